# FastNSF for a CPU: the published prior and optimiser, fitted to 8192 random points of each frame (the fitted
# prior still predicts every point) and stopped after 10 iterations without progress. A 100k-point AV2 pair in
# well under a minute on 2 cores (README "Measured here").
model:
  name: fastnsf
  num_frames: 2
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  filter_size: 128
  layer_size: 8
  iterations: 5000
  lr: 0.008
  min_delta: 0.00005
  early_patience: 10
  max_points: 8192
  nearest: auto
  seed: 0
