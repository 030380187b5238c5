# small: the camera world read from its image, the tiny demo's rows and base with a longer
# budget (1,200 steps) and the reading that lets a small random model see:
#   accelerate launch recipes/train_vla.py --config recipes/configs/small.yaml
# Measured (seed 0, 265 test rows, README "Results"): ADE 0.953 m against the tiny demo's
# 1.295 m, shuffled image 1.60x, command following 0.952, final lateral error on turning rows
# 1.60 m, non-drivable AUROC 0.922 (scene-blind 0.878), PDMS 0.835 (constant acceleration
# 0.789), off-road 0.060 (constant velocity 0.102); the agents are not placed (AUROC 0.509).
# Seed 1: 0.927 m, 1.54x, 0.944, 1.62 m, 0.919, PDMS 0.845, off-road 0.049. Training: 0.35-0.6 s
# a step on one thread of the 2-core machine (7-13 min, as loaded), after ~40 s of compiling.
# From a fresh clone on 2 idle cores, install included: 9 min 23 s (1,200 steps in 5 min 27 s).
extends: tiny.yaml
preset: small
model:
  config:
    # Each risk cell reads the language model's image states through its own learned view,
    # then by a projection of its own; the head reads the decoder's coarse map.
    decoder_image_view: true
    decoder_cell_projection: true
    head_reads_cells: true
    # A field that cannot yet place the camera's agents raises the road wherever they might
    # be: at the tiny preset's agent weight the same 1,200 steps keep the non-drivable AUROC at
    # the decoder's scene-blind level (0.861), without the agent term they reach 0.900.
    field_weight_agent: 0.1
train:
  max_steps: 1200
  field_compile: true       # the compiled field sampler: 0.6 s a step against 0.85 s without it (loaded machine)
