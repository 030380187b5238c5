# One CPU process (the laptop demo and CI); naming this file keeps `accelerate launch` from
# printing its note on defaults. For two CPU processes over gloo run
#   ACCELERATE_USE_CPU=1 accelerate launch --multi_gpu --num_processes 2 --num_machines 1 \
#       --mixed_precision no --dynamo_backend no recipes/train_vla.py
# (`accelerate launch --cpu --num_processes 2` starts several processes only through MPI;
# without it, it runs one and the recipe warns.)
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
use_cpu: true
num_processes: 1
num_machines: 1
machine_rank: 0
mixed_precision: 'no'
debug: false
