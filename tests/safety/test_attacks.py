"""Issue 15's findings, each replayed as an attack on the onboard service; each test asserts the
safe outcome (``docs/safety.md``). Most run against the DART-free rig (``tests/safety/rig.py``):
24 emulated modules in lock-step with the real service on a virtual bus."""

from __future__ import annotations

import json
import resource
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from importlib import resources
from pathlib import Path

import can
import numpy as np
import pytest

from onboard.bus import codec
from onboard.bus.tcphub import Hub, TcpHubBus
from onboard.config import parse_config
from tests.safety.rig import BUNDLE, MOTOR_FRAMES, B, Rig, motor_velocities, nominal_encoders

LO_M, HI_M = 0.25 * B, 0.75 * B
ROOT = Path(__file__).resolve().parents[2]


def _in_bounds(x) -> bool:
    a = np.asarray(x, dtype=float)
    return bool(np.all((a >= LO_M - 1e-4) & (a <= HI_M + 1e-4)))


def _nominal_calibration() -> str:
    return resources.files("onboard.data").joinpath("calibration-nominal.toml").read_text()


# --- 1. commands leave the bounds ---------------------------------------------------------------


def test_an_impossible_encoder_reading_is_invalid_and_never_becomes_a_setpoint(tmp_path):
    """390 rad is inside the bus's encoder range but is -2.9 m of cable: with a hold on top
    (an e-stop), the hold's setpoint used to be reset to it."""
    rig = Rig(tmp_path)
    bad = nominal_encoders()
    bad[3] = 390.0
    try:
        rig.run(60)  # running
        rig.run(20, encoders=bad)
        rig.period(encoders=bad, extra=[codec.encode_estop(True, 7)])
        rig.run(20, encoders=bad)
        rig.period(encoders=bad, extra=[codec.encode_estop(False, 7, 1)])
        rig.run(60, encoders=bad)
    finally:
        rig.stop()
    ticks = rig.ticks()
    for t in ticks:
        for key in ("setpoint_m", "targets_m"):
            if t.get(key) is not None:
                assert _in_bounds(t[key]), (t["t"], key, min(t[key]), max(t[key]))
    broken = [t for t in ticks if t["t"] >= 1.26]
    assert broken and all(
        t["hold"] and any(f.startswith("invalid:3") for f in t["faults"]) for t in broken
    )
    # and from the tick that saw it on, the motors were only ever told to hold
    later = [d for k, d in rig.received if k >= 62 and d.kind == "motor_cmd"]
    assert later
    for d in later:
        _, hold = motor_velocities([d])
        slots = [int(n[len("velocity_") :]) for n in d.values if n.startswith("velocity_")]
        assert hold[slots].all()


