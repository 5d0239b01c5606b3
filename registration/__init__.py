"""ugrt.registration: RGBD to clouds, kiss-icp stitching, CT surfaces, CT-to-camera alignment."""
