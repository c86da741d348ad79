# Replica (NICE-SLAM/SplaTAM layout, with semantic_class/ when present) at a CPU-friendly resolution:
# half of the native 1200x680. The SLAM settings keep the CPU defaults of slam/config.py but tracking
# (see below).
semantics:
  codec: onehot
# At 600x340 Levenberg-Marquardt needs more than the 8 default iterations: on room0 frame 1 (1.6 cm from
# the constant-velocity start) 8 iterations ended 3.5 cm off, 20 ended 0.94 cm off (the loop stops early
# once converged, so easy frames do not pay for it).
tracking:
  lm_iterations: 20
run:
  resolution: 600x340
  tree: replica_v2.json