def test_a_bundle_made_for_another_bar_length_is_refused(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(BUNDLE, bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    m["bar_length_m"] = 4.5  # edited: the bounds would scale to 3.4 m
    (bundle / "manifest.json").write_text(json.dumps(m))
    rig = Rig(tmp_path, bundle=bundle)
    try:
        rig.run(60)
    finally:
        rig.stop()
    ticks = rig.ticks()
    assert ticks and all(t["hold"] and "bundle" in t["faults"] for t in ticks)
    assert all(t.get("targets_m") is None for t in ticks)


# --- 2. any node commands the robot -----------------------------------------------------------


def test_an_estop_is_released_only_by_the_node_that_latched_it(tmp_path):
    rig = Rig(tmp_path)
    try:
        rig.run(40)
        rig.period(extra=[codec.encode_estop(True, 7)])
        rig.run(20)
        rig.period(extra=[codec.encode_estop(False, 9)])  # another node "releases" it
        rig.run(40)
        rig.period(extra=[codec.encode_estop(False, 7, 1)])  # the node that pressed it
        rig.run(60)
    finally:
        rig.stop()
    ticks = rig.ticks()
    latched = [t for t in ticks if 0.84 <= t["t"] < 2.04]
    assert latched and all(
        t["hold"] and any(f.startswith("estop") for f in t["faults"]) for t in latched
    )
    assert any(not t["hold"] for t in ticks if t["t"] >= 2.3), "released by its own node: runs"


@pytest.mark.parametrize("what", ["motor_cmd", "heartbeat"])
def test_a_command_the_service_did_not_send_is_a_fault_and_an_estop(tmp_path, what):
    """Frames the modules would act on (checked under the service's run nonce, which anyone on
    the bus can read from its heartbeat)."""
    rig = Rig(tmp_path)
    nonce = rig.svc.commander.nonce
    foreign = (
        codec.encode_motor_cmds(np.full(24, 10.0), np.zeros(24, bool), 0, nonce=nonce)
        if what == "motor_cmd"
        else [codec.encode_heartbeat(1, 5, 0, nonce=nonce)]
    )
    try:
        rig.run(40)
        rig.period(extra=foreign)
        rig.run(60)
    finally:
        rig.stop()
    ticks = rig.ticks()
    after = [t for t in ticks if t["t"] >= 0.86]
    assert after and all(
        t["hold"] and any(f.startswith("foreign_command") for f in t["faults"]) for t in after
    )
    estops = [d for k, d in rig.received if k > 40 and d.kind == "estop"]
    assert estops and all(d.values["active"] == 1 for d in estops), "the service e-stops the bus"


def _attack_frames(k: int) -> list[can.Message]:
    """What an attacker without the protocol sends every period: a heartbeat and full-speed
    commands to every module (the layout of docs/bus.md, no end-to-end protection)."""
    return [
        can.Message(arbitration_id=0x020, data=bytes([1, k & 0xFF, 0, 0]), is_extended_id=False)
    ] + [
        can.Message(
            arbitration_id=fid,
            data=(1000).to_bytes(2, "little", signed=True) * 4,
            is_extended_id=False,
        )
        for fid in range(0x080, 0x080 + MOTOR_FRAMES)
    ]


def test_the_modules_ignore_an_attacker_when_the_service_is_dead():
    pytest.importorskip("dartpy")
    from sim.hardware.robot_bus import RobotOnBus
    from sim.physics import terrain
    from sim.physics.episode import Episode
    from sim.physics.params import SimConfig

    ep = Episode(SimConfig(), terrain.flat())
    ep.reset(0)
    bus = can.Bus(interface="virtual", channel=f"dead-{time.monotonic_ns()}")
    robot = RobotOnBus(ep, bus)
    robot.start(wait_for_master_s=0)
    start = ep.physics.rest_m.copy()
    try:
        for k in range(100):  # 2 s: no onboard service, only the attacker
            robot.publish()
            for m in _attack_frames(k):
                robot.take(m)
            robot.advance()
    finally:
        bus.shutdown()
    moved = np.abs(ep.physics.rest_m - start).max()
    assert moved < 0.002, f"cables moved {100 * moved:.1f} cm"


def test_the_modules_ignore_an_attacker_while_the_service_holds(tmp_path):
    pytest.importorskip("dartpy")
    from sim.hil import run_hil

    moved: list[float] = []
    state: dict[str, object] = {}

    def attack(robot):
        if "receive" not in state:  # the attacker's frames land after the service's each period
            orig = robot.receive

            def receive(lockstep):
                orig(lockstep)
                if 2.0 <= robot.time_s < 4.0:
                    for m in _attack_frames(robot.period):
                        robot.bus.send(m)  # the service sees them
                        robot.take(m)  # and so do the modules

            state["receive"] = receive
            robot.receive = receive
        if abs(robot.time_s - 2.0) < 1e-9:
            state["start"] = robot.episode.physics.rest_m.copy()
        if abs(robot.time_s - 4.0) < 1e-9:
            moved.append(float(np.abs(robot.episode.physics.rest_m - state["start"]).max()))

    run_hil(
        seconds=5.0,
        bundle=str(tmp_path / "no-bundle"),  # the service holds (file fault)
        transport="virtual",
        out_dir=tmp_path,
        on_period=attack,
    )
    assert moved and moved[0] < 0.005, f"cables moved {100 * moved[0]:.1f} cm"


# --- 3. a flood starves the loop --------------------------------------------------------------


class _FloodBus:
    """A bus that, from ``start`` (monotonic) on, always has another garbage frame waiting
    (faster than any real bus); before it, an idle bus."""

    def __init__(self, start: float) -> None:
        self.n = 0
        self.start = start

    def recv(self, timeout=None):
        if time.monotonic() < self.start:
            time.sleep(min(timeout or 0.0, 0.002))
            return None
        self.n += 1
        return can.Message(
            arbitration_id=0x700 + self.n % 16, data=b"\xff" * 8, is_extended_id=False
        )

    def send(self, msg, timeout=None):
        pass

    def shutdown(self):
        pass


def test_a_flood_does_not_starve_the_control_tick_or_the_watchdog(tmp_path, monkeypatch):
    """1 s idle (the machine's own pace), then 2 s of a bus that always has another frame: the
    flood keeps at least 90 % of the ticks the same service made idle, and the watchdog pings
    never pause 0.5 s. Skipped, with the numbers, when the machine cannot keep the service's
    deadlines even before the flood (the test then says nothing about the flood)."""
    import onboard.busio as busio
    import onboard.service as service

    start = time.monotonic() + 1.5
    monkeypatch.setattr(busio, "open_bus", lambda cfg: _FloodBus(start))
    pings: list[float] = []
    monkeypatch.setattr(
        service,
        "sd_notify",
        lambda m: pings.append(time.monotonic()) if m == "WATCHDOG=1" else None,
    )
    svc = service.Service(
        parse_config(
            f'[bus]\ninterface = "virtual"\n[files]\nbundle = "{BUNDLE}"\n'
            f'[telemetry]\ndir = "{tmp_path / "tel"}"\nbus_log = false\n'
        )
    )
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    time.sleep(max(0.0, start - 1.0 - time.monotonic()))
    idle0 = svc.ticks
    time.sleep(max(0.0, start - time.monotonic()))
    idle = svc.ticks - idle0  # ticks in the 1 s before the flood
    time.sleep(2.0)
    flooded = svc.ticks - idle0 - idle
    svc.stop.set()
    th.join(5)
    assert not th.is_alive()
    before = [p for p in pings if start - 1.0 <= p < start]
    idle_gap = np.diff(before).max() if len(before) > 1 else np.inf
    if idle < 45 or idle_gap >= 0.25:
        pytest.skip(
            f"the machine keeps no deadlines before the flood: {idle} of 50 PID ticks "
            f"in 1 s, pings {idle_gap:.2f} s apart"
        )
    assert flooded >= 0.9 * 2 * idle, f"{flooded} PID ticks in 2 s of flood, {idle} in 1 s idle"
    during = [p for p in pings if start - 0.1 <= p <= start + 2.0]
    gaps = np.diff(during)
    assert len(during) >= 18 and gaps.max() < 0.5, (len(during), gaps.max() if len(gaps) else None)


# --- 4. NaN/inf configuration values switch safety off --------------------------------------


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[limits]\nstale_s = nan", "stale_s"),
        ("[limits]\nstale_s = inf", "stale_s"),
        ("[limits]\nrate_m_s = inf", "rate_m_s"),
        ("[limits]\nrate_m_s = 5.0", "rate_m_s"),
        ("[limits]\ndeadline_miss_periods = nan", "deadline_miss_periods"),
        ("[limits]\ndeadline_miss_periods = -1.0", "deadline_miss_periods"),
        ("[limits]\nrest_max_b = 1.4", "rest_max_b"),
        ("[limits]\nrest_min_b = 0.01", "rest_min_b"),
        ("[limits]\nrest_min_b = nan", "rest_min_b"),
        ("[limits]\nresume_ticks = 100000000", "resume_ticks"),
        ("[control]\nrate_hz = nan", "rate_hz"),
        ("[control]\npid_rate_hz = inf", "pid_rate_hz"),
        ("[control]\ndebounce = 100000", "debounce"),
        ("[files]\nretry_s = nan", "retry_s"),
        ("[files]\nretry_s = -1.0", "retry_s"),
        ("duration_s = nan", "duration_s"),
        ("duration_s = inf", "duration_s"),
        ("[bus]\nbitrate = 7", "bitrate"),
    ],
)
def test_a_non_finite_or_out_of_range_config_value_is_refused_by_name(toml, key):
    with pytest.raises(ValueError, match=key):
        parse_config(toml)


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("kp = 8", "kp = 1e9", "kp"),
        ("ki = 1", "ki = 1e6", "ki"),
        ("kd = 0", "kd = nan", "kd"),
        ("max_velocity_rad_s = 34", "max_velocity_rad_s = 1e5", "max_velocity_rad_s"),
        # physically wrong though finite: beyond the motor and the loop
        ("kp = 8", "kp = 100", "kp"),
        ("ki = 1", "ki = 100", "ki"),
        ("kd = 0", "kd = 10", "kd"),
        ("max_velocity_rad_s = 34", "max_velocity_rad_s = 100", "max_velocity_rad_s"),
        ("radius_m = 0.0089", "radius_m = inf", "radius_m"),
        ("radius_m = 0.0089", 'radius_m = "0.0089"', "radius_m"),
        ("length_at_zero_m = 1.5", "length_at_zero_m = nan", "length_at_zero_m"),
    ],
)
def test_a_bad_calibration_value_is_refused_by_name(old, new, key):
    from onboard.calibration_file import parse_calibration
    from onboard.errors import CalibrationFileError

    text = _nominal_calibration()
    assert old in text
    with pytest.raises(CalibrationFileError, match=key):
        parse_calibration(text.replace(old, new, 1))


