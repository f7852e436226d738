"""Seeded rollouts with smooth exploration noise (paper Sec. 6.3), recorded for training and for
the classifier.

Noise: white Gaussian noise per cable, smoothed over time with a Gaussian kernel (``smooth_steps``
standard deviation, 3 control steps = 0.3 s by default), rescaled to a standard deviation of
``amplitude_b`` (0.08 b) and multiplied by one U(0, 1) factor per rollout; it is added to the
reduced action before H^-1, as the policy's own output would be.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.features import FILTER_RATE_HZ, GravityFilter
from onboard.robot.layout import OBS_DIMS, action_to_rest_lengths
from sim.physics.episode import Episode
from sim.physics.errors import SimulationDiverged
from toolchain.controllers import Controller

NOISE_AMPLITUDE_B = 0.08
SENSE_SUBSTEPS = round(FILTER_RATE_HZ / 10.0)  # sensor readings per 10 Hz control period


def smooth_noise(
    rng: np.random.Generator, steps: int, dim: int, amplitude: float, smooth_steps: float = 3.0
) -> np.ndarray:
    """``[steps, dim]`` temporally smooth Gaussian noise with standard deviation ``amplitude``."""
    if amplitude == 0.0 or steps == 0:
        return np.zeros((steps, dim))
    half = int(np.ceil(3 * smooth_steps))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / smooth_steps) ** 2)
    white = rng.normal(size=(steps + 2 * half, dim))
    out = np.stack([np.convolve(white[:, i], k, mode="valid") for i in range(dim)], axis=1)
    return out / out.std() * amplitude if out.std() > 0 else out


@dataclass(frozen=True, eq=False)
class Rollout:
    """One recorded rollout of T control steps (arrays indexed by step; states have T + 1)."""

    seed: int
    noise_scale: float
    obs: np.ndarray  # [T, 45] (layouts 2 and 3: [T, 47], [T, 57])
    action: np.ndarray  # [T, 24] reduced action applied (policy + noise), units of b
    j: np.ndarray  # [T] selected relabeling
    face: np.ndarray  # [T + 1] true bottom face
    node_pos: np.ndarray  # [T + 1, 12, 3]
    node_vel: np.ndarray  # [T + 1, 12, 3]
    bar_omega: np.ndarray  # [T + 1, 6, 3]
    rest: np.ndarray  # [T + 1, 24]
    goal: np.ndarray  # [T, 2] commanded direction
    # [T + 1, 72] classifier features (onboard.features.GravityFilter over the readings taken
    # every control period / sense_substeps; the service's rate is sense_substeps=SENSE_SUBSTEPS)
    features: np.ndarray
    hits: int
    misses: int
    diverged: bool
    # a controller with its own estimate of the frame (onboard sensing): the frame each step's
    # observation and action are in ([T] Remap), and whether the policy had an observation
    # ([T] bool); None: the controller used the true state's frame (``j``)
    policy_frames: tuple[Any, ...] | None = None
    observed: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return len(self.obs)


def collect(
    ep: Episode,
    ctrl: Controller,
    seed: int,
    steps: int,
    noise_b: float = NOISE_AMPLITUDE_B,
    sense_substeps: int = 1,
) -> Rollout:
    """Reset with ``seed`` (on Ascent, with the Ascent task's uphill waypoints) and run ``steps``
    control steps of ``ctrl`` plus smooth noise.
    ``sense_substeps`` > 1 reads the sensors that many times per control period (the physics
    is the same) and runs the classifier's filter on every reading, as the service does at its
    PID rate (``SENSE_SUBSTEPS``; the kNN's training data). A controller with a
    ``sensor_periods`` rate (``toolchain.onboard_eval``) gets ``sense`` after each of those
    slices, and its frames are recorded (``Rollout.policy_frames``)."""
    rng = np.random.default_rng([seed, 7])
    scale = float(rng.uniform())
    noise = scale * smooth_noise(rng, steps, 24, noise_b)
    step = ep.reset(seed)  # the terrain's own task: on Ascent, the Ascent task as eval runs it
    ctrl.reset()
    b = ep.cfg.robot.b
    periods = ctrl.sensor_periods
    if periods > 1:
        sense_substeps = periods
    if ep.cfg.substeps % sense_substeps:
        raise ValueError(f"{ep.cfg.substeps} physics steps do not split into {sense_substeps}")
    chunk = ep.cfg.substeps // sense_substeps
    sense_dt = chunk * ep.cfg.physics_dt_s
    grav = GravityFilter()
    obs, act, js, goal, frames, seen = [], [], [], [], [], []
    truths = [step.truth]
    feats = [grav.update(step.sensors.accel_m_s2, step.sensors.gyro_rad_s, sense_dt).ravel()]
    diverged = False
    for t in range(steps):
        g = ep.goal_direction()
        d = ctrl.decide(step, g)
        u = np.clip(d.reduced_action + noise[t], REST_MIN_B, REST_MAX_B)
        target = action_to_rest_lengths(u, d.remap, b)
        try:
            for _ in range(sense_substeps):
                step = ep.step(target, physics_steps=chunk)
                up = grav.update(step.sensors.accel_m_s2, step.sensors.gyro_rad_s, sense_dt)
                if periods > 1:
                    ctrl.sense(step)
        except SimulationDiverged:
            diverged = True
            break
        obs.append(d.observation)
        act.append(u)
        js.append(d.remap.j)
        frames.append(d.remap)
        seen.append(d.observed)
        goal.append(g)
        truths.append(step.truth)
        feats.append(up.ravel())
    return Rollout(
        seed=seed,
        noise_scale=scale,
        obs=np.array(obs, dtype=np.float32).reshape(-1, OBS_DIMS[ctrl.layout]),
        action=np.array(act).reshape(-1, 24),
        j=np.array(js, dtype=np.int64),
        face=np.array([t.bottom_face for t in truths]),
        node_pos=np.array([t.node_pos_m for t in truths]),
        node_vel=np.array([t.node_vel_m_s for t in truths]),
        bar_omega=np.array([t.bar_omega_rad_s for t in truths]),
        rest=np.array([t.rest_length_m for t in truths]),
        goal=np.array(goal).reshape(-1, 2),
        features=np.array(feats, dtype=np.float32),
        hits=ep.tracker.hits,
        misses=ep.tracker.misses,
        diverged=diverged,
        policy_frames=tuple(frames) if periods > 1 else None,
        observed=np.array(seen, dtype=bool) if periods > 1 else None,
    )
