# Microsoft 7-Scenes (frame-%06d.color/depth/pose) at a CPU-friendly resolution: half of the native 640x480.
# 7-Scenes has no semantic labels, so no semantic channels are optimised.
# Handheld Kinect motion: the previous pose is tried as a start next to the constant-velocity guess
# (tracking.zero_velocity_fallback; without it tracking lost redkitchen at frame 40 at 320x240).
# Kinect depth (noisy, flying pixels at object boundaries; the loader registers colour to it): the map keeps
# SplaTAM's densification and depth weight instead of the defaults tuned on exact synthetic depth. On
# redkitchen at 320x240 with the defaults (edge radius 0.5, densify below silhouette 0.97, mapping depth
# weight 2) ATE was 1.09 / 2.76 cm after 60 / 100 frames, with these settings 0.60 / 1.66 cm.
# Tracking gets up to 16 LM iterations (default 8; LM averaged 7.15 of 8 per frame here). On redkitchen at
# 320x240 with registered colour, ATE after 100 / 150 / 200 frames was 1.52 / 2.32 / 3.55 cm with 8 and
# 1.06 / 1.81 / 3.05 cm with 16; converging further lets the older map pull the camera back where it was
# first mapped.
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  zero_velocity_fallback: true
  lm_iterations: 16
semantics:
  codec: none
run:
  resolution: 320x240
