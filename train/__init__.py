"""train: training of the geometric (PointNet++) encoder."""
