"""``superball-onboard`` (``python -m onboard.daemon``): the onboard service as a process. Takes
the signals first (SIGTERM/SIGINT stop, SIGUSR1 latches the service's e-stop, SIGUSR2 is the
operator's release; ``Signals``), then parses the command line, loads the configuration, runs
``onboard.service.Service`` and prints and writes its summary. (``python -m onboard.service``
runs the same, but only after importing the service: a signal in its first second kills it.)"""

from __future__ import annotations

import signal
import threading
from typing import Any

SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2)


class Signals:
    """The service's signals from the first moment of ``main``, before the configuration, the
    bundle and the heavy imports (which take a second or two): until the service exists each
    signal is recorded, then replayed to it in order, so an operator's e-stop sent during
    start-up is latched once running and no signal's default action kills the process."""

    def __init__(self) -> None:
        self.pending: list[int] = []
        self.svc: Any = None

    @property
    def stop_requested(self) -> bool:
        """SIGTERM or SIGINT arrived before the service existed."""
        return any(s in (signal.SIGTERM, signal.SIGINT) for s in self.pending)

    def install(self) -> dict[int, Any]:
        """Take the signals; returns the handlers they had (``restore``)."""
        if threading.current_thread() is not threading.main_thread():
            return {}  # signal handlers can only be set from the main thread (tests call main)
        return {sig: signal.signal(sig, self._on) for sig in SIGNALS}

    @staticmethod
    def restore(previous: dict[int, Any]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    def _on(self, signum: int, *_: Any) -> None:
        if self.svc is None:
            self.pending.append(signum)
        else:
            deliver(self.svc, signum)

    def attach(self, svc: Any) -> None:
        self.svc = svc
        pending, self.pending = self.pending, []
        for signum in pending:
            deliver(svc, signum)


def deliver(svc: Any, signum: int) -> None:
    if signum in (signal.SIGTERM, signal.SIGINT):
        svc.stop.set()
    elif signum == signal.SIGUSR1:
        svc.latch_estop()
    elif signum == signal.SIGUSR2:
        svc.operator_release()


def main(argv: list[str] | None = None) -> int:
    signals = Signals()
    previous = signals.install()  # before anything else (the imports below take a second)
    try:
        return _main(argv, signals)
    finally:
        Signals.restore(previous)


def _main(argv: list[str] | None, signals: Signals) -> int:
    import argparse
    import logging
    import os
    import sys
    from dataclasses import replace

    from onboard import cli, service
    from onboard.config import load_config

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
    if signals.stop_requested:  # SIGTERM while starting: nothing was commanded yet
        return 0
    svc = service.Service(cfg)
    signals.attach(svc)
    rc = svc.run()
    s = svc.summary()
    # a writer that did not finish in time means a stuck disk: the summary would hang too
    wrote = svc.telemetry_closed and svc.telemetry.write_summary(s)
    print(
        "onboard: "
        + " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items()),
        flush=True,
    )
    if not (svc.telemetry_closed and wrote):  # a stuck disk must not keep the process alive
        logging.shutdown()
        sys.stderr.flush()
        os._exit(rc)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
