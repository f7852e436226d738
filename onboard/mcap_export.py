"""A service run as MCAP, for the robotics tools (Foxglove, the ``mcap`` CLI and readers): the
run's ``ticks.jsonl`` and ``bus.log`` as channels, and, where the true state is known (the
simulator: ``sim.hil``, ``sim.render``), a 3D scene a tick. ``docs/telemetry.md`` lists the
channels. ``python -m onboard.mcap_export RUN_DIR`` converts a run written before (the JSONL
stays the service's own record: a line file survives a power cut, an unfinished MCAP does not).

Needs the package's ``telemetry`` extra (``foxglove-sdk``, imported only here and in
``onboard.foxglove_live``); the onboard service itself does not.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.constants import BAR_LENGTH_M
from onboard.extras import require
from onboard.robot.topology import DELTA, neutral_nodes, topology

TOPIC_TICK = "/superball/tick"  # every ticks.jsonl record (10 Hz), its JSON Schema
TOPIC_FAULTS = "/superball/faults"  # foxglove.Log: a fault appearing (WARNING) or clearing (INFO)
TOPIC_RAW = "/can/raw"  # every bus.log frame as it was on the wire
TOPIC_DECODED = "/can/decoded"  # every well-formed frame decoded (onboard.bus.codec)
TOPIC_SCENE = "/superball/scene"  # foxglove.SceneUpdate a tick: bars, cables, bottom face, ...
TOPIC_ESTIMATE = "/superball/estimate"  # foxglove.SceneUpdate a tick: what the service believes
FRAME_ID = "world"
ESTIMATE_FRAME_ID = "estimate"  # the estimate's own frame: the robot's, not placed in the world

RAW_SCHEMA = {
    "title": "superball.CanFrame",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "description": "arbitration id"},
        "extended": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "data": {"type": "string", "description": "payload, hex"},
        "direction": {"enum": ["rx", "tx"], "description": "received or sent by the service"},
    },
    "required": ["id", "data", "direction"],
}
DECODED_SCHEMA = {
    "title": "superball.DecodedFrame",
    "type": "object",
    "properties": {
        "id": {"type": "integer"},
        "kind": {"enum": ["state", "accel", "gyro", "motor_cmd", "heartbeat", "estop"]},
        "module": {"type": "integer", "description": "module, command group, or -1"},
        "values": {"type": "object", "additionalProperties": {"type": "number"}},
        "direction": {"enum": ["rx", "tx"]},
    },
    "required": ["id", "kind", "module", "values"],
}


@dataclass
class Truth:
    """The true state at each of a run's times (the simulator's): what the scene shows."""

    t_s: np.ndarray  # (n,) on the run's clock (a tick's ``t``)
    node_pos_m: np.ndarray  # (n, 12, 3)
    rest_m: np.ndarray  # (n, 24)
    heading_rad: float | None = None  # a commanded world heading, drawn as an arrow
    waypoints: np.ndarray | None = None  # (k, 2) or (k, 3)
    ground: tuple[np.ndarray, np.ndarray] | None = None  # triangles: points (m, 3), indices (3j,)
    rest_range_m: tuple[float, float] = (0.485, 1.455)  # cable colours: blue short .. red long
    bottom_face: np.ndarray | None = None  # (n,) the face each time lies on
    extra: dict[str, Any] = field(default_factory=dict)

    def at(self, t: float) -> int:
        """The index of the time nearest ``t``."""
        return int(np.clip(np.searchsorted(self.t_s, t - 1e-9), 0, len(self.t_s) - 1))


def _ns(unix_s: float) -> int:
    return int(round(unix_s * 1e9))


def _schema_for_ticks() -> dict[str, Any]:
    """docs/telemetry.schema.json in a checkout; outside one the record's title alone."""
    path = Path(__file__).resolve().parents[1] / "docs" / "telemetry.schema.json"
    try:
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    except (OSError, ValueError):
        return {"title": "superball.Tick", "type": "object"}


def _colour(v: float) -> Any:
    from foxglove.messages import Color

    if not np.isfinite(v):  # no value (a cable whose module is silent): grey
        return Color(r=0.6, g=0.6, b=0.6, a=1.0)
    v = float(np.clip(v, 0.0, 1.0))
    return Color(r=v, g=0.25, b=1.0 - v, a=1.0)


