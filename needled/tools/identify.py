"""``needled identify``: identify the robot through the running daemon (service role).

Starts the sweep (POST /api/v1/identification), follows its progress and prints the result
as JSON: the identified marker places and step pitch with their standard errors, the fit's
residuals, what it left unobservable, and where the file went (the next start loads it).
The token is the service role's: ``--token`` or the environment's NEEDLED_TOKEN.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import httpx

from needled import config


def _url(cfg: config.Config, given: str | None) -> str:
    return given or f"http://{cfg.api.host}:{cfg.api.port}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="needled identify", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--url", default=None, help="the daemon (default: the config's API)")
    ap.add_argument("--token", default=os.environ.get("NEEDLED_TOKEN"), help="service token")
    ap.add_argument("--timeout-s", type=float, default=900.0)
    args = ap.parse_args(argv)
    if not args.token:
        print(
            "needled identify: a service token is needed (--token or NEEDLED_TOKEN)",
            file=sys.stderr,
        )
        return 2
    try:
        cfg, _ = config.load(args.config)
    except config.ConfigError as exc:
        print(f"needled identify: {exc}", file=sys.stderr)
        return 2
    headers = {"Authorization": f"Bearer {args.token}"}
    with httpx.Client(base_url=_url(cfg, args.url), headers=headers, timeout=10.0) as http:
        try:
            r = http.post("/api/v1/identification")
        except httpx.HTTPError as exc:
            print(f"needled identify: the daemon is not reachable: {exc}", file=sys.stderr)
            return 1
        if r.status_code != 202:
            print(
                f"needled identify: refused ({r.status_code}): {r.json().get('detail')}",
                file=sys.stderr,
            )
            return 1
        status = _follow(http, args.timeout_s)
    print(json.dumps(status, indent=2))
    return 0 if status.get("error") is None and status.get("last") else 1


def _follow(http: httpx.Client, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    shown = None
    while time.monotonic() < deadline:
        status: dict[str, Any] = http.get("/api/v1/identification").json()
        if status.get("progress") != shown and status.get("progress"):
            shown = status["progress"]
            print(f"stop {shown[0] + 1} of {shown[1]}", file=sys.stderr)
        if not status.get("running"):
            return status
        time.sleep(1.0)
    return {"error": f"no result within {timeout_s:.0f} s"}


if __name__ == "__main__":
    sys.exit(main())
