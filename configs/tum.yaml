# TUM RGB-D at half the native 640x480, no semantics (the dataset has no labels).
# The same Kinect v1 settings as the 7scenes preset (handheld motion, noisy depth at object edges).
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  zero_velocity_fallback: true
  lm_iterations: 16
  jacobian_stride: 2
  odometry_weight: 1.0
semantics:
  codec: none
run:
  resolution: 320x240
