# paper_head: the tiny demo with the paper's action head, for the ablations. The trajectory
# queries alone decide the plan: the head gets no numeric ego state (velocity, acceleration,
# command) and predicts poses, not offsets from the constant-velocity rollout. The ego state
# and the command reach the model only as prompt text, as in Sec. 3.3.2. Without that
# kinematic shortcut, the plan has to come through the backbone's states, where the field's
# supervision acts. At the tiny preset's field weights the field is ~90% of the loss into that
# backbone, and in 2 of 3 seeds the plan collapsed to one command-blind trajectory; at
# `--set model.config.beta_field=0.05` it did not (README, "Does the field help the shipped preset?"):
#   python recipes/ablate.py --config recipes/configs/paper_head.yaml --out outputs/ablation_paper_head
#   accelerate launch recipes/train_vla.py --config recipes/configs/paper_head.yaml
extends: tiny.yaml
preset: paper_head
model:
  config:
    head_uses_ego_state: false
    predict_residual: false
