"""Can the robot's own sensors tell, at rest, that one spool's calibration is 10 cm off?
(``docs/safety.md`` hazard 4; the numbers in ``results/safety/README.md``.)

For settled random resets of the simulated robot (validation seeds 4,000,100 + i), this predicts
the resting bars' tilts from the 24 rest lengths (a zero-gravity form-finding: rigid bars of
length b, cables k (L - L0)+, relaxed from the neutral shape while the rest lengths move to
theirs, then each of the 20 faces put down) and compares them with the simulator's settled bars,
the one attitude the accelerometers give of a bar whatever its yaw: the RMS tilt difference for
the face that fits best, with the true rest lengths and with one cable's 10 cm off either way.

    python scripts/shape_check_probe.py --resets 16
"""

from __future__ import annotations

import argparse

import numpy as np

from onboard.robot.topology import neutral_nodes, topology
from sim.physics import terrain
from sim.physics.episode import Episode
from sim.physics.params import SimConfig

TOPO = topology()


def form_find(rest_m: np.ndarray, b: float, k: float, pretension_n: float) -> np.ndarray:
    """Node positions ``[12, 3]`` of the zero-gravity equilibrium of ``rest_m`` (m)."""
    x = neutral_nodes(b).copy()
    start = np.full(24, np.sqrt(6) / 4 * b - pretension_n / k)
    v = np.zeros_like(x)
    a, c = TOPO.cables[:, 0], TOPO.cables[:, 1]
    ramp, settle = 3000, 3000
    for it in range(ramp + settle):
        s = min(1.0, it / ramp)
        r = (1 - s) * start + s * rest_m
        d = x[c] - x[a]
        length = np.linalg.norm(d, axis=1)
        f = (k * np.maximum(0.0, length - r) / length)[:, None] * d
        force = np.zeros_like(x)
        np.add.at(force, a, f)
        np.add.at(force, c, -f)
        v = 0.5 * v + force / (16 * k)
        x = x + v
        mid, u = 0.5 * (x[0::2] + x[1::2]), x[1::2] - x[0::2]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        x[0::2], x[1::2] = mid - 0.5 * b * u, mid + 0.5 * b * u
    return x


def tilts_deg(x: np.ndarray, up: np.ndarray, b: float) -> np.ndarray:
    return np.degrees(np.arcsin(np.clip((x[1::2] - x[0::2]) @ up / b, -1, 1)))


def best_face_error_deg(x: np.ndarray, measured_deg: np.ndarray, b: float) -> float:
    errs = []
    for i, j, m in TOPO.faces:
        n = np.cross(x[j] - x[i], x[m] - x[j])
        errs.append(np.sqrt(np.mean((tilts_deg(x, -n / np.linalg.norm(n), b) - measured_deg) ** 2)))
    return float(min(errs))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--resets", type=int, default=16)
    a = p.parse_args(argv)
    cfg = SimConfig()
    b, cable = cfg.robot.b, cfg.robot.cable
    ep = Episode(cfg, terrain.flat())
    rng = np.random.default_rng(1)
    good, bad = [], []
    for i in range(a.resets):
        truth = ep.reset(4_000_100 + i).truth
        measured = tilts_deg(truth.node_pos_m, np.array([0.0, 0.0, 1.0]), b)

        def err(rest: np.ndarray, measured: np.ndarray = measured) -> float:
            x = form_find(rest, b, cable.stiffness_n_m, cable.pretension_n)
            return best_face_error_deg(x, measured, b)

        good.append(err(truth.rest_length_m))
        for m in rng.choice(24, 2, replace=False):
            for off in (0.1, -0.1):
                rest = truth.rest_length_m.copy()
                rest[m] += off
                bad.append(err(rest))
        print(f"reset {i:2d}: true lengths {good[-1]:.2f} deg; one cable 10 cm off "
              + " ".join(f"{x:.2f}" for x in bad[-4:]))  # fmt: skip
    g, w = np.array(good), np.array(bad)
    print(
        f"shape-check: true lengths {g.min():.2f}-{g.max():.2f} deg (median {np.median(g):.2f}); "
        f"one cable 10 cm off {w.min():.2f}-{w.max():.2f} deg (median {np.median(w):.2f}); "
        f"10 cm off minus true, same reset: median {np.median(w.reshape(-1, 4) - g[:, None]):+.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
