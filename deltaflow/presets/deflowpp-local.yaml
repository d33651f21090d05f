# DeFlow++ (SeFlow++'s network, OpenSceneFlow conf/model/deflowpp.yaml): three frames (P_t−2, P_t−1, P_t),
# 0.2 m pillars over ±51.2 m, z [−3, 3] m in one cell (512×512 pseudo-image), the shared-weight U-Net fusing
# the three frames, GRU decoder with 2 iterations. Trained here with the supervised DeFlow loss as the other
# pillar presets (SeFlow++'s self-supervised loss is not in this package yet).
model:
  name: deflowpp
  voxel_size: [0.2, 0.2, 6.0]
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  num_frames: 3
  num_iters: 2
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
    name: deflow
  optimizer: adam
  lr: 0.0002
  lr_schedule: constant
  max_epochs: 15
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
