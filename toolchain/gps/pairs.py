"""The S-step's training pairs (Alg. 2, line 10; Eq. 14): each C-step start's observation with
its improved action, written in the frame the policy saw, and the same pairs in the other
frames of the bottom triangle (SameTri) or of its neighbour (NeighborTri); for the simulator
C-step's trajectory labels, the states its improved runs reach."""

from __future__ import annotations

import numpy as np

from onboard.constants import BAR_LENGTH_M
from onboard.robot.layout import (
    OBS_DIMS,
    build_observation,
    extra_inputs,
    rest_lengths_to_action,
)
from onboard.robot.remap import neighbor_tri, reduce_cables, restore_cables, same_tri, select
from toolchain.gps.config import GpsConfig
from toolchain.gps.cstep import Improvement, Labels
from toolchain.gps.reduce import Samples
from toolchain.rollout import Rollout

B = BAR_LENGTH_M


def duplicates(
    rollouts: list[Rollout],
    r_idx: np.ndarray,
    t_idx: np.ndarray,
    u_star: np.ndarray,
    precision: np.ndarray | None = None,
    same: bool = True,
    neighbor: bool = False,
    layout: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each (y, u*) of rollout ``r_idx``'s step ``t_idx`` again in other frames (Eq. 14):
    ``duplicates_at`` on the recorded states."""
    at = [(rollouts[int(r)], int(t)) for r, t in zip(r_idx, t_idx, strict=True)]
    return duplicates_at(
        np.array([ro.node_pos[t] for ro, t in at]).reshape(-1, 12, 3),
        np.array([ro.node_vel[t] for ro, t in at]).reshape(-1, 12, 3),
        np.array([ro.rest[t] for ro, t in at]).reshape(-1, 24),
        np.array([ro.bar_omega[t] for ro, t in at]).reshape(-1, 6, 3),
        np.array([ro.goal[t] for ro, t in at]).reshape(-1, 2),
        u_star, precision, same, neighbor, layout,
    )  # fmt: skip


def duplicates_at(
    node_pos: np.ndarray,
    node_vel: np.ndarray,
    rest: np.ndarray,
    bar_omega: np.ndarray,
    goal: np.ndarray,
    u_star: np.ndarray,
    precision: np.ndarray | None = None,
    same: bool = True,
    neighbor: bool = False,
    layout: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Each (y, u*) of the states ``node_pos``... (``[m, ...]``; ``u_star`` in each state's
    Eq. 10 frame) again in other frames (Eq. 14): SameTri (the other frames of the same
    triangle) and/or NeighborTri (the frames of the neighbouring triangle nearest the CoM).
    ``precision`` ``[m, 24, 24]`` is relabelled with its action; ``layout``: the observation's
    (2 and 3: with each frame's extra inputs). Returns (y, u, precision)."""
    ys, us, ps = [], [], []
    order = np.arange(24)
    for i, (q, g, u) in enumerate(zip(node_pos, goal, u_star, strict=True)):
        h = select(q, g)
        phys = restore_cables(order, h)  # physical cable of each reduced slot
        frames = (same_tri(q, h) if same else ()) + (neighbor_tri(q, h) if neighbor else ())
        for h2 in frames:
            perm = reduce_cables(phys, h2)  # slot of u behind each slot of the duplicate
            extra = extra_inputs(layout, h2, q, node_vel[i])
            ys.append(build_observation(h2, rest[i], bar_omega[i], g, B, extra))
            us.append(u[perm])
            if precision is not None:
                ps.append(precision[i][np.ix_(perm, perm)])
    y = np.array(ys, dtype=np.float32).reshape(-1, OBS_DIMS[layout])
    return y, np.array(us).reshape(-1, 24), (np.array(ps).reshape(-1, 24, 24) if ps else None)


def label_pairs(
    lab: Labels, precision: np.ndarray | None, cfg: GpsConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The S-step pairs of the simulator C-step's trajectory labels (``cstep.Labels``): each
    reached state's observation in the frame the policy chooses there (Eq. 10) and the
    commanded targets written in that frame, with their start's ``precision`` ``[m, 24, 24]``
    (or None), plus the SameTri/NeighborTri duplicates."""
    ys, us = [], []
    for i in range(len(lab.point)):
        h = select(lab.node_pos[i], lab.goal[i])
        extra = extra_inputs(cfg.observation_layout, h, lab.node_pos[i], lab.node_vel[i])
        ys.append(build_observation(h, lab.rest[i], lab.bar_omega[i], lab.goal[i], B, extra))
        us.append(rest_lengths_to_action(lab.target_m[i], h, B))
    y = np.array(ys, dtype=np.float32).reshape(-1, OBS_DIMS[cfg.observation_layout])
    u = np.array(us).reshape(-1, 24)
    # an isotropic precision is the same in every frame
    lam = None if precision is None else precision[lab.point]
    if (cfg.same_tri or cfg.neighbor_tri) and cfg.symmetry and len(u):
        y2, u2, lam2 = duplicates_at(
            lab.node_pos, lab.node_vel, lab.rest, lab.bar_omega, lab.goal, u, lam,
            same=cfg.same_tri, neighbor=cfg.neighbor_tri, layout=cfg.observation_layout,
        )  # fmt: skip
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
        if lam is not None and lam2 is not None:
            lam = np.concatenate([lam, lam2])
    return y, u, lam


def to_observed_frames(
    y: np.ndarray,
    u: np.ndarray,
    lam: np.ndarray | None,
    perm: np.ndarray,
    observed: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float]:
    """The S-step pairs of onboard-sensing rollouts: keep the points where the policy saw an
    observation, and write each improved action ``u`` ``[m, 24]`` (and its precision
    ``[m, 24, 24]``) in the observation's frame with ``perm`` ``[m, 24]``
    (``Samples.obs_perm``). Returns (y, u, precision, how many pairs changed frame)."""
    keep = np.asarray(observed, dtype=bool)
    y, u, perm = y[keep], u[keep], perm[keep]
    moved = float(np.sum(np.any(perm != np.arange(perm.shape[1]), axis=1)))
    u = np.take_along_axis(u, perm, axis=1)
    if lam is not None:
        lam = lam[keep]
        lam = lam[np.arange(len(lam))[:, None, None], perm[:, :, None], perm[:, None, :]]
    return y, u, lam, moved


def s_step_pairs(
    rollouts: list[Rollout], samples: Samples, imp: Improvement, cfg: GpsConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float]:
    """The S-step's training pairs from a C-step's improvement ``imp`` (``cstep.Improvement``)
    of ``samples`` (``reduce.Samples`` of ``rollouts``): each start's observation and improved
    action, with its normalised precision (``s_step_weighting = "precision"``), written in the
    frame the policy saw, plus the SameTri/NeighborTri duplicates. Returns (y, u, precision or
    None, how many pairs onboard sensing saw in another frame)."""
    idx, u_star = imp.starts, imp.u_star
    y, u = samples.obs[idx], u_star
    lam = None
    if cfg.s_step_weighting == "precision":  # normalised: a mean eigenvalue of 1
        lam = imp.precision / np.mean(np.trace(imp.precision, axis1=1, axis2=2) / 24.0)
    if imp.labels is not None:  # the simulator C-step's trajectory labels (true state)
        y, u, lam = label_pairs(imp.labels, lam, cfg)
        return y, u, lam, 0.0
    onboard_pairs = 0.0
    if samples.obs_perm is not None and samples.observed is not None and len(idx):
        # the S-step maps what the service saw to the improved action, written in the frame
        # the service chose (the same physical cables as the C-step's action in the true frame)
        y, u, lam_fit, onboard_pairs = to_observed_frames(
            y, u, lam, samples.obs_perm[idx], samples.observed[idx]
        )
    else:
        lam_fit = lam
    if (cfg.same_tri or cfg.neighbor_tri) and cfg.symmetry and len(idx):
        y2, u2, lam2 = duplicates(
            rollouts, samples.rollout[idx], samples.step[idx], u_star, lam,
            same=cfg.same_tri, neighbor=cfg.neighbor_tri, layout=cfg.observation_layout,
        )  # fmt: skip
        # (in the true state's frames: the other frames of the true bottom triangle)
        y, u = np.concatenate([y, y2]), np.concatenate([u, u2])
        if lam_fit is not None and lam2 is not None:
            lam_fit = np.concatenate([lam_fit, lam2])
    return y, u, lam_fit, onboard_pairs
