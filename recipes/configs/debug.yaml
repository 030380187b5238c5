# debug: a few seconds on CPU, for tests and for checking a setup end to end.
# A tiny random backbone, 24 synthetic scenes, two optimizer steps, then a checkpoint,
# the final export and an evaluation on 4 test scenes.
#   accelerate launch recipes/train_vla.py --config recipes/configs/debug.yaml
preset: debug
seed: 0
data:
  path: outputs/data/synthetic_debug
  build_synthetic: true
  num_scenes: 24            # 20 train / 2 validation / 2 test at the default fractions
  val_fraction: 0.1
  test_fraction: 0.1
model:
  base: outputs/tiny_base
  build_tiny_base: true
  config:
    num_risk_tokens: 20     # a 5 x 4 coarse grid, upsampled 16x to the 80 x 64 field
    risk_grid: [5, 4]
    decoder_channels: [16, 16, 8, 8, 8]
    num_queries: 3
    head_hidden_size: 32
    llm_training: lora
    lora_rank: 4
    lora_alpha: 8
    lora_dropout: 0.1       # non-zero so resume tests cover the dropout RNG
optim:
  lr: 1.0e-3
  lr_heads: 3.0e-3
train:
  max_steps: 2
  epochs: null
  per_device_batch_size: 2
  gradient_accumulation_steps: 1
  log_every_steps: 1
checkpoint:
  every_steps: 1
  keep_last: 2
eval:
  every_steps: 0
  test_scenes: 4
  batch_size: 4
logging:
  trackers: [tensorboard]
