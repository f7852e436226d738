"""Render a rollout so a person can watch it: ``python -m sim.render --terrain rough --out r.gif``.

Draws bars (thick, one colour each), cables (thin grey), the bottom triangle (filled: blue for
Delta, orange for Lambda), the CoM track, the waypoints (hit: green, missed: red, active: black
ring, pending: grey) and the terrain around the robot. Writes a GIF (Pillow) or, for a ``.png``
output, a strip of still frames.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.robot.topology import DELTA, topology

BAR_COLOURS = ["tab:red", "tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:olive"]


@dataclass(frozen=True, eq=False)
class Frame:
    """What is drawn for one instant."""

    time_s: float
    node_pos_m: np.ndarray  # [12, 3]
    bottom_face: int
    active_waypoint: int
    rest_m: np.ndarray | None = None  # [24] the cables' rest lengths (an MCAP's colours)

    @classmethod
    def of(cls, episode: Any, step: Any) -> Frame:
        """What ``step`` of ``episode`` shows (its true state, the active waypoint)."""
        t = step.truth
        return cls(t.time_s, t.node_pos_m.copy(), t.bottom_face, episode.tracker.active,
                   t.rest_length_m.copy())  # fmt: skip


@dataclass(frozen=True, eq=False)
class Recording:
    frames: Sequence[Frame]
    waypoints: np.ndarray  # [n, 2]
    events: Sequence[tuple[float, int, str]]
    terrain: object  # sim.physics.terrain.Terrain
    title: str = ""


def record(
    episode: object,
    controller: Callable[[Any], np.ndarray],
    seconds: float,
    every: int = 2,
    on_step: Callable[[float], None] | None = None,
) -> Recording:
    """Run ``controller(step) -> target_rest_m`` on a reset ``episode`` and keep every n-th frame,
    for ``seconds`` or until every waypoint is resolved (as ``toolchain.evaluate.run_trial``);
    ``on_step(simulated seconds)`` after each control step (progress)."""
    from sim.physics.episode import Episode

    assert isinstance(episode, Episode) and episode.last is not None
    frames = []
    step = episode.last
    n = round(seconds / episode.cfg.control_dt_s)
    for i in range(n + 1):
        done = i == n or episode.tracker.finished
        if i % every == 0 or done:
            frames.append(Frame.of(episode, step))
        if done:
            break
        step = episode.step(controller(step))
        if on_step is not None:
            on_step(step.truth.time_s)
    return Recording(frames, episode.tracker.points, list(episode.tracker.events), episode.terrain)


def _draw(ax: Any, rec: Recording, fr: Frame, track: np.ndarray) -> None:
    topo = topology()
    q = fr.node_pos_m
    com = q.mean(axis=0)
    ax.cla()
    r = 2.0
    terr: Any = rec.terrain
    xs = np.linspace(com[0] - r, com[0] + r, 25)
    ys = np.linspace(com[1] - r, com[1] + r, 25)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = terr.height(X, Y)
    ax.plot_surface(X, Y, Z, color="0.8", alpha=0.5, linewidth=0, shade=True)
    for a, b in topo.cables:
        ax.plot(*q[[a, b]].T, color="0.45", lw=0.8)
    for k, (a, b) in enumerate(topo.bars):
        ax.plot(*q[[a, b]].T, color=BAR_COLOURS[k], lw=4)
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    tri = q[topo.faces[fr.bottom_face]]
    colour = "tab:blue" if topo.face_type[fr.bottom_face] == DELTA else "tab:orange"
    ax.add_collection3d(Poly3DCollection([tri], facecolor=colour, alpha=0.6))
    status = {i: e for _, i, e in rec.events}
    wp = rec.waypoints
    near = np.flatnonzero(np.hypot(*(wp - com[:2]).T) < 2.5 * r)
    for i in near:
        z = float(terr.height(wp[i, 0], wp[i, 1]))
        kind = status.get(int(i))
        colour = "tab:green" if kind == "hit" else "tab:red" if kind == "miss" else "0.5"
        marker = "o" if int(i) != fr.active_waypoint else "X"
        size = 40 if int(i) != fr.active_waypoint else 90
        ax.scatter(
            [wp[i, 0]],
            [wp[i, 1]],
            [z + 0.02],
            color=colour if marker == "o" else "k",
            s=size,
            marker=marker,
        )
    if len(track) > 1:
        ax.plot(
            track[:, 0],
            track[:, 1],
            np.full(len(track), 0.02) + terr.height(track[:, 0], track[:, 1]),
            "k--",
            lw=1,
        )
    ax.set_xlim(com[0] - r, com[0] + r)
    ax.set_ylim(com[1] - r, com[1] + r)
    ax.set_zlim(com[2] - r, com[2] + r)
    ax.set_box_aspect((1, 1, 1))
    for axis in "xyz":
        getattr(ax, f"set_{axis}label")(f"{axis} (m)", fontsize=7, labelpad=-4)
    ax.tick_params(labelsize=6, pad=0)
    kind = "Delta" if topo.face_type[fr.bottom_face] == DELTA else "Lambda"
    ax.set_title(f"{rec.title}\nt = {fr.time_s:5.1f} s, bottom {kind} {fr.bottom_face}", fontsize=8)


def _legend(fig: Any) -> None:
    """What the colours and markers mean, once per figure."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [
        Patch(color="tab:blue", alpha=0.6, label="bottom face: Delta"),
        Patch(color="tab:orange", alpha=0.6, label="bottom face: Lambda"),
        Line2D([], [], color="0.45", lw=0.8, label="cable"),
        Line2D([], [], color="k", ls="--", lw=1, label="CoM track"),
        Line2D([], [], color="k", marker="X", ls="", label="active waypoint"),
        Line2D([], [], color="tab:green", marker="o", ls="", label="hit"),
        Line2D([], [], color="tab:red", marker="o", ls="", label="missed"),
        Line2D([], [], color="0.5", marker="o", ls="", label="pending"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=7, frameon=False)


