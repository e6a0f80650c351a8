# DDP over 2 machines of 8 GPUs. Run the same command on every machine with its own machine_rank
# (0 on the main one), e.g. `accelerate launch --config_file training/configs/multi_node.yaml --machine_rank 1 ...`.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
num_processes: 16          # all processes on all machines
machine_rank: 0
main_process_ip: 10.0.0.1  # the main machine's address, reachable from the others
main_process_port: 29500
mixed_precision: bf16
rdzv_backend: static
same_network: true
dynamo_config: {}
