"""Simulator throughput benchmark: ``python -m sim.bench``.

Flat / Normal at the default physics step (`--compare-terrain rough`: also Rough, as a ratio). The robot is reset (seed 0) and driven for ``--steps``
control steps with a fixed, seeded sequence of random shape commands (a new one every second).

* ``control_steps_per_s``: control steps per second of the full ``Episode.step`` (cables, actuators,
  sensors, ground truth, waypoints, divergence checks).
* ``overhead_ratio``: time inside ``world.step`` / full step time. The same run is repeated from the
  same saved state with a timer around each ``world.step`` call; runs are bitwise deterministic, so
  both see the same trajectory and the same contacts. Each is run three times, alternating, and
  the fastest of each kept. (A loop of bare ``world.step`` calls alone
  would let the unstrung bars collapse and measure different contacts; it is printed for
  information as ``bare_loop_us``.)
* The second line runs the same benchmark in two processes at once.
* ``--compare-tubes``: the same runs with the end caps alone in contact (the bars' tube capsules
  off), as the ratio of the rates with and without them.

Ratios are measured within one run; absolute numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from onboard import cli
from sim.physics import terrain as terrains
from sim.physics.episode import Episode
from sim.physics.params import SimConfig


def _commands(steps: int, b: float) -> np.ndarray:
    rng = np.random.default_rng(1)
    every = 10
    shapes = rng.uniform(0.35, 0.7, size=(steps // every + 1, 24)) * b
    return np.repeat(shapes, every, axis=0)[:steps]


def _alternate(
    ep: Episode, cmds: np.ndarray, restore: Callable[[], None], repeats: int
) -> tuple[list[float], list[float], list[np.ndarray]]:
    """A (uninstrumented) and B (timing each ``world.step``) alternate ``repeats`` times from the
    same state; returns A's wall times, B's time inside ``world.step`` and every run's final
    positions (the fastest of each is kept by the caller: robust to a shared machine's stalls)."""
    ph = ep.physics
    world = ph.world
    inner = world.step
    perf = time.perf_counter
    spent = 0.0

    class Timed:
        """Stands in for the world and times each ``world.step`` call."""

        def step(self) -> None:
            nonlocal spent
            t = perf()
            inner()
            spent += perf() - t

        def __getattr__(self, name: str) -> object:
            return getattr(world, name)

    full_runs, world_runs, ends = [], [], []
    for _ in range(repeats):
        restore()
        t0 = perf()
        for u in cmds:
            ep.step(u)
        full_runs.append(perf() - t0)
        ends.append(ph.generalized()[0].copy())
        restore()
        spent = 0.0
        ph.world = Timed()
        try:
            for u in cmds:
                ep.step(u)
        finally:
            ph.world = world
        world_runs.append(spent)
        ends.append(ph.generalized()[0].copy())
    return full_runs, world_runs, ends


def run(
    steps: int,
    physics_dt_s: float,
    repeats: int = 3,
    terrain: str = "flat",
    tube_radius_m: float | None = None,
) -> dict[str, float]:
    """``tube_radius_m``: the bars' contact capsules (None: the default; 0: end caps only)."""
    cfg = SimConfig(physics_dt_s=physics_dt_s)
    if tube_radius_m is not None:
        bar = replace(cfg.robot.bar, tube_radius_m=tube_radius_m)
        cfg = replace(cfg, robot=replace(cfg.robot, bar=bar))
    ep = Episode(cfg, terrains.make(terrain, seed=0))
    ep.reset(seed=0)
    ph = ep.physics
    saved = (*ph.generalized(), ph.rest_m.copy(), ph.target_m.copy())
    cmds = _commands(steps, cfg.robot.b)

    def restore() -> None:
        ph.set_state(saved[0], saved[1], saved[2], saved[3])

    full_runs, world_runs, ends = _alternate(ep, cmds, restore, repeats)
    full_s, spent = min(full_runs), min(world_runs)
    same = all(np.array_equal(ends[0], e) for e in ends)

    # bare loop for information (no cables: the bars collapse, contacts differ)
    restore()
    n = steps * cfg.substeps
    inner = ph.world.step
    t0 = time.perf_counter()
    for _ in range(n):
        inner()
    bare_s = time.perf_counter() - t0
    return {
        "control_steps_per_s": steps / full_s,
        "overhead_ratio": spent / full_s,
        "world_step_us": spent / n * 1e6,
        "full_physics_step_us": full_s / n * 1e6,
        "bare_loop_us": bare_s / n * 1e6,
        "deterministic": float(same),
    }


def _worker(args: tuple[int, float]) -> dict[str, float]:
    return run(*args)


def main(argv: list[str] | None = None) -> int:
    p = cli.ArgumentParser(
        prog="python -m sim.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--steps",
        type=cli.integer(1, 1_000_000),
        default=300,
        help="control steps per run (default 300 = 30 s simulated)",
    )
    p.add_argument(
        "--physics-dt",
        type=cli.number(1e-4, 0.01),
        default=SimConfig().physics_dt_s,
        help="physics step, s (0.0001..0.01)",
    )
    p.add_argument("--no-parallel", action="store_true", help="skip the two-process line")
    p.add_argument(
        "--compare-terrain",
        choices=[t for t in terrains.TERRAINS if t != "flat"],
        help="also run on this terrain (seed 0) and print its steps/s next to Flat's, as a ratio",
    )
    p.add_argument(
        "--compare-tubes",
        action="store_true",
        help="also run Flat (and --compare-terrain) with the end caps alone in contact (no tube "
        "capsules) and print the rate with the tubes over the rate without",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    a = p.parse_args(argv)
    say = cli.Progress("sim.bench", 0, enabled=not a.no_progress).stage
    say(f"Flat, {a.steps} control steps, the fastest of 3 runs ...")
    one = run(a.steps, a.physics_dt)
    print(
        f"detail: world_step_us={one['world_step_us']:.1f} full_physics_step_us={one['full_physics_step_us']:.1f} "
        f"bare_loop_us={one['bare_loop_us']:.1f} same_trajectory_both_runs={bool(one['deterministic'])}"
    )
    if not a.no_parallel:
        say("the same in two processes at once ...")
        t0 = time.perf_counter()
        with mp.get_context("spawn").Pool(2) as pool:
            both = pool.map(_worker, [(a.steps, a.physics_dt)] * 2)
        wall = time.perf_counter() - t0
        total = sum(r["control_steps_per_s"] for r in both)
        print(
            f"sim-2proc: control_steps_per_s={total:.0f} speedup={total / one['control_steps_per_s']:.2f} "
            f"(per process {both[0]['control_steps_per_s']:.0f}, {both[1]['control_steps_per_s']:.0f}; wall {wall:.1f} s incl. start-up)"
        )
    rates = {"flat": one["control_steps_per_s"]}
    if a.compare_terrain:
        say(f"{a.compare_terrain} ...")
        other = run(a.steps, a.physics_dt, terrain=a.compare_terrain)
        rates[a.compare_terrain] = other["control_steps_per_s"]
        print(
            f"sim-{a.compare_terrain}: control_steps_per_s={other['control_steps_per_s']:.0f} "
            f"ratio_to_flat={other['control_steps_per_s'] / one['control_steps_per_s']:.2f} "
            f"world_step_us={other['world_step_us']:.1f}"
        )
    if a.compare_tubes:
        for name, rate in rates.items():
            say(f"{name} without the tube capsules ...")
            bare = run(a.steps, a.physics_dt, terrain=name, tube_radius_m=0.0)
            print(
                f"sim-{name}-no-tubes: control_steps_per_s={bare['control_steps_per_s']:.0f} "
                f"tubes_ratio={rate / bare['control_steps_per_s']:.2f}"
            )
    print(
        f"sim: control_steps_per_s={one['control_steps_per_s']:.0f} overhead_ratio={one['overhead_ratio']:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
