# Fast Neural Scene Flow (ICCV 2023) with the published settings, fitted to every point, as the reference runs it: NSFP's MLP prior 3 → 128 ×8 → 3 fitted per frame
# to the distance from each warped point to the nearest point of P_t (exact here; the reference interpolates a
# 0.1 m distance-transform grid), Adam lr 8e-3, ≤ 5000 iterations, early stop after 30 iterations without
# progress, ±51.2 m × z [−3, 3] m. Nothing to train. On a CPU about 277 s for a 100k-point AV2 pair on one
# thread (README "Methods"); `fastnsf` is these settings fitted to 16,384 points of each frame.
model:
  name: fastnsf
  num_frames: 2
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  filter_size: 128
  layer_size: 8
  iterations: 5000
  lr: 0.008
  min_delta: 0.00005
  early_patience: 30
  max_points: null
  nearest: auto
  seed: 0
