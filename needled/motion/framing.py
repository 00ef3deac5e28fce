"""Wire framing of the MCU link: COBS, zero-delimited, CRC-16/CCITT-FALSE.

A decoded frame is ``type (u8) | seq (u16 LE) | body | crc16 (u16 LE)``; the CRC covers
everything before it. On the wire each frame is COBS-encoded and ends with one 0x00, so a
receiver resynchronises at the next zero after any corruption. See firmware/PROTOCOL.md.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from needled.motion.protocol_table import MAX_FRAME_BYTES

_HEADER = struct.Struct("<BH")


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xor-out): the
    standard library's CRC-CCITT, in C (the bitwise Python loop was ~200x slower)."""
    return binascii.crc_hqx(data, crc)


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing: output has no zero byte, len(data)/254 + 1 longer."""
    out = bytearray([0])
    code_at = 0
    code = 1
    for b in data:
        if b == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at = len(out)
                out.append(0)
                code = 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises ValueError on a malformed block."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        i += 1
        if code == 0:
            raise ValueError("zero byte inside a COBS block")
        end = i + code - 1
        if end > n:
            raise ValueError("COBS block runs past the frame")
        chunk = data[i:end]
        if 0 in chunk:
            raise ValueError("zero byte inside a COBS block")
        out += chunk
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    """One decoded, CRC-checked frame."""

    type: int
    seq: int
    body: bytes
    crc: int


def pack_frame(msg_type: int, seq: int, body: bytes) -> tuple[bytes, int]:
    """Wire bytes (COBS + delimiter) of one frame, and the frame's CRC."""
    raw = _HEADER.pack(msg_type, seq & 0xFFFF) + body
    if len(raw) + 2 > MAX_FRAME_BYTES:
        raise ValueError(f"frame of {len(raw) + 2} bytes exceeds {MAX_FRAME_BYTES}")
    crc = crc16(raw)
    return cobs_encode(raw + struct.pack("<H", crc)) + b"\x00", crc


def parse_frame(raw: bytes) -> Frame:
    """Check and split one COBS-decoded frame; raises ValueError if it is not intact."""
    if len(raw) < 5:
        raise ValueError("frame shorter than header + CRC")
    (crc,) = struct.unpack_from("<H", raw, len(raw) - 2)
    if crc16(raw[:-2]) != crc:
        raise ValueError("CRC mismatch")
    msg_type, seq = _HEADER.unpack_from(raw)
    return Frame(msg_type, seq, bytes(raw[3:-2]), crc)


class FrameDecoder:
    """Streaming decoder: feed bytes, get intact frames; errors are counted, never raised.

    A receiver must not act on anything it cannot verify, so a damaged frame is simply
    dropped (the sender's retransmit recovers it) and shows up in ``errors``.
    """

    def __init__(self, max_frame_bytes: int = MAX_FRAME_BYTES) -> None:
        self._buf = bytearray()
        self._max_frame = max_frame_bytes
        self._max_encoded = max_frame_bytes + 2
        self._overflow = False
        self.errors = 0
        self.frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        for b in data:
            if b != 0:
                if len(self._buf) < self._max_encoded:
                    self._buf.append(b)
                else:
                    self._overflow = True
                continue
            if self._overflow:
                self.errors += 1
            elif self._buf:
                try:
                    raw = cobs_decode(bytes(self._buf))
                    # The buffer holds one byte more than the longest frame's encoding: a
                    # longer frame that fits it is as malformed as one that does not.
                    if len(raw) > self._max_frame:
                        raise ValueError(f"frame of {len(raw)} bytes")
                    frames.append(parse_frame(raw))
                    self.frames += 1
                except ValueError:
                    self.errors += 1
            self._buf.clear()
            self._overflow = False
        return frames
