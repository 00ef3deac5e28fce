"""What the API is given: the procedure service, the event bus, the journal and a read-only
view of the process (health, metrics, config), never the daemon itself."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from needled.api.settings import TokenConfig
from needled.events import EventBus
from needled.journal import Journal
from needled.procedure.service import ProcedureService
from needled.vision.component import VisionComponent


class SystemView(Protocol):
    """The process as /status, /metrics and /config show it."""

    @property
    def lifecycle(self) -> str: ...

    @property
    def uptime_s(self) -> float: ...

    @property
    def faults(self) -> Sequence[Any]: ...

    def component_health(self) -> dict[str, dict[str, Any]]: ...

    def readiness(self) -> dict[str, str]: ...

    def metrics_text(self) -> str: ...

    def loop_lag(self) -> dict[str, float]: ...

    def config_view(self) -> dict[str, Any]: ...


class SimControl(Protocol):
    """The simulator's control channel (truth, fault injection): simulation only."""

    async def request(self, op: str, **args: Any) -> dict[str, Any]: ...


@dataclass(frozen=True)
class ApiContext:
    service: ProcedureService
    bus: EventBus
    journal: Journal
    system: SystemView
    name: str
    tokens: tuple[TokenConfig, ...]
    static_dir: Path
    vision: VisionComponent | None = None
    sim: SimControl | None = None
    max_concurrent_requests: int = 8

    @property
    def mode(self) -> str:
        return "simulation" if self.sim is not None else "hardware"
