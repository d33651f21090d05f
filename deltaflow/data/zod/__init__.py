"""The Zenseact Open Dataset (ZOD Sequences and Drives: info JSON, LiDAR .npy, ego motion) → deltaflow HDF5 logs."""
