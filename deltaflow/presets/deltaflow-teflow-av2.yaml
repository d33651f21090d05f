# ΔFlow (AV2 leaderboard model, SPEC §2.1) trained self-supervised with TeFlow's loss (SPEC §8):
# multi-frame Chamfer, static, temporal cluster consistency; no ground-truth flow is read; run
# `deltaflow label DATA/train` first. Validation scores ground truth where DATA/val has it.
# Where the values come from: TeFlow trains the unchanged ΔFlow (5 frames), so model, batch and
# schedule are ΔFlow's AV2 recipe (SPEC §4: Adam, warm-up to 2e-3 over 2 epochs, cosine to 2e-4,
# clip 5); the epoch count (15) and the loss weights (1.0 each, history Chamfer 0.5) are our choice —
# SPEC §8 gives the terms and the reference's cost (~20 h on 10 GPUs), not these values.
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
      static_weight: 1.0
      temporal_cluster_weight: 1.0
      history_chamfer_weight: 0.5
      chamfer_cap_m: 2.0
  optimizer: adam
  lr: 0.002
  min_lr: 0.0002
  lr_schedule: cosine
  warmup_epochs: 2
  max_epochs: 15
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
