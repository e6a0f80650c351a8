# Fully sharded data parallel (FSDP 2): weights, gradients and AdamW states sharded over the GPUs; each
# CineDubTransformerBlock is one unit. For the released 1.4 B model on 24-40 GB cards.
#   accelerate launch --config_file training/configs/fsdp.yaml training/train_cinedub.py ...
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: CineDubTransformerBlock
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_activation_checkpointing: false
rdzv_backend: static
same_network: true
dynamo_config: {}
