"""The wire format of the openpi policy server: msgpack with numpy arrays, never pickle.

An array travels as ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": list}`` and a
numpy scalar as ``{"__npgeneric__": True, "data": value, "dtype": str}``, as in
``openpi_client.msgpack_numpy``, so openpi clients and this project's client talk to the server
unchanged. Decoding here is strict, because the bytes come from the network: only numeric and
boolean dtypes (object, void and other kinds would read pointers or arbitrary records from the
buffer), data length equal to shape x itemsize, bounded sizes and nesting. Anything else is a
``WireError`` (a ValueError), never a crash. Needs only numpy and msgpack (no torch).

The objects one message can create are bounded too (a byte of msgpack can be an empty map, a
Python dict of 64 bytes): an observation is a handful of nested maps (the message, ``cameras``,
one map per camera, one per array) and short lists (array shapes), so a message may hold at most
``MAX_CONTAINERS`` maps and lists of ``MAX_ITEMS`` entries each, and strings of
``MAX_STR_BYTES``. Decoding stops at the first container over the budget.

``from_json`` decodes the HTTP bodies of ``POST /act`` (json-numpy's arrays,
``{"__numpy__": base64, "dtype": str, "shape": list}``) with the same checks.
"""

from __future__ import annotations

import base64
import binascii
import json
import math

import msgpack
import numpy as np

ALLOWED_KINDS = "biuf"  # bool, signed and unsigned integers, floats
MAX_DIMS = 8
# An observation of 8 cameras is about 60 maps and lists; the limits leave room for a state
# vector sent as a list and any extra keys, and bound a message to ~64K Python objects.
MAX_CONTAINERS = 256
MAX_ITEMS = 256
MAX_STR_BYTES = 64 << 10


class WireError(ValueError):
    """A message that cannot be decoded; the text says why."""


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise WireError(f"cannot send arrays of dtype {obj.dtype}")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise WireError(f"cannot send scalars of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"cannot send {type(obj).__name__}")


def pack(obj) -> bytes:
    """Encode dicts, lists, strings, numbers, bytes and numpy arrays / scalars."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _dtype(value) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    if not isinstance(value, str):
        raise WireError("array dtype must be a string")
    try:
        dtype = np.dtype(value)
    except Exception:  # noqa: BLE001 - numpy parses some strings as code: "," is a SyntaxError
        raise WireError(f"unknown dtype {value!r}") from None
    if dtype.kind not in ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"refused dtype {value!r}: only bool, integer and float arrays")
    return dtype


def _array(data: bytes, dtype: np.dtype, shape) -> np.ndarray:
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) > MAX_DIMS
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise WireError(f"bad array shape {shape!r}")
    if math.prod(shape) * dtype.itemsize != len(data):
        raise WireError(
            f"array data has {len(data)} bytes, shape {list(shape)} of {dtype} needs "
            f"{math.prod(shape) * dtype.itemsize}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode(obj: dict):
    keys = set(obj)
    if b"__ndarray__" in keys or "__ndarray__" in keys:
        get = {k.decode() if isinstance(k, bytes) else k: v for k, v in obj.items()}
        data = get.get("data")
        if not isinstance(data, bytes):
            raise WireError("array data must be bytes")
        return _array(data, _dtype(get.get("dtype")), get.get("shape"))
    if b"__npgeneric__" in keys or "__npgeneric__" in keys:
        get = {k.decode() if isinstance(k, bytes) else k: v for k, v in obj.items()}
        dtype, value = _dtype(get.get("dtype")), get.get("data")
        if not isinstance(value, (bool, int, float)):
            raise WireError("scalar data must be a number")
        try:
            return dtype.type(value)
        except (OverflowError, ValueError, TypeError) as exc:
            raise WireError(f"bad scalar: {exc}") from None
    return {
        k.decode("utf-8", errors="replace") if isinstance(k, bytes) else k: v
        for k, v in obj.items()
    }


class _Budget:
    """Counts the maps and lists decoded so far; WireError past ``MAX_CONTAINERS``."""

    def __init__(self):
        self.left = MAX_CONTAINERS

    def spend(self) -> None:
        self.left -= 1
        if self.left < 0:
            raise WireError(f"message has over {MAX_CONTAINERS} maps and lists")

    def map(self, obj: dict):
        self.spend()
        return _decode(obj)

    def list(self, obj: list):
        self.spend()
        return obj


def unpack(data: bytes, max_bytes: int = 64 << 20):
    """Decode one message; WireError on anything malformed, larger than ``max_bytes`` or over
    the container limits."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("expected a binary message")
    if len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes is over the limit of {max_bytes}")
    budget = _Budget()
    try:
        return msgpack.unpackb(
            bytes(data),
            object_hook=budget.map,
            list_hook=budget.list,
            raw=False,
            strict_map_key=False,
            max_map_len=MAX_ITEMS,
            max_array_len=MAX_ITEMS,
            max_str_len=MAX_STR_BYTES,
            max_bin_len=max_bytes,
            max_ext_len=0,  # no extension types: nothing in the protocol uses them
        )
    except WireError:
        raise
    except (
        msgpack.exceptions.ExtraData,
        msgpack.exceptions.FormatError,
        msgpack.exceptions.StackError,
        ValueError,
        TypeError,
        OverflowError,
        RecursionError,
        MemoryError,
    ) as exc:
        raise WireError(f"malformed message: {type(exc).__name__}: {exc}") from None


def _decode_json(obj: dict):
    if "__numpy__" not in obj:
        return obj
    try:
        data = base64.b64decode(obj["__numpy__"], validate=True)
    except (binascii.Error, TypeError, ValueError):
        raise WireError("array data must be a base64 string") from None
    array = _array(data, _dtype(obj.get("dtype")), obj.get("shape"))
    return array if array.ndim else array[()]  # json-numpy sends scalars with shape []


def from_json(body: bytes | str):
    """Decode a json-numpy body (as ``json_numpy.dumps`` writes it) with ``unpack``'s checks;
    WireError on anything malformed (json_numpy's own decoder accepts any dtype, and some
    malformed arrays make it raise SyntaxError or KeyError) or over the container limits."""
    raw = body.encode() if isinstance(body, str) else bytes(body)
    # The json module has no limits, so count before parsing: every object or array opens with a
    # bracket and every further item follows a comma (those inside strings count too, which only
    # errs on the safe side; json-numpy's base64 data has neither).
    containers = raw.count(b"{") + raw.count(b"[")
    if containers > MAX_CONTAINERS or raw.count(b",") > MAX_CONTAINERS * MAX_ITEMS:
        raise WireError(f"body has over {MAX_CONTAINERS} objects and arrays")
    try:
        return json.loads(body, object_hook=_decode_json)
    except WireError:
        raise
    except (ValueError, TypeError, RecursionError) as exc:
        raise WireError(f"malformed JSON body: {type(exc).__name__}: {exc}") from None
