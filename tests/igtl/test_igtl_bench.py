"""``needled bench igtl`` runs to the end and prints its figures as JSON (no timing is
asserted: figures are the bench's to report)."""

from __future__ import annotations

import json

import pytest

from needled.bench import igtl


def test_bench_igtl_prints_ours_beside_the_baseline(capsys: pytest.CaptureFixture[str]) -> None:
    assert igtl.main(["--json", "--repetitions", "3", "--baseline-repetitions", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    for row in out["crc64"].values():
        assert row["same_crc"] is True
        assert row["ours_ms"] > 0 and row["baseline_python_table_ms"] > 0
    assert out["crc64"]["1_mib"]["bytes"] == 1 << 20
    assert out["crc64_1mib_ms"] == out["crc64"]["1_mib"]["ours_ms"]
