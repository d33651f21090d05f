# ICP-Flow for a CPU: the published clustering, matching and acceptance (icp-flow.yaml), with segments of up
# to 2,000 points (10,000 published) in registration and ≤ 30 ICP iterations (100). On the real AV2 pair the
# same 196 matches and three-way EPE (README "Methods").
model:
  name: icp-flow
  num_frames: 2
  point_cloud_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  thres_dist: 0.1
  translation_frame: 1.67
  thres_iou: 0.2
  max_points: 2000
  min_cluster_size: 20
  max_clusters: 200
  thres_box: 0.1
  thres_rot: 0.1
  thres_error: 0.2
  icp_iterations: 30
  icp_relative_rmse: 0.000001
  peaks: 5
  nms_kernel: 11
  seed: 0
