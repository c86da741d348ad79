# ScanNet (color/, depth/, pose/, label-filt/) at a CPU-friendly resolution: half of the 640x480 depth size
# (colour is resized from 1296x968). Labels are ScanNet ids, hence the ScanNet tree.
# Sensor depth: SplaTAM's densification and mapping depth weight, as in the 7scenes preset (measured there).
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
semantics:
  codec: onehot
run:
  resolution: 320x240
  tree: scannet_v2.json
