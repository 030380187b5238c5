# Data parallel (DDP) on every GPU of one machine; set num_processes to the GPU count
# (or override on the command line: accelerate launch --num_processes 4 ...).
#   accelerate launch --config_file recipes/accelerate/multi_gpu.yaml recipes/train_vla.py --config ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
gpu_ids: all
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: bf16
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
