"""``needled bench journal``: both writers measured on the same workloads, and the figure
that says which one shared its commits."""

from __future__ import annotations

import json

import pytest

from needled.bench import journal


def test_the_journal_bench_runs_both_writers_and_counts_their_commits(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--stops", "5", "--writers", "6", "--duration-s", "0.6", "--rounds", "2"]
    assert journal.main([*argv, "--dir", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    stops = out["stop_latch_to_answer_ms"]
    assert stops["one_commit_each"]["n"] == stops["group_commit"]["n"] == 5
    assert all(0.0 < s["p50"] <= s["max"] for s in stops.values()), stops
    rounds = zip(out["crowd"]["one_commit_each"], out["crowd"]["group_commit"], strict=True)
    for before, now in rounds:
        assert before["commits_per_record"] == 1.0  # the baseline commits every record
        # Six writers at once: the group commit shares (one commit each would read 1.0).
        assert now["commits_per_record"] < 1.0, now
        assert before["append_ms"]["n"] > 0 and now["append_ms"]["n"] > 0
    assert list(tmp_path.iterdir()) == []  # the journals went with the bench
