# DeepSpeed ZeRO stage 2: AdamW state and gradients split over the processes, parameters whole on
# each (pip install -e '.[deepspeed]').
#   accelerate launch --config_file configs/accelerate/deepspeed_zero2.yaml -m fourdvla.cli train ...
# The trainer gives DeepSpeed the recipe's gradient clipping (max_grad_norm) and per-process batch;
# gradient accumulation and bf16 come from the recipe too, so they are not set here. Checkpoints
# hold DeepSpeed's own files; the model/ folders are the usual from_pretrained ones.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  offload_optimizer_device: none
  offload_param_device: none
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
