# ICP-Flow (CVPR 2024) as the reference runs it (conf/model/icpflow.yaml): both frames clustered together by
# HDBSCAN (min cluster size 20, the 200 largest clusters), static pairs (a cluster with itself) and then
# dynamic pairs matched by a translation histogram's peaks + point-to-point ICP (correspondences within
# 0.1 m, ≤ 100 iterations), accepted by translation ≤ 1.67 m, inlier IoU ≥ 0.2, pitch/roll ≤ 9° and mean
# nearest distance < 0.2 m; segments of up to 10,000 points. Nothing to train: `deltaflow eval --model icp-flow`.
model:
  name: icp-flow
  num_frames: 2
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  thres_dist: 0.1
  translation_frame: 1.67
  thres_iou: 0.2
  max_points: 10000
  min_cluster_size: 20
  max_clusters: 200
  thres_box: 0.1
  thres_rot: 0.1
  thres_error: 0.2
  icp_iterations: 100
  icp_relative_rmse: 0.000001
  peaks: 5
  nms_kernel: 11
  seed: 0