def render(
    rec: Recording, out: Path, fps: int = 5, on_frame: Callable[[int], None] | None = None
) -> Path:
    """Write ``rec`` to ``out`` (.gif animation, or .png strip of up to 6 frames)."""
    from onboard.plotting import pyplot

    plt = pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    coms = np.array([f.node_pos_m.mean(axis=0) for f in rec.frames])
    if out.suffix.lower() == ".png":
        idx = np.unique(np.linspace(0, len(rec.frames) - 1, min(6, len(rec.frames))).astype(int))
        fig = plt.figure(figsize=(3.2 * len(idx), 4.0))
        for n, i in enumerate(idx):
            ax = fig.add_subplot(1, len(idx), n + 1, projection="3d")
            _draw(ax, rec, rec.frames[i], coms[: i + 1])
        fig.tight_layout(rect=(0, 0.1, 1, 1))
        _legend(fig)
        fig.savefig(out, dpi=80)
        plt.close(fig)
        return out
    fig = plt.figure(figsize=(5, 5.6))
    ax = fig.add_axes((0.0, 0.12, 1.0, 0.78), projection="3d")  # room above for the title
    _legend(fig)

    def update(i: int) -> list[Any]:
        if on_frame is not None:
            on_frame(i + 1)
        _draw(ax, rec, rec.frames[i], coms[: i + 1])
        return []

    anim = FuncAnimation(fig, update, frames=len(rec.frames), blit=False)
    anim.save(out, writer=PillowWriter(fps=fps), dpi=70)
    plt.close(fig)
    return out


def _policy(
    a: argparse.Namespace,
) -> tuple[Callable[[np.ndarray], np.ndarray], Any, Any, str]:
    """The reduced policy ``y -> u``, its frame rule, its stall rule and a name, of ``--bundle``
    (its policy and its manifest's rules), ``--policy`` (an ONNX policy, Eq. 10, no stall rule)
    or ``--quickstep`` (a JSON shape and its frame rule, no stall rule)."""
    import json

    from onboard.bundle import load_bundle, onnx_policy
    from onboard.robot.selection import SelectionRule

    if a.bundle:
        bundle = load_bundle(a.bundle)
        return bundle.policy, bundle.selection, bundle.stall, Path(a.bundle).name
    if a.policy:
        policy = onnx_policy(Path(a.policy).read_bytes())
        return policy, SelectionRule(), None, Path(a.policy).stem
    q = json.loads(Path(a.quickstep).read_text())
    u = np.asarray(q["u_bar_b"], dtype=np.float64)
    rule = SelectionRule.from_dict(q.get("selection"))
    return (lambda _y: u), rule, None, Path(a.quickstep).stem


