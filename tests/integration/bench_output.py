"""What a failed bench run says, for a test's assertion message."""

from __future__ import annotations

import json
from typing import Any

# Keys under which the benches list what went wrong, each entry with its cause.
_WRONG = ("failures", "faults", "stop_errors")


def what_went_wrong(out: Any) -> str:
    """Every entry of every list the bench's JSON keeps under a failure key, one per line,
    in full (a list as the message is cut to 240 characters by pytest's repr, which cut a
    freshness fault's words off and so kept the rerun policy from seeing them); the JSON
    itself where it lists none."""
    lines: list[str] = []

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                here = f"{where}.{key}" if where else str(key)
                if isinstance(value, list) and (key in _WRONG or key.endswith("_failures")):
                    lines.extend(f"{here}: {entry}" for entry in value)
                else:
                    walk(value, here)
        elif isinstance(node, list):
            for i, value in enumerate(node):
                walk(value, f"{where}[{i}]")

    walk(out, "")
    return "\n".join(lines) if lines else json.dumps(out)
