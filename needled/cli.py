"""Command line: ``needled run | sim | check-config | bench NAME | workspace | record``.

Sub-tools that belong to a component (benchmarks, the workspace report, recording) live in that
component's module as ``main(argv) -> int`` and are imported only when asked for, so
``needled run`` does not pay for them and a broken tool cannot break the daemon.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from needled import __version__, config, logs

EXIT_CONFIG = 2

# Delegated sub-commands: name -> module whose ``main(argv)`` runs it.
DELEGATED = {
    "workspace": "needled.kinematics.workspace",
    "record": "needled.tools.record",
    "calibrate-camera": "needled.tools.calibrate_camera",
    "identify": "needled.tools.identify",
}


def _load_config(path: str | None) -> tuple[config.Config, Path] | None:
    try:
        return config.load(path)
    except config.ConfigError as exc:
        print(f"needled: {exc}", file=sys.stderr)
        return None


def _refused(cfg: config.Config, path: Path) -> bool:
    """Print what ``run`` would refuse in this config (needled/preflight.py); True if any."""
    from needled import preflight

    problems = preflight.check(cfg, path)
    if problems:
        print(f"needled: {path}: {len(problems)} problem(s)", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
    return bool(problems)


def cmd_check_config(args: argparse.Namespace) -> int:
    loaded = _load_config(args.path or args.config)
    if loaded is None:
        return EXIT_CONFIG
    cfg, path = loaded
    if _refused(cfg, path):
        return EXIT_CONFIG
    print(config.summary(cfg, path))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from needled.daemon import Daemon

    loaded = _load_config(args.config)
    if loaded is None:
        return EXIT_CONFIG
    cfg, path = loaded
    if _refused(cfg, path):
        return EXIT_CONFIG
    logs.setup(cfg.daemon.log_level)
    daemon = Daemon(cfg, config_path=path)
    try:
        asyncio.run(daemon.run_until_stopped())
    except Exception as exc:
        logging.getLogger("needled").error("daemon failed", extra={"reason": repr(exc)})
        return 1
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from needled.sim.device import main as sim_main

    return sim_main([*(["--config", args.config] if args.config else []), *args.rest])


def _run_module(module: str, argv: list[str]) -> int:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            print(f"needled: {module} is not available in this build", file=sys.stderr)
            return 2
        raise
    return int(mod.main(argv))


def cmd_bench(args: argparse.Namespace) -> int:
    if not re.fullmatch(r"[a-z_]+", args.name):
        print(f"needled: no benchmark named {args.name!r}", file=sys.stderr)
        return 2
    return _run_module(f"needled.bench.{args.name}", list(args.rest))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="needled", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"needled {__version__}")
    config_help = "config file (default: $NEEDLED_CONFIG or ./config.toml)"
    parser.add_argument("--config", metavar="PATH", help=config_help)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the daemon in the foreground")
    # Users type it either side of the command; SUPPRESS keeps a leading --config when the
    # command is not given one.
    run.add_argument("--config", metavar="PATH", help=config_help, default=argparse.SUPPRESS)
    run.set_defaults(func=cmd_run)
    sim = sub.add_parser("sim", help="run the simulated robot (the daemon starts one itself)")
    sim.add_argument("rest", nargs=argparse.REMAINDER)
    sim.set_defaults(func=cmd_sim)
    check = sub.add_parser("check-config", help="validate a config file and summarise it")
    check.add_argument("path", nargs="?", help="file to check (default as --config)")
    check.add_argument("--config", metavar="PATH", help=config_help, default=argparse.SUPPRESS)
    check.set_defaults(func=cmd_check_config)
    bench = sub.add_parser("bench", help="run a benchmark: needled bench NAME --json")
    bench.add_argument("name")
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(func=cmd_bench)
    for name, module in DELEGATED.items():
        p = sub.add_parser(name, help=f"see needled {name} --help", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(func=lambda a, m=module: _run_module(m, list(a.rest)))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    # argparse will not pass a leading option (``workspace --depths-mm``) into REMAINDER, so
    # delegated commands get their arguments untouched.
    if args_list and args_list[0] in DELEGATED:
        return _run_module(DELEGATED[args_list[0]], args_list[1:])
    if args_list and args_list[0] == "sim":
        from needled.sim.device import main as sim_main

        return sim_main(args_list[1:])
    parser = build_parser()
    args = parser.parse_args(args_list)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