def _heading_entity(stamp: Any, com: np.ndarray, h: float) -> Any:
    """The commanded heading as a green arrow from the CoM, on the ground."""
    from foxglove.messages import ArrowPrimitive, Color, Pose, Quaternion, SceneEntity, Vector3

    arrow = ArrowPrimitive(
        pose=Pose(
            position=Vector3(x=float(com[0]), y=float(com[1]), z=0.05),
            orientation=Quaternion(x=0.0, y=0.0, z=float(np.sin(h / 2)), w=float(np.cos(h / 2))),
        ),
        shaft_length=1.0, shaft_diameter=0.04, head_length=0.25, head_diameter=0.12,
        color=Color(r=0.0, g=0.6, b=0.0, a=1.0),
    )  # fmt: skip
    return SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id="heading", arrows=[arrow])


def _waypoints_entity(stamp: Any, w: np.ndarray) -> Any:
    """The task's waypoints ``[n, 2 or 3]`` as dark spheres."""
    from foxglove.messages import Color, Pose, Quaternion, SceneEntity, SpherePrimitive, Vector3

    spheres = [
        SpherePrimitive(
            pose=Pose(
                position=Vector3(
                    x=float(x[0]), y=float(x[1]), z=float(x[2]) if len(x) > 2 else 0.0
                ),
                orientation=Quaternion(w=1.0),
            ),
            size=Vector3(x=0.2, y=0.2, z=0.2),
            color=Color(r=0.1, g=0.1, b=0.1, a=0.8),
        )
        for x in w
    ]
    return SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id="waypoints", spheres=spheres)


def scene_update(
    t_unix_s: float,
    node_pos_m: np.ndarray,
    rest_m: np.ndarray,
    bottom: int | None,
    truth: Truth,
    frame_id: str = FRAME_ID,
) -> Any:
    """One ``foxglove.SceneUpdate``: the 6 bars, the 24 cables coloured by rest length (blue
    shortest .. red longest of the robot's range), the bottom face (orange Delta, blue Lambda),
    and the heading arrow and waypoints when there are any, in ``frame_id``."""
    from foxglove.messages import (
        Color,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        SceneEntity,
        SceneUpdate,
        Timestamp,
        TriangleListPrimitive,
    )

    topo = topology()
    sec = int(t_unix_s)
    stamp = Timestamp(sec, int(round((t_unix_s - sec) * 1e9)) % 1_000_000_000)
    q = np.asarray(node_pos_m, dtype=float)

    def p(i: int) -> Any:
        return Point3(x=float(q[i, 0]), y=float(q[i, 1]), z=float(q[i, 2]))

    bars = LinePrimitive(
        type=LinePrimitiveLineType.LineList, thickness=0.05, color=Color(r=0.2, g=0.2, b=0.2, a=1.0),
        points=[p(int(n)) for bar in topo.bars for n in bar],
    )  # fmt: skip
    lo, hi = truth.rest_range_m
    shades = [_colour((float(r) - lo) / (hi - lo)) for r in rest_m]
    cables = LinePrimitive(
        type=LinePrimitiveLineType.LineList, thickness=0.012,
        points=[p(int(n)) for cable in topo.cables for n in cable],
        colors=[c for c in shades for _ in (0, 1)],
    )  # fmt: skip
    entity = {"bars": SceneEntity(timestamp=stamp, frame_id=frame_id, id="bars", lines=[bars]),
              "cables": SceneEntity(timestamp=stamp, frame_id=frame_id, id="cables", lines=[cables])}  # fmt: skip
    if bottom is not None and bottom >= 0:
        delta = int(topo.face_type[bottom]) == DELTA
        tri = TriangleListPrimitive(
            points=[p(int(n)) for n in topo.faces[bottom]],
            color=Color(r=1.0, g=0.55, b=0.0, a=0.6) if delta else Color(r=0.1, g=0.4, b=1.0, a=0.6),
        )  # fmt: skip
        entity["bottom"] = SceneEntity(
            timestamp=stamp, frame_id=frame_id, id="bottom_face", triangles=[tri]
        )
    if truth.heading_rad is not None:
        entity["heading"] = _heading_entity(stamp, q.mean(axis=0), truth.heading_rad)
    if truth.waypoints is not None and len(truth.waypoints):
        entity["waypoints"] = _waypoints_entity(stamp, np.asarray(truth.waypoints, dtype=float))
    return SceneUpdate(entities=list(entity.values()))


_ESTIMATE = Truth(t_s=np.zeros(1), node_pos_m=np.zeros((1, 12, 3)), rest_m=np.zeros((1, 24)))


