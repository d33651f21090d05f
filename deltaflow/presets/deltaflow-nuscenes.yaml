# ΔFlow for nuScenes: the paper's local configuration (SPEC §2.1, as for Waymo; SPEC names no other
# for nuScenes): 0.2 m voxels, ±51.2 m, 5 frames at 10 Hz (`deltaflow preprocess nuscenes` resamples
# the 20 Hz LIDAR_TOP sweeps), 512×512×32 grid. z: the reference stores nuScenes points in the
# LIDAR_TOP frame (1.84 m above the ground) and crops z to ±3.2 m there; our files are in the ego
# frame (ground at z ≈ 0, docs/nuscenes.md), so the same 6.4 m slab is z ∈ [-1.4, 5.0] here.
model:
  name: deltaflow
  voxel_size: [0.2, 0.2, 0.2]
  point_cloud_range: [-51.2, -51.2, -1.4, 51.2, 51.2, 5.0]
  num_frames: 5
  decay_factor: 0.4
  planes: [16, 32, 64, 128, 256, 256, 128, 64, 32, 16]
  num_layer: [2, 2, 2, 2, 2, 2, 2, 2, 2]
  decoder: mlp
# The paper's local recipe (as deltaflow-local): batch 32 = 4 per GPU × 8 GPUs, fixed lr 4e-3,
# 15 epochs, gradient clip 5.0. Only keyframes carry labels (one frame in five): training samples are
# the labelled keyframes with their 10 Hz history. Data: DATA/train and DATA/val as preprocess writes them.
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
