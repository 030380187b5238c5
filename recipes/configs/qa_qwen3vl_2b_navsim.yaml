# qa_qwen3vl_2b_navsim: stage 1 (driving QA) for Qwen3-VL-2B on NAVSIM scenes, with LoRA.
# The questions come from the NAVSIM scene dataset of the READ preset (qwen3vl_2b_navsim.yaml,
# docs/navsim.md), built once into data.path, its splits kept:
#   accelerate launch --config_file recipes/accelerate/single_gpu.yaml recipes/train_qa.py \
#       --config recipes/configs/qa_qwen3vl_2b_navsim.yaml --set data.scenes=/data/navsim_scenes
# Then stage 2 from the merged stage-1 model:
#   accelerate launch ... recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml \
#       --set model.base=outputs/qa_qwen3vl_2b_navsim/model
# Batch: 16 questions per GPU x 1 accumulation step; with one GPU raise the accumulation for
# a larger effective batch. Rates: the usual LoRA choice for a 2B VLM.
preset: qa_qwen3vl_2b_navsim
seed: 0
data:
  path: outputs/data/navsim_qa
  build: true                          # build the questions of data.scenes when data.path is missing
  scenes: outputs/data/navsim          # build_navsim.py --merge output (train, validation, test)
  build_synthetic: false
  max_answer_ratio: 3.0
  num_workers: 8
  min_pixels: 65536                    # the READ preset's image budget: the same image tokens in both stages
  max_pixels: 147456
model:
  base: Qwen/Qwen3-VL-2B-Instruct
  build_tiny_base: false
  training: lora
  lora_rank: 16
  lora_alpha: 32
  lora_dropout: 0.05
  train_vision: false
  dtype: bfloat16                      # base weights in bf16; LoRA adapters stay fp32
  attn_implementation: sdpa
  gradient_checkpointing: true
optim:
  lr: 2.0e-4
  weight_decay: 0.01
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.03
  min_lr_ratio: 0.1
train:
  epochs: 1
  max_steps: null
  per_device_batch_size: 16
  gradient_accumulation_steps: 1
  mixed_precision: bf16
  log_every_steps: 20
checkpoint:
  every_steps: 1000
  keep_last: 3
eval:
  every_steps: 2000
  num_questions: 1024
  test_questions: 8192
  batch_size: 32
  max_new_tokens: 12
logging:
  trackers: [tensorboard]
  project: read_vla