def resting_on(face: int, b: float = BAR_LENGTH_M) -> np.ndarray:
    """The neutral shape (``onboard.robot.topology.neutral_nodes``) turned so that ``face`` lies
    flat on the ground (z = 0), its outward normal down: ``[12, 3]`` metres."""
    q = neutral_nodes(b)
    a, b2, c3 = q[topology().faces[face]]
    n = np.cross(b2 - a, c3 - a)  # the face's plane, turned outward (away from the centre)
    n = n / np.linalg.norm(n) * np.sign(n @ (a + b2 + c3))
    down = np.array([0.0, 0.0, -1.0])
    axis, c = np.cross(n, down), float(n @ down)
    if np.linalg.norm(axis) < 1e-12:  # already down (or straight up: turn about x)
        rot = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:  # Rodrigues: the rotation taking n onto down
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + k + k @ k / (1.0 + c)
    q = q @ rot.T
    q[:, 2] -= q[:, 2].min()
    return q


def estimate_update(record: dict[str, Any], t_unix_s: float) -> Any | None:
    """What the service believes at a tick, as a ``foxglove.SceneUpdate`` in the frame
    ``estimate``: the neutral shape resting on the debounced bottom face (``mu``), the cables
    coloured by their measured rest lengths (grey where a module is silent). The service
    estimates the bottom face and the rest lengths, not the robot's 3D shape or its place, so
    the bars are the neutral ones: a picture of the belief, not of the robot. None before the
    service has a bottom face."""
    mu = record.get("mu")
    if not isinstance(mu, int) or not 0 <= mu < 20:
        return None
    measured = record.get("measured_m")
    rest = np.full(24, np.nan)
    if isinstance(measured, list) and len(measured) == 24:
        rest = np.array([float(v) if isinstance(v, int | float) else np.nan for v in measured])
    return scene_update(t_unix_s, resting_on(mu), rest, mu, _ESTIMATE, ESTIMATE_FRAME_ID)


def ground_update(truth: Truth, t_unix_s: float) -> Any | None:
    """The terrain as one triangle list (once, at the start), or None without one."""
    if truth.ground is None:
        return None
    from foxglove.messages import (
        Color,
        Point3,
        SceneEntity,
        SceneUpdate,
        Timestamp,
        TriangleListPrimitive,
    )

    pts, idx = truth.ground
    tri = TriangleListPrimitive(
        points=[Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in pts],
        indices=[int(i) for i in idx],
        color=Color(r=0.55, g=0.5, b=0.4, a=1.0),
    )
    sec = int(t_unix_s)
    return SceneUpdate(
        entities=[
            SceneEntity(
                timestamp=Timestamp(sec, 0), frame_id=FRAME_ID, id="terrain", triangles=[tri]
            )  # fmt: skip
        ]
    )


def _bus_frames(path: Path) -> Iterator[Any]:
    import can

    if path.is_file():
        yield from can.LogReader(str(path))


def _log_faults(
    channel: Any, rec: dict[str, Any], before: set[str], now: set[str], t: float
) -> int:
    """Each fault appearing at tick ``rec`` (WARNING, with its detail) or clearing (INFO) as a
    ``foxglove.Log`` at ``t``; the messages logged."""
    from foxglove.messages import Log, LogLevel, Timestamp

    sec = int(t)
    stamp = Timestamp(sec, int(round((t - sec) * 1e9)) % 1_000_000_000)
    detail = rec.get("fault_detail") or {}
    for f in sorted(now - before):
        channel.log(Log(timestamp=stamp, level=LogLevel.Warning, name="superball-onboard",
                        message=f"fault {f}: {detail.get(f.split(':')[0], '')}".rstrip(": ")),
                    log_time=_ns(t))  # fmt: skip
    for f in sorted(before - now):
        channel.log(Log(timestamp=stamp, level=LogLevel.Info, name="superball-onboard",
                        message=f"fault {f} cleared"), log_time=_ns(t))  # fmt: skip
    return len(now - before) + len(before - now)


