# A ΔFlow that trains in minutes on 2 CPU cores (synthetic logs, benchmarks/train_synthetic.py).
# 0.2 m voxels over ±38.4 m (the bucketed metric scores points within 35 m) and z ±3.2 m give a
# 384×384×32 grid (every axis divisible by 16 for the 4-level U-Net); one block per stage and
# quarter-width planes (834k parameters instead of 19.9 M). 0.4 m voxels train ~1.8× faster per step
# but were measured clearly less accurate at equal steps (held-out Mean Dynamic 0.33 vs 0.26): a
# pedestrian is one 0.4 m voxel wide.
model:
  name: deltaflow
  voxel_size: [0.2, 0.2, 0.2]
  point_cloud_range: [-38.4, -38.4, -3.2, 38.4, 38.4, 3.2]
  num_frames: 5
  decay_factor: 0.4
  planes: [16, 16, 32, 32, 64, 64, 32, 32, 16, 16]
  num_layer: [1, 1, 1, 1, 1, 1, 1, 1, 1]
  decoder: mlp
data:
  train: train
  val: val
  batch_size: 2
  val_batch_size: 2
  num_workers: 1
  augment:
    height_offset_p: 0.8
    height_offset_range_m: [0.5, 2.0]
    flip_x_p: 0.2
    flip_y_p: 0.2
train:
  loss:
    name: deltaflow
  optimizer: adam
  lr: 0.002
  min_lr: 0.0002
  lr_schedule: cosine
  warmup_epochs: 0.5
  max_epochs: 10
  gradient_clip: 5.0
  accelerator: cpu
  devices: 1
  save_top_k: 2
  log_every_n_steps: 5
