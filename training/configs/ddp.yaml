# Data parallel over the GPUs of one machine (DDP). Set num_processes to the GPU count.
#   accelerate launch --config_file training/configs/ddp.yaml training/train_cinedub.py ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
rdzv_backend: static
same_network: true
dynamo_config: {}
