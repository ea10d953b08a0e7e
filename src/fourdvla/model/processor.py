"""FourDVLAProcessor: turns contract observations into model inputs, and batches them.

It owns everything between raw data and the network: image resizing with K kept consistent,
ImageNet normalisation as InternVL expects, the patch-centre 3D points and their masks, the
prompt with its image placeholders, and action normalisation.

Prompt layout (InternVL's chat format), one ``<img>...</img>`` block per image: the current views
first, then the history frames in the order memory bank sampling kept them (newest first)::

    <|im_start|>user\\n<img>[T][vision tokens]</img>\\n ... {instruction}<|im_end|>\\n
    <|im_start|>assistant\\n[action query]

Every bracketed slot is an ``<IMG_CONTEXT>`` placeholder that the model fills with embeddings:
[T] is the temporal token (only with ``temporal="concat"``), the vision tokens are the spatial
vision tokens of that image (256 at 448 x 448, 64 at 224 x 224; a history frame takes
``config.tokens_per_history_frame()``, 12 with Grid Pooling, 10 with the Q-Former). The action
query is a learned embedding the model appends last; the head reads its hidden state.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from fourdvla.geometry import crop_box, crop_rgbd, patch_points, resize_rgbd
from fourdvla.model.configuration import FourDVLAConfig
from fourdvla.model.hub import resolve_checkpoint
from fourdvla.model.tokenizer import IM_END, IM_START, IMAGE_CONTEXT, IMAGE_END, IMAGE_START
from fourdvla.normalize import ActionNormalizer

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
ACTION_STATS_FILE = "action_stats.json"
CACHED_INSTRUCTION_CHARS = 1024


@dataclass
class ViewInputs:
    """One camera view of one frame at one model resolution.

    Attributes:
        points: (H / 14, W / 14, 3) patch-centre points in metres in the robot base frame (0 where
            the mask is False).
        point_mask: (H / 14, W / 14) bool, True where the patch has enough valid depth.
        pixels: (3, H, W) float32 ImageNet-normalised image, or None when ``features`` is given.
        features: (H / 14 * W / 14, D_vision) vision-tower output computed earlier (the streaming
            policy's cache), or None.
    """

    points: torch.Tensor
    point_mask: torch.Tensor
    pixels: torch.Tensor | None = None
    features: torch.Tensor | None = None


@dataclass
class Sample:
    """Everything the model needs for one prediction, before batching.

    Attributes:
        input_ids: (L,) prompt token ids with the image placeholders.
        current: the current frame, one entry per configured view, in config order.
        history: the primary view of each kept history frame, in sampling order.
        history_offsets: offset j >= 1 (frames before now) of each history entry.
        timestep: index t of the current frame in its episode (for absolute temporal encoding).
        actions: (chunk, 7) normalised action targets, or None at inference.
        state: (D,) float32 proprioception in the observation's units, for a model with
            ``proprio`` (None otherwise).
        own_history: this step's primary view as a history frame (the streaming policy's cache
            of it), for a model with ``history_from_current``: ``policy.predict`` stores in it
            the features derived from this step's encode. None: nothing to store.
    """

    input_ids: torch.Tensor
    current: list[ViewInputs]
    history: list[ViewInputs] = field(default_factory=list)
    history_offsets: list[int] = field(default_factory=list)
    timestep: int = 0
    actions: torch.Tensor | None = None
    state: torch.Tensor | None = None
    own_history: ViewInputs | None = None


@dataclass
class FourDVLAInputs:
    """A batch of B samples. V current views, up to M history frames per sample.

    Shapes: input_ids / attention_mask (B, L), left-padded; current_pixels (B, V, 3, Hc, Wc);
    current_points (B, V, hc, wc, 3); current_point_mask (B, V, hc, wc); history_pixels
    (B, M, 3, Hh, Wh) or history_features (B, M, hh * wh, D_vision); history_points
    (B, M, hh, wh, 3); history_point_mask (B, M, hh, wh); history_offsets (B, M) long;
    history_valid (B, M) bool (False for padding); timestep (B,) long; actions (B, chunk, 7);
    state (B, D) float32 (None unless every sample has one).
    """

    input_ids: torch.Tensor
    attention_mask: torch.Tensor
    current_pixels: torch.Tensor
    current_points: torch.Tensor
    current_point_mask: torch.Tensor
    history_points: torch.Tensor
    history_point_mask: torch.Tensor
    history_offsets: torch.Tensor
    history_valid: torch.Tensor
    timestep: torch.Tensor
    history_pixels: torch.Tensor | None = None
    history_features: torch.Tensor | None = None
    actions: torch.Tensor | None = None
    state: torch.Tensor | None = None

    def to(self, device=None, dtype=None) -> FourDVLAInputs:
        """Move to ``device``; floating image tensors are also cast to ``dtype`` if given."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                cast = (
                    dtype
                    if f.name in ("current_pixels", "history_pixels", "history_features")
                    else None
                )
                value = value.to(device=device, dtype=cast)
            moved[f.name] = value
        return FourDVLAInputs(**moved)


