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
