# `curate demo`: the whole path on the embedded synthetic data (curate.synth), on a CPU.
# A tiny WVM trained on expert episodes only (rewinding supplies the plateaus and the
# descents) scores a held-out mix of expert, hesitation and retry episodes.
# model: shipped — the checkpoint in demo_model/ (made by `curate train` with
#   recipes/demo_model.yaml on 4800 expert episodes; commands in demo_model/COMMANDS.md);
# model: train (`curate demo --train`) — trained in the run on train_data with model: and
#   train: below (wvm-tiny as is: cheaper than the shipped, widened model).
# `curate demo --out DIR` puts every path below under DIR (data in DIR/data/<source name>).
output: out/demo
seed: 0
resolution: [64, 64]
demo:
  model: shipped
  train_dataset: expert
  eval_dataset: evalset
  train_data: {episodes: 300, seed: 0, fps: 10, types: [expert]}   # scene variety matters more than windows per scene
  eval_data: {episodes: 48, seed: 1, fps: 10, types: [expert, hesitation, retry]}
sources:
  - name: expert
    format: lerobot
    path: out/demo/data/expert
    fps: 10
    embodiment: synth_arm
    action_chunk: 10
    progress_labels: progress.parquet
  - name: evalset
    format: lerobot
    path: out/demo/data/evalset
    fps: 10
    embodiment: synth_arm
    action_chunk: 10
    progress_labels: progress.parquet
    holdout: {rule: all}          # the whole set is held out (pool = eval): never trained on
ingest: {episodes_per_shard: 16}
encode:
  window_stride: 4
  rewind_ratio: 0.5
  plateau_ratio: 0.1
  vae_mode: window
  shard_max_samples: 500
model:
  preset: wvm-tiny
  vae: vae-small
  vae_path: demo_model/vae-small-synth-mw.safetensors   # relative to curate/assets; python -m curate.synth.vae_pretrain
  text: text-tiny
  lam: 0.0          # video co-training off on CPU: ~4x cheaper steps (the paper uses 1.0)
  prefix_p: 0.5
  prefix_keep_start: true
score:
  samples: 4        # noise draws per window, averaged (and value_std); one Euler step each, as in the paper
train:
  steps: 4000
  batch_size: 32
  lr: 2.0e-3
  warmup_steps: 200
  checkpoint_every: 500
  threads: 1
  val_every: 0