def export_run(run_dir: Path, out: Path, truth: Truth | None = None) -> dict[str, int]:
    """Write ``out`` from the service run in ``run_dir`` (``ticks.jsonl``, ``bus.log``,
    ``run.json``); the messages written per topic."""
    require_telemetry("python -m onboard.mcap_export")
    import foxglove
    from foxglove.channels import LogChannel, SceneUpdateChannel

    from onboard.bus import codec

    run_dir = Path(run_dir)
    info = json.loads((run_dir / "run.json").read_text())
    epoch = float(info.get("clock_epoch_unix_s", 0.0))  # runs before it: stamps from 0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    counts = {TOPIC_TICK: 0, TOPIC_FAULTS: 0, TOPIC_RAW: 0, TOPIC_DECODED: 0, TOPIC_SCENE: 0,
              TOPIC_ESTIMATE: 0}  # fmt: skip
    try:
        ticks = foxglove.Channel(TOPIC_TICK, schema=_schema_for_ticks(), context=ctx)
        faults = LogChannel(TOPIC_FAULTS, context=ctx)
        raw = foxglove.Channel(TOPIC_RAW, schema=RAW_SCHEMA, context=ctx)
        decoded = foxglove.Channel(TOPIC_DECODED, schema=DECODED_SCHEMA, context=ctx)
        scene = SceneUpdateChannel(TOPIC_SCENE, context=ctx) if truth is not None else None
        estimate = SceneUpdateChannel(TOPIC_ESTIMATE, context=ctx)
        if truth is not None and scene is not None:
            g = ground_update(truth, epoch)
            if g is not None:
                scene.log(g, log_time=_ns(epoch))
        active: set[str] = set()
        lines = (run_dir / "ticks.jsonl").read_text().splitlines()
        for line in lines:
            rec = json.loads(line)
            t = epoch + float(rec["t"])
            ticks.log(rec, log_time=_ns(t))
            counts[TOPIC_TICK] += 1
            belief = estimate_update(rec, t)
            if belief is not None:
                estimate.log(belief, log_time=_ns(t))
                counts[TOPIC_ESTIMATE] += 1
            now = set(rec.get("faults") or ())
            counts[TOPIC_FAULTS] += _log_faults(faults, rec, active, now, t)
            active = now
            if scene is not None and truth is not None:
                i = truth.at(float(rec["t"]))
                bottom = None if truth.bottom_face is None else int(truth.bottom_face[i])
                scene.log(
                    scene_update(t, truth.node_pos_m[i], truth.rest_m[i], bottom, truth),
                    log_time=_ns(t),
                )
                counts[TOPIC_SCENE] += 1
        for msg in _bus_frames(run_dir / "bus.log"):
            t_ns = _ns(float(msg.timestamp))
            direction = "rx" if msg.is_rx else "tx"
            raw.log(
                {"id": int(msg.arbitration_id), "extended": bool(msg.is_extended_id),
                 "remote": bool(msg.is_remote_frame), "data": bytes(msg.data).hex().upper(),
                 "direction": direction},
                log_time=t_ns,
            )  # fmt: skip
            counts[TOPIC_RAW] += 1
            d = codec.decode(msg)
            if isinstance(d, codec.Decoded):
                values = {k: float(v) for k, v in d.values.items() if np.isfinite(v)}
                decoded.log(
                    {"id": int(msg.arbitration_id), "kind": d.kind, "module": int(d.module),
                     "values": values, "direction": direction},
                    log_time=t_ns,
                )  # fmt: skip
                counts[TOPIC_DECODED] += 1
    finally:
        writer.close()
    return counts


def export_scene(out: Path, truth: Truth, epoch_s: float) -> int:
    """Write ``out`` holding the scene alone (a simulated trial: ``sim.render --mcap``): the
    terrain once, then a SceneUpdate at each of the truth's times; the scenes written."""
    require_telemetry("an MCAP of a trial (sim.render --mcap)")
    import foxglove
    from foxglove.channels import SceneUpdateChannel

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    try:
        scene = SceneUpdateChannel(TOPIC_SCENE, context=ctx)
        g = ground_update(truth, epoch_s)
        if g is not None:
            scene.log(g, log_time=_ns(epoch_s))
        for i, t in enumerate(truth.t_s):
            bottom = None if truth.bottom_face is None else int(truth.bottom_face[i])
            now = epoch_s + float(t)
            scene.log(
                scene_update(now, truth.node_pos_m[i], truth.rest_m[i], bottom, truth),
                log_time=_ns(now),
            )
    finally:
        writer.close()
    return len(truth.t_s)


def require_telemetry(what: str) -> None:
    require("telemetry", what=what)


def main(argv: list[str] | None = None) -> int:
    import argparse

    from onboard import cli

    p = cli.ArgumentParser(
        prog="python -m onboard.mcap_export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", type=cli.existing_dir, help="a run folder (telemetry/run-NNNN)")
    p.add_argument("--out", type=cli.output_file, help="MCAP to write (default RUN/run.mcap)")
    a = p.parse_args(argv)
    if not (a.run / "ticks.jsonl").is_file() or not (a.run / "run.json").is_file():
        p.error(f"{a.run} holds no service run (ticks.jsonl and run.json)")
    out = a.out or a.run / "run.mcap"
    counts = export_run(a.run, out)
    print(f"wrote {out}: " + " ".join(f"{k}={v}" for k, v in counts.items() if v))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
