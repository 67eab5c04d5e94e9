"""The wire format of openpi's websocket policy protocol: msgpack with numpy arrays.

`openpi_client.msgpack_numpy` writes an array as the map {b"__ndarray__": True, b"data": its
raw bytes, b"dtype": dtype.str, b"shape": shape} and a numpy scalar as {b"__npgeneric__":
True, b"data": item, b"dtype": dtype.str}. This module writes and reads the same maps, so
either end of a connection can be openpi's. Reading decodes plain msgpack values and those
two maps only (never pickle), and checks an array's byte count against its shape and dtype
before viewing the buffer, so a malformed frame is a `ProtocolError`, not a crash.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

# What an array on the wire may hold: booleans, numbers and fixed-width strings. Object and
# structured ("void") dtypes are refused both ways, as openpi's packer refuses them.
_WIRE_KINDS = frozenset("biufcSU")


class ProtocolError(ValueError):
    """A frame that is not a valid message of the protocol."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _WIRE_KINDS:
        raise TypeError(f"cannot send a numpy array of dtype {obj.dtype} (object/structured)")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),  # C order, whatever the array's layout
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _wire_dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise ProtocolError(f"an array's dtype must be a string, got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError) as err:
        raise ProtocolError(f"unknown array dtype {value!r}") from err
    if dtype.kind not in _WIRE_KINDS:
        raise ProtocolError(f"array dtype {value!r} is not allowed (object/structured)")
    return dtype


def _decode(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise ProtocolError(f"an array's shape must be a list of sizes, got {shape!r}")
        if not isinstance(data, bytes):
            raise ProtocolError("an array's data must be bytes")
        want = math.prod(shape) * dtype.itemsize
        if len(data) != want:
            raise ProtocolError(
                f"array of shape {tuple(shape)} and dtype {dtype.str} needs {want} bytes, "
                f"the frame holds {len(data)}"
            )
        # A read-only view of the received bytes: no copy of large frames.
        return np.ndarray(shape=tuple(shape), dtype=dtype, buffer=data)
    if b"__npgeneric__" in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as err:
            raise ProtocolError(f"bad numpy scalar of dtype {dtype.str}: {err}") from err
    return obj


def packb(obj: Any) -> bytes:
    """`obj` (dicts, lists, str, numbers, numpy arrays and scalars) as one msgpack message."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """One message read back; `ProtocolError` naming the problem for anything malformed."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except ProtocolError:
        raise
    except Exception as err:  # msgpack's errors have no common base below Exception
        why = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        raise ProtocolError(f"not a msgpack message ({why})") from err
