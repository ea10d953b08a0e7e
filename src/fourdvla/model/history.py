"""History compressors: the video-style baselines of the appendix's frame sampling ablations.

Memory bank sampling (``fourdvla.sampling``) chooses whole history frames and gives each its
full set of spatial vision tokens. The three baselines the paper compares it with instead change
what a history frame becomes in the LLM's input:

- Grid Pooling (LLaMA-VID): 2 x 2 average-pooled content tokens plus 8 context tokens,
- a per-frame Q-Former: 10 learned queries cross-attending to the frame,
- Adaptive Pooling (LongVU): redundant frames dropped, redundant tokens of kept frames dropped.

All three act on a history frame's spatial vision tokens e^ST = P(E(I) + E_S(P_w)), that is
*after* the projector P: the 3D embedding is added to the vision features before the pixel
shuffle and the projector, so every pooled, attended or kept token still carries its 3D cue,
and the compressed tokens are already in the LLM's width. A frame's e^ST form an
(H / 28) x (W / 28) grid in row-major order (the pixel shuffle keeps the image layout), 8 x 8 at
224 x 224. The temporal code of a frame is attached after compression, as for MBS.

Two options cut what a history frame costs under MBS (and uniform) sampling
(``docs/ablations.md``), both with :func:`pool_grid`:

- ``history_from_current``: a frame's history features are its current-resolution vision-tower
  patch features averaged over f x f patches (f = 2 for 448 -> 224), instead of a second
  vision-tower pass at the history size. The pooling acts on the patch grid, before the 3D
  embedding, the pixel shuffle and the projector: the result has the shape of a history-size
  encode, so the 3D embedding is added per history patch with that patch's own point and the
  rest of the path is unchanged; it is the frozen tower's output, what the policy caches. (After
  the pixel shuffle a token's channels hold 2 x 2 neighbouring patches, and averaging tokens
  would mix patches two apart; after the projector the average is of a non-linear map.)
- ``history_pool``: a frame's e^ST token grid averaged over p x p blocks (16 tokens at p = 2),
  after the projector like Grid Pooling's content tokens, so each pooled token is the mean of
  tokens that each carry their own 3D embedding.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def pool_grid(x: torch.Tensor, grid: tuple[int, int], factor: int) -> torch.Tensor:
    """Mean over factor x factor blocks of a row-major grid of vectors.

    (N, h * w, D) with ``grid`` = (h, w) -> (N, (h / factor) * (w / factor), D), row-major; the
    factor must divide h and w.
    """
    n, t, d = x.shape
    h, w = grid
    if t != h * w or h % factor or w % factor:
        raise ValueError(f"x: {t} vectors a frame do not form a {h}x{w} grid that {factor} divides")
    if factor == 1:
        return x
    image = x.transpose(1, 2).reshape(n, d, h, w)
    # Contiguous: InternVL's pixel shuffle views its input.
    return F.avg_pool2d(image, factor).flatten(2).transpose(1, 2).contiguous()


class GridPooling(nn.Module):
    """LLaMA-VID's two kinds of token per frame, with learned queries in place of the text.

    Content tokens: the frame's token grid average-pooled to ``grid`` x ``grid`` (4 tokens at 2).
    Context tokens: LLaMA-VID attends with text queries derived from the instruction,
    E = softmax(Q X^T / sqrt(D)) X, then a linear layer. The paper "replaces language tokens
    with 8 learnable queries"; read here as: Q is ``queries`` learned vectors instead of the
    instruction's embeddings, and each query gives its own context token (no mean over queries),
    so a frame becomes grid^2 + queries tokens (4 + 8 = 12), the paper's budget of 12 per frame.
    The instruction itself stays in the prompt as for every sampler.
    """

    def __init__(self, dim: int, token_grid: tuple[int, int], grid: int, queries: int):
        super().__init__()
        self.token_grid = token_grid
        self.grid = grid
        self.queries = nn.Parameter(torch.randn(queries, dim) * 0.02)
        self.context = nn.Linear(dim, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(N, h * w, D) tokens of N frames -> (N, grid^2 + queries, D): content, then context."""
        n, t, d = tokens.shape
        h, w = self.token_grid
        if t != h * w:
            raise ValueError(f"tokens: {t} per frame do not form the {h}x{w} token grid")
        image = tokens.transpose(1, 2).reshape(n, d, h, w)
        content = F.adaptive_avg_pool2d(image, self.grid).flatten(2).transpose(1, 2)
        weights = torch.softmax(self.queries @ tokens.transpose(1, 2) / d**0.5, dim=-1)
        return torch.cat([content, self.context(weights @ tokens)], dim=1)


class QFormerLayer(nn.Module):
    """Pre-norm cross-attention of the queries to one frame's tokens, then an MLP, residual."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.query_norm = nn.LayerNorm(dim)
        self.token_norm = nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, queries: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        keys = self.token_norm(tokens)
        queries = queries + self.attention(self.query_norm(queries), keys, keys)[0]
        return queries + self.mlp(self.mlp_norm(queries))


class FrameQFormer(nn.Module):
    """Per-frame Q-Former: ``queries`` learned vectors attend to each frame separately, in
    ``layers`` cross-attention + MLP layers; each frame becomes ``queries`` tokens (10)."""

    def __init__(self, dim: int, heads: int, queries: int, layers: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(queries, dim) * 0.02)
        self.layers = nn.ModuleList(QFormerLayer(dim, heads) for _ in range(layers))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(N, T, D) tokens of N frames -> (N, queries, D)."""
        queries = self.queries.expand(tokens.shape[0], -1, -1)
        for layer in self.layers:
            queries = layer(queries, tokens)
        return queries


