# Microsoft 7-Scenes at half the native 640x480, no semantics (the dataset has no labels).
# Handheld Kinect v1: the previous pose is also tried as a tracking start, a frame-to-frame odometry term
# backs the map up where it is thin, and the map keeps SplaTAM's densification and depth weight (noisy
# depth at object edges). Measurements behind these values: docs/results.md.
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
