"""FastAPI application factory. Routes are thin: they read the procedure's state or submit
requests to it, through the :class:`~needled.api.context.ApiContext` they are given."""

from __future__ import annotations

import logging
import math
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from needled import __version__
from needled.api.auth import TokenAuth
from needled.api.context import ApiContext
from needled.api.gate import RequestGate
from needled.api.routes import (
    camera,
    clinical,
    electrodes,
    events,
    identify,
    journal,
    procedure,
    sim,
    system,
)
from needled.motion.controller import MotionError
from needled.procedure.errors import RequestError
from needled.procedure.machine import WrongState

log = logging.getLogger("needled.api")


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as strings ("nan", "inf"), so it encodes as JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


# FastAPI's answer to a body it cannot decode as text (its own JSON errors are 422s).
_UNDECODABLE_BODY = "There was an error parsing the body"
_NOT_TEXT = "the body is not JSON: not UTF-8 text"
_HTTP_METHODS = {"get", "put", "post", "delete", "options", "head", "patch", "trace"}


def allowed_methods(app: FastAPI, path: str) -> list[str]:
    """Every method the API documents at ``path``, from its own OpenAPI document (what a
    client generates its calls from). Starlette's 405 names the methods of whatever
    answered, here the panel's static mount (GET, HEAD) for every API path, so a client
    reading ``Allow`` was told /targets takes GET and not POST."""
    table: list[tuple[re.Pattern[str], list[str]]] | None = getattr(app.state, "allow", None)
    if table is None:
        table = [
            (
                re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(p)) + "$"),
                sorted(m.upper() for m in ops if m in _HTTP_METHODS),
            )
            for p, ops in app.openapi().get("paths", {}).items()
        ]
        app.state.allow = table
    return next((methods for rx, methods in table if rx.match(path)), [])


def create_app(ctx: ApiContext) -> FastAPI:
    app = FastAPI(
        title="needled",
        version=__version__,
        summary="Control API of the MRI-compatible needle-positioning robot",
        docs_url="/docs",
        openapi_url="/openapi.json",
    )
    app.state.ctx = ctx
    app.state.streams = set()  # open event streams' subscriptions (routes/events.py)
    app.state.auth = TokenAuth(ctx.tokens)
    machine = ctx.service.machine
    for module in (system, procedure, clinical, electrodes, identify, journal, events, camera):
        app.include_router(module.router)
    if ctx.sim is not None:
        # Ground truth and fault injection exist only in simulation, never with hardware.
        app.include_router(sim.router)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Any:
        if exc.status_code == 400 and exc.detail == _UNDECODABLE_BODY:
            # A body that is not UTF-8 text is invalid JSON like any other: the documented
            # 422 and its shape, not an undocumented 400.
            return JSONResponse(
                {"detail": [{"type": "json_invalid", "loc": ["body"], "msg": _NOT_TEXT}]}, 422
            )
        if exc.status_code in (404, 405):
            # An API path asked with a method it does not take: the panel's static mount
            # answered (404 for GET /api/v1/targets, 405 naming its own GET, HEAD).
            allowed = allowed_methods(app, request.url.path)
            if allowed and request.method not in allowed:
                exc = StarletteHTTPException(405, headers={"Allow": ", ".join(allowed)})
        return await http_exception_handler(request, exc)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the bad input, and a NaN there cannot be encoded as
        # JSON: it would turn a 422 into a 500.
        return JSONResponse({"detail": _json_safe(jsonable_encoder(exc.errors()))}, 422)

    @app.exception_handler(WrongState)
    async def wrong_state(_: Request, exc: WrongState) -> JSONResponse:
        return JSONResponse({"detail": str(exc), "state": exc.state.value}, status_code=409)

    @app.exception_handler(RequestError)
    async def request_error(_: Request, exc: RequestError) -> JSONResponse:
        return JSONResponse({"detail": str(exc), "state": machine.state.value}, status_code=409)

    @app.exception_handler(MotionError)
    async def motion_error(_: Request, exc: MotionError) -> JSONResponse:
        return JSONResponse(
            {"detail": f"motion: {exc}", "state": machine.state.value}, status_code=409
        )

    # Outermost: logs, 500s and the concurrency gate (needled/api/gate.py).
    app.add_middleware(RequestGate, limit=ctx.max_concurrent_requests)

    static = ctx.static_dir
    if static.is_dir():
        # Mounted last so it never shadows an API route.
        app.mount("/", StaticFiles(directory=static, html=True), name="panel")
    else:
        log.warning("clinician panel not found", extra={"static_dir": str(static)})
    return app
