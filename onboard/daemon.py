"""``superball-onboard`` (``python -m onboard.service``): the onboard service as a process. Parses
the command line, loads the configuration, wires the signals (SIGTERM/SIGINT stop, SIGUSR1
latches the service's e-stop, SIGUSR2 is the operator's release), runs ``onboard.service.Service``
and prints and writes its summary."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from dataclasses import replace
from typing import Any

from onboard import cli, service
from onboard.config import load_config


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="superball-onboard",
        description=service.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        type=cli.existing_file,
        default=None,
        help="service TOML (default: built-in defaults; the robot's: deploy/service.toml)",
    )
    p.add_argument(
        "--duration",
        type=cli.number(0.0, 1e7),
        default=None,
        help="stop after this many seconds (0: never)",
    )
    p.add_argument("--log-level", type=cli.log_level, default="INFO", help="DEBUG .. CRITICAL")
    a = p.parse_args(argv)
    logging.basicConfig(level=a.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(a.config)
    except (OSError, ValueError) as err:
        print(f"superball-onboard: error: configuration: {cli.one_line(err)}", file=sys.stderr)
        return cli.EXIT_USAGE
    if a.duration is not None:
        cfg = replace(cfg, duration_s=a.duration)
    svc = service.Service(cfg)

    def on_term(*_: Any) -> None:
        svc.stop.set()

    def on_estop(signum: int, *_: Any) -> None:
        if signum == signal.SIGUSR1:
            svc.latch_estop()
        else:
            svc.operator_release()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    signal.signal(signal.SIGUSR1, on_estop)
    signal.signal(signal.SIGUSR2, on_estop)
    rc = svc.run()
    s = svc.summary()
    svc.telemetry.write_summary(s)
    print(
        "onboard: "
        + " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()),
        flush=True,
    )
    if not svc.telemetry_closed:  # a stuck telemetry writer must not keep the process alive
        logging.shutdown()
        sys.stderr.flush()
        os._exit(rc)
    return rc
