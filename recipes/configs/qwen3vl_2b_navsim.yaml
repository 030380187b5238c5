# qwen3vl_2b_navsim: the paper's VLA setting (Sec. 3.3.2 and 4): Qwen3-VL-2B fine-tuned on
# NAVSIM with the front camera image, the navigation command as text, Nr = 80 risk
# latents and M = 6 trajectory queries, for 20 epochs on eight GPUs.
#
# Data (docs/navsim.md): navtrain with 2% of its logs held out for validation, navtest as
# the test split, joined into data.path (train / validation / test splits):
#   python data_prep/build_navsim.py --split trainval --tokens $NAVSIM_DEVKIT_ROOT/navsim/planning/script/config/common/train_test_split/scene_filter/navtrain.yaml \
#       --val-fraction 0.02 --num-proc 16 --out outputs/data/navsim_navtrain
#   python data_prep/build_navsim.py --split test --tokens .../scene_filter/navtest.yaml --num-proc 16 --out outputs/data/navsim_navtest
#   python data_prep/build_navsim.py --merge outputs/data/navsim_navtrain outputs/data/navsim_navtest --out outputs/data/navsim
#
#   accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py \
#       --config recipes/configs/qwen3vl_2b_navsim.yaml --set data.path=/data/navsim_scenes
#
# Batch: 8 scenes per GPU x 8 GPUs x 1 accumulation step = 64 scenes per optimizer step
# (with fewer GPUs raise gradient_accumulation_steps to keep 64: 4 GPUs -> 2, 1 GPU -> 8).
# navtrain's ~103k scenes then give ~1.6k steps per epoch, ~32k over 20 epochs.
# Rates: the paper gives none; these are the usual choices for LoRA on a 2B VLM.
# - LoRA 2e-4 and the placeholder rows 2e-4: new directions in a pretrained model;
# - heads 5e-4: the field decoder and trajectory head start from scratch and need more;
# - 3% linear warmup, then a cosine to 10% of each rate; gradients clipped at norm 1.
# For full fine-tuning set model.config.llm_training=full and optim.lr=1e-5 (base weights).
preset: qwen3vl_2b_navsim
seed: 0
data:
  path: outputs/data/navsim             # build_navsim.py --merge of navtrain (train, validation) and navtest (test)
  build_synthetic: false
  train_split: train
  eval_split: validation
  test_split: test
  num_workers: 8                       # image decoding and rasterising per GPU
  min_pixels: 65536                    # 64 image tokens at least
  max_pixels: 147456                   # 512 x 288 (build_navsim's --image-size): 144 image tokens for the front camera
model:
  base: Qwen/Qwen3-VL-2B-Instruct
  build_tiny_base: false
  config:
    backbone_dtype: bfloat16           # frozen base weights in bf16; adapters and heads stay fp32
    backbone_attn_implementation: sdpa # flash_attention_2 when installed
    num_risk_tokens: 80                # a 10 x 8 coarse grid, upsampled 8x to 80 x 64
    risk_grid: [10, 8]
    decoder_channels: [256, 128, 64, 32]
    num_queries: 6
    head_hidden_size: 512
    head_uses_ego_state: true
    predict_residual: true             # offsets from the constant-velocity rollout
    lambda_score: 1.0
    beta_field: 1.0                    # beta of the paper; the matched control sets 0
    field_weight_reg: 0.5              # lambda_r, the paper's best
    llm_training: lora
    lora_rank: 16
    lora_alpha: 32
    lora_dropout: 0.05
    train_vision: false
    train_merger: false
    gradient_checkpointing: true       # 80 + 6 placeholders and 144 image tokens per scene at batch 8
optim:
  lr: 2.0e-4
  lr_lora: 2.0e-4
  lr_token_rows: 2.0e-4
  lr_heads: 5.0e-4
  lr_vision: 2.0e-5                    # used only with train_vision / train_merger
  weight_decay: 0.01
  betas: [0.9, 0.999]
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.03
  min_lr_ratio: 0.1
train:
  epochs: 20
  max_steps: null
  per_device_batch_size: 8
  gradient_accumulation_steps: 1
  mixed_precision: bf16
  log_every_steps: 20
checkpoint:
  every_steps: 1000
  keep_last: 3
eval:
  every_steps: 2000
  num_scenes: 1024
  batch_size: 16
logging:
  trackers: [tensorboard]              # add wandb (pip install wandb) for W&B
  project: read_vla
