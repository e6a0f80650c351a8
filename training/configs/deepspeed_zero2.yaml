# DeepSpeed ZeRO stage 2: AdamW states and gradients sharded over the GPUs (pip install deepspeed).
#   accelerate launch --config_file training/configs/deepspeed_zero2.yaml training/train_cinedub.py ...
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
rdzv_backend: static
same_network: true
dynamo_config: {}
