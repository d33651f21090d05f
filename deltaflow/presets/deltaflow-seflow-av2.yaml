# ΔFlow (AV2 leaderboard model, SPEC §2.1) trained self-supervised with SeFlow's loss (SPEC §8): no
# ground-truth flow is read; run `deltaflow label DATA/train` (DUFOMap + HDBSCAN) first. Validation
# scores ground truth where DATA/val has it.
# Recipe: the SeFlow reference's training command as far as we know it — loss weights all 1.0
# (chamfer, dynamic chamfer, static, cluster), Chamfer cap 2 m, Adam at a constant 2e-4, 9 epochs,
# batch 16 (here 2 per GPU × 8 GPUs). The reference trains DeFlow (2 frames) this way; the ΔFlow model
# keeps its 5 frames (SeFlow's terms use the pair P_{t−1}, P_t only).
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
    name: seflow
    self_supervised:
      chamfer_weight: 1.0
      dynamic_chamfer_weight: 1.0
      static_weight: 1.0
      cluster_weight: 1.0
      chamfer_cap_m: 2.0
  optimizer: adam
  lr: 0.0002
  lr_schedule: constant
  max_epochs: 9
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
