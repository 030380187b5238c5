# rl_tiny: stage 3 (GRPO on the PDM score) from the tiny demo's planner, on CPU.
# Run the demo first (accelerate launch recipes/train_vla.py writes outputs/tiny/model), then:
#   accelerate launch recipes/train_rl.py
preset: rl_tiny
seed: 0
data:
  path: outputs/data/synthetic_tiny_v2  # the demo's scenes
model:
  base: outputs/tiny/model              # the demo's planner (stage 2)
optim:
  lr: 1.0e-4                # a small step away from the imitation policy
  lr_heads: 3.0e-4
  max_grad_norm: 1.0
schedule:
  name: constant
  warmup_ratio: 0.0
train:
  max_steps: 200
  epochs: null
  per_device_batch_size: 8  # scenes a step, each with rl.group_size samples
  log_every_steps: 10
checkpoint:
  every_steps: 100
  keep_last: 2
eval:
  every_steps: 0
  batch_size: 16
  pdm_num_proc: 2
  input_checks: false
rl:
  group_size: 8
  sigma_xy: 0.5             # metres: samples a lane's width apart score differently
  sigma_heading: 0.05
  reward: pdms
  kl_weight: 0.05           # stay near the stage-2 policy
  updates_per_batch: 2
  score_num_proc: 1