def _driver(a: argparse.Namespace, ep: Any) -> tuple[Callable[[Any], np.ndarray], str]:
    """What drives the rendered robot: a bundle, policy or QuickStep on the simulator's true
    state (``onboard.robot.layout.act`` in the frame its rule selects, the goal from the
    waypoints: what ``toolchain eval`` rolls out), or, with none of them, random shapes (a new
    one every 2 s)."""
    b = ep.cfg.robot.b
    if a.bundle or a.policy or a.quickstep:
        from onboard.bundle import policy_layout
        from onboard.robot.layout import act, extra_inputs
        from onboard.robot.remap import candidates
        from onboard.robot.selection import Selector
        from onboard.robot.stall import StallKick

        policy, rule, own_stall, name = _policy(a)
        layout = policy_layout(Path(a.policy).read_bytes()) if a.policy else 1
        selector = Selector(rule)
        stall = getattr(a, "stall_kick", None) or own_stall  # --stall-kick, or the bundle's
        kick = StallKick(stall) if stall is not None else None
        if kick is not None:
            name += ", stall kick"

        def drive(step: Any) -> np.ndarray:
            t, goal = step.truth, ep.goal_direction()
            if kick is not None:
                goal = kick.direction(t.bottom_face, goal)
            h = selector.choose(candidates(t.node_pos_m), goal)
            extra = extra_inputs(layout, h, t.node_pos_m, t.node_vel_m_s)
            return act(policy, h, t.rest_length_m, t.bar_omega_rad_s, goal, b, extra)[2]

        return drive, name
    rng = np.random.default_rng(a.seed)
    shape = {"u": rng.uniform(0.3, 0.7, 24) * b, "n": 0}

    def random_shapes(_: object) -> np.ndarray:
        shape["n"] += 1
        if shape["n"] % 20 == 0:
            shape["u"] = rng.uniform(0.3, 0.7, 24) * b
        return np.asarray(shape["u"])

    return random_shapes, "random shapes"


def write_mcap(
    rec: Recording,
    out: Path,
    rest_range_m: tuple[float, float],
    heading_rad: float | None = None,
) -> int:
    """The recording as an MCAP scene (``onboard.mcap_export.export_scene``): the terrain under
    the track (3 m around it) once, the waypoints, then the robot at every kept frame (with an
    arrow for a constant-heading task's ``heading_rad``)."""
    import time

    from onboard.mcap_export import Truth, export_scene
    from sim.physics.terrain import triangles

    q = np.array([f.node_pos_m for f in rec.frames])
    com = q.mean(axis=1)
    pad = 3.0
    box = (com[:, 0].min() - pad, com[:, 0].max() + pad, com[:, 1].min() - pad,
           com[:, 1].max() + pad)  # fmt: skip
    terr: Any = rec.terrain
    wp = np.asarray(rec.waypoints, dtype=float)
    if wp.size:
        wp = np.column_stack([wp[:, :2], terr.height(wp[:, 0], wp[:, 1]) + 0.1])
    truth = Truth(
        t_s=np.array([f.time_s for f in rec.frames]),
        node_pos_m=q,
        rest_m=np.array(
            [f.rest_m if f.rest_m is not None else np.full(24, np.nan) for f in rec.frames]
        ),  # fmt: skip
        heading_rad=heading_rad,
        waypoints=wp if wp.size else None,
        ground=triangles(terr, box),
        rest_range_m=rest_range_m,
        bottom_face=np.array([f.bottom_face for f in rec.frames]),
    )
    return export_scene(out, truth, time.time())


