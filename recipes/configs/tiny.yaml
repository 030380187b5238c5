# tiny: the default demo, `accelerate launch recipes/train_vla.py` with no arguments.
# On a fresh machine with no GPU and no network it writes a tiny random Qwen3-VL
# (outputs/tiny_base, ~0.3 M parameters) and 2000 synthetic scenes
# (outputs/data/synthetic_tiny), trains for 800 steps (about 4 epochs), evaluates on the
# 200 held-out test scenes against the constant-velocity and constant-acceleration
# baselines, and exports outputs/tiny/model for `read-vla infer`. About 5 minutes on
# 2 CPU cores.
preset: tiny
seed: 0
data:
  path: outputs/data/synthetic_tiny
  build_synthetic: true
  num_scenes: 2000          # 1600 train / 200 validation / 200 test
  val_fraction: 0.1
  test_fraction: 0.1
model:
  base: outputs/tiny_base
  build_tiny_base: true
  config:
    num_risk_tokens: 20     # a 5 x 4 coarse grid, upsampled 16x to the full 80 x 64 m field
    risk_grid: [5, 4]
    decoder_channels: [32, 32, 16, 16, 8]
    num_queries: 3          # 3 proposals: the score head of a tiny model picks among few well
    head_hidden_size: 128
    head_uses_ego_state: true
    predict_residual: true  # offsets from the constant-velocity rollout
    llm_training: full      # a random backbone has nothing for LoRA to adapt: train it all
    train_vision: true      # likewise the random vision tower (it must learn to see lead cars)
optim:
  lr: 1.0e-3                # small random model: a large rate for every group
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.05
train:
  max_steps: 800
  epochs: null
  per_device_batch_size: 8  # one process on 2 cores: 8 scenes a step, ~0.3 s each
  gradient_accumulation_steps: 1
  log_every_steps: 50
checkpoint:
  every_steps: 400
  keep_last: 2
eval:
  every_steps: 200
  num_scenes: 64
  batch_size: 16
