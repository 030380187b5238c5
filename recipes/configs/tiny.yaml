# tiny: the default demo, `accelerate launch recipes/train_vla.py` with no arguments.
# On a fresh machine with no GPU and no network it writes a tiny random Qwen3-VL
# (outputs/tiny_base, ~0.3 M parameters) and 2000 sampled synthetic scenes, intersection-heavy
# and with counterfactual groups (outputs/data/synthetic_tiny_v2, about 2700 rows), trains for
# 1,200 steps (about 4.5 epochs), evaluates on the held-out test rows against the
# constant-velocity and constant-acceleration baselines, checks whether the model reads its
# image and command and what its field marks (eval_results.json: sensitivity, field,
# command following), and exports outputs/tiny/model for `read-vla infer`.
# The measurements behind each value: docs/presets.md.
preset: tiny
seed: 0
data:
  path: outputs/data/synthetic_tiny_v2
  build_synthetic: true
  num_scenes: 2000          # sampled scenes: 1600 train / 200 validation / 200 test, more rows with groups
  val_fraction: 0.1
  test_fraction: 0.1
  build_num_proc: 2         # the build is scene-parallel: both cores of the demo machine
  min_pixels: null          # the processor's own budget: 32 image tokens (4x as many read no better)
  synthetic:                # a world where the command and the image decide the plan within 4 s
    layout_weights: [0.1, 0.1, 0.4, 0.4]   # straight, curve, T junction, four-way
    near_junction_prob: 0.6                # intersection scenes at the junction's mouth
    counterfactual_prob: 0.8               # intersection scenes once per reachable branch
model:
  base: outputs/tiny_base
  build_tiny_base: true
  config:
    num_risk_tokens: 80     # a 10 x 8 grid of 8 m cells, upsampled 8x: better than 5 x 4 at ~4% more per step
    risk_grid: [10, 8]
    decoder_channels: [32, 32, 16, 8]
    num_queries: 1          # the tiny score head picks among 3 badly; one proposal trains on every row
    head_hidden_size: 128
    head_uses_ego_state: true
    predict_residual: true  # offsets from the constant-velocity rollout
    # Heavier non-drivable and sparsity terms keep the free road low while agents are not yet placed.
    field_weight_ndr: 10.0
    field_weight_reg: 10.0
    beta_field: 0.5
    llm_training: full      # a random backbone has nothing for LoRA to adapt: train it all
    train_vision: true      # likewise the random vision tower (it must learn to see lead cars)
    # Each risk cell reads the image states through its own learned view; without it the plan
    # ignores the image. The paper decodes the field from H_r alone: these go beyond it.
    decoder_image_view: true
    decoder_cell_projection: true
    head_reads_cells: true
    field_weight_agent: 0.1 # at 1, a field that cannot yet place agents raises the whole road
optim:
  lr: 1.0e-3                # small random model: a large rate for the backbone
  lr_heads: 5.0e-3          # the decoder must lift its near-empty start early and keep steps for the scene
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.05
train:
  max_steps: 1200           # the one-command demo, install included, under 12 minutes on 2 idle cores
  epochs: null
  per_device_batch_size: 8  # one process on 2 cores: 8 scenes a step
  gradient_accumulation_steps: 1
  log_every_steps: 50
  field_compile: true       # the compiled field sampler: faster steps on CPU (docs/presets.md)
checkpoint:
  every_steps: 500
  keep_last: 2
eval:
  every_steps: 0            # no mid-run validation: the final test evaluation reports everything
  num_scenes: 64
  batch_size: 16
  pdm_num_proc: 2           # the PDM scorer simulates each scene's proposals: both cores
