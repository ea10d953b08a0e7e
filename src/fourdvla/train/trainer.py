"""The training loop, on ``accelerate``: one code path for CPU, one GPU, DDP, FSDP, DeepSpeed and
several nodes (launch with ``accelerate launch --config_file configs/accelerate/<engine>.yaml``
or ``torchrun``; docs/train-eval.md).

Output folder::

    out/
      recipe.json            the recipe as run (after overrides)
      machine.json           the machine (CPU, threads, commit), the precision and the data it
                             ran on (the last start's)
      metrics.jsonl          one line per optimizer step: loss terms, learning rate, samples/s
      checkpoints/step_<n>/  model/ (a from_pretrained folder with the action statistics),
                             accelerate's state (model, optimizer, scheduler, RNG; sharded
                             under FSDP, DeepSpeed's own files under DeepSpeed),
                             trainer_state.json
      checkpoints/latest     the name of the newest complete checkpoint (with the recipe's
                             keep_last, only the newest keep_last checkpoints stay)
      model/                 the final model (from_pretrained folder)
      tensorboard/<project>/ TensorBoard logs (wandb as well, when asked)

Checkpoints and the final ``model/`` are written to a temporary folder, synced and renamed into
place (``fourdvla.durable``), and ``latest`` is replaced the same way after that, so neither a
crash nor a power cut leaves a corrupt latest checkpoint or a part of a model. ``resume=True``
restores the model, optimizer, scheduler and RNG states through ``accelerator.load_state`` and
the position in the data (epoch and batch), so a resumed run's losses match an uninterrupted
one's; a ``metrics.jsonl`` line the kill cut short is dropped, with a warning. The checkpoint
resumed from is verified first, and a damaged one skipped for the newest complete one of the
run (``fourdvla.train.resume``).

Under FSDP or DeepSpeed ZeRO-3 no process holds the whole model, so ``model/`` folders are
written from the full state dict accelerate gathers (``export_model``), in the same layout as
``FourDVLA.save_pretrained`` of an unsharded model.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from fourdvla.durable import fsync_dir, replace_dir, write_atomic
from fourdvla.hardware import machine_facts
from fourdvla.model import FourDVLA
from fourdvla.model.hub import resolve_checkpoint
from fourdvla.train.checkpoints import (
    CHECKPOINTS,
    LATEST,
    STATE_FILE,
    check_recipe,
    prune_checkpoints,
)
from fourdvla.train.engine import (
    configure_engine,
    enable_gradient_checkpointing,
    export_model,
    make_accelerator,
    set_cpu_threads,
    sharded_units,
)
from fourdvla.train.loading import action_conventions, make_loader
from fourdvla.train.recipes import Recipe
from fourdvla.train.resume import kept_metrics, latest_checkpoint

MACHINE_FILE = "machine.json"  # the machine and precision of the run's last (re)start

log = logging.getLogger(__name__)


def build_model(recipe: Recipe) -> FourDVLA:
    """The recipe's model, with gradient checkpointing when the recipe asks for it."""
    model = _initial_model(recipe)
    if recipe.gradient_checkpointing:
        enable_gradient_checkpointing(model)
    return model


def _initial_model(recipe: Recipe) -> FourDVLA:
    """A fourdvla checkpoint, a local InternVL checkpoint, or a preset."""
    dtype = torch.float32  # master weights; bf16 comes from autocast
    if recipe.init_from:
        path = resolve_checkpoint(recipe.init_from)  # a folder, or a Hub repository's snapshot
        config = path / "config.json"
        if not config.exists():
            raise ValueError(f"init_from: {path} has no config.json")
        if "internvl" in json.loads(config.read_text()):
            # A fourdvla checkpoint (pretraining -> fine-tuning): its weights under the recipe's
            # model fields; parts the new fields resize start from the recipe's seed.
            torch.manual_seed(recipe.seed)
            return FourDVLA.from_pretrained(path, dtype=dtype, **recipe.model)
        # By its own name: a repository id names the backbone in the config and the model card.
        return FourDVLA.from_internvl(recipe.init_from, dtype=dtype, **recipe.model)
    return FourDVLA.from_preset(recipe.preset, dtype=dtype, seed=recipe.seed, **recipe.model)


