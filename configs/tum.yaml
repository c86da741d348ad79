# TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt) at a CPU-friendly resolution: half of the native 640x480.
# TUM has no semantic labels, so no semantic channels are optimised.
# Handheld Kinect motion: the previous pose is tried as a start next to the constant-velocity guess
# (tracking.zero_velocity_fallback; without it tracking lost redkitchen at frame 40 at 320x240).
tracking:
  zero_velocity_fallback: true
semantics:
  codec: none
run:
  resolution: 320x240