def _stack_views(views: list[ViewInputs], attr: str) -> torch.Tensor:
    return torch.stack([getattr(v, attr) for v in views])


def collate(samples: list[Sample], pad_token_id: int) -> FourDVLAInputs:
    """Batch samples: left-pad the prompts and pad the history to the longest one."""
    if not samples:
        raise ValueError("samples: empty batch")
    batch = len(samples)
    length = max(len(s.input_ids) for s in samples)
    input_ids = torch.full((batch, length), pad_token_id, dtype=torch.long)
    attention_mask = torch.zeros((batch, length), dtype=torch.long)
    for b, s in enumerate(samples):
        input_ids[b, length - len(s.input_ids) :] = torch.as_tensor(s.input_ids)
        attention_mask[b, length - len(s.input_ids) :] = 1

    current = [s.current for s in samples]
    current_pixels = torch.stack([_stack_views(c, "pixels") for c in current])
    current_points = torch.stack([_stack_views(c, "points") for c in current])
    current_mask = torch.stack([_stack_views(c, "point_mask") for c in current])

    m = max(len(s.history) for s in samples)
    with_features = [v.features is not None for s in samples for v in s.history]
    if any(with_features) and not all(with_features):
        raise ValueError("history: mix of cached features and pixels in one batch")
    use_features = bool(with_features) and all(with_features)
    template = next((v for s in samples for v in s.history), None)
    if template is None:  # no sample has history: M = 0
        hh, wh = current_points.shape[2:4]
        points = torch.zeros((batch, 0, hh, wh, 3))
        point_mask = torch.zeros((batch, 0, hh, wh), dtype=torch.bool)
        images = None
    else:
        points = torch.zeros((batch, m, *template.points.shape))
        point_mask = torch.zeros((batch, m, *template.point_mask.shape), dtype=torch.bool)
        image = template.features if use_features else template.pixels
        # On the features' device: cached history features stay on the GPU, not a round trip.
        images = torch.zeros((batch, m, *image.shape), dtype=image.dtype, device=image.device)
    offsets = torch.zeros((batch, m), dtype=torch.long)
    valid = torch.zeros((batch, m), dtype=torch.bool)
    for b, s in enumerate(samples):
        if len(s.history_offsets) != len(s.history):
            raise ValueError("history_offsets: one offset per history frame")
        for i, (view, offset) in enumerate(zip(s.history, s.history_offsets, strict=True)):
            points[b, i] = view.points
            point_mask[b, i] = view.point_mask
            images[b, i] = view.features if use_features else view.pixels
            offsets[b, i] = offset
            valid[b, i] = True

    actions = None
    if all(s.actions is not None for s in samples):
        actions = torch.stack([torch.as_tensor(s.actions, dtype=torch.float32) for s in samples])
    return FourDVLAInputs(
        state=_stack_states(samples),
        input_ids=input_ids,
        attention_mask=attention_mask,
        current_pixels=current_pixels,
        current_points=current_points,
        current_point_mask=current_mask,
        history_points=points,
        history_point_mask=point_mask,
        history_offsets=offsets,
        history_valid=valid,
        timestep=torch.tensor([s.timestep for s in samples], dtype=torch.long),
        history_pixels=None if use_features else images,
        history_features=images if use_features else None,
        actions=actions,
    )


