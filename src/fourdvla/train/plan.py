"""Memory plan: what one GPU holds to train a recipe under DDP or FSDP full-shard, on 1-64 GPUs,
with and without gradient checkpointing, and whether the recipe's batch fits an 80 GB GPU.

Measured (on the meta device: no weight is allocated or read): the parameter counts of the
recipe's model, in all, trainable, frozen, in its largest layer (FSDP's wrap unit: each vision
and decoder layer) and outside the layers (FSDP's root unit). Measured with the model's
tokenizer: the prompt's length. Everything else is computed, with these formulas (bytes per GPU;
P parameters, T trainable, N GPUs, U the largest layer, R the root unit, w the compute dtype's
bytes: 2 for bf16, 4 for fp32):

- weights: fp32 (the master weights under bf16 autocast): 4 P under DDP, 4 P / N under FSDP.
- working copies: DDP, bf16: the autocast copies of the trainable weights the backward pass
  needs, 2 T (none in fp32). FSDP: the gathered parameters of the root unit and two layers (the
  one computing, the one prefetched), w (R + 2 U), and their unsharded gradients, w (R_T + U).
- gradients: fp32, trainable parameters only: 4 T, plus DDP's bucket copy 4 T on more than one
  GPU (gradient_as_bucket_view off, accelerate's default); 4 T / N under FSDP. Frozen
  parameters (the vision tower) sit in units of their own, so FSDP gives them no gradient.
- optimizer: AdamW's two fp32 moments of each trainable parameter, 8 T (/ N under FSDP).
- activations: micro-batch x tokens x bytes per token of each trained stack (``LAYER_FORMULAS``):
  the language model over the prompt (current views and history frames in vision tokens, the
  text, the action query), the vision tower over every image's patches when it trains (a
  frozen tower runs without grad and keeps nothing). With gradient checkpointing a stack keeps
  each layer's fp32 input (4 h per token) and recomputes one layer at a time, whose activations
  are added once. The projector, the 4D parts and the autoregressive / diffusion heads' action
  tokens are left out; so are the CUDA context, NCCL buffers and allocator fragmentation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import torch

from fourdvla.model import FourDVLA, FourDVLAConfig
from fourdvla.model.hub import resolve_checkpoint
from fourdvla.model.processor import FourDVLAProcessor
from fourdvla.model.tokenizer import build_offline_tokenizer
from fourdvla.train.recipes import Recipe

GPU_COUNTS = (1, 2, 4, 8, 16, 32, 64)
GPU_BYTES = 80e9
# LIBERO-Spatial's first task: the text the prompt's length is measured with.
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


@dataclass(frozen=True)
class Stack:
    """A stack of identical transformer layers: its shape and whether it trains."""

    kind: str  # "decoder" (the language model) or "vision" (InternViT)
    layers: int
    hidden: int
    intermediate: int
    heads: int
    kv_dim: int  # key / value width: kv heads x head dim (GQA), = hidden without GQA
    trains: bool


# Bytes one token keeps for the backward pass in one layer, by (kind, compute dtype bytes):
# the sum of the tensors autograd saves in transformers' Qwen2DecoderLayer and
# InternVLVisionLayer with SDPA, measured with saved-tensor hooks (tests/test_config.py checks
# them). bf16: autocast's casts of each projection's input and the bf16 projections, with the
# norms' inputs and outputs in fp32; fp32: everything in fp32.
LAYER_FORMULAS = {
    ("decoder", 2): lambda s: 30 * s.hidden + 4 * s.kv_dim + 8 * s.intermediate + 4 * s.heads + 8,
    ("decoder", 4): lambda s: 32 * s.hidden + 8 * s.kv_dim + 16 * s.intermediate + 4 * s.heads + 8,
    ("vision", 2): lambda s: 28 * s.hidden + 4 * s.intermediate + 4 * s.heads + 16,
    ("vision", 4): lambda s: 40 * s.hidden + 8 * s.intermediate + 4 * s.heads + 16,
}
FORMULA_TEXT = {
    ("decoder", 2): "30 h + 4 kv + 8 i + 4 heads + 8",
    ("decoder", 4): "32 h + 8 kv + 16 i + 4 heads + 8",
    ("vision", 2): "28 h + 4 i + 4 heads + 16",
    ("vision", 4): "40 h + 8 i + 4 heads + 16",
}


def layer_bytes(stack: Stack, dtype_bytes: int) -> int:
    """Bytes one token keeps in one layer of ``stack`` without checkpointing."""
    return LAYER_FORMULAS[stack.kind, dtype_bytes](stack)


def token_bytes(stack: Stack, dtype_bytes: int, checkpointing: bool) -> int:
    """Bytes one token keeps in the whole stack (0 when it does not train)."""
    if not stack.trains:
        return 0
    if checkpointing:
        return stack.layers * 4 * stack.hidden + layer_bytes(stack, dtype_bytes)
    return stack.layers * layer_bytes(stack, dtype_bytes)


@dataclass(frozen=True)
class Measured:
    """What the plan reads from the recipe's model built on the meta device."""

    parameters: int
    trainable: int
    largest_layer: int  # the most parameters of one layer (FSDP unit)
    root: int  # parameters outside the layers (FSDP's root unit)
    root_trainable: int
    decoder: Stack
    vision: Stack
    lm_tokens: int  # the language model's sequence: prompt + appended tokens
    text_tokens: int  # of them, text and image delimiters (not image placeholders)
    vision_tokens: int  # the vision tower's tokens per sample: every image's patches + class


