"""Frame codec: COBS/CRC properties and a Hypothesis fuzz of the streaming decoder."""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from needled.motion import protocol as proto
from needled.motion.framing import (
    FrameDecoder,
    cobs_decode,
    cobs_encode,
    crc16,
    pack_frame,
    parse_frame,
)


def test_crc_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE catalogue value


def _crc16_bitwise(data: bytes, crc: int = 0xFFFF) -> int:
    """The firmware's algorithm (firmware/src), bit by bit: what crc_hqx must agree with."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        crc &= 0xFFFF
    return crc


@given(st.binary(max_size=300), st.integers(0, 0xFFFF))
def test_crc_matches_the_bitwise_algorithm(data: bytes, init: int) -> None:
    assert crc16(data, init) == _crc16_bitwise(data, init)


@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zeros(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(enc) == data


@given(
    st.integers(0, 255),
    st.integers(0, 0xFFFF),
    st.binary(max_size=40),
    st.lists(st.integers(1, 8), max_size=10),
)
def test_frames_survive_any_chunking(t: int, seq: int, body: bytes, cuts: list[int]) -> None:
    wire, crc = pack_frame(t, seq, body)
    dec = FrameDecoder()
    frames = []
    i = 0
    for n in [*cuts, len(wire)]:
        frames += dec.feed(wire[i : i + n])
        i += n
    assert [(f.type, f.seq, f.body, f.crc) for f in frames] == [(t, seq, body, crc)]
    assert dec.errors == 0


@given(st.binary(max_size=2000))
@settings(max_examples=300)
def test_decoder_never_raises_and_only_yields_checked_frames(noise: bytes) -> None:
    dec = FrameDecoder()
    for f in dec.feed(noise):
        raw = struct.pack("<BH", f.type, f.seq) + f.body
        assert crc16(raw) == f.crc


@given(st.binary(min_size=3, max_size=40), st.data())
def test_every_single_bit_error_is_caught(raw: bytes, data: st.DataObject) -> None:
    framed = raw + struct.pack("<H", crc16(raw))
    bit = data.draw(st.integers(0, len(framed) * 8 - 1))
    bad = bytearray(framed)
    bad[bit // 8] ^= 1 << (bit % 8)
    try:
        parse_frame(bytes(bad))
    except ValueError:
        return
    raise AssertionError("a single-bit error passed the CRC")


@given(
    st.lists(st.tuples(st.integers(0, 3), st.integers(-400, 400)), min_size=1, max_size=20),
    st.binary(max_size=50),
)
def test_garbage_between_frames_loses_nothing_intact(
    cmds: list[tuple[int, int]], junk: bytes
) -> None:
    wire = b""
    for i, (ch, pos) in enumerate(cmds):
        # The zero delimiter after the junk resynchronises the decoder.
        wire += junk + b"\x00" + proto.encode("SET_ZERO", i, channel=ch, position_steps=pos)[0]
    got = [proto.decode(f) for f in FrameDecoder().feed(wire)]
    mine = [m for m in got if m.name == "SET_ZERO"]
    assert [(m["channel"], m["position_steps"]) for m in mine][-len(cmds) :] == cmds
