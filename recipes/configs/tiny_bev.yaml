# tiny_bev: the tiny demo on a top-down raster instead of the front camera, the check that the
# image path can learn. The rows (scenes, experts, masks, agents, commands) are the tiny
# preset's; only the image differs: the field grid seen from above at 2.5 px/m, drivable area
# grey on green, the agents' current boxes red, the ego blue, a red light's stop zone magenta
# (read_vla.data.synthetic.topdown). The field's non-drivable target and the agents' positions
# now are drawn in the pixels, so a planner that does not learn them from this image has a
# defect in its image path, not a hard input.
#   accelerate launch recipes/train_vla.py --config recipes/configs/tiny_bev.yaml
#   python benchmarks/bench_image_path.py --camera bev --model outputs/tiny_bev/model
extends: tiny.yaml
preset: tiny_bev
data:
  path: outputs/data/synthetic_tiny_bev
  synthetic:
    image: bev
model:
  config:
    # The settings the top-down figures of docs/presets.md were measured with, pinned against the demo's.
    decoder_image_view: true
    head_reads_cells: true
    decoder_cell_projection: false
    field_weight_agent: 1.0
train:
  max_steps: 400
  field_compile: false