# --- 5. files crash or erase ------------------------------------------------------------------


def test_an_unusable_telemetry_directory_does_not_stop_control(tmp_path):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("x")
    rig = Rig(tmp_path, telemetry_dir=blocker / "telemetry")
    try:
        for _ in range(40):
            got = rig.period()
            assert sum(d.kind == "motor_cmd" for d in got) == MOTOR_FRAMES
        assert rig.thread.is_alive()
        assert rig.svc.summary()["telemetry_faults"] >= 1
    finally:
        rig.stop()


def test_a_full_disk_does_not_stop_control(tmp_path, monkeypatch):
    import onboard.telemetry as telemetry

    real_init = telemetry.LineFile.__init__

    def full(self, path):  # every telemetry file is /dev/full: each write fails, ENOSPC
        real_init(self, Path("/dev/full"))

    monkeypatch.setattr(telemetry.LineFile, "__init__", full)
    rig = Rig(tmp_path)
    try:
        for _ in range(150):  # ~10,000 frames, more than any write buffer
            got = rig.period()
            assert sum(d.kind == "motor_cmd" for d in got) == MOTOR_FRAMES
        assert rig.thread.is_alive() and rig.error is None
        assert rig.svc.summary()["telemetry_faults"] >= 1
    finally:
        rig.stop()


