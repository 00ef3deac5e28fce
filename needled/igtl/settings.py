"""Configuration section ``[igtl]``: where the OpenIGTLink server listens, who may connect
from beyond loopback and with which role, and the limits that keep a misbehaving peer from
costing the daemon its descriptors, its memory or its loop."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, field_validator

from needled.settings_base import Section

IgtlRole = Literal["planner", "observer"]


class IgtlPeer(Section):
    """Peers beyond loopback that may connect: an address or a network (CIDR), and the role
    they get (OpenIGTLink carries no credentials: the address is all there is)."""

    network: str = Field(min_length=1)
    role: IgtlRole = "observer"

    @field_validator("network")
    @classmethod
    def _network(cls, value: str) -> str:
        try:
            return str(ipaddress.ip_network(value, strict=False))
        except ValueError as exc:
            raise ValueError(f"not an address or network: {exc}") from None


class IgtlConfig(Section):
    enabled: bool = True
    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=18944, ge=0, le=65535)
    max_connections: int = Field(default=8, ge=1, le=256)
    message_timeout_s: float = Field(default=5.0, gt=0.0, le=60.0)
    # BRP's largest message is a version 2 TRANSFORM with metadata: a few hundred bytes.
    max_body_bytes: int = Field(default=4096, ge=256, le=65536)
    # CURRENT_POSITION pushes while the motors move (Hz); the MCU reports at 50 Hz.
    position_push_hz: float = Field(default=10.0, ge=1.0, le=50.0)
    # A client with this many bytes unread misses pushes until it reads again.
    max_push_backlog_bytes: int = Field(default=65536, ge=1024)
    loopback_role: IgtlRole = "planner"
    peers: tuple[IgtlPeer, ...] = ()
