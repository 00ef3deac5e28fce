#!/usr/bin/env python3
"""Generate the firmware header and the host table from firmware/protocol.toml.

Stdlib only, so CI and the firmware Makefile can run it without the venv.
Usage: gen_protocol.py [--check]  (--check: exit 1 if a committed file is stale).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]
TABLE = ROOT / "firmware" / "protocol.toml"
C_OUT = ROOT / "firmware" / "src" / "protocol_gen.h"
PY_OUT = ROOT / "needled" / "motion" / "protocol_table.py"

SIZES = {"u8": 1, "i8": 1, "u16": 2, "i16": 2, "u32": 4, "i32": 4}
CTYPES = {
    "u8": "uint8_t",
    "i8": "int8_t",
    "u16": "uint16_t",
    "i16": "int16_t",
    "u32": "uint32_t",
    "i32": "int32_t",
}
# The value tables the fingerprint covers, besides the messages and the [protocol] constants.
CANON_TABLES = ("errors", "faults", "stop_reasons", "reset_causes")
STRUCT = {"u8": "B", "i8": "b", "u16": "H", "i16": "h", "u32": "I", "i32": "i"}


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), the link's frame check."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def parse_type(t: str) -> tuple[str, int]:
    m = re.fullmatch(r"(u8|i8|u16|i16|u32|i32)(?:\[(\d+)\])?", t)
    if not m:
        raise SystemExit(f"bad field type {t!r}")
    return m.group(1), int(m.group(2) or 1)


def load() -> dict:
    spec = tomllib.loads(TABLE.read_text())
    ids = set()
    for msg in spec["message"]:
        if msg["id"] in ids:
            raise SystemExit(f"duplicate message id {msg['id']:#x}")
        ids.add(msg["id"])
        size = 0
        for _, t in msg["fields"]:
            base, n = parse_type(t)
            size += SIZES[base] * n
        msg["size"] = size
        if size + 5 > spec["protocol"]["max_frame_bytes"]:
            raise SystemExit(f"{msg['name']} exceeds max_frame_bytes")
    spec["table_crc"] = fingerprint(spec)
    return spec


def fingerprint(spec: dict) -> int:
    """The table's fingerprint: both sides report it, so an edited table without a rebuild
    of the other side fails the IDENTIFY handshake. It covers every message, every value
    table and every constant both sides act on; the firmware's own version is not one (a
    firmware fix on the same table stays compatible)."""
    canon = ";".join(
        f"{m['name']}={m['id']}:{m['dir']}:{int(m['sequenced'])}:"
        + ",".join(f"{n}/{t}" for n, t in m["fields"])
        for m in spec["message"]
    )
    for table in CANON_TABLES:
        canon += "|" + ",".join(f"{k}={v}" for k, v in spec[table].items())
    canon += "|" + ",".join(
        f"{k}={v}" for k, v in sorted(spec["protocol"].items()) if k != "firmware_version"
    )
    return crc16(canon.encode())


def gen_c(spec: dict) -> str:
    p = spec["protocol"]
    out = [
        "/* GENERATED from firmware/protocol.toml by firmware/tools/gen_protocol.py. */",
        "/* Do not edit: edit the table and regenerate (a test checks this file). */",
        "#ifndef NEEDLED_PROTOCOL_GEN_H",
        "#define NEEDLED_PROTOCOL_GEN_H",
        "#include <stdint.h>",
        "#ifdef __cplusplus",
        "#define PROTO_STATIC_ASSERT static_assert",
        "#else",
        "#define PROTO_STATIC_ASSERT _Static_assert",
        "#endif",
        "",
        f"#define PROTO_VERSION {p['version']}u",
        f"#define PROTO_TABLE_CRC 0x{spec['table_crc']:04X}u",
        f"#define PROTO_FIRMWARE_VERSION 0x{p['firmware_version']:04X}u",
        f"#define PROTO_CHANNELS {p['channels']}u",
        f"#define PROTO_MAX_FRAME_BYTES {p['max_frame_bytes']}u",
        f"#define PROTO_HOST_WATCHDOG_MS {p['host_watchdog_ms']}u",
        f"#define PROTO_REPORT_PERIOD_MS {p['report_period_ms']}u",
        f"#define PROTO_MAX_RATE_CHZ {p['max_rate_chz']}u",
        f"#define PROTO_DEFAULT_RATE_CHZ {p['default_rate_chz']}u",
        "",
    ]
    for m in spec["message"]:
        out.append(f"/* {m['doc']} */")
        out.append(f"#define MSG_{m['name']} 0x{m['id']:02X}u")
        out.append(f"#define MSG_{m['name']}_LEN {m['size']}u")
        out.append(f"#define MSG_{m['name']}_SEQUENCED {int(m['sequenced'])}")
        lname = m["name"].lower()
        if not m["fields"]:
            out.append("")
            continue
        out.append(f"struct __attribute__((packed)) msg_{lname}_t {{")
        for name, t in m["fields"]:
            base, n = parse_type(t)
            arr = f"[{n}]" if "[" in t else ""
            out.append(f"    {CTYPES[base]} {name}{arr};")
        out.append("};")
        out.append(
            f"PROTO_STATIC_ASSERT(sizeof(struct msg_{lname}_t) == MSG_{m['name']}_LEN, "
            f'"{m["name"]} size");'
        )
        out.append("")
    for table, prefix in (
        ("errors", "ERR"),
        ("faults", "FAULT"),
        ("stop_reasons", "STOP_REASON"),
        ("reset_causes", "RESET"),
    ):
        for k, v in spec[table].items():
            out.append(f"#define {prefix}_{k} 0x{v:02X}u")
        out.append("")
    out.append("#endif")
    return "\n".join(out) + "\n"


def gen_py(spec: dict) -> str:
    p = spec["protocol"]
    out = [
        '"""GENERATED from firmware/protocol.toml by firmware/tools/gen_protocol.py: do not edit.',
        "",
        "The host's copy of the message table; a test checks it against the table.",
        '"""',
        "",
        "from __future__ import annotations",
        "",
        f"PROTOCOL_VERSION = {p['version']}",
        f"TABLE_CRC = 0x{spec['table_crc']:04X}",
        f"FIRMWARE_VERSION = 0x{p['firmware_version']:04X}",
        f"CHANNELS = {p['channels']}",
        f"MAX_FRAME_BYTES = {p['max_frame_bytes']}",
        f"HOST_WATCHDOG_MS = {p['host_watchdog_ms']}",
        f"REPORT_PERIOD_MS = {p['report_period_ms']}",
        f"MAX_RATE_CHZ = {p['max_rate_chz']}",
        f"DEFAULT_RATE_CHZ = {p['default_rate_chz']}",
        "",
        "# name: (id, direction, sequenced, struct format, field names, field counts)",
        "MESSAGES: dict[str, tuple[int, str, bool, str, tuple[str, ...], tuple[int, ...]]] = {",
    ]
    for m in spec["message"]:
        fmt = "<"
        names = []
        counts = []
        for name, t in m["fields"]:
            base, n = parse_type(t)
            fmt += (str(n) if n > 1 else "") + STRUCT[base]
            names.append(name)
            counts.append(n)
        # One item per line with magic trailing commas: stable under `ruff format`.
        out.append(f'    "{m["name"]}": (')
        out.append(f"        0x{m['id']:02X},")
        out.append(f'        "{m["dir"]}",')
        out.append(f"        {m['sequenced']},")
        out.append(f'        "{fmt}",')
        if len(names) == 1:
            out.append(f'        ("{names[0]}",),')
            out.append(f"        ({counts[0]},),")
        else:
            out.append("        (" if names else "        (),")
        if len(names) > 1:
            out.extend(f'            "{n}",' for n in names)
            out.append("        ),")
        if len(counts) != 1:
            out.append("        (" if counts else "        (),")
        if len(counts) > 1:
            out.extend(f"            {c}," for c in counts)
            out.append("        ),")
        out.append("    ),")
    out.append("}")
    for table in ("errors", "faults", "stop_reasons", "reset_causes"):
        out.append("")
        out.append(f"{table.upper()}: dict[str, int] = {{")
        for k, v in spec[table].items():
            out.append(f'    "{k}": {v},')
        out.append("}")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    spec = load()
    stale = []
    for path, text in ((C_OUT, gen_c(spec)), (PY_OUT, gen_py(spec))):
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.write_text(text)
    if stale:
        print("stale generated files: " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
