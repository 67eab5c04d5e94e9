"""`tf.train.Example` decoded from protobuf wire format by hand (no TensorFlow, no protos).

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }      # entry: key = 1, value = 2
    Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2;
                       Int64List int64_list = 3; } }    # each: repeated value = 1

Values are not copied: each feature records byte spans into the record, so a reader can
keep only offsets (JPEG frames, action arrays) and read them back from the file later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BYTES, FLOAT, INT64 = "bytes", "float", "int64"
_KINDS = {1: BYTES, 2: FLOAT, 3: INT64}


class WireError(ValueError):
    """The bytes are not a valid `tf.train.Example`."""


def read_varint(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= len(buf):
            raise WireError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise WireError("varint too long")


def _fields(buf: bytes | memoryview, start: int, end: int) -> list[tuple[int, int, int, int]]:
    """(field number, wire type, value start, value end) for each field in buf[start:end]."""
    out = []
    pos = start
    while pos < end:
        tag, pos = read_varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            vstart = pos
            _, pos = read_varint(buf, pos)
        elif wire == 1:
            vstart, pos = pos, pos + 8
        elif wire == 2:
            length, vstart = read_varint(buf, pos)
            pos = vstart + length
        elif wire == 5:
            vstart, pos = pos, pos + 4
        else:
            raise WireError(f"unsupported wire type {wire}")
        if pos > end:
            raise WireError("field runs past the end of its message")
        out.append((field, wire, vstart, pos))
    return out


@dataclass(frozen=True)
class FeatureSpans:
    """One feature of an Example: its kind and the byte spans of its values.

    bytes: one span per value. float/int64: spans of packed payloads or single
    elements, decoded with `decode_numeric`.
    """

    kind: str
    spans: tuple[tuple[int, int], ...]
    wires: tuple[int, ...]

    def count(self) -> int:
        if self.kind == BYTES:
            return len(self.spans)
        if self.kind == FLOAT:
            return sum(
                (e - s) // 4 if w == 2 else 1
                for (s, e), w in zip(self.spans, self.wires, strict=True)
            )
        return -1  # varints: known only after decoding


# The wire types a value may have: packed (2) or one element (floats fixed32, ints varint).
_ITEM_WIRES = {BYTES: (2,), FLOAT: (2, 5), INT64: (0, 2)}


def _check_items(name: str, kind: str, items: list[tuple[int, int, int]]) -> None:
    """Refuse values that decoding would misread or fail on: a wire type the kind never
    has, packed floats whose byte count is not a multiple of 4."""
    for s, e, w in items:
        if w not in _ITEM_WIRES[kind]:
            raise WireError(f"feature {name!r}: a {kind} value of wire type {w}")
        if kind == FLOAT and w == 2 and (e - s) % 4:
            raise WireError(f"feature {name!r}: packed floats of {e - s} bytes, not 4 each")


def parse_example(buf: bytes | memoryview) -> dict[str, FeatureSpans]:
    """Feature name -> spans, for a serialized `tf.train.Example`."""
    features: dict[str, FeatureSpans] = {}
    end = len(buf)
    for field, wire, s, e in _fields(buf, 0, end):
        if field != 1 or wire != 2:
            continue
        for f2, w2, s2, e2 in _fields(buf, s, e):  # Features: map entries
            if f2 != 1 or w2 != 2:
                continue
            name = None
            value: tuple[int, int] | None = None
            for f3, w3, s3, e3 in _fields(buf, s2, e2):
                if f3 == 1 and w3 == 2:
                    name = bytes(buf[s3:e3]).decode("utf-8")
                elif f3 == 2 and w3 == 2:
                    value = (s3, e3)
            if name is None:
                raise WireError("feature map entry without a name")
            if value is None:  # an empty Feature: no kind set
                features[name] = FeatureSpans(BYTES, (), ())
                continue
            kind_fields = _fields(buf, *value)
            if not kind_fields:
                features[name] = FeatureSpans(BYTES, (), ())
                continue
            f4, w4, s4, e4 = kind_fields[0]
            kind = _KINDS.get(f4)
            if kind is None or w4 != 2:
                raise WireError(f"feature {name!r}: unknown kind field {f4}")
            items = [(s5, e5, w5) for f5, w5, s5, e5 in _fields(buf, s4, e4) if f5 == 1]
            _check_items(name, kind, items)
            features[name] = FeatureSpans(
                kind, tuple((s5, e5) for s5, e5, _ in items), tuple(w5 for _, _, w5 in items)
            )
    return features


def decode_numeric(kind: str, chunks: list[bytes], wires: tuple[int, ...]) -> np.ndarray:
    """Decode the value bytes of a float or int64 feature (`chunks` match its spans)."""
    if kind == FLOAT:
        return np.frombuffer(b"".join(chunks), dtype="<f4").astype(np.float32)
    if kind == INT64:
        values: list[int] = []
        for chunk in chunks:
            pos = 0
            while pos < len(chunk):
                v, pos = read_varint(chunk, pos)
                values.append(v - (1 << 64) if v >= 1 << 63 else v)  # two's complement
        return np.array(values, dtype=np.int64)
    raise ValueError(f"not a numeric kind: {kind}")


# Encoding, the mirror image; writes RLDS shards (tests, small exports).


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _ld(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def encode_example(features: dict[str, list[bytes] | np.ndarray]) -> bytes:
    """Serialize a `tf.train.Example`: bytes lists, float32 arrays or integer arrays."""
    entries = []
    for name, value in features.items():
        if isinstance(value, list):
            kind = _ld(1, b"".join(_ld(1, v) for v in value))
        else:
            arr = np.asarray(value).reshape(-1)
            if arr.dtype.kind == "f":
                kind = _ld(2, _ld(1, arr.astype("<f4").tobytes()))
            else:
                kind = _ld(3, _ld(1, b"".join(_varint(int(v)) for v in arr)))
        entries.append(_ld(1, _ld(1, name.encode()) + _ld(2, kind)))
    return _ld(1, b"".join(entries))
