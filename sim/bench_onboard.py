"""Onboard service benchmark: ``python -m sim.bench_onboard``.

Two measurements of the service's per-tick compute time (p50/p99 of the 10 Hz control ticks,
which include the classifier and the policy, and of all 50 Hz PID ticks; wall clock, and the
control ticks' CPU time) and its peak resident memory:

1. **closed loop**: the service as its own process against the simulated robot (lock-step over
   the TCP hub, Flat/Normal, shipped bundle). On this 2-core machine the DART simulator runs
   between the service's ticks and evicts its caches (the kNN's training rows are 6 MB), so
   this is a pessimistic number.
2. **replay**: the robot's frames recorded in (1) (the service's own bus log) are played back to
   a fresh service process period by period, in lock-step, with nothing else running: what the
   service costs on a computer of this speed that runs only the service, as on the robot.

Both run with the robot's CPU wake-up latency request (``--cpu-dma-latency``, default 0 as in
``deploy/service.toml``; -1 runs without one). ``--realtime`` paces the replay to the wall clock.

Targets on the dev machine: control-tick p50 <= 1 ms, RSS <= 150 MiB.

``--flood RATE`` (frames/s, or ``line``: the most 8-byte frames a 1 Mbit/s bus carries, 9,009/s)
instead replays the recording in real time to a service on its own monotonic clock, as on the
robot, while another process floods the bus with garbage frames for ``--flood-seconds`` on top of
the robot's traffic (the TCP hub has no arbitration: the robot's frames still get through, which
is harsher than a real bus). It prints one line: the share of control ticks that started on time
(within half a PID period of their deadline; a tick the scheduler skipped counts as late) during
the flood, the largest gap between the service's systemd watchdog pings (read from its
``$NOTIFY_SOCKET``), and how long after the flood the service was back to on-time ticks and out of
any hold the flood caused. Targets: >= 95 % on time, no ping gap above 0.5 s,
recovered within 1 s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from onboard import cli
from onboard.bundle import load_bundle
from onboard.bus import codec
from onboard.constants import CMD_GROUP, N_MODULES
from onboard.errors import BundleError
from onboard.telemetry import latest_run
from sim.bus_flood import LINE_RATE_FRAMES_S, flood
from sim.hardware.robot_bus import PERIOD_S, wait_for_heartbeat
from sim.hil import run_hil
from sim.physics.params import system
from sim.service_proc import (
    start_service_process,
    stop_service_process,
    write_hub_service_toml,
)

ROBOT_KINDS = ("state", "accel", "gyro")


def recorded_periods(bus_log: Path) -> list[list[Any]]:
    """The robot's frames from a service bus log, grouped into 20 ms periods (a period ends
    where the service answers with its MOTOR_CMD frames)."""
    import can

    periods: list[list[Any]] = [[]]
    for msg in can.LogReader(str(bus_log)):
        d = codec.decode(msg)
        if isinstance(d, codec.BadFrame):
            continue
        if d.kind in ROBOT_KINDS:
            if periods[-1] and periods[-1][-1] is None:
                periods.append([])
            periods[-1].append(msg)
        elif d.kind == "motor_cmd" and periods[-1] and periods[-1][-1] is not None:
            periods[-1].append(None)  # marker: the service answered
    return [[m for m in p if m is not None] for p in periods if p and p[-1] is None]


def replay(
    periods: list[list[Any]],
    bundle: str,
    out: Path,
    rate_m_s: float,
    latency_us: int = -1,
    realtime: bool = False,
) -> dict[str, float]:
    """Play ``periods`` to a fresh service process over the TCP hub, waiting for its eight
    MOTOR_CMD frames after each period (``realtime``: and for the period's wall-clock start, so
    the service idles between ticks as on the robot); returns the service's summary."""
    from onboard.bus.tcphub import Hub, TcpHubBus

    hub = Hub().start()
    config = write_hub_service_toml(out, hub.port, bundle, rate_m_s, cpu_dma_latency_us=latency_us)
    proc = start_service_process(config)
    bus = TcpHubBus(channel=hub.port)
    try:
        wait_for_heartbeat(bus, 30.0)
        start = time.monotonic()
        for i, frames in enumerate(periods):
            if realtime:
                time.sleep(max(0.0, start + i * PERIOD_S - time.monotonic()))
            for msg in frames:
                bus.send(msg)
            got, limit = 0, time.monotonic() + 5.0
            while got < N_MODULES // CMD_GROUP and time.monotonic() < limit:
                msg = bus.recv(timeout=0.5)
                d = codec.decode(msg) if msg is not None else None
                if isinstance(d, codec.Decoded) and d.kind == "motor_cmd":
                    got += 1
    finally:
        bus.shutdown()
        summary = stop_service_process(proc, out / "telemetry")
        hub.close()
    return summary


