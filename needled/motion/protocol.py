"""Typed messages of the MCU protocol, built from the generated table (protocol_table.py).

``encode(name, seq, **fields)`` gives wire bytes; ``decode(frame)`` gives a :class:`Message`
with named fields. Array fields (``position_steps``) decode to tuples. The table itself is
generated from firmware/protocol.toml, shared with the firmware.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

from needled.motion import protocol_table as table
from needled.motion.framing import Frame, pack_frame


@dataclass(frozen=True)
class MessageSpec:
    name: str
    id: int
    direction: str
    sequenced: bool
    codec: struct.Struct
    fields: tuple[str, ...]
    counts: tuple[int, ...]


SPECS: dict[str, MessageSpec] = {
    name: MessageSpec(name, mid, d, seqd, struct.Struct(fmt), names, counts)
    for name, (mid, d, seqd, fmt, names, counts) in table.MESSAGES.items()
}
BY_ID: dict[int, MessageSpec] = {s.id: s for s in SPECS.values()}
ERROR_NAMES: dict[int, str] = {v: k for k, v in table.ERRORS.items()}
STOP_REASON_NAMES: dict[int, str] = {v: k for k, v in table.STOP_REASONS.items()}


def fault_names(bits: int) -> tuple[str, ...]:
    """Names of the set FAULT bits, in table order."""
    return tuple(k for k, v in table.FAULTS.items() if bits & v)


@dataclass(frozen=True)
class Message:
    """A decoded message: its table name, sequence number and fields."""

    name: str
    seq: int
    fields: dict[str, Any] = field(default_factory=dict)
    crc: int = 0

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]


def body(name: str, **values: Any) -> bytes:
    """Pack a message body from named fields (arrays as sequences)."""
    spec = SPECS[name]
    flat: list[Any] = []
    missing = set(spec.fields) - set(values)
    extra = set(values) - set(spec.fields)
    if missing or extra:
        raise TypeError(f"{name}: missing {sorted(missing)}, unexpected {sorted(extra)}")
    for fname, count in zip(spec.fields, spec.counts, strict=True):
        v = values[fname]
        if count == 1:
            flat.append(v)
        else:
            if len(v) != count:
                raise ValueError(f"{name}.{fname} needs {count} values")
            flat.extend(v)
    return spec.codec.pack(*flat)


def encode(name: str, seq: int, **values: Any) -> tuple[bytes, int]:
    """Wire bytes and CRC of message ``name`` with sequence number ``seq``."""
    return pack_frame(SPECS[name].id, seq, body(name, **values))


def decode_foreign_identify(frame: Frame) -> Message | None:
    """An IDENTIFY_REPLY of another table (its body another length): its first two fields,
    protocol_version and table_crc, lead every version's reply, so the host can still say
    which firmware it met instead of waiting for a reply it cannot decode. None otherwise."""
    spec = SPECS["IDENTIFY_REPLY"]
    if frame.type != spec.id or len(frame.body) < 4 or len(frame.body) == spec.codec.size:
        return None
    version, table_crc = struct.unpack_from("<HH", frame.body)
    return Message(
        spec.name, frame.seq, {"protocol_version": version, "table_crc": table_crc}, frame.crc
    )


def decode(frame: Frame) -> Message:
    """Decode an intact frame; raises ValueError for an unknown type or wrong length."""
    spec = BY_ID.get(frame.type)
    if spec is None:
        raise ValueError(f"unknown message type 0x{frame.type:02x}")
    if len(frame.body) != spec.codec.size:
        raise ValueError(f"{spec.name}: body of {len(frame.body)} bytes, want {spec.codec.size}")
    flat = spec.codec.unpack(frame.body)
    values: dict[str, Any] = {}
    i = 0
    for fname, count in zip(spec.fields, spec.counts, strict=True):
        if count == 1:
            values[fname] = flat[i]
        else:
            values[fname] = tuple(flat[i : i + count])
        i += count
    return Message(spec.name, frame.seq, values, frame.crc)
