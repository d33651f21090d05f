# SeFlow++ (HiMo, 2025): DeFlow++ (three frames, deflowpp) trained self-supervised with SeFlow++'s loss —
# SeFlow's four terms with the Chamfer terms checked forwards (q + ΔF against P_t) and backwards (q − ΔF
# against P_t−2) and halved. No ground-truth flow is read: run `deltaflow label DATA/train` first.
# Recipe: OpenSceneFlow's SeFlow++ command as far as we know it — loss weights all 1.0, Chamfer cap 2 m,
# Adam at a constant 2e-4, batch 16 (4 per GPU × 4 GPUs), 9 epochs as SeFlow.
model:
  name: deflowpp
  voxel_size: [0.2, 0.2, 6.0]
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  num_frames: 3
  num_iters: 2
data:
  train: train
  val: val
  train_index: ssl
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
    name: seflowpp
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
