"""``fourdvla serve``: a checkpoint to robots over websocket (openpi protocol) and HTTP."""

from __future__ import annotations

import argparse

import torch

from fourdvla.calibration import load_calibration
from fourdvla.eval.runner import checkpoint_hash
from fourdvla.model import FourDVLA
from fourdvla.model.hub import resolve_checkpoint


def serve_command(args: argparse.Namespace) -> int:
    """Serve a checkpoint over websocket (openpi protocol) and HTTP."""
    from fourdvla.serve.adapters import make_adapter  # the serve extra: json-numpy
    from fourdvla.serve.config import ServeConfig, read_api_key  # the serve extra
    from fourdvla.serve.record import Recorder  # the serve extra: h5py
    from fourdvla.serve.server import serve  # the serve extra: fastapi, json-numpy

    config = ServeConfig(
        host=args.host,
        port=args.port,
        api_key=read_api_key(args.api_key_file),
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_message_bytes=args.max_message_mb << 20,
        max_image_side=args.max_image_side,
        max_instruction_tokens=args.max_instruction_tokens,
        max_queue=args.max_queue,
        max_connections=args.max_connections,
        max_http_sessions=args.max_http_sessions,
        request_timeout_s=args.request_timeout,
        ws_idle_s=args.ws_idle_timeout,
        shutdown_grace_s=args.shutdown_grace,
        transport_nice=args.transport_nice,
        allowed_origins=tuple(o.strip() for o in args.allowed_origins.split(",") if o.strip()),
        tls_certfile=args.tls_certfile,
        tls_keyfile=args.tls_keyfile,
    )
    dtype = getattr(torch, args.dtype) if args.dtype else None
    # The file is checked before the model loads (minutes for a large one), its camera names
    # against the model's views once it has.
    calibration = load_calibration(args.cameras) if args.cameras else None
    # A Hub id: its cached snapshot at --revision.
    folder = resolve_checkpoint(args.checkpoint, revision=args.revision)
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
        lambda: FourDVLA.from_pretrained(folder, dtype=dtype, device=args.device),
        config,
        lambda model: make_adapter(args.adapter, model, calibration),
        recorder,
        about,
    )
    return 0
