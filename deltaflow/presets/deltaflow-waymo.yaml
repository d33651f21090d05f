# ΔFlow of the paper's Waymo runs (SPEC §2.1, §4): 0.2 m voxels, ±51.2 m, 5 frames, 512×512×32 grid.
# z: the reference stores Waymo points 2.184 m lower (z minus the TOP LiDAR's mounting height) and
# crops z to ±3.2 m there; our Waymo files keep the vehicle frame (ground at z ≈ 0, docs/waymo.md),
# so the same slab is z ∈ [-1.0, 5.4] here (6.4 m, 32 voxels).
model:
  name: deltaflow
  voxel_size: [0.2, 0.2, 0.2]
  point_cloud_range: [-51.2, -51.2, -1.0, 51.2, 51.2, 5.4]
  num_frames: 5
  decay_factor: 0.4
  planes: [16, 32, 64, 128, 256, 256, 128, 64, 32, 16]
  num_layer: [2, 2, 2, 2, 2, 2, 2, 2, 2]
  decoder: mlp
# The paper's local recipe (as deltaflow-local): batch 32 = 4 per GPU × 8 GPUs, fixed lr 4e-3,
# 15 epochs, gradient clip 5.0. Data: `deltaflow preprocess waymo` into DATA/train and DATA/val.
data:
  train: train
  val: val
  batch_size: 4
  val_batch_size: 1
  num_workers: 4
  augment:
    height_offset_p: 0.8
    height_offset_range_m: [0.5, 2.0]
    flip_x_p: 0.2
    flip_y_p: 0.2
train:
  loss:
    name: deltaflow
  optimizer: adam
  lr: 0.004
  lr_schedule: constant
  max_epochs: 15
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
