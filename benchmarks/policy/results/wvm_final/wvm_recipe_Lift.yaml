output: out/pi_wvm/wvm/Lift/expert
seed: 0
resolution:
- 64
- 64
sources:
- name: Lift_expert
  format: lerobot
  path: /work/main/out/pi_wvm/data/Lift_wvm_expert
  fps: 10
  camera: observation.images.agentview
  embodiment: panda
  action_chunk: 10
  holdout:
    rule: none
ingest:
  episodes_per_shard: 16
encode:
  window_stride: 2
  rewind_ratio: 0.5
  plateau_ratio: 0.1
  shard_max_samples: 500
model:
  preset: wvm-tiny
  vae: vae-small
  vae_path: /work/main/curate/assets/demo_model/vae-small-synth.safetensors
  text: text-tiny
  lam: 0.0
  prefix_p: 0.5
train:
  steps: 8000
  batch_size: 32
  lr: 0.002
  warmup_steps: 200
  checkpoint_every: 2000
  threads: 1
score:
  samples: 4
