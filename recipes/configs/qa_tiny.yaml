# qa_tiny: stage 1 (driving QA) on CPU in about a quarter of an hour, `accelerate launch recipes/train_qa.py`.
# Writes a tiny random Qwen3-VL (outputs/tiny_base, shared with the READ presets) if missing,
# 6000 synthetic scenes with more curves than the READ demo's world (outputs/data/synthetic_qa_v2)
# and their driving questions (outputs/data/driving_qa_tiny_v2), trains the whole tiny model on
# them, one conversation per scene, scores held-out accuracy per question kind (eval_results.json) and saves
# outputs/qa_tiny/model, which stage 2 takes as its base:
#   accelerate launch recipes/train_vla.py --set model.base=outputs/qa_tiny/model
preset: qa_tiny
seed: 0
data:
  path: outputs/data/driving_qa_tiny_v2
  build: true
  scenes: outputs/data/synthetic_qa_v2
  build_synthetic: true
  num_scenes: 6000          # 5400 train / 300 validation / 300 test scenes (a minute to build)
  val_fraction: 0.05
  test_fraction: 0.05
  build_num_proc: 2
  synthetic:
    layout_weights: [0.15, 0.35, 0.25, 0.25]   # straight, curve, T junction, four-way: bends to ask about
  max_answer_ratio: 2.0     # no answer of a kind more than twice as common as its rarest
  conversations: true       # all of a scene's questions in one sample: what first reads the road's bend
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
  max_steps: 3000           # 1500 steps still give the bend its commonest answer (docs/presets.md)
  epochs: null
  per_device_batch_size: 16
  gradient_accumulation_steps: 1
  log_every_steps: 50
checkpoint:
  every_steps: 1000
  keep_last: 2
eval:
  batch_size: 32
  max_new_tokens: 10
logging:
  trackers: [tensorboard]
