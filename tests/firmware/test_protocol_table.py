"""One message table: the committed C header and Python table match protocol.toml."""

from __future__ import annotations

import pathlib
import re
import subprocess
import sys

from needled.motion import protocol_table as T
from needled.motion.link import McuLink  # noqa: F401  (the host side imports cleanly)

ROOT = pathlib.Path(__file__).resolve().parents[2]
HEADER = ROOT / "firmware" / "src" / "protocol_gen.h"


def test_generated_files_are_current() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "firmware" / "tools" / "gen_protocol.py"), "--check"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode == 0, r.stderr


def test_header_and_host_table_agree() -> None:
    defines = dict(re.findall(r"#define (\w+) (0x[0-9A-Fa-f]+|\d+)u?\b", HEADER.read_text()))
    value = {k: int(v, 0) for k, v in defines.items()}
    assert value["PROTO_VERSION"] == T.PROTOCOL_VERSION
    assert value["PROTO_TABLE_CRC"] == T.TABLE_CRC
    assert value["PROTO_HOST_WATCHDOG_MS"] == T.HOST_WATCHDOG_MS == 500
    assert value["PROTO_REPORT_PERIOD_MS"] == T.REPORT_PERIOD_MS <= 20  # >= 50 Hz
    import struct

    for name, (mid, _d, seqd, fmt, _f, _c) in T.MESSAGES.items():
        assert value[f"MSG_{name}"] == mid, name
        assert value[f"MSG_{name}_LEN"] == struct.calcsize(fmt), name
        assert value[f"MSG_{name}_SEQUENCED"] == int(seqd), name
    for k, v in T.ERRORS.items():
        assert value[f"ERR_{k}"] == v
    for k, v in T.FAULTS.items():
        assert value[f"FAULT_{k}"] == v


def _generator():  # type: ignore[no-untyped-def]
    import importlib.util

    path = ROOT / "firmware" / "tools" / "gen_protocol.py"
    spec = importlib.util.spec_from_file_location("gen_protocol", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_fingerprint_covers_every_table_and_constant_both_sides_use() -> None:
    import copy

    gen = _generator()
    table = gen.load()
    assert gen.fingerprint(table) == T.TABLE_CRC
    changed = []
    for section in ("errors", "faults", "stop_reasons", "reset_causes", "protocol"):
        for key in table[section]:
            edited = copy.deepcopy(table)
            edited[section][key] += 1
            if gen.fingerprint(edited) == T.TABLE_CRC:
                changed.append(f"{section}.{key}")
    # Only the firmware's own version may change without the host noticing.
    assert changed == ["protocol.firmware_version"]
    edited = copy.deepcopy(table)
    edited["message"][0]["fields"] = [["host_protocol_version", "u8"]]
    assert gen.fingerprint(edited) != T.TABLE_CRC
