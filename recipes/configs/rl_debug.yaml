# rl_debug: a few seconds on CPU, for tests: two GRPO steps from the debug preset's planner.
# Train that planner first, then:
#   accelerate launch recipes/train_vla.py --config recipes/configs/debug.yaml
#   accelerate launch recipes/train_rl.py --config recipes/configs/rl_debug.yaml
extends: rl_tiny.yaml
preset: rl_debug
data:
  path: outputs/data/synthetic_debug
model:
  base: outputs/debug/model
train:
  max_steps: 2
  per_device_batch_size: 2
  log_every_steps: 1
checkpoint:
  every_steps: 1
eval:
  test_scenes: 4
  batch_size: 4
  pdm_num_proc: 1
rl:
  group_size: 4
