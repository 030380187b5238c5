# tiny: the default demo, `accelerate launch recipes/train_vla.py` with no arguments.
# On a fresh machine with no GPU and no network it writes a tiny random Qwen3-VL
# (outputs/tiny_base) and a synthetic dataset (outputs/data/synthetic_tiny), trains for
# a few minutes on 2 CPU cores, evaluates on held-out synthetic scenes against the
# constant-velocity and constant-acceleration baselines and exports outputs/tiny/model.
preset: tiny
seed: 0
data:
  path: outputs/data/synthetic_tiny
  build_synthetic: true
  num_scenes: 1000
  val_fraction: 0.1
  test_fraction: 0.2
model:
  base: outputs/tiny_base
  build_tiny_base: true
  config:
    num_risk_tokens: 20
    risk_grid: [5, 4]
    decoder_channels: [32, 32, 16, 16, 8]
    num_queries: 6
    head_hidden_size: 128
    llm_training: full
optim:
  lr: 1.0e-3
  lr_heads: 1.0e-3
train:
  max_steps: 400
  epochs: null
  per_device_batch_size: 8
  log_every_steps: 25
checkpoint:
  every_steps: 200
  keep_last: 2
eval:
  every_steps: 200
  num_scenes: 64
  batch_size: 16
