# ScanNet at half the 640x480 depth size (colour is resized from 1296x968); labels are ScanNet ids, hence
# the ScanNet tree. Sensor depth: SplaTAM's densification and mapping depth weight, as the 7scenes preset.
mapping:
  depth_weight: 1.0
densify:
  edge_radius_scale: 1.0
  silhouette_threshold: 0.5
tracking:
  jacobian_stride: 2
semantics:
  codec: onehot
run:
  resolution: 320x240
  tree: scannet_v2.json
