"""Property: whatever the bus says — impossible encoder values, fields at the limits of their
encoding, stale modules, e-stops and releases from random sources, foreign commands, garbage —
no command the service emits leaves the bounds (``docs/safety.md``). The frames go through the
service's own frame handling (``BusIO.handle``) into the sensor table and through the controller's
update, with the shipped bundle and the nominal calibration; no bus, no simulator."""

from __future__ import annotations

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.bus import codec
from onboard.bus.transport import BusConfig
from onboard.busio import BusIO
from onboard.calibration_file import load_calibration
from onboard.constants import HOLD_VELOCITY, ID_MOTOR_CMD, ID_STATE, N_MOTOR_FRAMES
from onboard.controller import Controller, TickInput
from onboard.safety import Bounds, FaultKind
from onboard.sensing import SensorTable
from tests.safety.rig import B, nominal_encoders, shipped_bundle

BOUNDS = Bounds.for_robot(B, 0.25, 0.75, 0.05)
VMAX = 34.0  # the nominal calibration's max_velocity_rad_s


def _controller() -> Controller:
    c = Controller(
        BOUNDS,
        0.02,
        rate_m_s=0.08,
        stale_s=0.1,
        resume_ticks=5,
        deadline_miss_periods=2.0,
        heading_rad=0.0,
        debounce=3,
    )
    c.set_calibration(load_calibration(None))
    c.set_bundle(shipped_bundle())
    return c


encoder = st.one_of(
    st.floats(-60.0, 420.0),  # the bus's range and beyond, impossible lengths included
    st.sampled_from([-214748.3648, 214748.3647, 0.0, 168.0, 400.0, -50.0]),  # encoding limits
    st.floats(30.0, 120.0),  # plausible readings (0.47..1.23 m), the policy's range and beyond
)
# a sequence is healthy steps (the modules report as before) with up to a dozen hazards at
# random steps, so that the robot also runs between them and the property is tested while it
# moves, not only in hold
DURATION = st.integers(1, 25)  # steps until the hazard is undone (the reading restored, the
# e-stop released by its own node, the foreign latch released by the operator)
hazard = st.one_of(
    st.tuples(st.just("encoder"), st.integers(0, 23), encoder, DURATION),
    st.tuples(st.just("silent"), st.sets(st.integers(0, 23), min_size=1, max_size=3)),
    st.tuples(st.just("estop"), st.integers(0, 255), DURATION),
    st.tuples(st.just("bad_release"), st.integers(0, 255), st.booleans()),
    st.tuples(st.just("foreign"), st.sampled_from(["motor_cmd", "heartbeat", "estop1"]), DURATION),
    st.tuples(st.just("garbage"), st.integers(0, 0x7FF), st.binary(max_size=8)),
    st.tuples(st.just("raw_state"), st.integers(0, 23), st.binary(min_size=8, max_size=8)),
    st.tuples(
        st.just("release"),
    ),
    st.tuples(st.just("late"), st.sampled_from([0.01, 0.05, 0.2])),
    st.tuples(st.just("tilt"), st.floats(-9.0, 9.0)),
)


@st.composite
def sequences(draw):
    n = draw(st.integers(60, 200))
    events = draw(st.lists(st.tuples(st.integers(0, n - 1), hazard), max_size=12))
    steps: list[tuple] = [("healthy",)] * n
    for k, h in events:
        steps[k] = h
    return steps


@settings(max_examples=60, deadline=None)
@given(sequences(), st.integers(0, 5))
def test_no_command_leaves_the_bounds(steps, seed):
    check_sequence(steps, seed)


