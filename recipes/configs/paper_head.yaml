# paper_head: the tiny demo with the paper's action head, for the ablations. The trajectory
# queries alone decide the plan: the head gets no numeric ego state (velocity, acceleration,
# command) and predicts poses, not offsets from the constant-velocity rollout. The ego state
# and the command reach the model only as prompt text, as in Sec. 3.3.2, so the plan comes
# through the backbone's states, where the field's supervision acts (docs/presets.md):
#   python recipes/ablate.py --config recipes/configs/paper_head.yaml --out outputs/ablation_paper_head
#   accelerate launch recipes/train_vla.py --config recipes/configs/paper_head.yaml
extends: tiny.yaml
preset: paper_head
model:
  config:
    head_uses_ego_state: false
    predict_residual: false
