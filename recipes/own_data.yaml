# `curate fit` on your own robot data: the small CPU configuration.
#   curate fit recipes/own_data.yaml          # ingest -> pretrain vae -> pretrain video -> encode -> train
#   curate score recipes/own_data.yaml --checkpoint out/own/train/final --ingest out/own/ingest
#   curate filter out/own/quality --top 0.7
# Every step resumes after a kill and a rerun skips what is done (out/own/fit.json says which).
# Settings and budgets are those measured on robosuite, 90 unlabeled + 90 expert episodes at 64 px (times and
# scores: README "Train a small WVM on your own data"; docs/results.md, "`curate fit` at 6000 value steps").
output: out/own
seed: 0
resolution: [64, 64]            # multiples of 16; 64 px keeps everything CPU-sized
sources:
  # Everything you recorded: failures, hesitations, other tasks and robots are welcome here —
  # they train the VAE and the video world model (L_video), never the values. No labels needed.
  - name: all_episodes
    format: lerobot               # lerobot | egodex | roboreward | videofolder
    path: /data/my_robot/all
    fps: 10
    role: pretrain
  # The episodes that teach values: successful demonstrations (t/(T-1) targets) or episodes with
  # per-frame progress labels (progress_labels: a parquet episode_index, frame_index, progress).
  - name: demos
    format: lerobot
    path: /data/my_robot/demos
    fps: 10
    role: both                    # also pretrains the world model
    value_episodes: success       # all | success (success label / top reward) | [0, 3, 7, ...]
    holdout: {rule: uniform, fraction: 0.1}   # a held-out eval pool for validation / Expert-VOC
ingest: {episodes_per_shard: 16}
encode:                         # the value windows (paper: rewinding 0.5, plateau 0.1)
  window_stride: 1              # every frame anchors a window: with few episodes, density is what values learn from
  start_windows: true           # (the default) frames 0..2 anchor windows too: without them a pause at the start of an
                                # episode was valued as a finished task (docs/results.md, "Start windows")
  # copies: N adds N-1 passes, each shifted up to encode.shift px: N x the encode time. On robosuite, 2 was within
  # noise of 1; 5 gave -0.02 Hesitation-RMSE, retries unchanged, at 3-5x the encode (docs/results.md, "Value-window
  # density", "Five augmented copies")
  rewind_ratio: 0.5
  plateau_ratio: 0.1
  vae_mode: window
  shard_max_samples: 500
model:                          # the paper's configuration: pretrained video stream, λ = 1, p = 0.5
  preset: wvm-tiny
  arch:                         # wvm-tiny widened (the demo model's size: README)
    video: {dim: 64, ffn_dim: 128, num_layers: 3}
    value_dim: 48
    value_ffn_dim: 96
    value_pixels: true          # + the anchor frame's pixels as value tokens (not in the paper): at 64 px the VAE
                                # latents lose small objects and where a still arm is in the task
    value_video_dropout: 0.25   # a quarter of the training windows' value tokens see no video token: without it
                                # the value stream ignored the pixels in 2 of 4 runs (docs/results.md, "The anchor
                                # frame's pixels"); ~1.6x the CPU per value step with the pixels
  vae: vae-small                # width preset; curate fit sets model.vae_path: <output>/pretrain/vae
  text: text-tiny
  lam: 1.0                      # video co-training on (~1.3x the CPU of a λ = 0 step: benchmarks/lambda_cost.py)
  prefix_p: 0.5
  prefix_keep_start: true       # the prefix before the first frame is exactly 0 at inference: never randomized
  prefix_noise: 0.05            # noise on the training prefixes, since scoring chains the model's own estimates (not in
                                # the paper): without it the curate fit model's Hesitation-RMSE was 0.006-0.011 higher
                                # (docs/results.md, "`curate fit` at 6000 value steps")
  # curate fit sets wan_dir: <output>/pretrain/video and video_init: wan (the pretrained stream)
pretrain:
  vae:
    spatial_compression: 8      # 64 px -> an 8x8 latent grid (16x, Wan2.2's, leaves 4x4)
    steps: 600                  # ~1-1.4 s CPU per step at 8x (0.7 s at 16x): the costliest pretraining step
    batch_size: 16
    crop: 32                    # random 32-px crops: 4x cheaper steps than whole 64-px frames
    motion_weight: 10           # weight what moves (arm, gripper, objects) over the static scene
    lr: 3.0e-3
    checkpoint_every: 250
    threads: 1
  video:
    steps: 3000
    batch_size: 32
    lr: 2.0e-3
    warmup_steps: 100
    window_stride: 2            # pretraining windows: forward only (rewind_ratio 0), every 2nd anchor
    checkpoint_every: 500
    threads: 1
train:
  steps: 6000                   # 9 min on an idle core with value_pixels (~15 min CPU on a busy box); 4000 gave
                                # Hesitation-RMSE 0.052 against 0.038 at 6000 on robosuite (docs/results.md, "Start windows")
  batch_size: 32
  lr: 2.0e-3
  warmup_steps: 200
  checkpoint_every: 1000
  threads: 1
  ema_decay: 0.999