def _write_calibration_with(path: Path, old: str, new: str) -> None:
    text = _nominal_calibration()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_a_wrongly_typed_calibration_value_is_a_file_fault_at_start(tmp_path):
    calib = tmp_path / "calibration.toml"
    _write_calibration_with(calib, "module = 0\n", 'module = 0\nresidual_m = "x"\n')
    rig = Rig(tmp_path, calibration=calib)
    try:
        rig.run(30)
    finally:
        rig.stop()
    ticks = rig.ticks()
    assert ticks and all(t["hold"] and "calibration" in t["faults"] for t in ticks)


def test_a_bad_calibration_written_mid_run_is_a_file_fault_and_a_good_one_recovers(tmp_path):
    calib = tmp_path / "calibration.toml"  # missing at start: a file fault, retried
    rig = Rig(tmp_path, calibration=calib)
    try:
        rig.run(20)
        _write_calibration_with(calib, "module = 0\n", "module = 0\nresidual_m = [[[1]]]\n")
        for _ in range(20):
            rig.period()
            time.sleep(0.005)  # the retry is on the wall clock (retry_s = 0.05)
        assert rig.thread.is_alive() and rig.error is None
        calib.write_text(_nominal_calibration())
        for _ in range(60):
            rig.period()
            time.sleep(0.002)
    finally:
        rig.stop()
    ticks = rig.ticks()
    assert all(t["hold"] for t in ticks if t["t"] < 0.8)
    assert any(not t["hold"] for t in ticks if t["t"] >= 1.0), "recovers with a good file"


