"""MAN TruckScenes (nuScenes-like JSON tables, several LiDARs per truck) → deltaflow HDF5 logs."""
