"""The offline tokenizer for random-init models (``tiny`` and the architecture presets).

Real checkpoints bring their own tokenizer. A random-init model still needs text ids, and the hub
is not reachable, so this builds a small byte-level BPE with the ``tokenizers`` library from a
fixed corpus of manipulation instructions: deterministic, a few hundred tokens, any UTF-8 text
encodes (byte fallback through the byte-level alphabet). It carries InternVL's special tokens so
the prompt layout is the same as with a real checkpoint.
"""

from __future__ import annotations

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast

PAD = "<|endoftext|>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
IMAGE_START = "<img>"
IMAGE_END = "</img>"
IMAGE_CONTEXT = "<IMG_CONTEXT>"
SPECIAL_TOKENS = [PAD, IM_START, IM_END, IMAGE_START, IMAGE_END, IMAGE_CONTEXT]
VOCAB_SIZE = 640

_OBJECTS = [
    "black bowl",
    "plate",
    "ramekin",
    "cookie box",
    "wooden cabinet",
    "flat stove",
    "drawer",
    "top drawer",
    "middle drawer",
    "bottom drawer",
    "table center",
    "tray",
    "basket",
    "mug",
    "alphabet soup",
    "cream cheese",
    "salad dressing",
    "bbq sauce",
    "ketchup",
    "tomato sauce",
    "butter",
    "milk",
    "chocolate pudding",
    "orange juice",
    "wine bottle",
    "wine rack",
    "microwave",
    "frying pan",
    "moka pot",
    "book",
    "caddy",
    "yellow cube",
    "red cube",
    "green cube",
    "blue cube",
    "cube",
    "block",
    "towel",
    "cup",
    "spoon",
    "marker",
    "box",
    "lid",
    "door",
]
_VERBS = [
    "pick up the {o} and place it on the {p}",
    "put the {o} on the {p}",
    "put the {o} in the {p}",
    "open the {o}",
    "close the {o}",
    "push the {o} to the {p}",
    "stack the {o} on the {p}",
    "turn on the {o}",
    "move the {o} next to the {p}",
    "pick up the {o} next to the {p} and place it in the {p}",
]


def _corpus() -> list[str]:
    lines = []
    for i, verb in enumerate(_VERBS):
        for j, obj in enumerate(_OBJECTS):
            place = _OBJECTS[(i * 7 + j * 3 + 1) % len(_OBJECTS)]
            lines.append(verb.format(o=obj, p=place))
    return lines


def build_offline_tokenizer() -> PreTrainedTokenizerFast:
    """A deterministic byte-level BPE tokenizer with InternVL's special tokens, built offline."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=VOCAB_SIZE,
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(), trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD,
        eos_token=IM_END,
        additional_special_tokens=SPECIAL_TOKENS[1:],
    )
