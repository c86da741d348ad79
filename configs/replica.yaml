# Replica (NICE-SLAM/SplaTAM layout, semantic_class/ when present) at half the native 1200x680.
# At 600x340 tracking gets up to 20 LM iterations (it stops early once converged).
semantics:
  codec: onehot
tracking:
  lm_iterations: 20
  jacobian_stride: 2
run:
  resolution: 600x340
  tree: replica_v2.json
