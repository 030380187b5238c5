# Several machines, DDP over all their GPUs. Run the same command on every machine,
# changing only --machine_rank (0 on the machine whose address is --main_process_ip):
#   accelerate launch --config_file recipes/accelerate/multi_node.yaml \
#       --num_machines 2 --machine_rank 0 --main_process_ip 10.0.0.1 --main_process_port 29500 \
#       recipes/train_vla.py --config recipes/configs/qwen3vl_2b_navsim.yaml --set data.path=/shared/navsim
# num_processes counts GPUs over all machines (2 machines x 8 GPUs = 16). output_dir and
# data.path must be on a file system every machine sees (checkpoints are written by all ranks).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
gpu_ids: all
num_processes: 16
num_machines: 2
machine_rank: 0
main_process_ip: 10.0.0.1
main_process_port: 29500
mixed_precision: bf16
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
