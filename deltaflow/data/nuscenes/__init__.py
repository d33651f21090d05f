"""nuScenes (v1.0-mini / v1.0-trainval): our reader of the JSON tables and LIDAR_TOP .pcd.bin files,
20 → 10 Hz resampling, box-derived flow labels at keyframes, the official splits (docs/nuscenes.md)."""
