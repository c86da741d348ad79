# ScanNet at the paper's resolution (640x480) with SplaTAM's ScanNet budgets: Adam tracking with 200
# iterations, 30 mapping iterations, a mapping window of 10 keyframes. Meant for a GPU (--device cuda).
# Sensor depth: SplaTAM's densification and mapping depth weight, as in the 7scenes preset (measured there).
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  method: adam
  adam_iterations: 200
mapping:
  depth_weight: 1.0
  iterations: 30
keyframes:
  window: 10
semantics:
  codec: onehot
run:
  resolution: 640x480
  tree: scannet_v2.json
