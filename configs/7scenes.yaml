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
# The finite-difference step of LM's Jacobian is 1e-4 (default 1e-3): on redkitchen pairs a 1e-3 step turned
# a 0.3 degree rotation error into a translation (rotation and translation are nearly interchangeable for
# the image; the larger step blurs the small difference), 1e-4 solved it. Over frames 0-399 ATE went from
# 3.69 to 3.43 cm (lower at every length checked) and 11.95 to 10.94 s/frame (9.2 instead of 11.0 LM
# iterations per frame).
# Tracking adds the frame-to-frame odometry term (tracking.odometry_weight 1, frames blurred by 2 pixels, 3 cm
# depth gate) next to the map: 3.43 -> 3.39 cm over frames 0-399 (2.79 vs 2.87 cm after 200 frames), at
# 13.80 instead of 10.94 s/frame.
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  zero_velocity_fallback: true
  lm_iterations: 16
  lm_fd_step: 0.0001
  odometry_weight: 1.0
semantics:
  codec: none
run:
  resolution: 320x240
