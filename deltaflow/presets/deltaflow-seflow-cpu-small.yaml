# The small CPU ΔFlow (deltaflow-cpu-small) trained self-supervised with SeFlow's loss (SPEC §8), for own
# unlabelled logs: `deltaflow preprocess folder|rosbag … DIR/train/ --self-supervised` (or `deltaflow label
# DIR/train`), then `deltaflow train --preset deltaflow-seflow-cpu-small --data DIR [--init CKPT]`.
# No ground-truth flow is read. data.val is off (own logs rarely have labels); data.val=val validates
# on labelled logs there. Loss weights as in deltaflow-seflow-av2 but the cluster term's (doubled, see
# train.loss); schedule as deltaflow-cpu-small but with a short warm-up (see train.warmup_epochs).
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
  val: null
  train_index: ssl
  # 2 as deltaflow-cpu-small. Batch 1 for twice the steps (the same samples) gave 0.512 / 0.547 against a
  # rerun of this preset's 0.527 / 0.553 (seeds 0 / 1, OMP_NUM_THREADS=1) in 1.15× the time: no gain per minute
  batch_size: 2
  val_batch_size: 2
  num_workers: 1
  augment:
    # 0.8 as the reference's. Off, 757 steps gave 0.500 / 0.542 against 0.527 / 0.553 (seeds 0 / 1), but the
    # offset pushes 27 % of the non-ground points above the 3.2 m range: off, the network sees 1.44× the voxels
    # and a step takes 1.24× as long (1.12 against 0.90 s, interleaved in one process): no gain per minute
    height_offset_p: 0.8
    height_offset_range_m: [0.5, 2.0]
    flip_x_p: 0.2
    flip_y_p: 0.2
train:
  loss:
    name: seflow
    self_supervised:
      # 2, not the reference's 1: in a short run the Chamfer terms (nearest neighbours, which shrink a moving
      # object's motion) outpull the cluster targets. benchmarks/train_selfsupervised.py, seed 0, 757 steps:
      # held-out Mean Dynamic 0.538 → 0.505 (OTHER_VEHICLES 0.588 → 0.493, cars 0.370 → 0.355)
      cluster_weight: 2.0
      # 1 as the reference's. Seeds 0 / 1, 757 steps, against 0.505 / 0.553: 2 0.582 (seed 1); 0.5 0.589 / 0.577
      dynamic_chamfer_weight: 1.0
      # 1 as the reference's. Seeds 0 / 1, 757 steps, against 0.505 / 0.553: 2 (which with the cluster
      # weight 2 is SeFlow's first release's balance, whose Chamfer terms were halved) 0.565 / 0.572;
      # 0.5 0.538 / 0.549
      static_weight: 1.0
  optimizer: adam
  # 2e-3 as deltaflow-cpu-small. Seeds 0 / 1, 757 steps, against 0.505 / 0.553: 4e-3 0.528 / 0.557,
  # 1e-3 0.545 / 0.590
  lr: 0.002
  # 2e-5 gave 0.537 / 0.556 against a rerun of this preset's 0.527 / 0.553 (OMP_NUM_THREADS=1)
  min_lr: 0.0002
  lr_schedule: cosine
  # 0.05 epoch, not deltaflow-cpu-small's 0.5 (the references warm up not at all): a run of 30 CPU
  # minutes is under two epochs, and half an epoch of warm-up spent a third of it below the set rate
  # (held-out Mean Dynamic 0.562 → 0.538, seed 0, 757 steps, cluster weight 1)
  warmup_epochs: 0.05
  max_epochs: 10
  gradient_clip: 5.0
  accelerator: cpu
  devices: 1
  save_top_k: 2
  log_every_n_steps: 5
