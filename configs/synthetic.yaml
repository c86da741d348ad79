# The synthetic room of `slam synth` (and of `slam run` without --data); the defaults of slam/config.py
# were chosen on this scene at 160x120. `run:` holds what SlamConfig has no place for.
semantics:
  codec: onehot
run:
  resolution: 160x120     # processing resolution; the generated scene is written at this size
  tree: replica_v2.json   # a file of the shipped trees/ folder or a path
  synthetic_frames: 50    # frames generated when --data is absent
