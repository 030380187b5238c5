# One CPU process (the laptop demo and CI). `accelerate launch --config_file
# recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 1 recipes/train_vla.py` prints no note
# on defaults (the thread flag only sets OMP_NUM_THREADS, which a config file cannot; the recipe
# sets torch's threads itself, train.cpu_threads). For two CPU processes over gloo run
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
