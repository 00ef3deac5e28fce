"""OpenIGTLink message codec (protocol version 1 replies; versions 1 and 2 accepted).

Header, 58 bytes, big-endian: version u16, type char[12], device name char[20], timestamp u64
(seconds << 32 | fraction), body size u64, CRC-64 (ECMA-182) of the body u64. Bodies used by the
BRP robot convention: STRING, STATUS, TRANSFORM, and the empty GET_* queries. Transforms are
4 × 4 homogeneous matrices in millimetres; on the wire the 3 × 3 rotation is sent column by
column, then the translation, as float32.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass

import numpy as np
from fastcrc import crc64 as _fast_crc64

HEADER = struct.Struct(">H12s20sQQQ")
HEADER_SIZE = HEADER.size  # 58
EXT_HEADER = struct.Struct(">HHIi")  # version 2: ext header size, meta header size, meta size, id
MAX_BODY_BYTES = 1 << 20  # far above any message this robot handles; bigger is garbage

_POLY = 0x42F0E1EBA9EA3693
_MASK = (1 << 64) - 1


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) if crc & (1 << 63) else (crc << 1)
            crc &= _MASK
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc64_python(data: bytes) -> int:
    """CRC-64/ECMA-182 byte by byte from a table, in Python: the definition that
    :func:`crc64` is checked against, and the baseline of ``needled bench igtl`` (53 ms a
    300 kB body: a loop stall, which is why it is not what the server uses)."""
    crc = 0
    for b in data:
        crc = _TABLE[((crc >> 56) ^ b) & 0xFF] ^ ((crc << 8) & _MASK)
    return crc


def crc64(data: bytes) -> int:
    """CRC-64/ECMA-182 as OpenIGTLink uses it (init 0, not reflected, no final xor), in
    compiled code (fastcrc): a fraction of a millisecond for the largest body accepted."""
    return int(_fast_crc64.ecma_182(data))


class CodecError(ValueError):
    """A message that cannot be decoded; the connection answers or closes, never crashes."""


@dataclass(frozen=True)
class Header:
    version: int
    type: str
    device: str
    timestamp_s: float
    body_size: int
    crc: int


def _fixed(text: str, size: int) -> bytes:
    raw = text.encode("ascii")
    if len(raw) > size:
        raise CodecError(f"{text!r} is longer than {size} bytes")
    return raw.ljust(size, b"\0")


def _unfixed(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


def decode_header(raw: bytes, max_body_bytes: int = MAX_BODY_BYTES) -> Header:
    if len(raw) != HEADER_SIZE:
        raise CodecError(f"header needs {HEADER_SIZE} bytes, got {len(raw)}")
    version, mtype, device, stamp, size, crc = HEADER.unpack(raw)
    if version not in (1, 2, 3):
        raise CodecError(f"unsupported OpenIGTLink version {version}")
    name = _unfixed(mtype)
    if not name or not all(c.isalnum() or c == "_" for c in name):
        raise CodecError(f"bad message type {mtype!r}")
    if size > max_body_bytes:
        raise CodecError(f"body of {size} bytes exceeds {max_body_bytes}")
    seconds, fraction = stamp >> 32, stamp & 0xFFFFFFFF
    return Header(version, name, _unfixed(device), seconds + fraction / 2**32, size, crc)


def content_of(header: Header, body: bytes) -> bytes:
    """The message content: version 2+ bodies carry an extended header and metadata."""
    if header.version < 2:
        return body
    if len(body) < EXT_HEADER.size:
        raise CodecError("version 2 body shorter than its extended header")
    ext_size, _meta_header_size, meta_size, _msg_id = EXT_HEADER.unpack_from(body)
    end = len(body) - meta_size - _meta_header_size
    if ext_size < EXT_HEADER.size or end < ext_size:
        raise CodecError("inconsistent version 2 extended header")
    return body[ext_size:end]


def encode(mtype: str, device: str, content: bytes, timestamp_s: float | None = None) -> bytes:
    """A version 1 message."""
    stamp = time.time() if timestamp_s is None else timestamp_s
    seconds = int(stamp)
    fraction = int((stamp - seconds) * 2**32) & 0xFFFFFFFF
    head = HEADER.pack(
        1,
        _fixed(mtype, 12),
        _fixed(device, 20),
        (seconds << 32) | fraction,
        len(content),
        crc64(content),
    )
    return head + content


# --------------------------------------------------------------------------- bodies

STRING_HEAD = struct.Struct(">HH")
ENC_ASCII, ENC_UTF8 = 3, 106


def encode_string(text: str) -> bytes:
    raw = text.encode("utf-8")
    enc = ENC_ASCII if raw.isascii() else ENC_UTF8
    return STRING_HEAD.pack(enc, len(raw)) + raw


def decode_string(content: bytes) -> str:
    if len(content) < STRING_HEAD.size:
        raise CodecError("STRING body too short")
    enc, length = STRING_HEAD.unpack_from(content)
    raw = content[STRING_HEAD.size : STRING_HEAD.size + length]
    if len(raw) != length:
        raise CodecError("STRING length field exceeds the body")
    try:
        return raw.decode("utf-8" if enc == ENC_UTF8 else "ascii")
    except UnicodeDecodeError as exc:
        raise CodecError(f"STRING not decodable: {exc}") from None


TRANSFORM_BODY = struct.Struct(">12f")


def encode_transform(matrix_mm: np.ndarray) -> bytes:
    m = np.asarray(matrix_mm, dtype=float)
    if m.shape != (4, 4):
        raise CodecError("a TRANSFORM is a 4 x 4 matrix")
    values = [*m[:3, 0], *m[:3, 1], *m[:3, 2], *m[:3, 3]]
    return TRANSFORM_BODY.pack(*values)


def decode_transform(content: bytes) -> np.ndarray:
    if len(content) != TRANSFORM_BODY.size:
        raise CodecError(f"TRANSFORM body must be 48 bytes, got {len(content)}")
    v = TRANSFORM_BODY.unpack(content)
    if not all(math.isfinite(x) for x in v):
        raise CodecError("TRANSFORM contains NaN or infinity")
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    return m


STATUS_HEAD = struct.Struct(">Hq20s")
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_PANICK_MODE = 3  # the spec's spelling: "panic mode (emergency)"
STATUS_NOT_FOUND = 4
STATUS_ACCESS_DENIED = 5
STATUS_CHECKSUM_ERROR = 9
STATUS_CONFIG_ERROR = 10
STATUS_UNKNOWN_INSTRUCTION = 12
STATUS_NOT_READY = 13


def encode_status(code: int, error_name: str = "", message: str = "", subcode: int = 0) -> bytes:
    name = error_name.encode("ascii", errors="replace")[:20]
    return STATUS_HEAD.pack(code, subcode, name.ljust(20, b"\0")) + message.encode() + b"\0"


@dataclass(frozen=True)
class Status:
    code: int
    subcode: int
    error_name: str
    message: str


def decode_status(content: bytes) -> Status:
    if len(content) < STATUS_HEAD.size:
        raise CodecError("STATUS body too short")
    code, sub, name = STATUS_HEAD.unpack_from(content)
    msg = content[STATUS_HEAD.size :].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return Status(code, sub, _unfixed(name), msg)