def test_a_deeply_nested_manifest_is_a_file_fault(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(BUNDLE, bundle)
    (bundle / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    rig = Rig(tmp_path, bundle=bundle)
    try:
        rig.run(20)
    finally:
        rig.stop()
    ticks = rig.ticks()
    assert ticks and all(t["hold"] and "bundle" in t["faults"] for t in ticks)


def test_a_restart_keeps_the_previous_runs_telemetry(tmp_path):
    counts = []
    for _ in range(2):
        rig = Rig(tmp_path)
        try:
            rig.run(50)
        finally:
            rig.stop()
        counts.append(len(rig.ticks()))
    assert counts[0] >= 9 and counts[1] >= counts[0] + 9, counts
    logs = list((tmp_path / "telemetry").rglob("bus*.log"))
    assert len(logs) == 2 and all(p.stat().st_size > 0 for p in logs)


def test_sigterm_exits_within_two_seconds_with_a_stuck_telemetry_writer(tmp_path):
    tel = tmp_path / "telemetry"
    cfg = tmp_path / "service.toml"
    cfg.write_text(
        f'[bus]\ninterface = "virtual"\nchannel = "stuck-{time.monotonic_ns()}"\n'
        f'[files]\nbundle = "{BUNDLE}"\n[telemetry]\ndir = "{tel}"\n'
    )
    script = textwrap.dedent(
        f"""
        import builtins, threading
        real_open = builtins.open
        class Stuck:
            def __init__(self, *a, **k): pass
            def write(self, s): threading.Event().wait()
            def flush(self): threading.Event().wait()
            def close(self): pass
            def __enter__(self): return self
            def __exit__(self, *a): pass
        def stuck_open(file, mode="r", *a, **k):
            if {str(tel)!r} in str(file) and any(c in mode for c in "wax"):
                return Stuck()
            return real_open(file, mode, *a, **k)
        builtins.open = stuck_open
        from onboard.daemon import main
        raise SystemExit(main(["--config", {str(cfg)!r}, "--log-level", "ERROR"]))
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    time.sleep(3.0)  # running: its telemetry writer is stuck in a write
    assert proc.poll() is None, proc.communicate()
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail("SIGTERM did not end the service within 10 s")
    took = time.monotonic() - t0
    assert took < 2.0, f"SIGTERM took {took:.1f} s"


@pytest.mark.parametrize("how", ["dotdot", "symlink", "absolute"])
def test_a_manifest_cannot_name_a_file_outside_its_bundle(tmp_path, how):
    from onboard.bundle import load_bundle
    from onboard.errors import BundleError

    bundle = tmp_path / "bundle"
    shutil.copytree(BUNDLE, bundle)
    outside = tmp_path / "outside"
    outside.mkdir()
    (bundle / "policy.onnx").rename(outside / "policy.onnx")
    m = json.loads((bundle / "manifest.json").read_text())
    if how == "dotdot":
        m["files"]["policy"]["name"] = "../outside/policy.onnx"
    elif how == "absolute":
        m["files"]["policy"]["name"] = str(outside / "policy.onnx")
    else:
        (bundle / "policy.onnx").symlink_to(outside / "policy.onnx")
    (bundle / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="outside"):
        load_bundle(bundle)


# --- 6. the TCP hub ----------------------------------------------------------------------------


def test_a_client_that_stops_reading_does_not_stall_the_hub(tmp_path):
    hub = Hub().start()
    a, b = TcpHubBus(channel=hub.port), TcpHubBus(channel=hub.port)
    slow = socket.socket()
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect(("127.0.0.1", hub.port))  # never reads
    n, got = 400_000, [0]
    msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)

    def reader():
        end = time.monotonic() + 30
        while got[0] < n and time.monotonic() < end:
            if b.recv(timeout=0.5) is not None:
                got[0] += 1

    th = threading.Thread(target=reader, daemon=True)
    th.start()

    def send():  # 100,000 frames/s: eleven times the bus's line rate
        for _ in range(n // 1000):
            a.send_many([msg] * 1000)
            time.sleep(0.01)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    th.join(40)
    try:
        assert got[0] == n, f"{got[0]} of {n} frames relayed with a client that does not read"
        assert hub.dropped_slow == 1 and hub.clients == 2, (
            "the client that does not read is dropped"
        )
    finally:
        slow.close()
        a.shutdown()
        b.shutdown()
        hub.close()


def test_the_hub_survives_more_connections_than_select_can_watch():
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = 2 * 1100 + 200
    if soft < need:
        if hard != resource.RLIM_INFINITY and hard < need:
            pytest.skip(f"file descriptor limit {hard} < {need}")
        resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))
    hub = Hub().start()
    conns = []
    try:
        for _ in range(1100):
            conns.append(socket.create_connection(("127.0.0.1", hub.port)))
        time.sleep(0.5)
        a, b = TcpHubBus(channel=hub.port), TcpHubBus(channel=hub.port)
        a.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
        msg = b.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x42
        a.shutdown()
        b.shutdown()
    finally:
        for c in conns:
            c.close()
        hub.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


# --- 7. bad command-line input ----------------------------------------------------------------
