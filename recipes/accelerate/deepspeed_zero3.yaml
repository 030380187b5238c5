# DeepSpeed ZeRO-3 on one machine: parameters, gradients and optimizer state sharded over the GPUs.
# gradient_accumulation_steps here must equal train.gradient_accumulation_steps of the preset.
# Needs `pip install deepspeed`. Checkpoints hold DeepSpeed's own sharded state (resume needs
# the same GPU count); the final export gathers the weights on the first process.
#   accelerate launch --config_file recipes/accelerate/deepspeed_zero3.yaml recipes/train_vla.py --config ...
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: bf16
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
deepspeed_config:
  zero_stage: 3
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false                 # the planner is built from a loaded base, not initialised under ZeRO
  zero3_save_16bit_model: true           # gather full weights for the final export
