"""Fuzz the onboard service through the hardware-in-the-loop set-up: ``python -m sim.fuzz``.

The service runs as its own process (lock-step over the TCP hub, shipped bundle) against the
simulated robot while another node sends ``--frames`` fuzzed frames spread over the run: random
identifiers and lengths, the robot's own identifiers with random payloads, the commanding
identifiers (MOTOR_CMD, HEARTBEAT, ESTOP) with random payloads, extended, remote and error
frames. The modules see them too (their firmware must reject them). It prints one line: the
tracebacks in the service's stderr, whether the telemetry ticks are contiguous, and the service's
resident memory growth from the end of the first tenth of the run to the end (the targets:
0 tracebacks, contiguous ticks, growth < 5 MiB).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from onboard import cli
from onboard.bus import codec
from onboard.constants import ID_ACCEL, ID_ESTOP, ID_GYRO, ID_HEARTBEAT, ID_STATE
from onboard.telemetry import latest_run

BUNDLE = "models/quickstep-flat-normal"


@dataclass(frozen=True)
class FuzzResult:
    frames: int
    seconds: float
    tracebacks: int
    control_ticks: int
    contiguous: bool
    rss_start_mib: float
    rss_end_mib: float
    bad_frames: int
    foreign_frames: int
    modules_rejected: int  # fuzzed frames the module firmware rejected

    @property
    def rss_growth_mib(self) -> float:
        return self.rss_end_mib - self.rss_start_mib

    def line(self) -> str:
        return (
            f"fuzz: frames={self.frames} seconds={self.seconds:g} tracebacks={self.tracebacks} "
            f"control_ticks={self.control_ticks} contiguous={self.contiguous} "
            f"rss_growth_mib={self.rss_growth_mib:.2f} (from {self.rss_start_mib:.1f}) "
            f"bad_frames={self.bad_frames} foreign_frames={self.foreign_frames} "
            f"rejected_by_modules={self.modules_rejected}"
        )


def fuzzed_frame(rng: np.random.Generator) -> can.Message:
    """One frame of the fuzzing mix."""
    r = rng.random()
    data = rng.bytes(int(rng.integers(0, 9)))
    if r < 0.35:  # any standard identifier, any length
        return can.Message(
            arbitration_id=int(rng.integers(0, 0x800)), data=data, is_extended_id=False
        )
    if r < 0.65:  # the robot's identifiers, the right length, random values
        base = (ID_STATE, ID_ACCEL, ID_GYRO)[int(rng.integers(0, 3))]
        n = 8 if base == ID_STATE else 7
        fid = base + int(rng.integers(0, 24))
        return can.Message(arbitration_id=fid, data=rng.bytes(n), is_extended_id=False)
    if r < 0.8:  # the commanding identifiers
        fid = (ID_ESTOP, ID_HEARTBEAT, *codec.MOTOR_CMD_IDS)[int(rng.integers(0, 10))]
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)
    if r < 0.9:
        return can.Message(
            arbitration_id=int(rng.integers(0, 2**29)), data=data, is_extended_id=True
        )
    if r < 0.95:
        return can.Message(
            arbitration_id=int(rng.integers(0, 0x800)),
            is_remote_frame=True,
            dlc=int(rng.integers(0, 9)),
            is_extended_id=False,
        )
    return can.Message(arbitration_id=0, is_error_frame=True, data=data, is_extended_id=False)


def _rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class _Injector:
    """Before each 20 ms period: that period's share of fuzzed frames, sent to the service
    and shown to the simulated modules; the service's RSS at 10 % and at the end."""

    def __init__(self, rng: np.random.Generator, per_period: np.ndarray, pid: int) -> None:
        self.rng, self.per_period, self.pid = rng, per_period, pid
        self.rss: dict[str, float] = {}
        self.rejected = 0  # frames the modules' firmware refused

    def __call__(self, r: Any) -> None:
        periods = len(self.per_period)
        if r.period == periods // 10:
            self.rss["start"] = _rss_mib(self.pid)
        if r.period < periods:
            before = r.firmware.rejected_frames
            for _ in range(self.per_period[r.period]):
                msg = fuzzed_frame(self.rng)
                r.bus.send(msg)  # the service sees it
                r.take(msg)  # and so do the modules
            self.rejected += r.firmware.rejected_frames - before
        if r.period == periods - 1:
            self.rss["end"] = _rss_mib(self.pid)


