# FSDP2, full shard: parameters, gradients and AdamW state split over all processes; each
# InternVL vision layer and language-model decoder layer is gathered for its forward and
# backward and freed after (the trainer names the classes, InternVLVisionLayer and
# Qwen2DecoderLayer, from the model when fsdp_transformer_layer_cls_to_wrap is left out).
#   accelerate launch --config_file configs/accelerate/fsdp.yaml -m fourdvla.cli train ...
# FSDP2 keeps the original parameters: the frozen vision tower stays requires_grad=False and
# gets no optimizer state. The recipe's `precision: bf16` computes in bf16 and reduces gradients
# in float32. Checkpoints are sharded (each process writes its shard; resume on another number of
# GPUs works); the model/ folders hold the gathered full weights.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_reshard_after_forward: true
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  # Gradient checkpointing is the recipe's `gradient_checkpointing` field (transformers'), not
  # FSDP's activation checkpointing.
  fsdp_activation_checkpointing: false
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
