"""A bench's "ours" row learns its robot as a service engineer would: a failed learning is
recorded with its cause and tried once more, and a robot never learned is reported, not
benched with a model it does not have."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from needled.bench import asbuilt


@pytest.mark.asyncio
@pytest.mark.parametrize(("fails", "learned"), [(0, True), (1, True), (2, False)])
async def test_learning_is_tried_once_more_and_every_failure_recorded(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, fails: int, learned: bool
) -> None:
    calls: list[int] = []

    async def learn(seed: int, folder: Path) -> Any:
        calls.append(seed)
        if len(calls) <= fails:
            raise RuntimeError(f"identification ended in FAULT: loop lag (call {len(calls)})")
        return object()

    monkeypatch.setattr(asbuilt, "learn", learn)
    failures: list[str] = []
    assert await asbuilt.learn_as_a_user(7, tmp_path, failures) is learned
    assert calls == [7] * min(fails + 1, 2)
    assert failures == [
        f"seed 7, attempt {k}: RuntimeError('identification ended in FAULT: loop lag (call {k})')"
        for k in range(1, fails + 1)
    ]