def fuzz_hil(
    frames: int, seconds: float, out_dir: Path, seed: int = 0, bundle: str = BUNDLE
) -> FuzzResult:
    from onboard.bus.tcphub import Hub, TcpHubBus
    from sim.hardware.robot_bus import PERIOD_S, RobotOnBus
    from sim.physics import terrain
    from sim.physics.episode import Episode
    from sim.physics.params import SimConfig
    from sim.service_proc import (
        start_service_process,
        stop_service_process,
        write_hub_service_toml,
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    periods = round(seconds / PERIOD_S)
    per_period = np.diff(np.linspace(0, frames, periods + 1).round().astype(int))
    ep = Episode(SimConfig(), terrain.flat())
    ep.reset(seed, constant_heading=True, heading_rad=0.0)
    hub = Hub().start()
    config = write_hub_service_toml(out_dir, hub.port, bundle, ep.cfg.system.rate_m_s)
    stderr_path = out_dir / "service.stderr"
    with open(stderr_path, "w") as err:
        proc = start_service_process(config, stderr=err)
        bus = TcpHubBus(channel=hub.port)
        inject = _Injector(rng, per_period, proc.pid)
        try:
            RobotOnBus(ep, bus).run(seconds, before_period=inject)
        finally:
            bus.shutdown()
            summary = stop_service_process(proc, out_dir / "telemetry")
            hub.close()
    text = stderr_path.read_text(errors="replace")
    ticks = [
        json.loads(x)
        for x in (latest_run(out_dir / "telemetry") / "ticks.jsonl").read_text().splitlines()
    ]
    n = [t["tick"] for t in ticks]
    return FuzzResult(
        frames=int(per_period.sum()),
        seconds=seconds,
        tracebacks=text.count("Traceback"),
        control_ticks=len(ticks),
        contiguous=n == list(range(len(n))),
        rss_start_mib=inject.rss.get("start", float("nan")),
        rss_end_mib=inject.rss.get("end", float("nan")),
        bad_frames=int(summary.get("bad_frames", -1)),
        foreign_frames=int(summary.get("foreign_frames", -1)),
        modules_rejected=inject.rejected,
    )


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="python -m sim.fuzz",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--frames", type=cli.integer(1, 10_000_000), default=100_000)
    p.add_argument("--seconds", type=cli.number(2.0, 3600.0), default=60.0, help="simulated")
    p.add_argument("--seed", type=cli.integer(0, 2**32 - 1), default=0)
    p.add_argument("--bundle", type=cli.bundle_dir, default=BUNDLE)
    p.add_argument("--out", type=Path, default=None, help="keep the run here (default: a temp dir)")
    p.add_argument("--json", type=Path, default=None, help="also write the result as JSON")
    a = p.parse_args(argv)
    cli.Progress("sim.fuzz", 0).stage(
        f"{a.frames:,} fuzzed frames into a {a.seconds:g} s HIL run (about as many wall "
        "seconds; the result line at the end)"
    )

    def go(out: Path) -> FuzzResult:
        return fuzz_hil(a.frames, a.seconds, out, a.seed, str(a.bundle))

    if a.out is not None:
        res = go(a.out)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            res = go(Path(tmp))
    print(res.line())
    if a.json is not None:
        record: dict[str, Any] = {**asdict(res), "rss_growth_mib": res.rss_growth_mib}
        a.json.write_text(json.dumps(record, indent=1) + "\n")
    ok = res.tracebacks == 0 and res.contiguous and res.rss_growth_mib < 5.0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
