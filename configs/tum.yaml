# TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt) at a CPU-friendly resolution: half of the native 640x480.
# TUM has no semantic labels, so no semantic channels are optimised.
# Handheld Kinect motion: the previous pose is tried as a start next to the constant-velocity guess
# (tracking.zero_velocity_fallback; without it tracking lost redkitchen at frame 40 at 320x240).
# Kinect depth (noisy, flying pixels at object boundaries; TUM registers it to colour): the map keeps
# SplaTAM's densification and depth weight instead of the defaults tuned on exact synthetic depth, as the
# 7scenes preset does (measured there on the same sensor; no TUM data here to measure on).
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  zero_velocity_fallback: true
  lm_iterations: 16  # as the 7scenes preset (same sensor, handheld)
semantics:
  codec: none
run:
  resolution: 320x240
