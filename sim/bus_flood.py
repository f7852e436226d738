"""The bus-flood benchmark's machinery (``python -m sim.bench_onboard --flood RATE``): a
recorded run replayed in real time to a service on its own monotonic clock while another process
floods the TCP hub with garbage frames; what the service's control ticks and watchdog pings did
during and after the flood (targets in ``sim.bench_onboard``'s help)."""

from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.constants import PID_PERIOD_S
from onboard.telemetry import latest_run
from sim.hardware.robot_bus import PERIOD_S, wait_for_heartbeat
from sim.service_proc import (
    start_service_process,
    stop_service_process,
    write_hub_service_toml,
)

LINE_RATE_FRAMES_S = 1_000_000 / 111  # 8-byte frames, nominal bits (docs/bus.md)


def _flooder(
    port: int, rate: float, dlc: int, start_at: float, seconds: float, tail_s: float
) -> None:
    """Another process: garbage frames (unknown identifiers) at ``rate`` frames/s, in batches
    every 5 ms, from wall time ``start_at`` (``time.time``) for ``seconds``."""
    import random

    import can

    from onboard.bus.tcphub import TcpHubBus

    bus = TcpHubBus(channel=port)
    rnd = random.Random(0)
    frames = [
        can.Message(
            arbitration_id=0x700 + rnd.randrange(256),
            data=rnd.randbytes(dlc),
            is_extended_id=False,
        )
        for _ in range(4096)
    ]
    try:
        while time.time() < start_at:
            bus.discard()
            time.sleep(0.005)
        t0, sent, k = time.monotonic(), 0, 0
        while (now := time.monotonic()) < t0 + seconds:
            due = int(rate * (now - t0)) - sent
            if due > 0:
                batch = [frames[(k + i) % len(frames)] for i in range(due)]
                k += due
                bus.send_many(batch)
                sent += due
            bus.discard()
            time.sleep(0.005)
        while time.time() < start_at + seconds + tail_s:
            bus.discard()
            time.sleep(0.005)
    finally:
        bus.shutdown()


