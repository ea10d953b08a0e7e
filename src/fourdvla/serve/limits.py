"""What one request may cost: body bytes read, decode work, image sides, instruction tokens.

Everything here runs before a request is queued, and the decoding off the event loop (a small
thread pool), so a costly message delays neither ``/healthz`` nor other robots' replies.
"""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from fourdvla.observation import check_instruction_text, validate_observation
from fourdvla.serve.config import ServeConfig

# A token is rarely over 16 characters, so an instruction this many times longer than the token
# cap is refused before tokenising it at all.
CHARS_PER_TOKEN_BOUND = 32


class BodyTooLarge(ValueError):
    """An HTTP body over ``max_message_bytes`` (answered 413)."""


async def read_body(request, limit: int, timeout_s: float) -> bytes:
    """The body of ``request`` (a Starlette Request), refused as soon as it passes ``limit``
    bytes, declared (Content-Length) or streamed (chunked); TimeoutError past ``timeout_s``."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise BodyTooLarge(f"body of {declared} bytes is over the limit of {limit}")
    chunks, size = [], 0
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise BodyTooLarge(f"body is over the limit of {limit} bytes")
                chunks.append(chunk)
    except TimeoutError:
        raise TimeoutError(f"body not received within the server's {timeout_s:g} s") from None
    return b"".join(chunks)


def check_sizes(observation, limit: int) -> None:
    """Refuse images larger than ``limit`` pixels on a side before any work is done."""
    cameras = observation.get("cameras") if isinstance(observation, dict) else None
    if not isinstance(cameras, dict):
        return  # the contract check names the problem
    for name, camera in cameras.items():
        if not isinstance(camera, dict):
            continue
        for key in ("rgb", "depth"):
            value = camera.get(key)
            if isinstance(value, np.ndarray) and value.ndim >= 2 and max(value.shape[:2]) > limit:
                raise ValueError(
                    f"cameras[{name!r}][{key!r}]: {value.shape[0]}x{value.shape[1]} is over the "
                    f"server's limit of {limit} pixels a side"
                )


def check_instruction(observation, processor, max_tokens: int) -> None:
    """Refuse an instruction of more than ``max_tokens`` tokens (as the model's processor
    tokenises it); other problems with it are the contract check's."""
    instruction = observation.get("instruction") if isinstance(observation, dict) else None
    if not isinstance(instruction, str):
        return
    check_instruction_text(instruction)  # the tokenizer fails on text UTF-8 cannot encode
    if len(instruction) > max_tokens * CHARS_PER_TOKEN_BOUND:
        raise ValueError(
            f"instruction: {len(instruction)} characters is over the server's limit of "
            f"{max_tokens} tokens"
        )
    tokens = len(processor.instruction_tokens(instruction))
    if tokens > max_tokens:
        raise ValueError(f"instruction: {tokens} tokens is over the server's limit of {max_tokens}")


def _kind(value) -> str:
    return "nil" if value is None else type(value).__name__


def _is_reset_only(observation) -> bool:
    return (
        isinstance(observation, dict)
        and bool(observation.get("reset"))
        and ("cameras" not in observation)
    )


class Admission:
    """Decodes a message and checks its costs and the contract on a small thread pool, off the
    event loop, so that junk never takes a batch's place or the model thread's time."""

    def __init__(self, processor, config: ServeConfig, views, workers: int = 2):
        self.processor, self.config, self.views = processor, config, tuple(views)
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="fourdvla-decode")

    def _check(self, decode, data, convert):
        message = decode(data)
        if not isinstance(message, dict):  # msgpack nil, a number, a list: no request at all
            raise ValueError(f"message: must be a map of the request's keys, got {_kind(message)}")
        observation = convert(message) if convert is not None else message
        if _is_reset_only(observation):
            return message, observation
        check_sizes(observation, self.config.max_image_side)
        check_instruction(observation, self.processor, self.config.max_instruction_tokens)
        validate_observation(observation, self.views)  # again in prepare: this copy is dropped
        return message, observation

    async def __call__(self, decode, data, convert=None):
        """``(message, observation)``: ``message = decode(data)``, ``observation =
        convert(message)`` (or the message itself), after the checks; raises what they raise
        (ValueError for a bad message)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.pool, self._check, decode, data, convert)
