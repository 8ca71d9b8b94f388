# The paper's training mixture (WVM, Appendix A, Table 6) and its held-out Expert-VOC
# pools (Appendix C). Edit the paths; everything else reproduces the paper's settings.
output: out/paper
seed: 0
resolution: [256, 256]          # [width, height] of the frames the VAE sees
# model + train: paper scale (Appendix A). Wan2.2-TI2V-5B and umT5-xxl from local folders;
# 32 GPUs x 8 windows x 4 accumulation = global batch 1024, FSDP2 sharding per MoT layer
# with activation checkpointing, bf16 autocast on GPU.
model:
  preset: wvm-5b
  wan_dir: /models/Wan2.2-TI2V-5B      # diffusion_pytorch_model-0000X-of-00003.safetensors + index
  vae: wan2.2-vae
  vae_path: /models/Wan2.2-TI2V-5B/Wan2.2_VAE.pth
  text: umt5-xxl
  text_path: /models/umt5-xxl          # tokenizer + encoder
  lam: 1.0
  prefix_p: 0.5
  grad_checkpointing: true
train:
  steps: 30000
  batch_size: 8
  grad_accum: 4
  workers: 32
  strategy: fsdp
  use_gpu: true
  lr: 1.0e-4
  warmup_steps: 500
ingest:
  episodes_per_shard: 64
  frame_quality: 95
sources:
  - name: robocoin               # LeRobot v2.1 (+ annotations/*.jsonl), 30/50 fps
    format: lerobot
    path: /data/robocoin
    fps: 2.0
    camera: observation.images.cam_high_rgb
    embodiment: mixed
    holdout: {rule: shortest_per_instruction}
  - name: egodex                 # {part}/{task}/{i}.hdf5 + .mp4, 30 fps
    format: egodex
    path: /data/egodex
    fps: 2.0
    parts: [part1, part2, part3, part4, part5, extra]
    embodiment: human
    holdout: {rule: shortest_per_instruction}
  - name: roboreward             # OXE + RoboArena, 10 fps; train split, reward 5 only, DROID left view
    format: roboreward
    path: /data/roboreward
    fps: 2.0
    splits: [train]
    min_reward: 5
    droid_view: left
    embodiment: mixed
    holdout: {rule: uniform, fraction: 0.05}
  - name: robosuite              # self-collected LeRobot v3.0, 10 fps
    format: lerobot
    path: /data/robosuite
    fps: 2.0
    camera: observation.images.agentview
    embodiment: panda
    action_chunk: 10
    holdout: {rule: uniform, fraction: 0.05}
  - name: agilex_single          # 15 fps, 3 fps after resampling, small set: 20% held out
    format: lerobot
    path: /data/agilex_single
    fps: 3.0
    camera: observation.images.cam_high
    embodiment: agilex
    action_chunk: 50
    holdout: {rule: uniform, fraction: 0.2}
  - name: agilex_dual
    format: lerobot
    path: /data/agilex_dual
    fps: 3.0
    camera: observation.images.cam_high
    embodiment: agilex
    action_chunk: 50
    holdout: {rule: uniform, fraction: 0.2}
  - name: arx
    format: lerobot
    path: /data/arx
    fps: 3.0
    camera: observation.images.cam_high
    embodiment: arx
    action_chunk: 50
    holdout: {rule: uniform, fraction: 0.2}
