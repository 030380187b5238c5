# One GPU, bf16 autocast (Ampere or newer; use fp16 on older cards).
#   accelerate launch --config_file recipes/accelerate/single_gpu.yaml recipes/train_vla.py --config ...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
gpu_ids: '0'
num_processes: 1
num_machines: 1
machine_rank: 0
mixed_precision: bf16
use_cpu: false
debug: false
