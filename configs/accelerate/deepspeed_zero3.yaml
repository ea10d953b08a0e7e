# DeepSpeed ZeRO stage 3: parameters, gradients and AdamW state split over the processes
# (pip install -e '.[deepspeed]').
#   accelerate launch --config_file configs/accelerate/deepspeed_zero3.yaml -m fourdvla.cli train ...
# zero3_save_16bit_model gathers the weights for the model/ folders, in bf16 (DeepSpeed keeps the
# float32 master weights in its own checkpoint files; its zero_to_fp32.py recovers them).
# Otherwise as deepspeed_zero2.yaml.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 3
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
  zero3_save_16bit_model: true
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
