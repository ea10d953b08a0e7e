"""``fourdvla serve``: a checkpoint to robots over websocket (openpi protocol) and HTTP."""

from __future__ import annotations

import argparse
import os

import torch

from fourdvla.model import FourDVLA


def serve_command(args: argparse.Namespace) -> int:
    """Serve a checkpoint over websocket (openpi protocol) and HTTP."""
    from fourdvla.serve.server import ServeConfig, serve  # the serve extra: fastapi, json-numpy

    config = ServeConfig(
        host=args.host,
        port=args.port,
        api_key=args.api_key or os.environ.get("FOURDVLA_API_KEY"),
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_message_bytes=args.max_message_mb << 20,
        max_image_side=args.max_image_side,
    )
    dtype = getattr(torch, args.dtype) if args.dtype else None
    serve(
        lambda: FourDVLA.from_pretrained(args.checkpoint, dtype=dtype, device=args.device), config
    )
    return 0