def model_config(recipe: Recipe) -> FourDVLAConfig:
    """The recipe's model config: the preset's, or the ``init_from`` checkpoint's (its
    config.json only: a local folder, or a Hub repository's cached snapshot), with the recipe's
    model fields."""
    if not recipe.init_from:
        return recipe.model_config()
    stored = json.loads((resolve_checkpoint(recipe.init_from) / "config.json").read_text())
    if "internvl" in stored:  # a fourdvla checkpoint
        return FourDVLAConfig.from_dict(stored).replace(**recipe.model)
    return FourDVLAConfig(internvl=stored, backbone=recipe.init_from, **recipe.model)


def meta_model(recipe: Recipe) -> FourDVLA:
    """The recipe's model with every tensor on the meta device: shapes without memory."""
    from transformers import AutoModel, InternVLConfig

    with torch.device("meta"):
        if not recipe.init_from:
            return FourDVLA.from_preset(recipe.preset, seed=None, **recipe.model)
        config = model_config(recipe)
        vlm = AutoModel.from_config(InternVLConfig(**config.internvl))
        return FourDVLA(config, vlm, FourDVLAProcessor(config, build_offline_tokenizer()))


def _stack(kind: str, config, layers, trains: bool) -> Stack:
    heads = config.num_attention_heads
    kv_heads = getattr(config, "num_key_value_heads", heads)
    head_dim = getattr(config, "head_dim", None) or config.hidden_size // heads
    return Stack(
        kind,
        len(layers),
        config.hidden_size,
        config.intermediate_size,
        heads,
        kv_heads * head_dim,
        trains,
    )


