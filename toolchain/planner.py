"""A traversability oracle: receding-horizon planning on the simulator itself (beyond the paper).

Not a product controller (the robot has no simulator of itself to plan in): an upper bound of
what a policy can do on our physics at a planning budget, which tells a learning gap from a
physics gap (``docs/training.md``, "The planner"). Each control step, or every ``replan`` steps,
it copies the trial's whole state into a planning world of its own (``Physics.snapshot`` and
``restore``; the trial's own world is never restored, so the trial is a plain one) and improves
a residual sequence ``r`` ``[horizon, 24]`` (units of b, physical cable order) added to a base
controller's targets, ``target_t = base(x_t) + r_t``, the base run closed-loop in the planning
world: ``iterations`` rounds of ``samples`` sequences ``r + eps`` (``eps`` smooth Gaussian noise
of ``std_b``, as the rollouts' exploration noise), each scored by the Eq. 15 cost per step toward
the waypoint's direction of the moment; the cheapest run is kept, and with more than one round
the next round samples around their weighted average under the KL trust region of the
simulator C-step (``toolchain.gps.sampling.kl_weights``), which is run too. The trial then
runs the plan's first ``replan`` residuals; the plan is shifted and its tail filled with zeros
(the base alone), the warm start of the next replan.

The planning world restores without a fresh collision detector (``fresh_contacts=False``): a
fresh one on the Rough mesh costs 42 ms and 18 MB that the process never frees
(``docs/platform-facts.md``), and the plan only needs a close model; the statistics report how
close (``predicted`` against ``realised``, the cost the trial's next steps had).

Budget per replan: ``PlannerConfig.runs_per_replan`` runs of ``horizon`` control steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.robot.layout import rest_lengths_to_action
from sim.physics.episode import Episode
from toolchain.controllers import (
    ControllerSpec,
    ControllerStats,
    Decision,
    ReducedController,
    SimulatorSpec,
)
from toolchain.gps.sampling import kl_weights
from toolchain.rollout import smooth_noise


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's budget and step (module docstring)."""

    samples: int = 16  # sequences per round
    iterations: int = 1  # rounds per replan
    horizon: int = 10  # control steps planned ahead (the C-step's t_sub)
    replan: int = 1  # control steps run from each plan
    std_b: float = 0.04  # the sequences' noise, units of b (the simulator C-step's)
    smooth_steps: float = 3.0
    kl: float = 1.0  # nats
    v_star_m_s: float = 0.8  # Eq. 15's target speed (the C-step's)
    w_vertical: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("samples", "iterations", "horizon", "replan"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"planner {name} must be at least 1")
        if self.replan > self.horizon:
            raise ValueError(
                f"planner replan ({self.replan} steps) must not exceed its horizon "
                f"({self.horizon} steps)"
            )

    @property
    def runs_per_replan(self) -> int:
        """The current plan, each round's samples, and each round's mean after the first."""
        return 1 + self.iterations * self.samples + (self.iterations if self.iterations > 1 else 0)

    def as_dict(self) -> dict[str, float]:
        from dataclasses import asdict

        return asdict(self)


def cost(v: np.ndarray, goal: np.ndarray, cfg: PlannerConfig) -> float:
    """Eq. 15 for the CoM velocity ``v`` ``[3]`` (world) and the commanded direction ``[2]``
    (W = diag(1, 1, w_vertical) is the same in every frame Eq. 10 picks: turns about the
    vertical and reflections)."""
    e = v - cfg.v_star_m_s * np.array([goal[0], goal[1], 0.0])
    return float(e[0] ** 2 + e[1] ** 2 + cfg.w_vertical * e[2] ** 2)


