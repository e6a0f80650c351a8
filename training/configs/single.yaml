# One process: one GPU, or the CPU (accelerate picks CUDA when present).
#   accelerate launch --config_file training/configs/single.yaml training/train_cinedub.py ...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
mixed_precision: bf16
use_cpu: false
dynamo_config: {}
