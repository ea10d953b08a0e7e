# DDP: every process holds the whole model, gradients are all-reduced (NCCL on GPUs, gloo on CPU).
#   accelerate launch --config_file configs/accelerate/ddp.yaml -m fourdvla.cli train ...
# num_processes / num_machines / machine_rank / main_process_ip are the launch's: override them on
# the command line (docs/train-eval.md). The recipe's `precision` field sets the mixed precision.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