class Planner:
    """The oracle around ``base`` (a ``ReducedController`` on the true state) in the episode
    ``ep``'s world; ``model_base``, a second instance of the same controller, is the one the
    planning world runs (its frame rule's memory is the trial's business). A
    ``toolchain.controllers.Controller``."""

    sensor_periods = 1

    def __init__(
        self, base: ReducedController, model_base: ReducedController, ep: Any, cfg: PlannerConfig
    ) -> None:
        if ep.gap is not None:
            raise ValueError("the planner plans on the nominal simulator: no --perturb")
        self.base, self.model_base, self.ep, self.cfg = base, model_base, ep, cfg
        self.model = Episode(ep.cfg, ep.terrain)  # the planning world (its physics only)
        self.b = ep.cfg.robot.b
        self.layout = base.layout
        self.count = {"replans": 0, "runs": 0, "steps": 0, "diverged": 0}
        self.predicted: list[float] = []  # each replan's planned cost per step of its first
        self.realised: list[float] = []  # ``replan`` steps, and what the trial got there
        self.reset()

    def reset(self) -> None:
        self.base.reset()
        self.rng = np.random.default_rng([self.cfg.seed, 23])
        self.plan = np.zeros((self.cfg.horizon, 24))
        self.k = 0  # steps run of the current plan
        self._pending: list[float] = []
        self._goal: np.ndarray | None = None

    def _run(self, state: np.ndarray, goal: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """Per-step costs of ``residual`` over the horizon from ``state`` in the planning world
        (inf from a divergence on)."""
        from sim.physics.errors import SimulationDiverged

        ph, out = self.model.physics, np.full(len(residual), np.inf)
        ph.restore(state, fresh_contacts=False)
        self.model_base.reset()
        self.count["runs"] += 1
        for t, r in enumerate(residual):
            truth = self.model.truth()
            base = self.model_base.decide_on(truth, goal)
            target = np.clip(base.target_rest_m / self.b + r, REST_MIN_B, REST_MAX_B) * self.b
            try:
                ph.step(target)
            except SimulationDiverged:
                self.count["diverged"] += 1
                return out
            self.count["steps"] += 1
            out[t] = cost(ph.nodes()[1].mean(axis=0), goal, self.cfg)
        return out

    def _replan(self, goal: np.ndarray) -> None:
        cfg = self.cfg
        state = self.ep.physics.snapshot()
        mean = self.plan
        per_step = self._run(state, goal, mean)
        best, best_cost = mean, float(per_step.mean())
        best_steps = per_step
        for _ in range(cfg.iterations):
            eps = np.stack(
                [smooth_noise(self.rng, cfg.horizon, 24, cfg.std_b, cfg.smooth_steps)
                 for _ in range(cfg.samples)]
            )  # fmt: skip
            seqs = mean[None] + eps
            runs = [self._run(state, goal, s) for s in seqs]
            costs = np.array([r.mean() for r in runs])
            k = int(np.argmin(costs))
            if costs[k] < best_cost:
                best, best_cost, best_steps = seqs[k], float(costs[k]), runs[k]
            w = kl_weights(costs, cfg.kl)
            if w.any():
                mean = np.einsum("k,kti->ti", w, seqs)
                if cfg.iterations > 1:  # (one round: the plan is the cheapest sequence)
                    c = self._run(state, goal, mean)
                    if c.mean() < best_cost:
                        best, best_cost, best_steps = mean, float(c.mean()), c
        self.count["replans"] += 1
        self.plan = best
        self.predicted.append(float(np.mean(best_steps[: cfg.replan])))

    def decide(self, step: Any, goal_dir: np.ndarray) -> Decision:
        if self._goal is not None:  # the step just run, toward the direction it was planned for
            self._pending.append(cost(step.truth.com_vel_m_s, self._goal, self.cfg))
        if self.k == 0:
            if self._pending:  # what the trial got from the last plan's steps
                self.realised.append(float(np.mean(self._pending)))
                self._pending = []
            self._goal = np.asarray(goal_dir, dtype=np.float64).copy()
            self._replan(self._goal)
        d = self.base.decide(step, goal_dir)
        target = np.clip(d.target_rest_m / self.b + self.plan[self.k], REST_MIN_B, REST_MAX_B)
        self.k += 1
        if self.k >= self.cfg.replan:  # shift: the next plan starts where this one ends
            r = self.cfg.replan
            self.plan = np.concatenate([self.plan[r:], np.zeros((r, 24))])
            self.k = 0
        # the action as the base's frame writes it (a rollout adds its noise to it)
        u = rest_lengths_to_action(target * self.b, d.remap, self.b)
        return Decision(d.remap, d.observation, u, target * self.b)

    def sense(self, step: Any) -> None:
        """Nothing: it decides on the simulator's state at the tick."""

    def stats(self) -> ControllerStats:
        """The base's kicks, and the planning budget spent and how well the planning world
        predicted the trial (the mean cost per step of each plan's steps, planned and as the
        trial ran them)."""
        p, r = np.array(self.predicted[: len(self.realised)]), np.array(self.realised)
        ok = np.isfinite(p) & np.isfinite(r)
        extra = {
            **{k: float(v) for k, v in self.count.items()},
            "predicted_cost": float(p[ok].mean()) if ok.any() else float("nan"),
            "realised_cost": float(r[ok].mean()) if ok.any() else float("nan"),
        }
        return ControllerStats(kicks=self.base.kicks, extra=extra)


def add_options(p: Any) -> None:
    """``toolchain eval``'s planner options (an ``argparse`` parser)."""
    from onboard import cli

    p.add_argument(
        "--planner",
        type=cli.integer(1, 1024),
        default=None,
        metavar="SAMPLES",
        help="the traversability oracle (toolchain/planner.py; not a product controller): plan "
        "on the simulator itself, SAMPLES sequences a round, around the controller given; "
        "an upper bound of a policy at that budget. It costs about --planner-iterations x "
        "(SAMPLES + 1) x --planner-horizon / --planner-replan simulated steps per control step",
    )
    p.add_argument(
        "--planner-horizon", type=cli.integer(1, 100), default=10, help="control steps (10)"
    )
    p.add_argument(
        "--planner-replan",
        type=cli.integer(1, 100),
        default=1,
        help="control steps run from each plan (1)",
    )
    p.add_argument("--planner-iterations", type=cli.integer(1, 20), default=1, help="rounds (1)")


@dataclass(frozen=True)
class PlannerSpec(ControllerSpec):
    """The oracle with the budget ``config`` around the controller ``inner`` (simulator
    sensing), which it builds twice: the trial's and the planning world's."""

    config: PlannerConfig
    inner: SimulatorSpec

    def build(self, ep: Episode) -> Planner:
        b = ep.cfg.robot.b
        return Planner(self.inner.reduced(b), self.inner.reduced(b), ep, self.config)

    def as_tuple(self) -> tuple[str, object]:
        return ("planner", (self.config.as_dict(), self.inner.as_tuple()))


def wrap(a: Any, spec: ControllerSpec) -> ControllerSpec:
    """``spec`` inside the planner when ``--planner`` is given (``ValueError``: a bad budget)."""
    if getattr(a, "planner", None) is None:
        return spec
    try:
        cfg = PlannerConfig(
            samples=a.planner, horizon=a.planner_horizon, replan=a.planner_replan,
            iterations=a.planner_iterations,
        )  # fmt: skip
    except ValueError as err:  # PlannerConfig's own checks, said against the options
        raise ValueError(f"--planner: {err}") from err
    if not isinstance(spec, SimulatorSpec):
        raise ValueError("--planner runs on the simulator's state, not with --onboard-sensing")
    return PlannerSpec(cfg, spec)
