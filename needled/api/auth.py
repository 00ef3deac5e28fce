"""Bearer tokens mapped to roles: planner < clinician < service.

Tokens are stored as SHA-256 hashes only; a presented token is hashed and compared in constant
time. 401 = no or unknown token, 403 = valid token whose role is too low. STOP needs no
token at all: whoever sees a problem must be able to halt the robot.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from needled.api.settings import TokenConfig
from needled.procedure.machine import Role

ROLE_RANK: dict[str, int] = {"planner": 1, "clinician": 2, "service": 3}

_bearer = HTTPBearer(auto_error=False, description="Bearer token mapped to a role")


@dataclass(frozen=True)
class Principal:
    role: str
    # A short, non-secret id of the token for the journal (a prefix of its hash).
    token_id: str

    def at_least(self, role: str) -> bool:
        return ROLE_RANK.get(self.role, 0) >= ROLE_RANK[role]


class TokenAuth:
    def __init__(self, tokens: Sequence[TokenConfig]) -> None:
        self._tokens = [(bytes.fromhex(t.sha256), t.role) for t in tokens]

    def authenticate(self, token: str | None) -> Principal:
        if not token:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "missing bearer token",
                headers={"WWW-Authenticate": "Bearer"},
            )
        digest = hashlib.sha256(token.encode()).digest()
        role: str | None = None
        for known, known_role in self._tokens:  # no early exit: constant time over the list
            if hmac.compare_digest(digest, known):
                role = known_role
        if role is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "unknown bearer token",
                headers={"WWW-Authenticate": "Bearer"},
            )
        return Principal(role=role, token_id=digest.hex()[:8])


def authenticate_request(request: Request, query_token: str | None) -> Principal:
    """Bearer header, else ``?token=`` (EventSource and <img> cannot send headers)."""
    header = request.headers.get("authorization", "")
    presented = header[7:] if header.lower().startswith("bearer ") else query_token
    auth: TokenAuth = request.app.state.auth
    return auth.authenticate(presented)


def require(role: Role) -> Callable[..., Awaitable[Principal]]:
    """FastAPI dependency: a principal with at least ``role``."""

    async def dependency(
        request: Request,
        creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
    ) -> Principal:
        auth: TokenAuth = request.app.state.auth
        principal = auth.authenticate(creds.credentials if creds else None)
        if not principal.at_least(role):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"this needs the {role} role; the token has {principal.role}",
            )
        return principal

    return dependency


# Route parameter types: ``principal: Clinician`` reads as what it guards.
Planner = Annotated[Principal, Depends(require("planner"))]
Clinician = Annotated[Principal, Depends(require("clinician"))]
Service = Annotated[Principal, Depends(require("service"))]