def _stack_states(samples: list[Sample]) -> torch.Tensor | None:
    """(B, D) float32 states, or None when no sample has one; a mix is an error."""
    states = [s.state for s in samples if s.state is not None]
    if not states:
        return None
    if len(states) != len(samples):
        raise ValueError("state: some samples of the batch have a state and some do not")
    return torch.stack([torch.as_tensor(s, dtype=torch.float32) for s in states])


class FourDVLAProcessor:
    """Preprocessing, prompt building and action normalisation for one model configuration."""

    def __init__(
        self, config: FourDVLAConfig, tokenizer, normalizer: ActionNormalizer | None = None
    ):
        self.config = config
        self.tokenizer = tokenizer
        self.normalizer = normalizer
        self.image_token_id = tokenizer.convert_tokens_to_ids(IMAGE_CONTEXT)
        if self.image_token_id is None or self.image_token_id == tokenizer.unk_token_id:
            raise ValueError(f"tokenizer: has no {IMAGE_CONTEXT} token; not an InternVL tokenizer")
        self._image_start = tokenizer.convert_tokens_to_ids(IMAGE_START)
        self._image_end = tokenizer.convert_tokens_to_ids(IMAGE_END)
        self._user = self._encode(f"{IM_START}user\n")
        self._newline = self._encode("\n")
        self._mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        self._answer = self._encode(f"{IM_END}\n{IM_START}assistant\n")
        self._cached_instruction_ids = lru_cache(maxsize=256)(self._instruction)

    @property
    def pad_token_id(self) -> int:
        pad = self.tokenizer.pad_token_id
        return pad if pad is not None else self.tokenizer.eos_token_id

    def _encode(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    def instruction_tokens(self, instruction: str) -> list[int]:
        """The instruction's token ids, as plain text: a special token's spelling in it (say
        ``<IMG_CONTEXT>``) is split into ordinary tokens, so no instruction can add an image
        placeholder or end the user's turn."""
        return self.tokenizer(instruction, add_special_tokens=False, split_special_tokens=True)[
            "input_ids"
        ]

    def _instruction(self, instruction: str) -> tuple[int, ...]:
        return tuple(self.instruction_tokens(instruction) + self._answer)

    def _instruction_ids(self, instruction: str) -> tuple[int, ...]:
        # Only short instructions are cached (256 of at most CACHED_INSTRUCTION_CHARS characters
        # each), so the cache stays a few MB whatever the instructions.
        if len(instruction) > CACHED_INSTRUCTION_CHARS:
            return self._instruction(instruction)
        return self._cached_instruction_ids(instruction)

    def view(
        self, camera: dict, size: tuple[int, int], box: tuple[int, int, int, int] | None = None
    ) -> ViewInputs:
        """One validated contract camera -> model inputs at ``size`` (height, width).

        The image is first cropped to ``box`` (top, left, height, width in pixels; training's
        random crop) or, by default, to the centre box of ``config.crop_area``; K follows the crop
        and the resize, so the patch points stay in the robot base frame. ValueError if a point
        is not finite in float32, the dtype the spatial embedding computes in (the contract's
        ranges keep them finite; this is the check where the arithmetic happens)."""
        rgb, depth, K = self._resized(camera, size, box)
        points, mask = patch_points(
            torch.from_numpy(np.ascontiguousarray(depth)),
            torch.as_tensor(K),
            torch.as_tensor(camera["cam_to_base"]),
            self.config.patch_size,
            self.config.min_valid_fraction,
        )
        points = points.float()
        if not torch.isfinite(points).all():
            raise ValueError(
                "points: lifting the depth through K and cam_to_base overflows float32 (a depth, "
                "focal length or translation out of physical range)"
            )
        return ViewInputs(points=points, point_mask=mask, pixels=self._pixels(rgb))

    def history_view(
        self, camera: dict, box: tuple[int, int, int, int] | None = None
    ) -> ViewInputs:
        """One camera as a history frame: its view at ``history_size``; with
        ``history_from_current`` the pixels at ``current_size`` instead (the model encodes them
        there and averages the features to the history grid), the points still those of
        ``history_size``, so only the features differ from the paper's history frame."""
        view = self.view(camera, self.config.history_size, box)
        if self.config.history_from_current:
            view.pixels = self._pixels(self._resized(camera, self.config.current_size, box)[0])
        return view

    def frame_views(
        self, camera: dict, box: tuple[int, int, int, int] | None = None
    ) -> tuple[ViewInputs, ViewInputs]:
        """One camera now and as history: (``view`` at ``current_size``, ``history_view``); with
        ``history_from_current`` the history view shares the current view's pixels."""
        cfg = self.config
        current = self.view(camera, cfg.current_size, box)
        if not cfg.history_from_current:
            return current, self.history_view(camera, box)
        history = self.view(camera, cfg.history_size, box)
        return current, ViewInputs(history.points, history.point_mask, pixels=current.pixels)

    def _resized(self, camera: dict, size: tuple[int, int], box) -> tuple:
        """(rgb, depth, K) of ``camera`` cropped to ``box`` (default: the centre box of
        ``config.crop_area``) and resized to ``size``."""
        rgb, depth, K = camera["rgb"], camera["depth"], camera["K"]
        box = box or crop_box(*rgb.shape[:2], self.config.crop_area)
        if box != (0, 0, *rgb.shape[:2]):
            rgb, depth, K = crop_rgbd(rgb, depth, K, *box)
        return resize_rgbd(rgb, depth, K, size)

    def _pixels(self, rgb) -> torch.Tensor:
        """(H, W, 3) uint8 -> (3, H, W) float32, ImageNet-normalised."""
        pixels = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
        return (pixels - self._mean) / self._std

    def prompt_ids(self, instruction: str, num_history: int) -> torch.Tensor:
        """Token ids of the prompt for the configured current views and ``num_history`` frames."""
        extra = 1 if self.config.temporal == "concat" else 0
        current = self.config.tokens_per_image(self.config.current_size) + extra
        history = self.config.tokens_per_history_frame() + extra
        ids = list(self._user)
        for n in [current] * len(self.config.views) + [history] * num_history:
            ids += [self._image_start] + [self.image_token_id] * n + [self._image_end]
            ids += self._newline
        ids += self._instruction_ids(instruction)
        return torch.tensor(ids, dtype=torch.long)

    def collate(self, samples: list[Sample]) -> FourDVLAInputs:
        return collate(samples, self.pad_token_id)

    def save_pretrained(self, directory: str | Path) -> None:
        directory = Path(directory)
        self.tokenizer.save_pretrained(directory)
        if self.normalizer is not None:
            self.normalizer.save(directory / ACTION_STATS_FILE)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        config: FourDVLAConfig | None = None,
        *,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        token: str | bool | None = None,
    ) -> FourDVLAProcessor:
        """The processor of a checkpoint folder or Hub repository id (``hub.resolve_checkpoint``:
        ``revision``, ``cache_dir``, ``token``): its tokenizer and action statistics, for
        ``config`` (default: the checkpoint's config.json)."""
        from transformers import AutoTokenizer

        directory = resolve_checkpoint(
            directory, revision=revision, cache_dir=cache_dir, token=token
        )
        if config is None:
            config = FourDVLAConfig.load(directory / "config.json")
        tokenizer = AutoTokenizer.from_pretrained(directory)
        stats = directory / ACTION_STATS_FILE
        normalizer = ActionNormalizer.load(stats) if stats.exists() else None
        return cls(config, tokenizer, normalizer)