def _print(name: str, s: dict[str, float]) -> None:
    print(
        f"{name}: control ticks={int(s['control_ticks'])} pid ticks={int(s['ticks'])} "
        f"overruns={int(s['overruns'])}; control tick CPU p50={s['control_tick_cpu_p50_ms']:.3f} ms"
    )
    stages = {k[len("stage_") : -3]: v for k, v in s.items() if k.startswith("stage_")}
    print(f"  policy-step stages, mean ms: {' '.join(f'{k}={v:.3f}' for k, v in stages.items())}")
    parts = {k[len("section_") : -3]: v for k, v in s.items() if k.startswith("section_")}
    print(f"  control-tick sections, mean ms: {' '.join(f'{k}={v:.3f}' for k, v in parts.items())}")
    print(
        f"onboard-{name}: control_tick_p50_ms={s['control_tick_p50_ms']:.3f} "
        f"control_tick_p99_ms={s['control_tick_p99_ms']:.3f} pid_tick_p50_ms={s['pid_tick_p50_ms']:.3f} "
        f"pid_tick_p99_ms={s['pid_tick_p99_ms']:.3f} rss_mib={s['peak_rss_mib']:.0f}"
    )


def _flood_rate(text: str) -> float:
    return LINE_RATE_FRAMES_S if text == "line" else cli.number(1.0, 100_000.0)(text)


