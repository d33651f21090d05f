"""Names of the preprocessed HDF5 layout (SPEC §5). One file per log, one group per timestamp.

The dataset names are the reference's, so files it wrote stay readable; our files add attributes.
"""
from __future__ import annotations

# 1: first release. 2: adds ATTR_SEGMENT_STARTS (a file without it, e.g. of version 1, is one segment).
SCHEMA_VERSION = 2

LIDAR = "lidar"                          # (N, 3) float32, ego frame (reference AV2 files: up-LiDAR frame)
GROUND_MASK = "ground_mask"              # (N,) bool
POSE = "pose"                            # (4, 4) float64 world_SE3_ego
FLOW = "flow"                            # (N, 3) float32 total flow (ego + object), metres per frame
FLOW_IS_VALID = "flow_is_valid"          # (N,) bool
FLOW_CATEGORY = "flow_category_indices"  # (N,) uint8 AV2 index
FLOW_INSTANCE = "flow_instance_id"       # (N,) int16 track index + 1, 0 = none
EGO_MOTION = "ego_motion"                # (4, 4) float64 ego1_SE3_ego0 = inv(pose1) @ pose0
LIDAR_ID = "lidar_id"                    # (N,) uint8
LIDAR_DT = "lidar_dt"                    # (N,) float32 seconds (offset_ns / 1e9)
EVAL_MASK = "eval_mask"                  # (N,) bool, val/test
# Real-scan labels without flow for moving points (SemanticKITTI): True = a moving object (its flow is
# unknown, so not valid); static labelled points are valid with flow = ego-motion flow. Scored by the
# moving-object IoU (LiDAR-MOS convention) and the static EPE of `deltaflow eval`.
MOVING_MASK = "moving_mask"              # (N,) bool

# File attributes written by deltaflow (absent in reference files).
ATTR_SCHEMA_VERSION = "deltaflow_schema_version"
ATTR_FRAME = "coordinate_frame"          # "ego"
ATTR_UNITS = "units"                     # "m"
ATTR_FRAME_RATE = "frame_rate_hz"
ATTR_SOURCE = "source"
ATTR_GT_OPTIONS = "gt_options"           # JSON string
ATTR_COMPLETE = "complete"               # True only once every group is written
ATTR_SOURCE_NUM_SWEEPS = "source_num_sweeps"          # sweeps in the raw log (resume check)
ATTR_MEASURED_INTERVAL_S = "measured_frame_interval_s"  # median sweep spacing of the raw log
ATTR_HAS_EVAL_MASK = "has_eval_mask"                  # official eval masks were given to preprocessing
ATTR_POSE_SOURCE = "pose_source"       # where the poses came from: a file, a topic, an odometry
ATTR_GROUND_METHOD = "ground_method"   # the ground method(s) used per frame, as ground.GroundTally.describe words them
ATTR_POSE_CHECK = "pose_check"         # what the poses check measured (deltaflow/data/pose_check.py)
# Group names (str array) of the first frame of each segment, oldest first; a gap in the sweeps starts
# a new segment, and no pair, flow label or history window crosses from one segment into the next.
ATTR_SEGMENT_STARTS = "segment_starts"
# (3,) float64: the LiDAR's position in the points' frame (the rays' origin), where the source says it
# (AV2: the up LiDAR's calibration). Absent: the self-supervision labels fall back on the source's default.
ATTR_SENSOR_ORIGIN = "sensor_origin_m"

# Optional self-supervision labels (``deltaflow label``, ``preprocess … --self-supervised``;
# deltaflow/data/selfsupervised.py). Any schema-2 file may carry them; readers that do not know them
# ignore them. They are versioned on their own: ATTR_SSL_VERSION says which labelling wrote them and
# ATTR_SSL_OPTIONS (JSON) with what settings. The dataset names are the SeFlow reference's (as far as
# we know its label script), so its labelled files are read as well.
SSL_DYNAMIC = "dufo_label"               # (N,) uint8 1 = dynamic (DUFOMap, world frame), 0 = static; ground 0
SSL_CLUSTER = "label"                    # (N,) int32 HDBSCAN cluster of the dynamic points, 1.., 0 = none
SSL_VERSION = 1                          # 1: DUFOMap + component vote + HDBSCAN of the dynamic points
ATTR_SSL_VERSION = "ssl_label_version"
ATTR_SSL_OPTIONS = "ssl_label_options"   # JSON string
ATTR_SSL_SECONDS = "ssl_label_seconds"   # float: wall seconds the labelling of this log took (absent before)

# Index files written beside the logs (the reference's names): lists of [log_id, timestamp str].
INDEX_ALL = "index_total.pkl"
INDEX_FLOW = "index_flow.pkl"
INDEX_EVAL = "index_eval.pkl"
