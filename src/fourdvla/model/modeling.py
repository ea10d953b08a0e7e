"""FourDVLA: InternVL with spatial vision tokens, temporal tokens and an MLP action head.

Data flow for one image (section 3.2 of the paper)::

    pixels -> vision tower E (frozen) -> (h x w patch grid, D_vision)        h = H / 14
           + E_S(patch-centre points in the robot base frame), where the patch mask is True
           -> pixel shuffle (2 x 2 -> 1) -> projector P -> spatial vision tokens e^ST

The LLM sees, per kept frame, an optional temporal token e^T = E_T(offset) followed by that
frame's e^ST (section 3.3), then the instruction and a learned action query. The sampler's
history compressor, if any (``fourdvla.model.history``: Grid Pooling, a per-frame Q-Former,
Adaptive Pooling), acts on a history frame's e^ST, after the projector, before E_T, as does
``history_pool``; with ``history_from_current`` a history frame's patch features are its
current-resolution ones averaged to the history grid, not a second vision-tower pass. A
two-layer MLP on the query's last hidden state predicts [dx, dy, dz, droll, dpitch, dyaw,
gripper logit] for each of ``chunk`` future steps, in normalised units (section 3.4).

The wrapped backbone is transformers' ``InternVLModel`` (the body of
``InternVLForConditionalGeneration``): vision tower, pixel shuffle, projector and language model.
The language-model head is dropped, since the action head replaces it (136 M parameters saved on
the 1B architecture).
"""

from __future__ import annotations

import hashlib
import math
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from transformers import AutoModel, InternVLConfig

from fourdvla.model import pretrained
from fourdvla.model.configuration import FourDVLAConfig
from fourdvla.model.heads import ActionPrefix, build_action_head
from fourdvla.model.history import (
    adaptive_keep,
    compact,
    filled_slots,
    history_compressor,
    pool_grid,
    prune_blocks,
)
from fourdvla.model.processor import FourDVLAInputs, FourDVLAProcessor
from fourdvla.model.proprio import ProprioEmbedding
from fourdvla.model.tokenizer import build_offline_tokenizer
from fourdvla.normalize import ActionNormalizer


@contextmanager
def _own_draws(part: str):
    """Build one 4D part on random draws of its own: torch's global generator is forked, seeded
    from its current state and the part's name, and restored afterwards, as if the part had
    drawn nothing. The part's init still follows the seed set before the model was built."""
    base = int(torch.randint(2**62, (1,), generator=_peek_generator(), device="cpu"))
    with torch.random.fork_rng(devices=[]):
        digest = hashlib.sha256(f"{base}:{part}".encode()).digest()
        torch.manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
        yield


def _peek_generator() -> torch.Generator:
    """A copy of torch's global CPU generator: drawing from it leaves the global one as it was."""
    generator = torch.Generator()
    generator.set_state(torch.random.get_rng_state())
    return generator


