# VoteFlow (CVPR 2025, OpenSceneFlow conf/model/voteflow.yaml on conf/config.yaml's grid) as the reference trains
# it (OpenSceneFlow README: model=voteflow optimizer.lr=2e-4 StepLR step_size=6 epochs=12 batch_size=4 m=8 n=128
# loss_fn=seflowLoss, all four SeFlow terms at 1.0, +ssl_label=seflow_auto): 0.2 m pillars over ±51.2 m, z [−3, 3] m
# in one cell (512×512), FastFlow3D's pillar encoder and U-Net, the translation vote (the first 128 P_t pillars
# within 11 cells, pooled over the 8 nearest P_t−1 pillars, a 22 × 22 volume), one hidden decoder layer;
# 6,892,755 parameters. Self-supervised: run `deltaflow label DATA/train` (DUFOMap + HDBSCAN) first. Two frames.
model:
  name: voteflow
  voxel_size: [0.2, 0.2, 6.0]
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  num_frames: 2
  use_voting: true
  src_neighbours: 8
  dst_candidates: 128
  use_ball_query: false
  vote_range_frames: 1
  decoder_layers: 1
  vol_conv_hidden_dim: 16
# Global batch 16 = 4 per GPU × 4 GPUs (the README's 4 × V100 run); same data and augmentation as the other presets.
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
    name: seflow
    self_supervised:
      chamfer_weight: 1.0
      dynamic_chamfer_weight: 1.0
      static_weight: 1.0
      cluster_weight: 1.0
      chamfer_cap_m: 2.0
  optimizer: adam
  lr: 0.0002
  lr_schedule: step
  lr_step_epochs: 6
  lr_step_gamma: 0.5
  max_epochs: 12
  gradient_clip: 5.0
  devices: auto
  sync_batchnorm: true
  save_top_k: 3
