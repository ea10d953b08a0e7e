# FSDP2, full shard, with CPU offload: as fsdp.yaml, but each process keeps its shard of the
# parameters, gradients and AdamW state in CPU memory and copies a layer to the GPU only for its
# forward and backward; the optimizer step runs on the CPU. Slower; for a model whose shards do not
# fit the GPUs.
#   accelerate launch --config_file configs/accelerate/fsdp_offload.yaml -m fourdvla.cli train ...
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_reshard_after_forward: true
  fsdp_offload_params: true
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  fsdp_activation_checkpointing: false
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
