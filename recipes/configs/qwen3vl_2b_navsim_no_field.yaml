# qwen3vl_2b_navsim_no_field: the matched control of qwen3vl_2b_navsim. Everything is
# identical (prompt, placeholders, heads, data, schedule, seed) except beta = 0: the risk
# field receives no supervision and no gradient reaches the backbone through it. Same data
# as qwen3vl_2b_navsim (outputs/data/navsim, built as its header says).
#   accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py \
#       --config recipes/configs/qwen3vl_2b_navsim_no_field.yaml --set data.path=/data/navsim_scenes
extends: qwen3vl_2b_navsim.yaml
preset: qwen3vl_2b_navsim_no_field
model:
  config:
    beta_field: 0.0
