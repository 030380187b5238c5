# qa_small: qa_tiny trained longer, 7,000 steps (about 40 minutes on 2 CPU cores), the stage-1
# model that reads the lead vehicle best so far (docs/results.md, "Stage 1 on the demo"):
#   accelerate launch recipes/train_qa.py --config recipes/configs/qa_small.yaml
#   accelerate launch recipes/train_vla.py --set model.base=outputs/qa_small/model
extends: qa_tiny.yaml
preset: qa_small
train:
  max_steps: 7000           # the lead vehicle climbs on to 0.90 on validation by 6,000 (0.74 commonest)