def check_sequence(steps, seed) -> dict[str, int]:
    """Run the steps through the frame handling and the controller, checking every output;
    returns how many ticks ran and held."""
    ctrl = _controller()
    table = SensorTable()
    now = [0.0]
    io = BusIO(BusConfig("virtual", "property"), table, stamp=lambda d: now[0])
    rng = np.random.default_rng(seed)
    healthy = nominal_encoders(rng.uniform(0.7, 1.2, 24))
    enc = healthy.copy()
    tilt = 0.0
    counts = {"run": 0, "hold": 0}
    undo: dict[int, list[tuple]] = {}  # step -> what is undone then
    for k, s in enumerate(steps):
        t = 0.02 * k
        now[0] = t
        kind = s[0]
        silent: set[int] = set()
        extra: list[can.Message] = []
        late, release = 0.0, False
        for u in undo.pop(k, []):
            if u[0] == "restore":
                enc[u[1]] = healthy[u[1]]
            elif u[0] == "estop_release":  # the node that pressed it lets go
                extra.append(codec.encode_estop(False, u[1], k))
            elif u[0] == "operator":
                release = True
        if kind == "encoder":
            enc[s[1]] = s[2]
            undo.setdefault(k + s[3], []).append(("restore", s[1]))
        elif kind == "silent":
            silent = s[1]
        elif kind == "estop":
            extra.append(codec.encode_estop(True, s[1], k))
            if s[1] != 1:  # the service's own source: only the operator releases it
                undo.setdefault(k + s[2], []).append(("estop_release", s[1]))
            else:
                undo.setdefault(k + s[2], []).append(("operator",))
        elif kind == "bad_release":  # another node, or a corrupt frame, tries to release
            f = codec.encode_estop(False, s[1], k)
            if s[2]:
                f.data[-1] ^= 0x5A
            extra.append(f)
        elif kind == "foreign":
            undo.setdefault(k + s[2], []).append(("operator",))
            if s[1] == "motor_cmd":
                extra += codec.encode_motor_cmds(np.full(24, 30.0), np.zeros(24, bool), k)
            elif s[1] == "heartbeat":
                extra.append(codec.encode_heartbeat(1, k, 0))
            else:  # an ESTOP release claiming to be the service
                extra.append(codec.encode_estop(False, 1, k, release_all=True))
        elif kind == "garbage":
            extra.append(can.Message(arbitration_id=s[1], data=s[2], is_extended_id=False))
        elif kind == "raw_state":  # whatever the STATE encoding can carry
            extra.append(
                can.Message(arbitration_id=ID_STATE + s[1], data=s[2], is_extended_id=False)
            )
        elif kind == "release":
            release = True
        elif kind == "late":
            late = s[1]
        elif kind == "tilt":
            tilt = s[1]
        g = np.array([tilt, 0.0, 9.81])
        for m in range(24):
            if m in silent:
                continue
            io.handle(codec.encode_state(m, float(enc[m]), 0.0, 1, k))
            if k % 2 == 0:
                io.handle(codec.encode_accel(m, g, k))
                io.handle(codec.encode_gyro(m, np.zeros(3), k))
        for f in extra:
            io.handle(f)
        out = ctrl.update(
            TickInput(t=t, control=k % 5 == 0, late_s=late, operator_release=release), table
        )
        if release:
            table.estop_sources.clear()
        counts["hold" if out.hold else "run"] += 1
        v = out.velocity_rad_s
        assert v.shape == (24,) and np.all(np.isfinite(v)) and np.all(np.abs(v) <= VMAX + 1e-9)
        for arr in (out.setpoint_m, out.targets_m):
            if arr is not None:
                assert np.all(arr >= BOUNDS.lo_m - 1e-12) and np.all(arr <= BOUNDS.hi_m + 1e-12)
        if out.hold:
            assert np.all(v == 0.0)
        m = out.measured_m
        assert m is not None
        assert np.all(v[m >= BOUNDS.hi_m] >= 0.0), "lengthening a cable past its upper bound"
        assert np.all(v[m <= BOUNDS.lo_m] <= 0.0), "shortening a cable past its lower bound"
        if BOUNDS.implausible(m).any() or table.estop_sources:
            assert out.hold
        if any(f.kind is FaultKind.FOREIGN_COMMAND for f in out.faults):
            assert out.hold and out.estop
        # what goes on the bus: hold in every slot when holding, the velocities otherwise
        sent = {}
        for f in codec.encode_motor_cmds(v, np.full(24, out.hold), k):
            assert f.arbitration_id - ID_MOTOR_CMD in range(N_MOTOR_FRAMES)
            sent.update(codec.decode(f).values)
        for i in range(24):
            x = sent[f"velocity_{i:02d}"]
            if out.hold:
                assert x == HOLD_VELOCITY
            else:
                assert abs(x - v[i]) <= 0.005 + 1e-9
    return counts


def test_the_property_is_tested_while_the_robot_moves():
    """Without hazards the same sequence runs the robot (the property is not only checked in
    hold), and one impossible reading stops it."""
    counts = check_sequence([("healthy",)] * 120, 0)
    assert counts["run"] > 80, counts
    counts = check_sequence(
        [("healthy",)] * 60 + [("encoder", 5, 390.0, 1000)] + [("healthy",)] * 60, 0
    )
    assert 30 < counts["run"] < 60, counts
