# qa_debug: stage 1 (driving QA) in a few seconds on CPU, for tests and for checking a setup.
# The debug preset's tiny random backbone and 24 synthetic scenes, their driving questions,
# two LoRA steps, a checkpoint after each, the merged export and a test evaluation.
#   accelerate launch recipes/train_qa.py --config recipes/configs/qa_debug.yaml
preset: qa_debug
seed: 0
data:
  path: outputs/data/driving_qa_debug
  build: true
  scenes: outputs/data/synthetic_debug   # the debug preset's scenes (same settings: one build serves both)
  build_synthetic: true
  num_scenes: 24
  val_fraction: 0.1
  test_fraction: 0.1
model:
  base: outputs/tiny_base
  build_tiny_base: true
  training: lora
  lora_rank: 4
  lora_alpha: 8
  lora_dropout: 0.1         # non-zero so resume tests cover the dropout RNG
optim:
  lr: 1.0e-3
train:
  max_steps: 2
  epochs: null
  per_device_batch_size: 4
  gradient_accumulation_steps: 1
  log_every_steps: 1
checkpoint:
  every_steps: 1
  keep_last: 2
eval:
  test_questions: 8
  batch_size: 8
  max_new_tokens: 10
  num_examples: 2
logging:
  trackers: [tensorboard]
