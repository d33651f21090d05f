# ΔFlow (AV2 leaderboard model, SPEC §2.1) trained self-supervised with TeFlow's loss (SPEC §8):
# multi-frame Chamfer and dynamic Chamfer, static, temporal cluster vote; no ground-truth flow is read;
# run `deltaflow label DATA/train` first. Validation scores ground truth where DATA/val has it.
# Recipe: the TeFlow reference's training command — the unchanged ΔFlow (5 frames, 0.15 m voxels,
# ±38.4 / ±3 m), the four loss weights 1.0, Adam at 2e-3 halved every 9 epochs (StepLR), 15 epochs,
# batch 2 per GPU (the reference ran 8 GPUs: batch 16).
model:
  name: deltaflow
  voxel_size: [0.15, 0.15, 0.15]
  point_cloud_range: [-38.4, -38.4, -3.0, 38.4, 38.4, 3.0]
  num_frames: 5
  decay_factor: 0.4
  planes: [16, 32, 64, 128, 256, 256, 128, 64, 32, 16]
  num_layer: [2, 2, 2, 2, 2, 2, 2, 2, 2]
  decoder: mlp
  allow_indivisible_grid: true
data:
  train: train
  val: val
  train_index: ssl
  batch_size: 2
  val_batch_size: 1
  num_workers: 4
  augment:
    height_offset_p: 0.8
    height_offset_range_m: [0.5, 2.0]
    flip_x_p: 0.2
    flip_y_p: 0.2
train:
  loss:
    name: teflow
    self_supervised:
      chamfer_weight: 1.0
      dynamic_chamfer_weight: 1.0
      static_weight: 1.0
      cluster_weight: 1.0
      chamfer_cap_m: 2.0
  optimizer: adam
  lr: 0.002
  lr_schedule: step
  lr_step_epochs: 9
  lr_step_gamma: 0.5
  max_epochs: 15
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
