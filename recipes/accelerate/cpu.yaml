# One CPU process (the laptop demo and CI). For two CPU processes over gloo:
#   accelerate launch --cpu --num_processes 2 recipes/train_vla.py
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
use_cpu: true
num_processes: 1
num_machines: 1
machine_rank: 0
mixed_precision: 'no'
debug: false
