# qa_tiny: stage 1 (driving QA) on CPU in about ten minutes, `accelerate launch recipes/train_qa.py`.
# Writes a tiny random Qwen3-VL (outputs/tiny_base, shared with the READ presets) if missing,
# 1000 synthetic scenes with more curves than the READ demo's world (outputs/data/synthetic_qa)
# and their driving questions (outputs/data/driving_qa_tiny), trains the whole tiny model on
# them, scores held-out accuracy per question kind (eval_results.json) and saves
# outputs/qa_tiny/model, which stage 2 takes as its base:
#   accelerate launch recipes/train_vla.py --set model.base=outputs/qa_tiny/model
preset: qa_tiny
seed: 0
data:
  path: outputs/data/driving_qa_tiny
  build: true
  scenes: outputs/data/synthetic_qa
  build_synthetic: true
  num_scenes: 1000          # 800 train / 100 validation / 100 test scenes
  val_fraction: 0.1
  test_fraction: 0.1
  build_num_proc: 2
  synthetic:
    layout_weights: [0.15, 0.35, 0.25, 0.25]   # straight, curve, T junction, four-way: bends to ask about
  max_answer_ratio: 2.0     # no answer of a kind more than twice as common as its rarest
model:
  base: outputs/tiny_base
  build_tiny_base: true
  training: full            # a random backbone has nothing for LoRA to adapt: train it all
  train_vision: true        # likewise its vision tower, which must learn to see the scene
optim:
  lr: 1.0e-3                # small random model: a large rate
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.05
train:
  max_steps: 1500           # 300 steps answer every kind with its commonest answer (docs/presets.md)
  epochs: null
  per_device_batch_size: 16
  gradient_accumulation_steps: 1
  log_every_steps: 50
checkpoint:
  every_steps: 500
  keep_last: 2
eval:
  batch_size: 32
  max_new_tokens: 10
logging:
  trackers: [tensorboard]
