"""``fourdvla serve``: a checkpoint to robots over websocket (openpi protocol) and HTTP."""

from __future__ import annotations

import typing
from dataclasses import asdict, dataclass, field, fields, make_dataclass
from typing import Annotated, Literal

import docstring_parser
import torch
import tyro

from fourdvla.calibration import load_calibration
from fourdvla.eval.runner import checkpoint_hash
from fourdvla.model import FourDVLA
from fourdvla.model.hub import resolve_checkpoint


def _limits() -> type:
    """``ServeConfig``'s fields but the API key, each with its help from ServeConfig's own
    docstring and its default: the server's settings, declared once, as flags."""
    from fourdvla.serve.config import ServeConfig  # the serve extra's package, torch-free

    docs = {
        p.arg_name: " ".join(p.description.split())
        for p in docstring_parser.parse(ServeConfig.__doc__).params
    }
    types = typing.get_type_hints(ServeConfig)
    specs = [
        (
            f.name,
            Annotated[types[f.name], tyro.conf.arg(help=docs[f.name])],
            field(default=f.default),
        )
        for f in fields(ServeConfig)
        if f.name != "api_key"
    ]
    return make_dataclass("ServeLimits", specs, frozen=True)


ServeLimits = _limits()


@dataclass(frozen=True)
class ServeOptions:
    checkpoint: tyro.conf.Positional[str]
    """A from_pretrained folder or a Hub repository id."""
    revision: str = ""
    """The Hub repository's branch, tag or commit when the checkpoint is a repository id."""
    api_key_file: str = ""
    """File holding the API key, required to bind a non-loopback address (or set
    FOURDVLA_API_KEY; never on the command line, where ps shows it)."""
    device: str = ""
    """Where the model runs, e.g. cuda (default: where it loads)."""
    dtype: Literal["", "float32", "bfloat16"] = ""
    """The model's dtype (default: the checkpoint's, float32 for half precision on a CPU
    without bf16 units)."""
    cameras: str = ""
    """Calibration file (YAML or JSON: K, cam_to_base or cam_to_ee per camera), so requests
    may leave K and cam_to_base out (docs/serving.md)."""
    adapter: Literal["native", "openpi-libero", "openvla"] = "native"
    """The peer protocol: openpi's LIBERO harness on the websocket, or OpenVLA's deploy.py on
    POST /act (both need --cameras)."""
    record: str = ""
    """Episode store to record every session's episodes into."""
    record_max_mb: int = 10240
    """Stop recording past this size, MB."""
    limits: Annotated[ServeLimits, tyro.conf.arg(name="")] = field(default_factory=ServeLimits)


def serve_command(args: ServeOptions) -> int:
    """Serve a checkpoint over websocket (openpi protocol) and HTTP."""
    from fourdvla.serve.adapters import make_adapter  # the serve extra: json-numpy
    from fourdvla.serve.config import ServeConfig, read_api_key  # the serve extra
    from fourdvla.serve.record import Recorder  # the serve extra: h5py
    from fourdvla.serve.server import serve  # the serve extra: fastapi, json-numpy

    config = ServeConfig(**asdict(args.limits), api_key=read_api_key(args.api_key_file or None))
    dtype = getattr(torch, args.dtype) if args.dtype else None
    # The file is checked before the model loads (minutes for a large one), its camera names
    # against the model's views once it has.
    calibration = load_calibration(args.cameras) if args.cameras else None
    # A Hub id: its cached snapshot at --revision.
    folder = resolve_checkpoint(args.checkpoint, revision=args.revision or None)
    about = {"checkpoint": args.checkpoint}
    if args.revision:
        about["revision"] = args.revision
    if (folder / "model.safetensors").exists():  # named in the metadata (remote evaluation)
        about["checkpoint_sha256"] = checkpoint_hash(folder)
    recorder = None
    if args.record:
        recorder = Recorder(
            args.record, args.record_max_mb << 20, about={**about, "adapter": args.adapter}
        )
    serve(
        lambda: FourDVLA.from_pretrained(folder, dtype=dtype, device=args.device or None),
        config,
        lambda model: make_adapter(args.adapter, model, calibration),
        recorder,
        about,
    )
    return 0
