"""Hardware-in-the-loop: the unchanged onboard service drives the simulated robot over a
simulated CAN bus. ``python -m sim.hil`` (and ``make demo``).

* ``--transport tcp`` (default): two processes. This process runs the TCP loopback hub and the
  simulated robot; the onboard service runs as its own process (``python -m onboard.daemon``)
  with a generated config (bus = the hub, clock = bus lock-step). SIGTERM ends it at the end.
* ``--transport virtual``: one process, python-can's virtual bus, the service in a thread.
* ``--service-cmd CMD`` runs another installed service (a robot computer's ``superball-onboard``
  from its own wheel) instead of this interpreter's, and ``--service-config FILE`` starts it with
  that file (the robot's ``/etc/superball/service.toml``), only its bus, clock and telemetry
  folder replaced by the hub's, the simulated clock's and ``--out``'s.

The task is the hardware one (Sec. 8.2): a constant commanded heading, measured in the first
bottom triangle's frame (``heading_deg``, 0 = its heading h). The robot's ground truth gives the
distance along that heading, the mean speed and the drift (the angle between the commanded
direction and the actual displacement).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard import cli
from onboard.bundle import load_bundle
from onboard.bus.transport import BusConfig
from onboard.calibration_file import load_calibration
from onboard.config import ServiceConfig, load_config
from onboard.errors import BundleError, CalibrationFileError
from onboard.mcap_export import Truth
from onboard.robot.orientation import face_heading_angle
from onboard.robot.topology import topology
from onboard.spool import SpoolParams
from onboard.telemetry import latest_run
from sim import hil_report
from sim.hardware.robot_bus import MOTOR_TAU_S, RobotOnBus
from sim.hil_report import HilResult
from sim.physics import terrain as terrains
from sim.physics.episode import Episode
from sim.physics.params import SYSTEMS, SimConfig, system
from sim.service_proc import (
    SERVICE_CMD,
    service_config,
    start_service_process,
    stop_service_process,
    write_service_toml,
)


def _world_heading(ep: Episode, heading_deg: float) -> float:
    t = ep.last.truth  # type: ignore[union-attr]
    f = t.bottom_face
    a, b, c = (int(n) for n in topology().faces[f])
    nodes = (a, b, c)
    return face_heading_angle(t.node_pos_m, nodes, int(topology().face_type[f])) + math.radians(
        heading_deg
    )


def run_hil(
    *,
    seconds: float = 60.0,
    bundle: str = "models/quickstep-flat-normal",
    transport: str = "tcp",
    system_name: str = "normal",
    seed: int = 0,
    heading_deg: float = 0.0,
    calibration: str = "",
    spools: SpoolParams | None = None,
    motor_tau_s: np.ndarray | float = MOTOR_TAU_S,
    mount_error: np.ndarray | None = None,
    out_dir: str | Path = "out/hil",
    silent: set[int] | None = None,
    log_level: str = "WARNING",
    on_period: Callable[[RobotOnBus], None] | None = None,
    retry_s: float = 5.0,
    realtime: bool = False,
    cpu_dma_latency_us: int = -1,
    service_cmd: tuple[str, ...] | list[str] = SERVICE_CMD,
    service_config_file: str | Path | None = None,
    mcap: bool = False,
    foxglove_port: int | None = None,
) -> HilResult:
    """Run the service against the simulated robot; ``on_period(robot)`` is called before every
    20 ms period (fault injection in tests).
    ``spools``, ``motor_tau_s`` and ``mount_error`` describe a robot that differs from the
    design (calibration tests). ``service_cmd``: the service to start (tcp); ``service_config_file``:
    its own configuration, of which the bus, clock and telemetry folder are replaced (its bundle,
    calibration, limits and heading stand; ``bundle`` and ``calibration`` are then not used).
    ``mcap``: write ``out/run.mcap`` (the service's run with the true scene a tick,
    ``onboard.mcap_export``); ``foxglove_port``: stream the scene and the simulator's ticks live
    on a Foxglove WebSocket server at 127.0.0.1:port (0: any free port, in ``out/foxglove.json``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = SimConfig(system=system(system_name))
    spools = spools or SpoolParams.nominal()
    ep = Episode(cfg, terrains.flat(), spools=spools, mount_error=mount_error)
    ep.reset(seed, constant_heading=True, heading_rad=0.0)
    heading_world = _world_heading(ep, heading_deg)
    start = ep.last.truth.com_m[:2].copy()  # type: ignore[union-attr]
    track: list[list[float]] = []
    truth_rest: dict[int, np.ndarray] = {}
    poses: dict[int, tuple[np.ndarray, int]] = {}  # period -> true node positions, bottom face
    scene = hil_report.empty_scene(heading_world, cfg.robot.rest_bounds_m)
    live = _live_server(out, foxglove_port)
    cfg_service = service_config(
        interface="tcp" if transport == "tcp" else "virtual", channel="", bundle=bundle,
        calibration=calibration, heading_deg=heading_deg, telemetry_dir=str(out / "telemetry"),
        rate_m_s=cfg.system.rate_m_s, retry_s=retry_s,
        clock="monotonic" if realtime else "bus", cpu_dma_latency_us=cpu_dma_latency_us,
    )  # fmt: skip
    if service_config_file is not None:
        cfg_service = _robots_own(service_config_file, cfg_service)
        bundle = cfg_service.files.bundle

    record = _recorder(ep, poses, live, scene, time.time())

    def drive(bus: Any) -> None:
        robot = RobotOnBus(ep, bus, silent=silent or set(), motor_tau_s=motor_tau_s)
        _drive(robot, seconds, track, truth_rest, on_period, realtime, record)

    try:
        summary = (
            _service_process_on_tcp(out, cfg_service, log_level, drive, service_cmd)
            if transport == "tcp"
            else _service_thread_on_virtual(out, cfg_service, drive)
        )
    finally:
        if live is not None:
            live.close()
    if mcap:
        hil_report.write_mcap(out, truth_rest, poses, scene)
    rest_error = hil_report.setpoint_error(out / "telemetry", truth_rest)
    res = dataclasses.replace(
        hil_report.result(track, start, heading_world, seconds, summary, rest_error),
        **hil_report.holds(out / "telemetry"),
    )
    hil_report.save(res, out, start, f"HIL {transport}, {system_name}, {bundle}")
    return res


def _live_server(out: Path, port: int | None) -> Any:
    """The live Foxglove server of ``--foxglove-port`` (None: off), its port in
    ``out/foxglove.json``."""
    if port is None:
        return None
    from onboard.foxglove_live import LiveServer

    live = LiveServer(port, name="superball sim.hil")
    (out / "foxglove.json").write_text(json.dumps({"host": "127.0.0.1", "port": live.port}))
    return live


def _recorder(
    ep: Episode,
    poses: dict[int, tuple[np.ndarray, int]],
    live: Any,
    scene: Truth,
    wall0: float,
) -> Callable[[RobotOnBus], None]:
    """What every period keeps of the true state (``poses``), and sends to ``live`` at the
    service's control rate."""

    def record(robot: RobotOnBus) -> None:
        t = ep.last.truth  # type: ignore[union-attr]
        poses[robot.period] = (t.node_pos_m.copy(), int(t.bottom_face))
        if live is not None and robot.period % 5 == 0:  # the service's control rate
            now = wall0 + robot.time_s
            live.scene(now, t.node_pos_m, ep.physics.rest_m, int(t.bottom_face), scene)
            live.tick({"t": round(robot.time_s, 3), "period": robot.period,
                       "com_m": [round(float(x), 4) for x in t.com_m],
                       "bottom_face": int(t.bottom_face)}, now)  # fmt: skip

    return record


def _robots_own(path: str | Path, ours: ServiceConfig) -> ServiceConfig:
    """The robot's own service file with only the simulator's parts replaced: the clock and
    the telemetry folder (the bus is the hub's, set where the service starts), no duration."""
    own = load_config(path)
    return dataclasses.replace(
        own,
        control=dataclasses.replace(own.control, clock=ours.control.clock),
        telemetry=ours.telemetry,
        duration_s=0.0,
    )


def _service_process_on_tcp(
    out: Path,
    cfg: ServiceConfig,
    log_level: str,
    drive: Callable[[Any], None],
    cmd: tuple[str, ...] | list[str] = SERVICE_CMD,
) -> dict[str, Any]:
    """The service as its own process on a fresh TCP hub while ``drive(bus)`` runs the robot;
    the service's summary."""
    from onboard.bus.tcphub import Hub, TcpHubBus

    hub = Hub().start()
    cfg = dataclasses.replace(cfg, bus=BusConfig("tcp", str(hub.port)))
    proc = start_service_process(write_service_toml(out, cfg), log_level, cmd=cmd)
    bus = TcpHubBus(channel=hub.port)
    try:
        drive(bus)
    finally:
        bus.shutdown()
        summary = stop_service_process(proc, out / "telemetry")
        hub.close()
    return summary


def _service_thread_on_virtual(
    out: Path, cfg: ServiceConfig, drive: Callable[[Any], None]
) -> dict[str, Any]:
    """The service in a thread of this process on a fresh python-can virtual channel."""
    import can

    from onboard.service import Service

    channel = f"hil-{os.getpid()}-{time.monotonic_ns()}"
    cfg = dataclasses.replace(cfg, bus=BusConfig("virtual", channel))
    write_service_toml(out, cfg)
    svc = Service(cfg)
    th = threading.Thread(target=svc.run, name="onboard-service", daemon=True)
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    th.start()
    try:
        drive(bus)
    finally:
        svc.stop.set()
        th.join(timeout=30)
        bus.shutdown()
    return svc.summary()


def _drive(
    robot: RobotOnBus,
    seconds: float,
    track: list[list[float]],
    truth_rest: dict[int, np.ndarray],
    on_period: Callable[[RobotOnBus], None] | None = None,
    realtime: bool = False,
    also: Callable[[RobotOnBus], None] | None = None,
) -> None:
    """Lock-step (default), or paced to the wall clock with the service on its own clock;
    records the CoM track and the true rest lengths after every period."""
    ep = robot.episode

    def record(_: RobotOnBus) -> None:
        t = ep.last.truth  # type: ignore[union-attr]
        track.append(t.com_m[:2].tolist())
        truth_rest[robot.period] = ep.physics.rest_m.copy()
        if also is not None:
            also(robot)

    robot.run(
        seconds,
        lockstep=not realtime,
        realtime=realtime,
        before_period=on_period,
        after_period=record,
    )


def _parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(
        prog="python -m sim.hil",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=cli.seconds, default=60.0, help="simulated seconds")
    p.add_argument("--bundle", type=cli.bundle_dir, default="models/quickstep-flat-normal")
    p.add_argument("--transport", choices=["tcp", "virtual"], default="tcp")
    p.add_argument("--system", type=str.lower, choices=sorted(SYSTEMS), default="normal")
    p.add_argument("--seed", type=cli.integer(0, 2**32 - 1), default=0)
    p.add_argument("--heading-deg", type=cli.number(-360.0, 360.0), default=0.0)
    p.add_argument(
        "--calibration",
        type=cli.existing_file,
        default=None,
        help="calibration file for the service (default nominal)",
    )
    p.add_argument(
        "--out",
        type=cli.output_dir,
        default="out/hil",
        help="output folder, created if missing (make demo writes out/demo)",
    )
    p.add_argument("--prefix", default="hil", help="name on the result line (make demo: demo)")
    p.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    p.add_argument(
        "--service-cmd",
        type=shlex.split,
        default=list(SERVICE_CMD),
        metavar="CMD",
        help="the service to drive, e.g. an installed /opt/superball/.venv/bin/superball-onboard "
        "(default: this interpreter's python -m onboard.daemon; tcp only); it is started as "
        "CMD --config FILE --log-level LEVEL",
    )
    p.add_argument(
        "--service-config",
        type=cli.existing_file,
        default=None,
        metavar="FILE",
        help="start the service with this configuration (e.g. the robot's "
        "/etc/superball/service.toml): its bundle, calibration and limits stand, its bus, clock "
        "and telemetry folder become the simulator's (--bundle and --calibration are not used)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace simulated time to the wall clock; the service runs on its own monotonic clock",
    )
    p.add_argument(
        "--mcap",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="write OUT/run.mcap: the service's run (ticks, faults, raw and decoded CAN) with the "
        "true scene a tick, for Foxglove (default: on where the telemetry extra is installed)",
    )
    p.add_argument(
        "--foxglove-port",
        type=cli.integer(0, 65535),
        default=None,
        metavar="PORT",
        help="stream the scene and ticks live to Foxglove (WebSocket on 127.0.0.1:PORT; 0 picks "
        "a free port, written to OUT/foxglove.json); off by default",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if a.mcap is None:
        from onboard.extras import EXTRAS, missing

        a.mcap = not missing(EXTRAS["telemetry"])
    other = a.service_cmd != list(SERVICE_CMD)
    if other and a.transport != "tcp":
        p.error("--service-cmd runs the service as its own process: --transport tcp")
    if not a.service_cmd:
        p.error("--service-cmd: empty")
    try:  # what the service would refuse, refused here with the reason (not a silent hold)
        if a.service_config is not None:
            own = load_config(a.service_config)
            bundle, calibration = own.files.bundle, own.files.calibration
        else:
            bundle, calibration = str(a.bundle), str(a.calibration or "")
        if not other:  # another service finds its bundle in its own installation
            load_bundle(bundle)
            if calibration:
                load_calibration(calibration)
    except (BundleError, CalibrationFileError, OSError, ValueError) as err:
        p.error(cli.one_line(err))
    t0 = time.perf_counter()
    flown = cli.Progress(f"{a.prefix}: flying", a.seconds, " s", enabled=not a.no_progress)
    res = run_hil(
        seconds=a.seconds,
        bundle=str(a.bundle),
        transport=a.transport,
        system_name=a.system,
        seed=a.seed,
        heading_deg=a.heading_deg,
        calibration=str(a.calibration or ""),
        out_dir=a.out,
        realtime=a.realtime,
        service_cmd=a.service_cmd,
        service_config_file=a.service_config,
        mcap=a.mcap,
        foxglove_port=a.foxglove_port,
        on_period=lambda robot: flown.update(robot.time_s),  # simulated seconds flown
    )
    flown.close()
    mcap_note = f"; MCAP: {Path(a.out) / 'run.mcap'}" if a.mcap else ""
    print(
        f"ground track: {Path(a.out) / 'ground_track.png'}; telemetry: "
        f"{latest_run(Path(a.out) / 'telemetry')}{mcap_note}; wall {time.perf_counter() - t0:.0f} s"
    )
    print(f"{a.prefix}: {res.line()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
