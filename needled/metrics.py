"""A minimal Prometheus text-format exporter.

Components register collector callables that return samples on demand, so nothing is copied on
the hot path and the numbers in ``/metrics`` are always those of ``/api/v1/status``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

_NAME_RE = re.compile(r"^[a-zA-Z_:][a-zA-Z0-9_:]*$")
MetricType = Literal["gauge", "counter"]


@dataclass(frozen=True)
class Sample:
    name: str
    value: float
    help: str
    type: MetricType = "gauge"
    labels: dict[str, str] = field(default_factory=dict)


Collector = Callable[[], Iterable[Sample]]


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _format_value(value: float) -> str:
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(float(value))


class MetricsRegistry:
    def __init__(self) -> None:
        self._collectors: list[Collector] = []

    def register(self, collector: Collector) -> None:
        self._collectors.append(collector)

    def render(self) -> str:
        by_name: dict[str, list[Sample]] = {}
        for collector in self._collectors:
            for sample in collector():
                if not _NAME_RE.match(sample.name):
                    raise ValueError(f"bad metric name {sample.name!r}")
                by_name.setdefault(sample.name, []).append(sample)
        lines: list[str] = []
        for name, samples in by_name.items():
            lines.append(f"# HELP {name} {samples[0].help}")
            lines.append(f"# TYPE {name} {samples[0].type}")
            for s in samples:
                label = ",".join(f'{k}="{_escape(v)}"' for k, v in sorted(s.labels.items()))
                lines.append(
                    f"{name}{{{label}}} {_format_value(s.value)}"
                    if label
                    else f"{name} {_format_value(s.value)}"
                )
        return "\n".join(lines) + "\n"
