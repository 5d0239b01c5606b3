"""ugrt.calib: ChArUco detection, intrinsics, classical hand-eye and the GTSAM factor graph."""
