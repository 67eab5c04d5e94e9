"""TFRecord framing, read without TensorFlow.

Each record is: uint64 length, uint32 masked crc32c(length), data, uint32 masked
crc32c(data), little-endian. A short read or a checksum mismatch is a corrupt file.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numba
import numpy as np

from collage.errors import UserError

_MASK_DELTA = 0xA282EAD8


def _crc32c_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _crc32c_table()


@numba.njit(cache=True, nogil=True)
def _crc32c(data: np.ndarray, table: np.ndarray) -> int:  # pragma: no cover - jitted
    crc = np.uint32(0xFFFFFFFF)
    for b in data:
        crc = table[(crc ^ b) & np.uint32(0xFF)] ^ (crc >> np.uint32(8))
    return crc ^ np.uint32(0xFFFFFFFF)


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of `data`."""
    return int(_crc32c(np.frombuffer(data, dtype=np.uint8), _TABLE))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate right by 15 bits, add a constant."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class Record:
    offset: int  # file offset of the record's data (after the 12-byte header)
    data: bytes


def iter_records(path: str | Path, *, verify: bool = True) -> Iterator[Record]:
    """Yield every record of a TFRecord file; `UserError` on truncation or bad checksums."""
    path = Path(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        index = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise UserError(f"{path}: truncated TFRecord file (record {index} header cut off)")
            length, length_crc = struct.unpack("<QI", header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise UserError(f"{path}: corrupt TFRecord file (record {index} length checksum)")
            offset = f.tell()
            if length > size - offset - 4:
                # checked before reading: a length field of 2**60 (with a valid crc, or
                # unverified) must not become one huge allocation
                raise UserError(
                    f"{path}: truncated or corrupt TFRecord file (record {index} says "
                    f"{length} bytes, the file has {max(size - offset - 4, 0)} left)"
                )
            data = f.read(length)
            footer = f.read(4)
            if len(data) < length or len(footer) < 4:
                raise UserError(f"{path}: truncated TFRecord file (record {index} cut off)")
            if verify and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                raise UserError(f"{path}: corrupt TFRecord file (record {index} data checksum)")
            yield Record(offset, data)
            index += 1


def write_record(f: BinaryIO, data: bytes) -> None:
    """Append one framed record to the binary file object `f`."""
    header = struct.pack("<Q", len(data))
    f.write(header + struct.pack("<I", masked_crc32c(header)))
    f.write(data + struct.pack("<I", masked_crc32c(data)))
