"""The training engine under the loop, on ``accelerate``: the Accelerator a launch configuration
asks for (DDP, FSDP with bf16 compute and float32 gradient reduction, DeepSpeed), FSDP's wrap
units (the backbone's repeated layers), gradient checkpointing, CPU threads, and the export of a
``from_pretrained`` folder from the full state dict accelerate gathers (under FSDP or ZeRO-3 no
process holds the whole model)."""

from __future__ import annotations

import importlib.util
import logging
import os
from collections import Counter
from pathlib import Path

import torch

from fourdvla.hardware import cpu_has_bf16, cpu_model
from fourdvla.model import FourDVLA
from fourdvla.train.recipes import Recipe

log = logging.getLogger(__name__)


def enable_gradient_checkpointing(model: FourDVLA) -> None:
    """Recompute every vision-tower and language-model layer's activations in the backward pass
    instead of keeping them (transformers' checkpointing of its layer blocks). Non-reentrant:
    the layers' inputs need not require grad, and a frozen tower, run without grad, is skipped.
    """
    vlm = model.vlm
    # Later transformers 5 releases renamed it (the old name warns); earlier ones have only it.
    enable = getattr(vlm, "activation_checkpointing_enable", None)
    if enable is not None:
        enable(activation_checkpointing_kwargs={"use_reentrant": False})
    else:
        vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})


def layer_classes(model: FourDVLA) -> list[str]:
    """The backbone's repeated blocks, FSDP's wrap units (each is gathered for its forward and
    backward, then freed): InternVL's ``InternVLVisionLayer`` and its language model's decoder
    layer (``Qwen2DecoderLayer``; ``LlamaDecoderLayer`` in InternVL2.5-2B), as transformers
    lists them in ``_no_split_modules``."""
    return sorted(model.vlm._no_split_modules)


def sharded_units(model: torch.nn.Module) -> str:
    """The modules FSDP wrapped, by class, e.g. "FourDVLA x1, InternVLVisionLayer x24, ..."."""
    from torch.distributed.fsdp import FSDPModule, FullyShardedDataParallel

    names = Counter(
        # FSDP2 swaps a module's class for an FSDP<class> subclass; FSDP1 wraps the module.
        type(m.module if isinstance(m, FullyShardedDataParallel) else m).__name__.removeprefix(
            "FSDP"
        )
        for m in model.modules()
        if isinstance(m, (FSDPModule, FullyShardedDataParallel))
    )
    return ", ".join(f"{name} x{count}" for name, count in sorted(names.items()))


def export_model(
    accelerator, model: torch.nn.Module, unwrapped: FourDVLA, directory, **card_facts
) -> None:
    """Write the from_pretrained folder of ``model`` (as accelerate prepared it) to
    ``directory``, ``card_facts`` to its model card. Every process must call it: under FSDP and
    ZeRO-3 gathering the full state dict is a collective; the main process writes it."""
    state = accelerator.get_state_dict(model)
    if accelerator.is_main_process:
        _on_weights(unwrapped, state).save_pretrained(directory, **card_facts)


def _on_weights(model: FourDVLA, state: dict) -> FourDVLA:
    """A FourDVLA with ``model``'s config and processor whose weights are the tensors of the full
    state dict ``state``: built on the meta device and filled by assignment, so it allocates and
    copies nothing (``model`` itself may hold only a shard)."""
    from transformers import AutoModel

    with torch.device("meta"):
        copy = FourDVLA(model.config, AutoModel.from_config(model.vlm.config), model.processor)
    copy.load_state_dict(state, assign=True)
    return copy


def fsdp_plugin(recipe: Recipe):
    """The FSDP plugin an ``accelerate launch`` FSDP configuration asks for (accelerate passes it
    in the environment), or None. With bf16 the gathered weights and the gradients are bf16 but
    the gradients are reduced over the processes in float32, as torchtitan does: a bf16 sum of
    many shards' gradients would lose their low bits."""
    from accelerate.utils import FullyShardedDataParallelPlugin

    if os.environ.get("ACCELERATE_USE_FSDP", "false").lower() != "true":
        return None
    plugin = FullyShardedDataParallelPlugin()  # reads the launch configuration
    if plugin.fsdp_version == 1 and not plugin.use_orig_params:
        # FSDP1 flattens a unit's parameters into one, which must be all trained or all frozen;
        # with the original parameters the frozen tower keeps requires_grad=False and the
        # optimizer (and its weight-decay groups) sees the model's own parameters.
        raise ValueError("fsdp: FSDP1 needs fsdp_use_orig_params: true (a frozen vision tower)")
    if recipe.precision == "bf16" and plugin.mixed_precision_policy is None:
        if plugin.fsdp_version == 1:
            from torch.distributed.fsdp import MixedPrecision

            plugin.mixed_precision_policy = MixedPrecision(
                param_dtype=torch.bfloat16, reduce_dtype=torch.float32, buffer_dtype=torch.float32
            )
        else:
            from torch.distributed.fsdp import MixedPrecisionPolicy

            plugin.mixed_precision_policy = MixedPrecisionPolicy(
                param_dtype=torch.bfloat16, reduce_dtype=torch.float32
            )
    return plugin