class SpatialEmbedding(nn.Module):
    """E_S: a 3D point (metres, robot base frame) -> a vector of the vision tower's width.

    Optional Fourier features sin/cos(w_i p) with w_i = pi 2^i / 2 rad/m (periods from 4 m down
    to a few centimetres) precede a two-layer MLP. The last layer starts at zero, so adding the
    embedding leaves a pretrained VLM unchanged at the start of training.
    """

    def __init__(self, out_dim: int, hidden: int, fourier_bands: int):
        super().__init__()
        self.fourier_bands = fourier_bands
        self.mlp = nn.Sequential(
            nn.Linear(3 + 6 * fourier_bands, hidden), nn.GELU(), nn.Linear(hidden, out_dim)
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # Features in float32: bf16 would quantise metres to ~5 mm before the sines.
        p = points.float()
        feats = [p]
        if self.fourier_bands:
            bands = torch.arange(self.fourier_bands, dtype=torch.float32, device=p.device)
            angles = (p[..., None] * (math.pi * 2.0**bands / 2.0)).flatten(-2)
            feats += [angles.sin(), angles.cos()]
        x = torch.cat(feats, dim=-1).to(self.mlp[0].weight.dtype)
        return self.mlp(x)


class TemporalEncoding(nn.Module):
    """E_T: the temporal code of a frame, from its offset j = t - (frame index) or its step.

    ``concat`` and ``additive`` use a learnable table over relative offsets 0 .. window - 1,
    ``absolute`` a learnable table over episode steps, ``sinusoidal`` fixed sin/cos codes of the
    relative offset.
    """

    def __init__(self, mode: str, dim: int, window: int, max_timestep: int):
        super().__init__()
        self.mode = mode
        if mode == "sinusoidal":
            position = torch.arange(window, dtype=torch.float32)[:, None]
            rate = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(1e4) / dim))
            table = torch.zeros(window, dim)
            table[:, 0::2] = torch.sin(position * rate)
            table[:, 1::2] = torch.cos(position * rate)[:, : dim // 2]
            self.embedding = nn.Embedding.from_pretrained(table, freeze=True)
        else:
            self.embedding = nn.Embedding(max_timestep if mode == "absolute" else window, dim)
            nn.init.normal_(self.embedding.weight, std=0.02)

    def forward(self, offsets: torch.Tensor, timestep: torch.Tensor) -> torch.Tensor:
        index = timestep - offsets if self.mode == "absolute" else offsets
        return self.embedding(index.clamp(0, self.embedding.num_embeddings - 1))


@dataclass
class FourDVLAOutput:
    """prediction: (B, chunk, 7) normalised [translation, rotation, gripper score], the score's
    sign the gripper decision (> 0 closed; the MLP head's logit, the other heads' 2 g - 1); with
    targets given, None for the heads whose loss pass predicts nothing (autoregressive and
    diffusion). loss / losses: the total and each term, when targets were given.
    history_features: with ``history_from_current``, (B, hh * wh, D_vision) each sample's
    primary view as a history frame, derived from this pass's encode (``derive_history``): what
    a streaming policy caches for the frame; None otherwise."""

    prediction: torch.Tensor | None
    loss: torch.Tensor | None = None
    losses: dict[str, torch.Tensor] | None = None
    history_features: torch.Tensor | None = None


class FourDVLA(nn.Module):
    """The 4D-VLA policy network. Build with :meth:`from_preset`, :meth:`from_internvl` or
    :meth:`from_pretrained`; ``self.processor`` carries its tokenizer and action statistics."""

    def __init__(self, config: FourDVLAConfig, vlm: nn.Module, processor: FourDVLAProcessor):
        super().__init__()
        self.config = config
        self.vlm = vlm
        self.processor = processor
        vision_dim = vlm.config.vision_config.hidden_size
        text_dim = vlm.config.text_config.hidden_size
        heads = vlm.config.text_config.num_attention_heads
        # Each 4D part draws its init from a generator of its own (``_own_draws``), so a part
        # that one configuration has and another lacks (the spatial embedding of the 3D arm, a
        # temporal table, a compressor) leaves every other part's init unchanged: two arms of
        # one seed start from the same weights in everything they share.
        with _own_draws("spatial_embedding"):
            self.spatial_embedding = (
                SpatialEmbedding(vision_dim, config.spatial_hidden, config.fourier_bands)
                if config.spatial
                else None
            )
        with _own_draws("temporal_encoding"):
            self.temporal_encoding = (
                TemporalEncoding(config.temporal, text_dim, config.window, config.max_timestep)
                if config.temporal != "none"
                else None
            )
        with _own_draws("history_compressor"):
            self.history_compressor = history_compressor(config, text_dim, heads)
        with _own_draws("action_query"):
            self.action_query = nn.Parameter(torch.randn(text_dim) * 0.02)
        with _own_draws("action_head"):
            self.action_head = build_action_head(config, text_dim, processor.tokenizer.vocab_size)
        with _own_draws("proprio_embedding"):
            self.proprio_embedding = (
                ProprioEmbedding(config.proprio_dim, text_dim) if config.proprio else None
            )
        dtype = next(vlm.parameters()).dtype
        for module in (
            self.spatial_embedding,
            self.temporal_encoding,
            self.history_compressor,
            self.action_head,
            self.proprio_embedding,
        ):
            if module is not None:
                module.to(dtype)
        self.action_query.data = self.action_query.data.to(dtype)
        if config.freeze_vision:
            self.vlm.vision_tower.requires_grad_(False)
            self.vlm.vision_tower.eval()

    # ----------------------------------------------------------------------------- construction

    @classmethod
    def from_preset(
        cls,
        name: str = "tiny",
        dtype: torch.dtype = torch.float32,
        normalizer: ActionNormalizer | None = None,
        seed: int | None = 0,
        **overrides,
    ) -> FourDVLA:
        """A random-init model of a preset architecture with the offline tokenizer.

        Args:
            name: "tiny" or a published architecture (see ``configuration.BACKBONES``).
            dtype: parameter dtype (bf16 halves memory and is fast on recent CPUs and GPUs).
            normalizer: action statistics to ship with the model.
            seed: seeds the random init (None leaves the global RNG alone).
            **overrides: FourDVLAConfig fields.
        """
        config = FourDVLAConfig.from_preset(name, **overrides)
        tokenizer = build_offline_tokenizer()
        text = config.internvl["text_config"]
        if text["vocab_size"] < len(tokenizer):
            text["vocab_size"] = len(tokenizer)
        config.internvl["image_token_id"] = tokenizer.convert_tokens_to_ids("<IMG_CONTEXT>")
        if seed is not None:
            torch.manual_seed(seed)
        vlm = AutoModel.from_config(InternVLConfig(**config.internvl), dtype=dtype)
        return cls(config, vlm, FourDVLAProcessor(config, tokenizer, normalizer))

    @classmethod
    def from_internvl(
        cls,
        path: str | Path,
        dtype: torch.dtype | None = None,
        normalizer: ActionNormalizer | None = None,
        *,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        token: str | bool | None = None,
        **overrides,
    ) -> FourDVLA:
        """Start from a transformers-format InternVL checkpoint (the ``-hf`` repos) with its own
        tokenizer: a local folder or a Hub repository id such as
        ``"OpenGVLab/InternVL2_5-1B-MPO-hf"``, resolved through huggingface_hub's cache
        (``revision``, ``cache_dir``, ``token``, ``HF_HUB_OFFLINE``; ``hub.resolve_checkpoint``).
        The new 4D parts are freshly initialised; ``overrides`` are FourDVLAConfig fields.
        ``dtype`` None keeps the checkpoint's bfloat16, except on a machine whose CPU would
        emulate it (no GPU, no bf16 units: float32 there, ``hardware.runtime_dtype``)."""
        hub = {"revision": revision, "cache_dir": cache_dir, "token": token}
        return pretrained.from_internvl(cls, path, dtype, normalizer, **hub, **overrides)

    def save_pretrained(self, directory: str | Path, **card_facts) -> None:
        """Write config.json, model.safetensors, the tokenizer, action_stats.json and the model
        card README.md (``fourdvla.model.pretrained``). ``card_facts`` are what the card states
        that the checkpoint does not record (``card.model_card``'s keywords: ``repo_id``,
        ``license``, ``action_units``, ``action_rotation``)."""
        pretrained.save_pretrained(self, directory, **card_facts)

    def push_to_hub(self, repo_id: str, **options):
        """Upload the :meth:`save_pretrained` folder, its card naming ``repo_id``, as one commit
        to Hub model repository ``repo_id`` (created if missing). ``options``: commit_message,
        private (for a new repository), token (default: the saved login), branch (created if
        missing) or create_pr instead of main, endpoint (default ``HF_ENDPOINT``), and the
        card facts of :meth:`save_pretrained`. Returns huggingface_hub's CommitInfo (``oid``,
        ``commit_url``, ``pr_url``)."""
        return pretrained.push_to_hub(self, repo_id, **options)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        dtype: torch.dtype | None = None,
        device=None,
        *,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        token: str | bool | None = None,
        **overrides,
    ) -> FourDVLA:
        """Load a folder written by :meth:`save_pretrained` (safetensors only, never pickle), or
        a Hub repository id (``"org/name"``) of one, resolved through huggingface_hub's cache
        (``revision``, ``cache_dir``, ``token``, ``HF_HUB_OFFLINE``; a local folder of that
        name wins; ``hub.resolve_checkpoint``).

        ``overrides`` are FourDVLAConfig fields applied to the checkpoint's config (fine-tuning a
        pretrained model with other views, sizes, k, loss weights or head): the backbone always
        comes from the checkpoint. A 4D part whose parameters no longer fit the new config (the
        head's ``chunk``, the temporal table's ``window``, a spatial embedding switched on) is
        freshly initialised and logged; everything else keeps the checkpoint's weights.
        """
        hub = {"revision": revision, "cache_dir": cache_dir, "token": token}
        return pretrained.from_pretrained(cls, directory, dtype, device, **hub, **overrides)

    # ----------------------------------------------------------------------------------- forward

    def train(self, mode: bool = True):
        super().train(mode)
        if self.config.freeze_vision:
            self.vlm.vision_tower.eval()
        return self

    @property
    def dtype(self) -> torch.dtype:
        return self.action_query.dtype

    @property
    def device(self) -> torch.device:
        return self.action_query.device

    def encode_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """Vision-tower patch features (N, h * w, D_vision) of (N, 3, H, W) normalised images.

        This is the part a streaming policy caches: with the tower frozen it depends only on the
        image.
        """
        layer = self.vlm.config.vision_feature_layer
        grad = torch.no_grad() if self.config.freeze_vision else nullcontext()
        with grad:
            out = self.vlm.vision_tower(
                pixel_values=pixels.to(self.dtype), output_hidden_states=layer != -1
            )
            features = out.last_hidden_state if layer == -1 else out.hidden_states[layer]
            if self.vlm.config.vision_feature_select_strategy == "default":
                features = features[:, 1:]  # drop CLS
        return features

    def derive_history(self, features: torch.Tensor) -> torch.Tensor:
        """``history_from_current``: (N, hc * wc, D_vision) patch features of images encoded at
        current_size -> (N, hh * wh, D_vision) at the history grid, each f x f block of patches
        averaged (f = ``config.history_downscale``); the block covers the pixels of one patch at
        history_size."""
        cfg = self.config
        grid = (cfg.current_size[0] // cfg.patch_size, cfg.current_size[1] // cfg.patch_size)
        return pool_grid(features, grid, cfg.history_downscale)

    def encode_history(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, hh * wh, D_vision) features of (N, 3, H, W) history frames (as
        ``processor.history_view`` makes them): the vision tower at history_size, or with
        ``history_from_current`` at current_size, then :meth:`derive_history`."""
        cfg = self.config
        if not cfg.history_from_current:
            return self.encode_images(pixels)
        if tuple(pixels.shape[-2:]) != cfg.current_size:
            raise ValueError(
                f"history pixels: {tuple(pixels.shape[-2:])}, but history_from_current encodes "
                f"history frames at current_size {cfg.current_size} (processor.history_view)"
            )
        return self.derive_history(self.encode_images(pixels))

    def spatial_tokens(
        self, features: torch.Tensor, points: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """e^ST = P(E(I) + E_S(P_w)): (N, h * w, D_vision) features, (N, h, w, 3) points and
        (N, h, w) mask -> (N, h * w / 4, D_text) tokens. Masked patches get no 3D embedding."""
        n, h, w = mask.shape
        if features.shape[1] != h * w:
            raise ValueError(
                f"features: {features.shape[1]} patches do not match the {h}x{w} point grid"
            )
        if self.spatial_embedding is not None:
            embedding = self.spatial_embedding(points)
            embedding = torch.where(mask[..., None], embedding, torch.zeros_like(embedding))
            features = features + embedding.reshape(n, h * w, -1).to(features.dtype)
        grid = features.reshape(n, h, w, -1)
        grid = self.vlm.pixel_shuffle(grid, scale_factor=self.vlm.config.downsample_ratio)
        return self.vlm.multi_modal_projector(grid.reshape(n, -1, grid.shape[-1]))

    def _frame_blocks(self, tokens: torch.Tensor, offsets, timestep) -> list[torch.Tensor]:
        """Attach temporal codes to each frame's tokens (N, T, D): concat or add."""
        if self.temporal_encoding is None:
            return list(tokens)
        code = self.temporal_encoding(offsets, timestep).to(tokens.dtype)  # (N, D)
        if self.config.temporal == "concat":
            return list(torch.cat([code[:, None], tokens], dim=1))
        return list(tokens + code[:, None])

    def _adaptive_pooling(
        self, tokens: torch.Tensor, blocks: list[torch.Tensor], per_sample: list[int]
    ) -> list[torch.Tensor]:
        """Adaptive Pooling (``history.adaptive_keep``) on each sample's history frames: the
        frame blocks, their dropped tokens (and a dropped frame's temporal token) removed.

        The batch stays a batch: each sample's prompt has every slot of its window's frames,
        the slots of dropped tokens are removed from its sequence and the batch is left-padded
        again to its longest sequence (``history.compact``); a dropped frame leaves its empty
        ``<img></img>`` tags, so the text around the images is the same whatever is dropped."""
        cfg = self.config
        keep = [
            adaptive_keep(
                frames,
                cfg.adaptive_frame_threshold,
                cfg.adaptive_token_threshold,
                cfg.num_frames - 1,
            )
            for frames in tokens.split(per_sample)
        ]
        leading = 1 if cfg.temporal == "concat" else 0
        return prune_blocks(blocks, torch.cat(keep), leading)

    def forward(self, inputs: FourDVLAInputs) -> FourDVLAOutput:
        cfg = self.config
        batch, views = inputs.current_pixels.shape[:2]
        device = self.device

        current_features = self.encode_images(inputs.current_pixels.flatten(0, 1).to(device))
        current = self.spatial_tokens(
            current_features,
            inputs.current_points.flatten(0, 1).to(device),
            inputs.current_point_mask.flatten(0, 1).to(device),
        )
        zeros = torch.zeros(batch * views, dtype=torch.long, device=device)
        step = inputs.timestep.to(device)
        current = self._frame_blocks(current, zeros, step.repeat_interleave(views))

        valid = inputs.history_valid.to(device)
        history: list[torch.Tensor] = []
        if valid.any():
            if inputs.history_features is not None:
                features = inputs.history_features.to(device)[valid]
            elif inputs.history_pixels is not None:
                features = self.encode_history(inputs.history_pixels.to(device)[valid])
            else:
                raise ValueError("inputs: history frames without pixels or features")
            tokens = self.spatial_tokens(
                features,
                inputs.history_points.to(device)[valid],
                inputs.history_point_mask.to(device)[valid],
            )
            tokens = pool_grid(tokens, cfg.history_token_grid, cfg.history_pool)
            if self.history_compressor is not None:
                tokens = self.history_compressor(tokens)
            steps = step[:, None].expand_as(valid)[valid]
            history = self._frame_blocks(tokens, inputs.history_offsets.to(device)[valid], steps)
            if cfg.sampler == "adaptive":
                history = self._adaptive_pooling(tokens, history, valid.sum(dim=1).tolist())

        # The visual stream in prompt order: each sample's current views, then its history.
        per_sample = valid.sum(dim=1).tolist()
        stream, h = [], 0
        for b in range(batch):
            stream += current[b * views : (b + 1) * views]
            stream += history[h : h + per_sample[b]]
            h += per_sample[b]
        lengths = [len(block) for block in stream]
        stream = torch.cat(stream, dim=0)

        input_ids = inputs.input_ids.to(device)
        embeds = self.vlm.get_input_embeddings()(input_ids)
        slots = input_ids == self.processor.image_token_id
        attention_mask = inputs.attention_mask.to(device)
        if cfg.sampler == "adaptive":  # each image block's unfilled slots are removed below
            filled = filled_slots(slots, lengths)
            keep, slots = ~slots | filled, filled
        if int(slots.sum()) != stream.shape[0]:
            raise ValueError(
                f"input_ids: {int(slots.sum())} image placeholders for {stream.shape[0]} visual "
                "tokens; build the prompt with processor.prompt_ids for the same frames"
            )
        embeds = embeds.masked_scatter(slots[..., None], stream.to(embeds.dtype))
        if cfg.sampler == "adaptive":
            embeds, attention_mask = compact(embeds, attention_mask, keep)

        output = self.act_on_prompt(embeds, attention_mask, inputs)
        if cfg.history_from_current:
            primary = current_features.unflatten(0, (batch, views))[:, 0]
            output.history_features = self.derive_history(primary).detach()
        return output

    def act_on_prompt(
        self, embeds: torch.Tensor, attention_mask: torch.Tensor, inputs: FourDVLAInputs
    ) -> FourDVLAOutput:
        """The prompt's embeddings (B, L, D) with their attention mask -> the head's output:
        the proprioceptive token (with ``proprio``) and the action query are appended, and the
        head (``fourdvla.model.heads``) reads from the query on."""
        appended = [self.action_query.to(embeds.dtype).expand(len(embeds), 1, -1)]
        if self.proprio_embedding is not None:
            if inputs.state is None:
                raise ValueError("inputs: the model reads the state (proprio=True); none given")
            token = self.proprio_embedding(inputs.state.to(self.device))
            appended.insert(0, token[:, None].to(embeds.dtype))
        prefix = ActionPrefix(
            embeds=torch.cat([embeds, *appended], dim=1),
            attention=F.pad(attention_mask, (0, len(appended)), value=1),
            language_model=self.vlm.language_model,
        )
        if inputs.actions is None:
            return FourDVLAOutput(prediction=self.action_head.predict(prefix))
        prediction, losses = self.action_head.loss(prefix, inputs.actions.to(self.device))
        return FourDVLAOutput(prediction=prediction, loss=losses["loss"], losses=losses)