def _parser() -> cli.ArgumentParser:
    p = cli.ArgumentParser(
        prog="python -m sim.bench_onboard",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--seconds",
        type=cli.number(1.0, 3600.0),
        default=120.0,
        help="simulated seconds (10 control ticks each)",
    )
    p.add_argument("--bundle", type=cli.bundle_dir, default="models/quickstep-flat-normal")
    p.add_argument(
        "--cpu-dma-latency",
        type=cli.integer(-1, 1_000_000),
        default=0,
        metavar="US",
        help="the services hold this CPU wake-up latency request ([control] "
        "cpu_dma_latency_us): default 0 (CPUs poll instead of idling), the robot's setting in "
        "deploy/service.toml; -1: none",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="replay each 20 ms period at its wall-clock time, so the service idles between "
        "ticks as on the robot (1000 control ticks take 100 s per replay)",
    )
    p.add_argument(
        "--compare",
        type=cli.existing_dir,
        default=None,
        metavar="BUNDLE",
        help="also replay the same recording to a service with this bundle, alternating with "
        "--bundle (three replays each), and print the ratio of their control-tick p50s",
    )
    p.add_argument(
        "--compare-latency",
        type=cli.integer(-1, 1_000_000),
        default=None,
        metavar="US",
        help="also replay to a service holding this latency request instead of "
        "--cpu-dma-latency's, alternating (three replays each), and print the ratio",
    )
    p.add_argument(
        "--flood",
        type=_flood_rate,
        default=None,
        metavar="RATE",
        help="flood benchmark instead: garbage frames at RATE frames/s ('line': 9009, the line "
        "rate of 8-byte frames) on top of the robot's traffic, for --flood-seconds",
    )
    p.add_argument("--flood-seconds", type=cli.number(1.0, 600.0), default=10.0)
    p.add_argument(
        "--flood-dlc", type=cli.integer(0, 8), default=8, help="data bytes per flood frame"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    try:
        load_bundle(a.bundle)
        if a.compare is not None:
            load_bundle(a.compare)
    except BundleError as err:
        p.error(cli.one_line(err))
    a.bundle = str(a.bundle)
    a.compare = None if a.compare is None else str(a.compare)
    rate = system("normal").rate_m_s
    return _main_flood(a, rate) if a.flood is not None else _main_replay(a, rate)


def _main_replay(a: argparse.Namespace, rate: float) -> int:
    variants = [(a.bundle, a.cpu_dma_latency)]
    if a.compare is not None:
        variants.append((a.compare, a.cpu_dma_latency))
    if a.compare_latency is not None:
        variants.append((a.bundle, a.compare_latency))

    def label(v: tuple[str, int]) -> str:
        return f"{v[0]}, cpu_dma_latency_us={v[1]}"

    say = cli.Progress("sim.bench_onboard", 0).stage
    rounds = 3 if len(variants) > 1 else 1
    say(f"a closed-loop HIL run of {a.seconds:g} simulated s, then {rounds * len(variants)} "
        "replays of its frames (the result lines after each)")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        res = run_hil(
            seconds=a.seconds,
            bundle=a.bundle,
            transport="tcp",
            out_dir=tmp,
            cpu_dma_latency_us=a.cpu_dma_latency,
        )
        _print("closed-loop", res.service)
        periods = recorded_periods(latest_run(Path(tmp) / "telemetry") / "bus.log")
        mode = "real-time" if a.realtime else "lock-step"
        print(f"replay ({mode}): {len(periods)} recorded periods", flush=True)
        p50: dict[tuple[str, int], list[float]] = {v: [] for v in variants}
        for _ in range(rounds):  # alternate, so a slow spell of this shared machine hits all
            for v in variants:
                with tempfile.TemporaryDirectory() as tmp2:
                    s = replay(periods, v[0], Path(tmp2), rate, v[1], a.realtime)
                _print("replay" if rounds == 1 else f"replay[{label(v)}]", s)
                p50[v].append(s["control_tick_p50_ms"])
        if rounds > 1:
            base = sorted(p50[variants[0]])[1]
            for v in variants[1:]:
                other = sorted(p50[v])[1]
                print(
                    f"compare: control-tick p50, median of 3 replays: {label(variants[0])} "
                    f"{base:.3f} ms, {label(v)} {other:.3f} ms, ratio {base / other:.2f}"
                )
    return 0


def _main_flood(a: argparse.Namespace, rate_m_s: float) -> int:
    need = 5.0 + a.flood_seconds + 4.0
    cli.Progress("sim.bench_onboard", 0).stage(
        f"a closed-loop HIL run of {need + 1:g} simulated s, then its replay with "
        f"{a.flood_seconds:g} s of flood (the result line at the end)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        res = run_hil(
            seconds=need + 1.0,
            bundle=a.bundle,
            transport="tcp",
            out_dir=tmp,
            cpu_dma_latency_us=a.cpu_dma_latency,
        )
        periods = recorded_periods(latest_run(Path(tmp) / "telemetry") / "bus.log")
        print(f"recorded {len(periods)} periods (closed loop: {res.speed_cm_s:.1f} cm/s)")
        with tempfile.TemporaryDirectory() as tmp2:
            m = flood(
                periods,
                a.bundle,
                Path(tmp2),
                rate_m_s,
                a.flood,
                a.flood_seconds,
                a.flood_dlc,
                a.cpu_dma_latency,
            )
    ok = m["on_time_share"] >= 0.95 and m["max_ping_gap_s"] <= 0.5 and m["recovery_s"] <= 1.0
    print(
        f"flood: rate_frames_s={m['rate_frames_s']:.0f} seconds={m['flood_s']:g} "
        f"on_time={100 * m['on_time_share']:.1f}% ({int(m['control_ticks_in_flood'])} of "
        f"{int(m['expected_ticks'])} control ticks ran) max_ping_gap_s={m['max_ping_gap_s']:.3f} "
        f"recovery_s={m['recovery_s']:.2f} held_ticks={int(m['held_ticks_in_flood'])} "
        f"frames_in={int(m['frames_in'])} telemetry_faults={int(m['telemetry_faults'])} "
        f"target={'met' if ok else 'NOT met'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
