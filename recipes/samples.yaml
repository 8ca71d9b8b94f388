# The three small datasets in ../shared/samples (robosuite Panda, written by the real
# lerobot writers and in the RoboReward layout), resampled to 2 fps.
output: out/samples
resolution: [96, 96]
ingest: {episodes_per_shard: 4}
sources:
  - {name: robosuite_v30, format: lerobot, path: ../shared/samples/lerobot-v3.0, fps: 2.0,
     camera: observation.images.agentview, embodiment: panda, action_chunk: 10}
  - {name: robosuite_v21, format: lerobot, path: ../shared/samples/lerobot-v2.1, fps: 2.0,
     camera: observation.images.agentview, embodiment: panda, action_chunk: 10}
  - {name: robosuite_rr, format: roboreward, path: ../shared/samples/roboreward, fps: 2.0,
     splits: [test], embodiment: panda, action_chunk: 10}