class WatchdogPings:
    """A ``$NOTIFY_SOCKET`` at ``path`` that records the monotonic time of every systemd
    watchdog ping (``WATCHDOG=1``) the service sends, from a thread, while in ``with``."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.times: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)

    def __enter__(self) -> WatchdogPings:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2)

    def _listen(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(self.path)
        sock.settimeout(0.1)
        try:
            while not self._stop.is_set():
                try:
                    msg = sock.recv(256)
                except TimeoutError:
                    continue
                if b"WATCHDOG=1" in msg:
                    self.times.append(time.monotonic())
        finally:
            sock.close()


def flood(
    periods: list[list[Any]],
    bundle: str,
    out: Path,
    rate_m_s: float,
    rate_frames_s: float,
    flood_s: float,
    dlc: int = 8,
    latency_us: int = -1,
    lead_s: float = 5.0,
    tail_s: float = 4.0,
) -> dict[str, float]:
    """Replay ``periods`` in real time to a service on its monotonic clock with a flood of
    ``rate_frames_s`` from ``lead_s`` after the start for ``flood_s``; the measured line's
    numbers."""
    import multiprocessing as mp

    from onboard.bus.tcphub import Hub, TcpHubBus

    need = lead_s + flood_s + tail_s
    if len(periods) * PERIOD_S < need:
        raise ValueError(
            f"the recording is {len(periods) * PERIOD_S:.0f} s; the flood needs {need:.0f} s"
        )
    hub = Hub().start()
    config = write_hub_service_toml(out, hub.port, bundle, rate_m_s, "monotonic", latency_us)
    try:
        with WatchdogPings(str(out / "notify.sock")) as pings:
            proc = start_service_process(config, env={"NOTIFY_SOCKET": pings.path})
            bus = TcpHubBus(channel=hub.port)
            flooder = None
            try:
                wait_for_heartbeat(bus, 30.0)  # the service is up (its INIT heartbeat)
                periods = periods[: round(need / PERIOD_S)]
                wall0, mono0 = time.time(), time.monotonic()
                flooder = mp.get_context("spawn").Process(
                    target=_flooder,
                    args=(hub.port, rate_frames_s, dlc, wall0 + lead_s, flood_s, tail_s),
                )
                flooder.start()
                for i, frames in enumerate(periods):
                    time.sleep(max(0.0, mono0 + i * PERIOD_S - time.monotonic()))
                    bus.send_many(frames)
                    bus.discard()
            finally:
                bus.shutdown()
                summary = stop_service_process(proc, out / "telemetry")
                if flooder is not None:
                    flooder.join(10)
    finally:
        hub.close()
    ticks = [
        json.loads(x)
        for x in (latest_run(out / "telemetry") / "ticks.jsonl").read_text().splitlines()
    ]
    window = FloodWindow(mono0, lead_s, flood_s, rate_frames_s)
    return {**flood_metrics(ticks, pings.times, window), **_service_counts(summary)}


@dataclass(frozen=True)
class FloodWindow:
    """When the flood ran: ``lead_s`` after the replay's first period (``replay_start``,
    ``time.monotonic``), for ``seconds``."""

    replay_start: float
    lead_s: float
    seconds: float
    rate_frames_s: float

    @property
    def start(self) -> float:
        return self.replay_start + self.lead_s


def _service_counts(summary: dict[str, float]) -> dict[str, float]:
    return {
        "frames_in": summary.get("frames_in", float("nan")),
        "telemetry_faults": summary.get("telemetry_faults", float("nan")),
    }


def flood_metrics(
    ticks: list[dict[str, Any]], pings: list[float], w: FloodWindow
) -> dict[str, float]:
    """The flood line's numbers from the service's control ticks (``ticks.jsonl``: ``t`` on
    its own clock, ``late_ms``, ``hold``) and its watchdog pings (monotonic times)."""
    # the service's clock starts when it does; its ticks are at t = k * 0.1 s of its own time
    # and its monotonic start is the first ping's time minus that tick's t (pings are sent by
    # control ticks): line the flood window up with it
    t_first = pings[0] - ticks[0]["t"] if pings else w.replay_start
    f0, f1 = w.start - t_first, w.start + w.seconds - t_first
    late_ok_ms = 1000 * PID_PERIOD_S / 2
    in_flood = [t for t in ticks if f0 <= t["t"] < f1]
    expected = round(w.seconds * 10)

    def on_time(window: list[dict[str, Any]]) -> int:
        return sum(1 for t in window if t.get("late_ms", 0.0) <= late_ok_ms)

    gaps = np.diff(pings) if len(pings) > 1 else np.array([np.inf])
    window = [p for p in pings if w.start - 1.0 <= p <= w.start + w.seconds + 2.0]
    gap = float(np.max(np.diff(window))) if len(window) > 1 else float("inf")
    lead = [t for t in ticks if f0 - w.lead_s + 1.0 <= t["t"] < f0]  # the service settled
    lead_pings = [p for p in pings if w.start - w.lead_s + 1.0 <= p < w.start]
    after = [t for t in ticks if t["t"] >= f1]
    ok_from = None
    for k in range(len(after)):  # from here on: on time and not held for anything but before
        if all(x.get("late_ms", 0.0) <= late_ok_ms and not x["hold"] for x in after[k : k + 20]):
            ok_from = after[k]["t"]
            break
    return {
        "rate_frames_s": w.rate_frames_s,
        "flood_s": w.seconds,
        "control_ticks_in_flood": len(in_flood),
        "expected_ticks": expected,
        "on_time_share": on_time(in_flood) / expected if expected else float("nan"),
        "max_ping_gap_s": gap,
        "max_ping_gap_whole_run_s": float(np.max(gaps)),
        "recovery_s": (ok_from - f1) if ok_from is not None else float("inf"),
        "held_ticks_in_flood": sum(1 for t in in_flood if t["hold"]),
        # the same numbers before the flood: what the machine itself manages (a loaded machine
        # misses deadlines with no flood at all)
        "lead_on_time_share": on_time(lead) / len(lead) if lead else float("nan"),
        "lead_max_ping_gap_s": (
            float(np.max(np.diff(lead_pings))) if len(lead_pings) > 1 else float("inf")
        ),
    }
