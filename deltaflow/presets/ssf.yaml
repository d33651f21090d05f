# SSF (ICRA 2025, OpenSceneFlow conf/model/ssf.yaml) as the reference trains it (OpenSceneFlow README:
# model=ssf optimizer.lr=8e-3 epochs=25 batch_size=64 loss_fn=deflowLoss "voxel_size=[0.2, 0.2, 6]"
# "point_cloud_range=[-51.2, -51.2, -3, 51.2, 51.2, 3]"): 0.2 m pillars over ±51.2 m, z [−3, 3] m in one
# cell (grid 512×512×1), both frames' union voxels through the dynamic scatter VFE, the sparse U-Net and the
# linear head; 38,842,019 parameters. Two frames only. The published ssf_long.ckpt (±102.4 m) loads with its
# own range from the checkpoint.
model:
  name: ssf
  voxel_size: [0.2, 0.2, 6.0]
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  num_frames: 2
# Global batch 64 = 8 per GPU × 8 GPUs (the README's 8×A100 run); same data and augmentation as the other
# presets, so a comparison differs only in the model.
data:
  train: train
  val: val
  batch_size: 8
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
  lr: 0.008
  lr_schedule: constant
  max_epochs: 25
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