def _parser() -> argparse.ArgumentParser:
    from onboard import cli
    from sim.physics import terrain as terrains
    from sim.physics.params import SYSTEMS

    p = cli.ArgumentParser(
        prog="python -m sim.render",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--terrain", default="flat", choices=["flat", "rough", "ascent"])
    p.add_argument(
        "--slope", type=cli.number(0.0, 45.0), default=25.0, help="ascent incline, degrees"
    )
    p.add_argument(
        "--rough-slope",
        type=cli.number(0.0, 80.0, lo_open=True),
        default=terrains.ROUGH_MEAN_SLOPE_DEG,
        metavar="DEG",
        help="rough: the mean facet slope (default 44, the paper's; as toolchain eval's)",
    )
    p.add_argument(
        "--rough-field",
        type=cli.reasoned(terrains.parse_rough_field),
        default=None,
        metavar="GRID,CORR,FINE",
        help="rough: another field (grid m, correlation length m, share of the 0.25 m "
        "component; default the shipped one; as toolchain eval's, docs/sim.md)",
    )
    p.add_argument("--system", type=str.lower, choices=sorted(SYSTEMS), default="normal")
    p.add_argument("--seconds", type=cli.number(0.0, 3600.0, lo_open=True), default=10.0)
    p.add_argument(
        "--seed",
        type=cli.integer(0, 2**32 - 1),
        default=0,
        help="the trial's reset seed (toolchain eval's trial i uses 1,000,000 + i)",
    )
    p.add_argument(
        "--terrain-seed",
        type=cli.integer(0, 2**32 - 1),
        default=0,
        help="the Rough mesh's seed (default 0, as toolchain eval's --terrain-seed)",
    )
    p.add_argument(
        "--every", type=cli.integer(1, 1000), default=2, help="keep every n-th control step"
    )
    p.add_argument("--out", type=Path, default=Path("out/rollout.gif"), help=".gif or .png")
    who = p.add_mutually_exclusive_group()
    who.add_argument(
        "--bundle", type=cli.bundle_dir, help="drive the robot with a bundle's policy (true state)"
    )
    who.add_argument("--policy", type=cli.policy_file, help="drive it with a policy .onnx")
    who.add_argument("--quickstep", type=cli.existing_file, help="drive it with a QuickStep JSON")
    cli.add_stall_kick(p, "with a controller:", "; a bundle's own rule is used without it")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.add_argument(
        "--mcap",
        type=cli.output_file,
        default=None,
        metavar="FILE",
        help="also write the trial as MCAP: the terrain, the waypoints and a 3D scene a kept "
        "step (the telemetry extra)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    from onboard import cli
    from sim.physics import terrain as terrains
    from sim.physics.episode import Episode
    from sim.physics.params import SimConfig, system

    p = _parser()
    a = p.parse_args(argv)
    if a.terrain != "rough" and (
        a.rough_field is not None or a.rough_slope != terrains.ROUGH_MEAN_SLOPE_DEG
    ):
        p.error("--rough-slope and --rough-field need --terrain rough")
    ground = terrains.make(a.terrain, a.terrain_seed, a.slope, a.rough_slope, a.rough_field)
    ep = Episode(SimConfig(system=system(a.system)), ground)
    ep.reset(a.seed)  # the terrain's own task: on Ascent, the Ascent task as eval runs it
    drive, name = _driver(a, ep)
    sim_p = cli.Progress("sim.render: simulating", a.seconds, " s", enabled=not a.no_progress)
    rec = record(ep, drive, a.seconds, a.every, on_step=sim_p.update)
    sim_p.close()
    rec = Recording(
        rec.frames, rec.waypoints, rec.events, rec.terrain, f"{name}, {a.terrain}/{a.system}"
    )
    hits = sum(1 for _, _, e in rec.events if e == "hit")
    draw_p = cli.Progress(
        f"sim.render: drawing {a.out}", len(rec.frames), " frames", enabled=not a.no_progress
    )
    written = render(rec, a.out, on_frame=draw_p.update)
    draw_p.close()
    print(f"wrote {written} ({hits} hits, {len(rec.events) - hits} misses)")
    if a.mcap is not None:
        n = write_mcap(rec, a.mcap, ep.cfg.robot.rest_bounds_m)
        print(f"wrote {a.mcap} ({n} scenes on the terrain; Foxglove's 3D panel)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
