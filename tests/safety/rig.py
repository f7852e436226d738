"""A DART-free test rig for the onboard service: 24 emulated modules on a python-can
``virtual`` bus, in lock-step with the service (``control.clock = "bus"``), each period's
sensor frames chosen by the test. Frames sent through ``Rig.send`` reach the service as a
third node's would.

The modules here have no physics: encoders read what the test says. That is enough to check
what the service *commands* (telemetry and the frames it sends), which is what the safety
tests are about.
"""

from __future__ import annotations

import json
import threading
import time
from functools import cache
from pathlib import Path
from typing import Any

import can
import numpy as np

from onboard.bundle import Bundle, load_bundle
from onboard.bus import codec
from onboard.config import parse_config
from onboard.constants import CMD_GROUP, HOLD_VELOCITY, N_MODULES
from onboard.service import Service
from onboard.spool import SpoolParams

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "quickstep-flat-normal"
B = 1.94
MOTOR_FRAMES = N_MODULES // CMD_GROUP
REST_M = 1.0  # every cable's rest length when the test says nothing else


@cache
def shipped_bundle() -> Bundle:
    """The shipped QuickStep bundle, loaded once (its sessions hold no state between calls)."""
    return load_bundle(BUNDLE, B)


def nominal_encoders(rest_m: float | np.ndarray = REST_M) -> np.ndarray:
    return SpoolParams.nominal().angle(np.broadcast_to(np.asarray(rest_m, float), (24,)))


def service_toml(
    channel: str,
    telemetry_dir: Path,
    bundle: Path | str = BUNDLE,
    calibration: Path | str = "",
    extra: str = "",
) -> str:
    return f"""
[bus]
interface = "virtual"
channel = "{channel}"
[control]
clock = "bus"
[files]
bundle = "{bundle}"
calibration = "{calibration}"
retry_s = 0.05
[telemetry]
dir = "{telemetry_dir}"
{extra}
"""


class Rig:
    def __init__(
        self,
        tmp: Path,
        bundle: Path | str = BUNDLE,
        *,
        calibration: Path | str = "",
        telemetry_dir: Path | None = None,
        extra: str = "",
        start: bool = True,
    ) -> None:
        self.tmp = tmp
        self.telemetry_dir = telemetry_dir or tmp / "telemetry"
        self.channel = f"rig-{time.monotonic_ns()}"
        self.toml = service_toml(self.channel, self.telemetry_dir, bundle, calibration, extra)
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.k = 0
        self.received: list[tuple[int, Any]] = []  # (period, decoded frame) sent by the service
        self.raw: list[Any] = []  # the same frames as they were on the bus
        self.svc: Service | None = None
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        if start:
            self.start()

    def start(self) -> None:
        self.svc = Service(parse_config(self.toml))

        def run() -> None:
            try:
                self.svc.run()  # type: ignore[union-attr]
            except BaseException as err:  # the test reports it
                self.error = err

        self.thread = threading.Thread(target=run, name="service-under-test", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # the service's INIT heartbeat: its bus is open
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                d = codec.decode(msg)
                if isinstance(d, codec.Decoded) and d.kind == "heartbeat":
                    return
        raise AssertionError("the service never sent its INIT heartbeat")

    def send(self, msgs: list[Any]) -> None:
        for m in msgs:
            self.bus.send(m)

    def period(
        self,
        encoders: np.ndarray | None = None,
        silent: set[int] | frozenset[int] = frozenset(),
        accel: np.ndarray | None = None,
        gyro: np.ndarray | None = None,
        status: int = 1,
        extra: list[Any] | None = None,
        wait: bool = True,
    ) -> list[Any]:
        """One 20 ms period: the modules' frames, ``extra`` frames (another node), then the
        service's answer (until its motor commands; ``wait=False``: do not wait)."""
        enc = nominal_encoders() if encoders is None else encoders
        a = np.tile([0.0, 0.0, 9.81], (24, 1)) if accel is None else accel
        w = np.zeros((24, 3)) if gyro is None else gyro
        c = self.k & 0xFF
        for m in range(24):
            if m in silent:
                continue
            if self.k % 2 == 0:
                self.bus.send(codec.encode_accel(m, a[m], c))
                self.bus.send(codec.encode_gyro(m, w[m], c))
            self.bus.send(codec.encode_state(m, float(enc[m]), 0.0, status, c))
        for msg in extra or []:
            self.bus.send(msg)
        got: list[Any] = []
        motor = 0
        deadline = time.monotonic() + (2.0 if wait else 0.0)
        while True:
            left = deadline - time.monotonic()
            msg = self.bus.recv(timeout=max(0.0, left) if motor < MOTOR_FRAMES else 0.0)
            if msg is None:
                break
            d = codec.decode(msg)
            if isinstance(d, codec.Decoded):
                got.append(d)
                self.received.append((self.k, d))
                self.raw.append(msg)
                motor += d.kind == "motor_cmd"
        self.k += 1
        return got

    def run(self, n: int, **kw: Any) -> None:
        for _ in range(n):
            self.period(**kw)

    def stop(self) -> None:
        if self.svc is not None:
            self.svc.stop.set()
        if self.thread is not None:
            self.thread.join(5)
            assert not self.thread.is_alive(), "the service did not stop within 5 s"
        self.bus.shutdown()

    def ticks(self) -> list[dict[str, Any]]:
        """Every telemetry line written under the telemetry directory (any run layout)."""
        return telemetry_ticks(self.telemetry_dir)


def telemetry_ticks(directory: Path) -> list[dict[str, Any]]:
    """Every telemetry line written under ``directory``, run by run (any run layout)."""
    out = []
    for path in sorted(Path(directory).rglob("ticks*.jsonl")):
        out += [json.loads(x) for x in path.read_text().splitlines()]
    return out


def record_services(monkeypatch: Any) -> list[Service]:
    """Every ``Service`` started from now on (``sim.hil`` starts one in a thread), in order, so a
    test can act as its operator (``operator_release``)."""
    import onboard.service

    services: list[Service] = []

    class Recorded(onboard.service.Service):
        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            services.append(self)

    monkeypatch.setattr(onboard.service, "Service", Recorded)
    return services


def hil(out: Path, on_period: Any, seconds: float) -> None:
    """``sim.hil`` with the service in a thread on the virtual bus, ``on_period(robot)`` before
    every 20 ms period; telemetry under ``out / "telemetry"`` (skipped without dartpy)."""
    import pytest

    pytest.importorskip("dartpy")
    from sim.hil import run_hil

    run_hil(seconds=seconds, transport="virtual", out_dir=out, on_period=on_period)


def motor_velocities(frames: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(velocity [24] rad/s, hold [24]) from one period's MOTOR_CMD frames."""
    v = np.full(24, np.nan)
    for d in frames:
        if d.kind != "motor_cmd":
            continue
        for name, x in d.values.items():
            if name.startswith("velocity_"):
                v[int(name[len("velocity_") :])] = x
    hold = v <= HOLD_VELOCITY + 1e-6
    return np.where(hold, 0.0, v), hold
