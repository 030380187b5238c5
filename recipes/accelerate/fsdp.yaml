# FSDP2 on one machine: parameters, gradients and optimizer state sharded over the GPUs,
# one FSDP unit per Qwen3-VL decoder layer (and per vision block). For full fine-tuning
# (model.config.llm_training=full) or when the 2B model with long prompts does not fit DDP.
# Checkpoints then hold the sharded engine state (resume needs the same GPU count); the
# final export gathers the weights on the first process.
#   accelerate launch --config_file recipes/accelerate/fsdp.yaml recipes/train_vla.py --config ...
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: bf16
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Qwen3VLTextDecoderLayer,Qwen3VLVisionBlock
  fsdp_reshard_after_forward: true
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  fsdp_activation_checkpointing: false   # use model.config.gradient_checkpointing instead