def measure(recipe: Recipe) -> Measured:
    model = meta_model(recipe)
    cfg = model.config
    decoder_layers = model.vlm.language_model.layers
    vision_layers = model.vlm.vision_tower.encoder.layer
    layers = [*decoder_layers, *vision_layers]
    in_layers = {id(p) for layer in layers for p in layer.parameters()}
    root = [p for p in model.parameters() if id(p) not in in_layers]
    vision_trains = any(p.requires_grad for p in vision_layers.parameters())

    needs = cfg.data_needs()
    history = needs.num_frames - 1
    prompt = model.processor.prompt_ids(INSTRUCTION, history)
    image_slots = int((prompt == model.processor.image_token_id).sum())
    patch = cfg.patch_size
    # history_from_current trains on history frames encoded at the current size, then pooled.
    history_size = needs.current_size if cfg.history_from_current else needs.history_size
    sizes = [needs.current_size] * len(needs.views) + [history_size] * history
    return Measured(
        parameters=sum(p.numel() for p in model.parameters()),
        trainable=sum(p.numel() for p in model.parameters() if p.requires_grad),
        largest_layer=max(sum(p.numel() for p in layer.parameters()) for layer in layers),
        root=sum(p.numel() for p in root),
        root_trainable=sum(p.numel() for p in root if p.requires_grad),
        decoder=_stack("decoder", model.vlm.config.text_config, decoder_layers, True),
        vision=_stack("vision", model.vlm.config.vision_config, vision_layers, vision_trains),
        lm_tokens=len(prompt) + 1 + int(cfg.proprio),  # the action query, the proprio token
        text_tokens=len(prompt) - image_slots,
        vision_tokens=sum((h // patch) * (w // patch) + 1 for h, w in sizes),
    )


@dataclass(frozen=True)
class Row:
    """One GPU's memory, in bytes, for one way of training the recipe."""

    gpus: int
    strategy: str  # "DDP" or "FSDP"
    checkpointing: bool
    micro_batch: int  # samples per GPU per forward pass; 0: the batch does not split
    weights: float
    working: float
    gradients: float
    optimizer: float
    activations_per_sample: float

    @property
    def activations(self) -> float:
        return self.micro_batch * self.activations_per_sample

    @property
    def static(self) -> float:
        return self.weights + self.working + self.gradients + self.optimizer

    @property
    def total(self) -> float:
        return self.static + self.activations

    @property
    def fits(self) -> bool:
        return self.micro_batch > 0 and self.total <= GPU_BYTES

    @property
    def max_micro_batch(self) -> int:
        """The most samples per GPU that fit in GPU_BYTES (0: not even the states)."""
        return max(0, int((GPU_BYTES - self.static) // self.activations_per_sample))


def per_gpu(
    measured: Measured, recipe: Recipe, gpus: int, strategy: str, checkpointing: bool
) -> Row:
    """One GPU's memory with ``gpus`` GPUs under ``strategy`` ("DDP" or "FSDP")."""
    if strategy not in ("DDP", "FSDP"):
        raise ValueError(f"strategy: {strategy!r} is not DDP or FSDP")
    m, shards = measured, gpus if strategy == "FSDP" else 1
    w = 2 if recipe.precision == "bf16" else 4
    if strategy == "FSDP":
        working = w * (m.root + 2 * m.largest_layer) + w * (m.root_trainable + m.largest_layer)
        gradients = 4 * m.trainable / shards
    else:
        working = 2 * m.trainable if w == 2 else 0
        gradients = 4 * m.trainable * (2 if gpus > 1 else 1)
    micro = recipe.batch_size // recipe.grad_accumulation
    per_sample = m.lm_tokens * token_bytes(m.decoder, w, checkpointing) + (
        m.vision_tokens * token_bytes(m.vision, w, checkpointing)
    )
    return Row(
        gpus=gpus,
        strategy=strategy,
        checkpointing=checkpointing,
        micro_batch=micro // gpus if micro % gpus == 0 else 0,
        weights=4 * m.parameters / shards,
        working=working,
        gradients=gradients,
        optimizer=8 * m.trainable / shards,
        activations_per_sample=per_sample,
    )


def memory_plan(recipe: Recipe, gpu_counts=GPU_COUNTS) -> tuple[Measured, list[Row]]:
    measured = measure(recipe)
    rows = [
        per_gpu(measured, recipe, n, strategy, checkpointing)
        for checkpointing in (False, True)
        for strategy in ("DDP", "FSDP")
        for n in gpu_counts
    ]
    return measured, rows


def format_plan(recipe: Recipe, measured: Measured, rows: list[Row]) -> str:
    m, w = measured, 2 if recipe.precision == "bf16" else 4
    micro = recipe.batch_size // recipe.grad_accumulation
    lines = [
        f"Memory plan for {recipe.name} ({recipe.init_from or recipe.preset}): batch "
        f"{recipe.batch_size} = {recipe.grad_accumulation} accumulation step(s) of {micro}, "
        f"precision {recipe.precision}, AdamW, gradient_checkpointing "
        f"{recipe.gradient_checkpointing}; GB = 1e9 bytes, per GPU.",
        "measured (model on the meta device):",
        f"  parameters {m.parameters:,}: trainable {m.trainable:,}, frozen "
        f"{m.parameters - m.trainable:,}",
        f"  largest layer (FSDP unit) {m.largest_layer:,}; root unit {m.root:,} "
        f"({m.root_trainable:,} trainable)",
        f"  tokens per sample: language model {m.lm_tokens} ({m.text_tokens} text and image "
        f"delimiters, measured with the tokenizer on {INSTRUCTION!r}), vision tower "
        f"{m.vision_tokens}",
        "computed (formulas in fourdvla.train.plan):",
    ]
    for stack in (m.decoder, m.vision):
        trains = "trains" if stack.trains else "frozen: no activations kept"
        lines.append(
            f"  {stack.kind}: {stack.layers} layers, h {stack.hidden}, i {stack.intermediate}, "
            f"heads {stack.heads}, kv {stack.kv_dim} ({trains}); bytes per token per layer "
            f"{FORMULA_TEXT[stack.kind, w]} = {layer_bytes(stack, w):,}; with checkpointing "
            f"4 h per layer + one layer"
        )
    lines += [
        "",
        "gpus strategy ckpt micro-batch | weights working grads optim activations | total "
        "| fits 80 GB | max micro-batch",
    ]
    gb = 1e9
    for r in rows:
        batch = str(r.micro_batch) if r.micro_batch else "n/a"
        lines.append(
            f"{r.gpus:>4} {r.strategy:<8} {'on' if r.checkpointing else 'off':<4} "
            f"{batch:>11} | {r.weights / gb:7.1f} {r.working / gb:7.1f} "
            f"{r.gradients / gb:5.1f} {r.optimizer / gb:5.1f} {r.activations / gb:11.1f} | "
            f"{r.total / gb:5.1f} | {'yes' if r.fits else 'no':<10} | {r.max_micro_batch}"
        )
    return "\n".join(lines)