def parameter_groups(model: FourDVLA, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay on weight matrices only, none on biases, norms, embeddings
    and the action query. The frozen vision tower is left out."""
    # Embedding tables by module type: a name test would also catch the spatial embedding's
    # linear layers, which are weight matrices like any other.
    tables = {
        id(module.weight) for module in model.modules() if isinstance(module, torch.nn.Embedding)
    }
    decay, no_decay = [], []
    for param in model.parameters():
        if not param.requires_grad:
            continue
        (no_decay if param.ndim < 2 or id(param) in tables else decay).append(param)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


@dataclass
class _Run:
    """One training run's moving parts and position (step, epoch, batch in the epoch)."""

    recipe: Recipe
    out: Path
    accelerator: object
    model: torch.nn.Module  # as accelerate prepared it
    unwrapped: FourDVLA
    optimizer: torch.optim.Optimizer
    scheduler: object
    dataset: object
    loader: torch.utils.data.DataLoader
    streaming: bool
    total_steps: int
    card_facts: dict  # the data's action conventions, for the model card
    step: int = 0
    epoch: int = 0
    skip: int = 0  # optimizer steps of the epoch a resumed run has already done

    @property
    def micro_batch(self) -> int:
        return self.recipe.batch_size // self.recipe.grad_accumulation

    def resume(self, checkpoint: Path) -> None:
        """Model, optimizer, scheduler and RNG states through accelerate (each process its own
        shard under FSDP), then the position in the data."""
        state = json.loads((checkpoint / STATE_FILE).read_text())
        accelerator = self.accelerator
        # accelerate's files of an unsharded run: optimizer.bin and model.safetensors.
        files = {path.name for path in checkpoint.iterdir()}
        if "optimizer.bin" in files and "model.safetensors" not in files:
            # Written before accelerate's state held the model (the weights were in model/
            # only): accelerate loads the rest, the weights come from model/.
            hook = accelerator.register_load_state_pre_hook(lambda models, _: models.clear())
            accelerator.load_state(str(checkpoint))
            hook.remove()
            weights = FourDVLA.from_pretrained(checkpoint / "model", dtype=torch.float32)
            self.unwrapped.load_state_dict(weights.state_dict())
        else:
            accelerator.load_state(str(checkpoint))
        self.step, self.epoch, self.skip = state["step"], state["epoch"], state["batch_in_epoch"]

    def checkpoint(self, batch_in_epoch: int) -> None:
        """Write checkpoints/step_<n> through a temporary folder, then point ``latest`` at it."""
        accelerator = self.accelerator
        root = self.out / CHECKPOINTS
        name = f"step_{self.step:07d}"
        tmp = root / f".tmp_{name}"
        if accelerator.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        accelerator.wait_for_everyone()
        accelerator.save_state(str(tmp))
        export_model(accelerator, self.model, self.unwrapped, tmp / "model", **self.card_facts)
        accelerator.wait_for_everyone()  # every process's state files written before the sync
        if accelerator.is_main_process:
            state = {
                "step": self.step,
                "epoch": self.epoch,
                "batch_in_epoch": batch_in_epoch,
                "total_steps": self.total_steps,
                "recipe": self.recipe.name,
            }
            (tmp / STATE_FILE).write_text(json.dumps(state, indent=2))
            fsync_dir(self.out)  # holds checkpoints/, created with the first one
            replace_dir(tmp, root / name)  # every file synced before the rename, the folder after
            write_atomic(root / LATEST, name)
            if self.recipe.keep_last:
                prune_checkpoints(root, self.step, self.recipe.keep_last)
        accelerator.wait_for_everyone()

    def open_metrics(self):
        """metrics.jsonl for appending (main process only), less what a killed run logged after
        its last checkpoint and a last line the kill cut short."""
        if not self.accelerator.is_main_process:
            return None
        path = self.out / "metrics.jsonl"
        kept = kept_metrics(path, self.step)
        # Atomic: a crash while rewriting keeps the whole old file, not a part of it.
        write_atomic(path, "".join(line + "\n" for line in kept))
        return open(path, "a")

    def log(self, metrics, bar, sums: dict, rate: float) -> None:
        """Average one step's loss terms over accumulation and processes; log and show them."""
        accelerator, recipe = self.accelerator, self.recipe
        terms = {
            # On the accelerator's device: NCCL cannot reduce CPU tensors.
            k: float(
                accelerator.reduce(
                    torch.tensor(v / recipe.grad_accumulation, device=accelerator.device), "mean"
                )
            )
            for k, v in sums.items()
        }
        record = {
            "step": self.step,
            "epoch": self.epoch,
            **terms,
            "lr": self.scheduler.get_last_lr()[0],
            "samples_per_s": rate,
        }
        if metrics is not None:
            metrics.write(json.dumps(record) + "\n")
            metrics.flush()
        if self.step % recipe.log_every == 0 or self.step == self.total_steps:
            accelerator.log(
                {f"train/{k}": v for k, v in record.items() if k != "step"}, step=self.step
            )
        bar.set_postfix(
            {k: f"{terms[k]:.3f}" for k in ("loss", "translation", "rotation", "gripper")}
            | {"s/s": f"{rate:.1f}"}
        )

    def micro_step(self, inputs):
        """Forward and backward of one micro-batch; clipping, AdamW and the schedule step when it
        completes an accumulation (accelerate holds the optimizer back until then)."""
        accelerator, model = self.accelerator, self.model
        with accelerator.accumulate(model):
            output = model(inputs)
            accelerator.backward(output.loss)
            if accelerator.sync_gradients:
                accelerator.clip_grad_norm_(model.parameters(), self.recipe.max_grad_norm)
            self.optimizer.step()
            self.scheduler.step()
            self.optimizer.zero_grad()
        return output

    def epoch_steps(self, metrics, bar, tick: float, samples: int) -> int:
        """Run the current epoch until it ends or the last step; returns the samples seen."""
        recipe, accelerator = self.recipe, self.accelerator
        if not self.streaming:
            self.loader.set_epoch(self.epoch)
        self.dataset.set_epoch(self.epoch)
        batches = accelerator.skip_first_batches(self.loader, self.skip * recipe.grad_accumulation)
        batch_in_epoch, self.skip = self.skip, 0
        sums: dict[str, float] = {}
        for inputs in batches:
            if self.streaming:
                inputs = inputs.to(accelerator.device)
            output = self.micro_step(inputs)
            for key, value in output.losses.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            samples += self.micro_batch
            if not accelerator.sync_gradients:
                continue
            self.step += 1
            batch_in_epoch += 1
            self.log(metrics, bar, sums, samples / (time.perf_counter() - tick))
            sums = {}
            bar.update()
            if self.step % recipe.checkpoint_every == 0 or self.step == self.total_steps:
                self.checkpoint(batch_in_epoch)
            if self.step >= self.total_steps:
                return samples
        self.epoch += 1
        return samples


def _prepare(recipe: Recipe, data, out: Path, accelerator) -> _Run:
    """Model, data, optimizer and schedule, prepared by accelerate."""
    from accelerate.utils import DistributedType
    from transformers import get_cosine_schedule_with_warmup

    micro_batch = recipe.batch_size // recipe.grad_accumulation
    model = build_model(recipe)
    configure_engine(recipe, model, accelerator, micro_batch)
    dataset, loader, streaming = make_loader(recipe, data, model, accelerator, micro_batch)
    model.processor.normalizer = dataset.normalizer  # travels with every checkpoint
    if len(loader) == 0:
        raise ValueError(f"data: {len(dataset)} samples are fewer than one batch of {micro_batch}")
    # accelerate also steps on an epoch's last, partial accumulation when it prepared the loader;
    # a stream it does not see steps on full accumulations only.
    if streaming:
        steps_per_epoch = len(loader) // recipe.grad_accumulation
    else:
        steps_per_epoch = math.ceil(len(loader) / recipe.grad_accumulation)
    total_steps = recipe.max_steps or math.ceil(recipe.epochs * steps_per_epoch)
    optimizer = torch.optim.AdamW(
        parameter_groups(model, recipe.weight_decay), lr=recipe.learning_rate
    )
    scheduler = get_cosine_schedule_with_warmup(
        optimizer, round(recipe.warmup_ratio * total_steps), total_steps
    )
    if streaming:
        model, optimizer, scheduler = accelerator.prepare(model, optimizer, scheduler)
    else:
        model, optimizer, loader, scheduler = accelerator.prepare(
            model, optimizer, loader, scheduler
        )
    if accelerator.distributed_type == DistributedType.FSDP:
        log.info("FSDP units: %s", sharded_units(model))
    return _Run(
        recipe=recipe,
        out=out,
        accelerator=accelerator,
        model=model,
        unwrapped=accelerator.unwrap_model(model),
        optimizer=optimizer,
        scheduler=scheduler,
        dataset=dataset,
        loader=loader,
        streaming=streaming,
        total_steps=total_steps,
        card_facts=action_conventions(dataset),
    )


def train(
    recipe: Recipe,
    data: str | Path,
    out: str | Path,
    resume: bool = False,
    wandb: bool = False,
    progress: bool = True,
    allow_changed_config: bool = False,
    wandb_project: str = "fourdvla",
    wandb_entity: str | None = None,
    wandb_run_name: str | None = None,
) -> dict:
    """Train ``recipe`` on the episode store ``data``, writing to ``out``. Returns a summary.

    ``allow_changed_config``: resume a run whose recipe.json differs from ``recipe``.
    ``wandb_project`` names the tracker project (wandb's, and TensorBoard's folder under
    ``tensorboard/``); ``wandb_entity`` and ``wandb_run_name`` (default: the folder's name) name
    wandb's team and run.
    """
    from accelerate.utils import set_seed
    from tqdm import tqdm

    out = Path(out)
    resume_from = latest_checkpoint(out) if resume else None
    if resume and resume_from is None:  # the checkpoints skipped, and why, are logged
        raise ValueError(f"resume: {out} has no complete checkpoint in {out / CHECKPOINTS}")
    if resume:
        check_recipe(out, recipe, allow_changed=allow_changed_config)
    accelerator = make_accelerator(recipe, out, wandb)
    set_seed(recipe.seed)
    set_cpu_threads(recipe, accelerator)
    run = _prepare(recipe, data, out, accelerator)
    if resume_from is not None:
        run.resume(resume_from)
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        (out / "recipe.json").write_text(json.dumps(recipe.to_dict(), indent=2))
        # What ran it: numerics differ across CPUs, and the precision may not be the recipe's.
        facts = {**machine_facts(), "precision": accelerator.mixed_precision, "data": str(data)}
        write_atomic(out / MACHINE_FILE, json.dumps(facts, indent=2) + "\n")
    accelerator.init_trackers(
        wandb_project,
        config={
            k: v for k, v in recipe.to_dict().items() if isinstance(v, (int, float, str, bool))
        },
        init_kwargs={
            "wandb": {"entity": wandb_entity, "name": wandb_run_name or out.name, "dir": str(out)}
        },
    )
    metrics = run.open_metrics()
    bar = tqdm(
        total=run.total_steps,
        initial=run.step,
        desc=recipe.name,
        dynamic_ncols=True,
        disable=not (progress and accelerator.is_main_process),
    )
    tick, samples = time.perf_counter(), 0
    run.model.train()
    while run.step < run.total_steps:
        samples = run.epoch_steps(metrics, bar, tick, samples)
    bar.close()
    # Through a temporary folder: a crash while saving keeps the previous model/ whole.
    tmp = out / ".tmp_model"
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
    export_model(accelerator, run.model, run.unwrapped, tmp, **run.card_facts)
    if accelerator.is_main_process:
        replace_dir(tmp, out / "model")
        metrics.close()
    accelerator.wait_for_everyone()
    accelerator.end_training()  # also ends the process group
    return {
        "steps": run.step,
        "epochs": run.epoch,
        "samples": len(run.dataset),
        "skipped_episodes": run.dataset.skipped,
        "model": str(out / "model"),
    }
