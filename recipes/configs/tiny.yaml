# tiny: the default demo, `accelerate launch recipes/train_vla.py` with no arguments.
# On a fresh machine with no GPU and no network it writes a tiny random Qwen3-VL
# (outputs/tiny_base, ~0.3 M parameters) and 2000 sampled synthetic scenes, intersection-heavy
# and with counterfactual groups (outputs/data/synthetic_tiny_v2, about 2700 rows), trains for
# 1,200 steps (about 4.5 epochs), evaluates on the held-out test rows against the
# constant-velocity and constant-acceleration baselines, checks whether the model reads its
# image and command and what its field marks (eval_results.json: sensitivity, field,
# command following), and exports outputs/tiny/model for `read-vla infer`.
# Each risk cell reads the language model's image states through its own learned view, so the
# plan and the field follow the camera (README, "Results": shuffled image 1.6x, non-drivable
# AUROC 0.92 against the scene-blind 0.88); the agents are not placed.
preset: tiny
seed: 0
data:
  path: outputs/data/synthetic_tiny_v2
  build_synthetic: true
  num_scenes: 2000          # sampled scenes: 1600 train / 200 validation / 200 test, more rows with groups
  val_fraction: 0.1
  test_fraction: 0.1
  build_num_proc: 2         # the build is scene-parallel: both cores of the demo machine
  # The processor's own budget: 32 image tokens of 32 x 32 camera pixels. 128 tokens of 16 x 16
  # (`data.min_pixels=131072`) changed none of the input checks and cost 16% more per step.
  min_pixels: null
  synthetic:                # a world where the command and the image decide the plan within 4 s
    layout_weights: [0.1, 0.1, 0.4, 0.4]   # straight, curve, T junction, four-way
    near_junction_prob: 0.6                # intersection scenes at the junction's mouth
    counterfactual_prob: 0.8               # intersection scenes once per reachable branch
model:
  base: outputs/tiny_base
  build_tiny_base: true
  config:
    # A 10 x 8 grid of 8 m risk tokens, upsampled 8x to the 80 x 64 m field. Against 5 x 4
    # tokens of 16 m (one 900-step run each): ADE 1.208 -> 1.170 m, shuffled image 1.00x ->
    # 1.05x, command following 0.919 -> 0.935, agent AUROC 0.612 -> 0.617; ~4% more per step.
    num_risk_tokens: 80
    risk_grid: [10, 8]
    decoder_channels: [32, 32, 16, 8]
    # One proposal. With 3 the tiny score head chose the proposal nearest the expert in only
    # 57% of test rows (best of 3: ADE 0.70 m; chosen: 1.32 m, command following 0.82); one
    # proposal trained on every row plans at 1.21 m and follows the command in 92% of groups.
    num_queries: 1
    head_hidden_size: 128
    head_uses_ego_state: true
    predict_residual: true  # offsets from the constant-velocity rollout
    # The constraints are means over their own cells, so each of the few agent cells pulls
    # ~10x harder than a non-drivable cell and ~100x harder than the sparsity prior: at the
    # paper's weights (1, 1, 0.5) a model that cannot yet place agents fills the whole road
    # (mean field 0.85, non-drivable AUROC 0.47). Heavier non-drivable and sparsity terms,
    # halved overall, keep the free road low: effective ndr 5, agent 0.5, reg 5, gt 0.5, res 0.5.
    # Re-checked once ndr and agent became per-scene means over interior cells: non-drivable
    # AUROC 0.87 with these weights (scene-blind prior: 0.88).
    field_weight_ndr: 10.0
    field_weight_reg: 10.0
    beta_field: 0.5
    llm_training: full      # a random backbone has nothing for LoRA to adapt: train it all
    train_vision: true      # likewise the random vision tower (it must learn to see lead cars)
    # Each risk cell reads the LM's image-token states through its own learned view (a softmax
    # over a 16 x 16 view grid, model/image_view.py), then a projection of its own; the head
    # reads the decoder's coarse map. Without them (the preset before, 400 steps) the plan
    # ignored the image: shuffled image 1.00x, non-drivable AUROC 0.869 against the scene-blind
    # 0.878. The paper decodes the field from H_r alone: these go beyond it.
    decoder_image_view: true
    decoder_cell_projection: true
    head_reads_cells: true
    # A field that cannot yet place the camera's agents raises the road wherever they might
    # be: at agent weight 1 the same 1,200 steps keep the non-drivable AUROC at the decoder's
    # scene-blind level (0.861); without the agent term they reach 0.900.
    field_weight_agent: 0.1
optim:
  lr: 1.0e-3                # small random model: a large rate for the backbone
  # Adam moves a weight by about lr per step: at 1e-3 the field decoder needed most of the
  # run to lift its output from the near-empty start (weight 0.02) to the constraints' level,
  # and had no steps left to make the field depend on the scene.
  lr_heads: 5.0e-3
  max_grad_norm: 1.0
schedule:
  name: cosine
  warmup_ratio: 0.05
train:
  # 1,200 steps keep the one-command demo, install included, under 12 minutes on 2 idle cores
  # (README, Results: 0.27 s a step with the compiled field sampler; 400 steps without the
  # image view learned nothing of the image).
  max_steps: 1200
  epochs: null
  per_device_batch_size: 8  # one process on 2 cores: 8 scenes a step
  gradient_accumulation_steps: 1
  log_every_steps: 50
  field_compile: true       # the compiled field sampler: 0.6 s a step against 0.85 s without it (loaded machine)
checkpoint:
  every_steps: 500
  keep_last: 2
eval:
  every_steps: 0            # no mid-run validation: the final test evaluation reports everything
  num_scenes: 64
  batch_size: 16
  pdm_num_proc: 2           # the PDM scorer simulates each scene's proposals: both cores
