"""Configuration sections ``[api]`` (where the REST API and the panel listen) and ``[auth]``
(bearer tokens, stored as SHA-256 hashes, mapped to the procedure's roles)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from needled.procedure.machine import Role
from needled.settings_base import Section


class ApiConfig(Section):
    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=8470, ge=0, le=65535)
    static_dir: Path = Path("static")
    # Ordinary requests handled at once; more wait at the door (needled/api/gate.py).
    # STOP and the event/camera streams never wait.
    max_concurrent_requests: int = Field(default=8, ge=1, le=256)
    # HTTP on a loop and thread of its own; each route's endpoint still runs on the control
    # loop (needled/api/loops.py). False serves it all on the control loop.
    own_loop: bool = True


class TokenConfig(Section):
    role: Role
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class AuthConfig(Section):
    tokens: tuple[TokenConfig, ...] = ()
    # The development tokens config.toml ships with are refused when the API listens beyond
    # loopback (needled/preflight.py); true allows them there, e.g. on an isolated lab net.
    allow_development_tokens: bool = False

    @field_validator("tokens")
    @classmethod
    def _unique_hashes(cls, tokens: tuple[TokenConfig, ...]) -> tuple[TokenConfig, ...]:
        seen = [t.sha256 for t in tokens]
        if len(seen) != len(set(seen)):
            raise ValueError("the same token hash is listed twice")
        return tokens