def make_accelerator(recipe: Recipe, out: Path, wandb: bool):
    from accelerate import Accelerator
    from accelerate.utils import DataLoaderConfiguration, DistributedType, ProjectConfiguration

    if wandb and importlib.util.find_spec("wandb") is None:  # accelerate would drop it silently
        raise ValueError("wandb: the wandb package is not installed (pip install -e '.[wandb]')")
    fsdp = fsdp_plugin(recipe)
    accelerator = Accelerator(
        # Without a GPU, several processes (torchrun / accelerate launch) train with gloo.
        cpu=not torch.cuda.is_available(),
        fsdp_plugin=fsdp,
        mixed_precision=effective_precision(recipe),
        gradient_accumulation_steps=recipe.grad_accumulation,
        log_with=["tensorboard"] + (["wandb"] if wandb else []),
        # TensorBoard writes to tensorboard/<project>: the project is also wandb's.
        project_config=ProjectConfiguration(
            project_dir=str(out), logging_dir=str(out / "tensorboard")
        ),
        # The DataLoader's batch is the global micro-batch, split over the processes, so one and
        # several processes see the same samples at every step.
        dataloader_config=DataLoaderConfiguration(split_batches=True, use_seedable_sampler=True),
    )
    # accelerate shards only on accelerators: on CPU it runs the processes as DDP over gloo and
    # drops an FSDP or DeepSpeed configuration without a word, so each would hold everything.
    for engine, flag in (
        ("FSDP", "ACCELERATE_USE_FSDP"),
        ("DEEPSPEED", "ACCELERATE_USE_DEEPSPEED"),
    ):
        asked = os.environ.get(flag, "false").lower() == "true"
        if asked and accelerator.distributed_type != DistributedType(engine):
            raise ValueError(
                f"{engine}: the launch configuration asks for {engine} but accelerate runs "
                f"{accelerator.distributed_type.value} (it shards on GPUs only); on CPU launch "
                "with configs/accelerate/ddp.yaml"
            )
    if (recipe.batch_size // recipe.grad_accumulation) % accelerator.num_processes:
        raise ValueError(
            f"batch_size / grad_accumulation = {recipe.batch_size // recipe.grad_accumulation} "
            f"does not split over {accelerator.num_processes} processes"
        )
    return accelerator


def effective_precision(recipe: Recipe) -> str:
    """The recipe's precision as this machine runs it: bf16 autocast where the hardware has
    bf16 (a GPU, a CPU with bf16 units), float32 ("no") on a CPU that would emulate it, where
    bf16 matmuls run up to ~90x slower (logged; the run folder's ``machine.json`` says so)."""
    if recipe.precision == "bf16" and not torch.cuda.is_available() and not cpu_has_bf16():
        log.warning(
            "precision: bf16 on a CPU without bf16 units (%s) is emulated; training in float32",
            cpu_model(),
        )
        return "no"
    return recipe.precision


def set_cpu_threads(recipe: Recipe, accelerator) -> None:
    """On CPU the loader workers and the training processes share the cores: each process gets
    its share less its workers (at least one thread); more torch threads than free cores make
    every matmul wait on a descheduled thread."""
    if not torch.cuda.is_available():
        cores = (os.cpu_count() or 1) // accelerator.num_processes
        torch.set_num_threads(max(1, cores - recipe.num_workers))


def configure_engine(recipe: Recipe, model: FourDVLA, accelerator, micro_batch: int) -> None:
    """What the FSDP and DeepSpeed configurations leave to the model and the recipe: FSDP's wrap
    units (unless the configuration names them) and DeepSpeed's clipping and per-process batch
    (which DeepSpeed applies itself, in place of the loop's)."""
    from accelerate.utils import DistributedType

    if accelerator.distributed_type == DistributedType.FSDP:
        plugin = accelerator.state.fsdp_plugin
        if plugin.transformer_cls_names_to_wrap is None:
            plugin.transformer_cls_names_to_wrap = layer_classes(model)
    elif accelerator.distributed_type == DistributedType.DEEPSPEED:
        config = accelerator.state.deepspeed_plugin.deepspeed_config
        config["gradient_clipping"] = recipe.max_grad_norm
        config["train_micro_batch_size_per_gpu"] = micro_batch // accelerator.num_processes
