"""FourDVLAConfig: everything that defines a 4D-VLA model, and the backbone presets.

The backbone is stored as the ``InternVLConfig`` dictionary of ``transformers``, so a config.json
fully describes the architecture and a checkpoint never depends on the hub.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

# The history samplers of the paper's tables: MBS, its baselines, and the video-style
# compressors of the appendix's frame sampling ablations (docs/ablations.md).
SAMPLERS = ("mbs", "uniform", "single", "grid", "qformer", "adaptive")
TEMPORAL_ENCODINGS = ("concat", "additive", "sinusoidal", "absolute", "none")
# The action heads of the appendix's ablation (docs/ablations.md): the names of
# fourdvla.model.heads.HEADS, spelled out so a config is checked without importing torch.
HEADS = ("mlp", "autoregressive", "diffusion")

# InternViT-300M-448px-V2_5, the vision tower of InternVL2.5 (1B/2B/4B) and InternVL3 (1B/2B).
_INTERNVIT_300M = {
    "hidden_size": 1024,
    "num_hidden_layers": 24,
    "num_attention_heads": 16,
    "intermediate_size": 4096,
    "attention_bias": True,
    "use_qk_norm": False,
    "norm_type": "layer_norm",
    "layer_norm_eps": 1e-6,
    "layer_scale_init_value": 0.1,
    "image_size": [448, 448],
    "patch_size": [14, 14],
    "use_mean_pooling": True,
}


def _qwen2(hidden, layers, heads, kv_heads, mlp, tie) -> dict:
    return {
        "model_type": "qwen2",
        "hidden_size": hidden,
        "num_hidden_layers": layers,
        "num_attention_heads": heads,
        "num_key_value_heads": kv_heads,
        "intermediate_size": mlp,
        "vocab_size": 151674,
        "max_position_embeddings": 32768,
        "rms_norm_eps": 1e-6,
        "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0},
        "tie_word_embeddings": tie,
        "use_cache": False,
    }


def _internvl(vision: dict, text: dict) -> dict:
    return {
        "vision_config": dict(vision),
        "text_config": dict(text),
        "downsample_ratio": 0.5,
        "projector_hidden_act": "gelu",
        "vision_feature_layer": -1,
        "vision_feature_select_strategy": "default",
    }


# Published architectures (random init here; real weights come from a local checkpoint folder).
# InternVL2.5-2B's language model is InternLM2.5-1.8B, which transformers runs as Llama.
BACKBONES = {
    "internvl2.5-1b": _internvl(_INTERNVIT_300M, _qwen2(896, 24, 14, 2, 4864, tie=False)),
    "internvl2.5-2b": _internvl(
        _INTERNVIT_300M,
        {
            "model_type": "llama",
            "hidden_size": 2048,
            "num_hidden_layers": 24,
            "num_attention_heads": 16,
            "num_key_value_heads": 8,
            "intermediate_size": 8192,
            "vocab_size": 92553,
            "max_position_embeddings": 32768,
            "rms_norm_eps": 1e-5,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0},
            "tie_word_embeddings": False,
            "use_cache": False,
        },
    ),
    "internvl2.5-4b": _internvl(_INTERNVIT_300M, _qwen2(2048, 36, 16, 2, 11008, tie=True)),
    "internvl3-1b": _internvl(_INTERNVIT_300M, _qwen2(896, 24, 14, 2, 4864, tie=False)),
    "internvl3-2b": _internvl(_INTERNVIT_300M, _qwen2(1536, 28, 12, 2, 8960, tie=True)),
    # Tiny: builds offline in well under a second; for tests and the CPU demo. The vocabulary size
    # and image token id are set from the offline tokenizer when the model is built.
    "tiny": _internvl(
        {
            **_INTERNVIT_300M,
            "hidden_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "intermediate_size": 128,
        },
        {**_qwen2(64, 2, 4, 2, 128, tie=False), "vocab_size": 0},
    ),
    # Small: tiny twice as wide and deep, for corpora of many tasks (the pretraining
    # experiment measures whether tiny's loss needs it); about 4x tiny's step time.
    "small": _internvl(
        {
            **_INTERNVIT_300M,
            "hidden_size": 128,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "intermediate_size": 256,
        },
        {**_qwen2(128, 4, 4, 2, 256, tie=False), "vocab_size": 0},
    ),
}


@dataclass(frozen=True)
class DataNeeds:
    """What one sample of a model is made of: the part of ``FourDVLAConfig`` that the data
    pipeline and the policy read (``FourDVLAConfig.data_needs``), as LeRobot's datasets ask the
    policy config for its delta indices, so data and model are never configured apart.

    Attributes:
        views: camera names of the current frame; the first, the primary view, is the only one
            kept as history.
        current_size / history_size: (height, width) in pixels of the current views and of the
            history frames.
        window: frames t, t-1, ..., t-window+1 the sampler chooses from; num_frames: k, the
            frames kept, the current one included; sampler: one of ``SAMPLERS``. With
            "single" both are 1: no history frame is loaded, cached or encoded.
        chunk: action targets a_t .. a_{t+chunk-1}.
        crop_area: fraction of the image's area each view is cropped to (random box in
            training, centre box at inference).
        proprio: the sample carries the step's proprioceptive state (the model reads it).
    """

    views: tuple[str, ...]
    current_size: tuple[int, int]
    history_size: tuple[int, int]
    window: int
    num_frames: int
    sampler: str
    chunk: int
    crop_area: float
    proprio: bool = False


@dataclass(frozen=True)
class FourDVLAConfig:
    """A 4D-VLA model: backbone, inputs, the 4D components, head and loss.

    Attributes:
        internvl: the backbone's ``InternVLConfig`` as a dict.
        backbone: preset name or checkpoint path the backbone came from (informational).
        views: camera names of the current frame; the first is the primary view, the only one kept
            as history (the paper: front + wrist now, front only in history).
        current_size: (height, width) in pixels the current views are resized to; a multiple
            of 28 (patch 14, pixel-shuffle 2).
        history_size: (height, width) in pixels the history frames are resized to; a multiple of
            28.
        window: temporal window n: the frames t, t - 1, ..., t - n + 1 the sampler chooses from.
        num_frames: k, the frames kept, the current one included.
        sampler: how history is read (docs/ablations.md): "mbs" (memory bank sampling over
            thumbnail phi features, the paper's), "uniform" (k evenly spaced frames), "single"
            (no history: n and k are not used), "grid" (uniform k, each history frame pooled to
            grid_size^2 tokens plus grid_queries learned context tokens, LLaMA-VID), "qformer"
            (uniform k, each history frame read by qformer_queries learned queries in
            qformer_layers cross-attention layers) or "adaptive" (LongVU's adaptive pooling over
            every frame of the window; k - 1 caps the history frames it keeps).
        grid_size: Grid Pooling's content grid side (its grid_size^2 pooled tokens a frame).
        grid_queries: Grid Pooling's learned context tokens a frame.
        qformer_queries: the per-frame Q-Former's learned queries (its tokens a frame).
        qformer_layers: the per-frame Q-Former's cross-attention layers.
        adaptive_frame_threshold: Adaptive Pooling's cosine similarity above which a frame (its
            mean token) is redundant with the last kept frame and dropped.
        adaptive_token_threshold: Adaptive Pooling's cosine similarity above which a token is
            redundant with the same grid position of the last kept frame and dropped.
        history_from_current: a history frame's vision features come from its encode at
            current_size, each f x f block of patches averaged to one patch of the history grid
            (f = current_size / history_size, the same whole number on both axes), instead of a
            second vision-tower pass at history_size; training encodes history frames at
            current_size and pools them the same way (``processor.history_view``). False: the
            paper's separate pass.
        history_pool: each history frame's spatial vision tokens, its (H / 28) x (W / 28) grid
            at history_size, are averaged over history_pool x history_pool blocks after the
            projector (the 3D embedding is added before): 1 keeps the paper's 64 tokens at
            224 x 224, 2 leaves 16, 4 leaves 4. For the mbs, uniform and adaptive samplers.
        spatial: add the 3D embedding of the patch points (the spatial vision tokens).
        spatial_hidden: the 3D embedding MLP's hidden width.
        fourier_bands: the 3D embedding's Fourier frequency bands (0: raw coordinates).
        min_valid_fraction: a patch with fewer valid depth pixels gets no 3D embedding.
        crop_area: fraction of each image's area the model sees, in a box of the image's aspect
            ratio: the training augmentation crops a random box of this area, inference and
            evaluation the centre box (OpenVLA's convention, 0.9 there), so both see objects at
            one scale; 1 = the whole image.
        temporal: "concat" (a learnable token before each frame, the paper's best), "additive"
            (learnable, added to the frame's tokens), "sinusoidal" (fixed, added), "absolute"
            (learnable, added, indexed by the frame's absolute step), or "none".
        max_timestep: size of the absolute-step table (steps beyond it share the last entry).
        chunk: the number of future actions the head predicts.
        head_hidden: the action head's hidden width.
        lambda_d: the weight of the directional loss term (the MLP head's loss).
        direction_eps: the epsilon of the direction d(x) = x / (||x|| + eps), in normalised
            action units (the MLP head's loss).
        freeze_vision: keep the vision tower frozen (the paper does, in both stages).
        head: "mlp" (regression on the action query's hidden state, the paper's), "autoregressive"
            (OpenVLA's 256 bins per dimension as tokens, greedy decoding) or "diffusion" (a
            conditional denoiser, DDIM sampling); docs/ablations.md.
        diffusion_steps: the diffusion head's training timesteps T.
        diffusion_inference_steps: the diffusion head's DDIM sampling steps (1..T).
        proprio: feed the observation's ``state`` as one token before the action query (the
            paper finds it hurts).
        proprio_dim: the state's length D (8 for LIBERO, 7 for DROID).
    """

    internvl: dict
    backbone: str = "tiny"
    views: tuple[str, ...] = ("agentview",)
    current_size: tuple[int, int] = (448, 448)
    history_size: tuple[int, int] = (224, 224)
    window: int = 20
    num_frames: int = 6
    sampler: str = "mbs"
    grid_size: int = 2
    grid_queries: int = 8
    qformer_queries: int = 10
    qformer_layers: int = 2
    adaptive_frame_threshold: float = 0.99
    adaptive_token_threshold: float = 0.96
    history_from_current: bool = False
    history_pool: int = 1
    spatial: bool = True
    spatial_hidden: int = 256
    fourier_bands: int = 8
    min_valid_fraction: float = 0.1
    crop_area: float = 1.0
    temporal: str = "concat"
    max_timestep: int = 1024
    chunk: int = 1
    head_hidden: int = 1024
    lambda_d: float = 1.0
    direction_eps: float = 1e-2
    freeze_vision: bool = True
    head: str = "mlp"
    diffusion_steps: int = 100
    diffusion_inference_steps: int = 10
    proprio: bool = False
    proprio_dim: int = 8

    def __post_init__(self):
        if isinstance(self.views, str):  # tuple("front") would be five one-letter cameras
            raise ValueError(f"views: a sequence of camera names, got the string {self.views!r}")
        for name in ("views", "current_size", "history_size"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        step = self.patch_size * self.shuffle
        for name in ("current_size", "history_size"):
            size = getattr(self, name)
            if len(size) != 2 or any(s <= 0 or s % step for s in size):
                raise ValueError(f"{name}: {size} must be (height, width) multiples of {step}")
        if not self.views or len(set(self.views)) != len(self.views):
            raise ValueError(f"views: need distinct camera names, got {self.views}")
        if self.window < 1 or not 1 <= self.num_frames <= self.window:
            raise ValueError(
                f"window/num_frames: need 1 <= num_frames <= window, got {self.num_frames}, "
                f"{self.window}"
            )
        for name, allowed in (
            ("sampler", SAMPLERS),
            ("temporal", TEMPORAL_ENCODINGS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: {getattr(self, name)!r} is not one of {allowed}")
        self._check_history_compression()
        self._check_history_budget()
        for name in ("chunk", "spatial_hidden", "head_hidden", "max_timestep"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.fourier_bands < 0:
            raise ValueError(f"fourier_bands: must be >= 0, got {self.fourier_bands}")
        if self.lambda_d < 0:
            raise ValueError(f"lambda_d: must be >= 0, got {self.lambda_d}")
        if self.direction_eps <= 0:
            raise ValueError(f"direction_eps: must be > 0, got {self.direction_eps}")
        if not 0.0 < self.crop_area <= 1.0:
            raise ValueError(f"crop_area: must be in (0, 1], got {self.crop_area}")
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ValueError(
                f"min_valid_fraction: must be in [0, 1], got {self.min_valid_fraction}"
            )
        self._check_head_and_proprio()

    def _check_head_and_proprio(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head: {self.head!r} is not one of {HEADS}")
        if self.diffusion_steps < 1:
            raise ValueError(f"diffusion_steps: must be >= 1, got {self.diffusion_steps}")
        if not 1 <= self.diffusion_inference_steps <= self.diffusion_steps:
            raise ValueError(
                f"diffusion_inference_steps: must be in 1..{self.diffusion_steps} (the training "
                f"timesteps), got {self.diffusion_inference_steps}"
            )
        if self.proprio_dim < 1:
            raise ValueError(f"proprio_dim: must be >= 1, got {self.proprio_dim}")

    def _check_history_compression(self) -> None:
        for name in ("grid_size", "qformer_queries", "qformer_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.grid_queries < 0:
            raise ValueError(f"grid_queries: must be >= 0, got {self.grid_queries}")
        for name in ("adaptive_frame_threshold", "adaptive_token_threshold"):
            if not -1.0 <= getattr(self, name) <= 1.0:
                raise ValueError(
                    f"{name}: a cosine similarity in [-1, 1], got {getattr(self, name)}"
                )

    def _check_history_budget(self) -> None:
        options = [
            name
            for name, used in (
                ("history_from_current", self.history_from_current),
                ("history_pool", self.history_pool != 1),
            )
            if used
        ]
        if self.sampler == "single" and options:
            raise ValueError(f"{', '.join(options)}: the single sampler reads no history frame")
        if self.history_pool < 1:
            raise ValueError(f"history_pool: must be >= 1, got {self.history_pool}")
        if self.history_pool > 1 and self.sampler in ("grid", "qformer"):
            raise ValueError(
                f"history_pool: the {self.sampler} sampler compresses each history frame itself;"
                " history_pool is for mbs, uniform and adaptive"
            )
        grid = self.history_token_grid
        if any(side % self.history_pool for side in grid):
            raise ValueError(
                f"history_pool: {self.history_pool} does not divide the {grid[0]}x{grid[1]} token "
                f"grid of history_size {self.history_size}"
            )
        factor = self.history_downscale
        if self.history_from_current and any(
            c != factor * h for c, h in zip(self.current_size, self.history_size, strict=True)
        ):
            raise ValueError(
                f"history_from_current: current_size {self.current_size} must be the same whole "
                f"multiple of history_size {self.history_size} on both axes"
            )

    @property
    def history_token_grid(self) -> tuple[int, int]:
        """(rows, columns) of a history frame's spatial vision tokens before ``history_pool``:
        8 x 8 at 224 x 224."""
        step = self.patch_size * self.shuffle
        return self.history_size[0] // step, self.history_size[1] // step

    @property
    def history_downscale(self) -> int:
        """current_size / history_size (rounded down): with ``history_from_current``, the side
        of the block of current-resolution patches one history patch averages (2 for 448 / 224).
        """
        return self.current_size[0] // self.history_size[0]

    @property
    def patch_size(self) -> int:
        patch = self.internvl["vision_config"].get("patch_size", 14)
        return int(patch[0] if isinstance(patch, (list, tuple)) else patch)

    @property
    def shuffle(self) -> int:
        """Pixel-shuffle factor: 2 for InternVL's downsample ratio 0.5."""
        return round(1 / self.internvl.get("downsample_ratio", 0.5))

    def tokens_per_image(self, size: tuple[int, int]) -> int:
        """LLM tokens one image of ``size`` (height, width) becomes: 256 at 448, 64 at 224."""
        step = self.patch_size * self.shuffle
        return (size[0] // step) * (size[1] // step)

    def tokens_per_history_frame(self) -> int:
        """Image placeholders one history frame takes in the prompt, its temporal token aside:
        the frame's spatial vision tokens (64 at 224 x 224; for "adaptive" the most it keeps,
        the model removes the slots of the tokens it drops), grid_size^2 + grid_queries for
        "grid" (12), qformer_queries for "qformer" (10); ``history_pool`` divides the first by
        its square (16 at 2)."""
        if self.sampler == "grid":
            return self.grid_size**2 + self.grid_queries
        if self.sampler == "qformer":
            return self.qformer_queries
        return self.tokens_per_image(self.history_size) // self.history_pool**2

    def data_needs(self) -> DataNeeds:
        """The frames, sizes and action targets a sample of this model holds."""
        needs = {f.name: getattr(self, f.name) for f in fields(DataNeeds)}
        if self.sampler == "single":  # no history: a window of the current frame alone
            needs.update(window=1, num_frames=1)
        return DataNeeds(**needs)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> FourDVLAConfig:
        if name not in BACKBONES:
            raise ValueError(f"preset: unknown {name!r}; choose from {sorted(BACKBONES)}")
        return cls(internvl=json.loads(json.dumps(BACKBONES[name])), backbone=name, **overrides)

    def replace(self, **changes) -> FourDVLAConfig:
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"config: unknown fields {sorted(unknown)}")
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FourDVLAConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"config: unknown fields {sorted(unknown)}")
        return cls(**data)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> FourDVLAConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))