@torch.no_grad()
def adaptive_keep(
    tokens: torch.Tensor, frame_threshold: float, token_threshold: float, max_frames: int
) -> torch.Tensor:
    """LongVU's adaptive pooling over the history frames of one sample (its cross-modal query
    stage left out, as in the paper). Returns the (F, T) bool mask of the tokens kept.

    The frames (F, T, D), newest first (the order the window's offsets 1, 2, ... come in), are
    read going back in time. The first becomes the reference and keeps every token. A later
    frame whose mean token (its pooled feature) has cosine similarity above ``frame_threshold``
    to the reference's is dropped; otherwise it keeps the tokens whose cosine similarity to the
    reference's token at the same grid position is at most ``token_threshold`` (the others are
    dropped, LongVU's spatial compression) and becomes the reference. A frame left with no token
    counts as dropped. At most ``max_frames`` frames are kept: the newest distinct ones.
    """
    x = tokens.float()
    keep = torch.zeros(x.shape[:2], dtype=torch.bool, device=x.device)
    reference, kept = None, 0
    for f in range(x.shape[0]):
        if kept == max_frames:
            break
        if reference is None:
            keep[f] = True
        else:
            pooled = F.cosine_similarity(x[f].mean(0), x[reference].mean(0), dim=0)
            if pooled > frame_threshold:
                continue
            keep[f] = F.cosine_similarity(x[f], x[reference], dim=-1) <= token_threshold
            if not keep[f].any():
                continue
        reference, kept = f, kept + 1
    return keep


def prune_blocks(
    blocks: list[torch.Tensor], keep: torch.Tensor, leading: int
) -> list[torch.Tensor]:
    """Keep each frame block's tokens where ``keep`` (F, T) is True; the ``leading`` rows of a
    block (its concatenated temporal token) stay with a frame that keeps any token and go with a
    dropped one, so a dropped frame leaves an empty block."""
    pruned = []
    for block, mask in zip(blocks, keep, strict=True):
        if not mask.any():
            pruned.append(block[:0])
        else:
            pruned.append(torch.cat([block[:leading], block[leading:][mask]]))
    return pruned


def filled_slots(slots: torch.Tensor, lengths: list[int]) -> torch.Tensor:
    """Which image placeholders a variable-length visual stream fills.

    ``slots`` (B, L) marks the placeholders; each maximal run of them is one image block of the
    prompt, in stream order (row-major), and block r is filled from its first slot with
    ``lengths[r]`` tokens. Returns the (B, L) mask of filled slots; the rest are to be removed.
    """
    flat = slots.flatten()
    previous = torch.cat([flat.new_zeros(1), flat[:-1]])
    starts = flat & ~previous
    run = torch.cumsum(starts.long(), 0) - 1  # the run each slot belongs to
    if int(starts.sum()) != len(lengths):
        raise ValueError(f"input_ids: {int(starts.sum())} image blocks for {len(lengths)} images")
    index = torch.arange(flat.numel(), device=flat.device)
    first = torch.zeros(len(lengths), dtype=torch.long, device=flat.device)
    first[run[starts]] = index[starts]
    size = torch.bincount(run[flat], minlength=len(lengths))
    wanted = torch.as_tensor(lengths, device=flat.device)
    if (wanted > size).any():
        raise ValueError("input_ids: an image has more tokens than its block has placeholders")
    within = index - first[run.clamp(min=0)]
    return (flat & (within < wanted[run.clamp(min=0)])).view_as(slots)


def compact(
    embeds: torch.Tensor, attention: torch.Tensor, keep: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Remove the positions where ``keep`` (B, L) is False from each sequence and left-pad the
    batch again to its new longest sequence (zeros, attention 0), as the processor pads prompts.

    Position ids come from the attention mask (``FourDVLA.forward``), so the LLM sees each
    sequence exactly as if it had been built without the removed positions.
    """
    keep = keep & attention.bool()
    counts = keep.sum(dim=1)
    length = int(counts.max())
    out = embeds.new_zeros(embeds.shape[0], length, embeds.shape[-1])
    mask = attention.new_zeros(attention.shape[0], length)
    for b, count in enumerate(counts.tolist()):
        out[b, length - count :] = embeds[b, keep[b]]
        mask[b, length - count :] = 1
    return out, mask


def history_compressor(config, dim: int, heads: int) -> nn.Module | None:
    """The learned compressor of ``config.sampler`` for tokens of width ``dim`` (the LLM's),
    or None where history frames keep their tokens (mbs, uniform, single, adaptive)."""
    if config.sampler == "grid":
        step = config.patch_size * config.shuffle
        token_grid = (config.history_size[0] // step, config.history_size[1] // step)
        return GridPooling(dim, token_grid, config.grid_size, config.grid_queries)
    if config.sampler == "qformer":
        return FrameQFormer(dim, heads, config.qformer_queries, config.qformer_layers)
    return None
