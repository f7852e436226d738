"""Symmetry reduction of recorded rollouts into GPS dynamics samples (paper Sec. 5.3, 6.4).

Every step t of a rollout becomes one sample (x_t, u_t, x'_t) in the reduced frame H_j(t):

* x: the dimension-reduced state x-breve — the CoM velocity followed by the CoM-relative positions of
  a node subset (Sec. 6.4: ``bottom3`` = the bottom triangle's nodes, ``lower6``, ``all12``; ``+vel``
  appends those nodes' velocities, ``+rest`` the 24 cables' rest lengths in units of b, in the
  frame's cable order: the actuators' state, which the paper's "nodes+cables" adds, Fig. 16;
  ``+ground``, beyond the paper, the ground's height under a 3 x 3 grid of points b/2 apart
  around the CoM, in the frame's axes, relative to the CoM's height: the terrain the robot is
  on and rolls onto, which the paper's state does not hold), all in the frame of step t;
* u: the reduced action actually applied at t (units of b);
* x': the same quantities at t + 1, in the frame chosen at t + 1 (across a frame change this is
  what the class's model has to learn, Fig. 12);
* class xi = 2 * (face type Delta/Lambda at t) + (frame changed between t and t + 1).

Shapes: ``[n, dim]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.constants import BAR_LENGTH_M
from onboard.robot.orientation import centre_of_mass
from onboard.robot.remap import Remap, reduce_cables, reduce_node_vectors, reduce_positions
from onboard.robot.topology import DELTA, reference_face, topology
from toolchain.rollout import Rollout

SUBSPACES = (
    "bottom3",
    "lower6",
    "all12",
    "bottom3+vel",
    "lower6+vel",
    "all12+vel",
    "bottom3+rest",
    "all12+rest",
    "bottom3+ground",
    "bottom3+rest+ground",
)
# ``+ground``: the grid's points in the vehicle frame, units of b (x, y)
GROUND_GRID_B = np.array([(x, y) for x in (-0.5, 0.0, 0.5) for y in (-0.5, 0.0, 0.5)])

# the ground's height under world points (x, y), m: ``sim.physics.terrain.Terrain.height``
Ground = Callable[[np.ndarray, np.ndarray], np.ndarray]


def needs_ground(subspace: str) -> bool:
    """Whether a subspace's state holds the ground's heights (``+ground``)."""
    return "ground" in subspace.split("+")[1:]


def ground_of(world: Any, subspace: str) -> Ground | None:
    """The height function a ``+ground`` subspace's reduction needs, from the run's world
    (``sim.physics.worldspec.WorldSpec``); None for any other subspace."""
    return world.ground().height if needs_ground(subspace) else None


def ground_heights(q: np.ndarray, h: Remap, ground: Ground, bar_length_m: float) -> np.ndarray:
    """The ``+ground`` part of x-breve, m: the ground's height under ``GROUND_GRID_B`` (in the
    vehicle frame of ``h``, around the CoM of ``q`` ``[12, 3]``) minus the CoM's height."""
    com = centre_of_mass(q)
    offsets = np.zeros((len(GROUND_GRID_B), 3))
    offsets[:, :2] = GROUND_GRID_B * bar_length_m
    world = com[:2] + (offsets @ h.A)[:, :2]  # A is orthogonal: world = A^T p; A keeps z
    return np.asarray(ground(world[:, 0], world[:, 1])) - com[2]


def _node_subset(kind: str, face_type: int) -> np.ndarray:
    """Reduced-label node ids of a subspace (reduced labels put the bottom face at the reference)."""
    topo = topology()
    ref = topo.faces[reference_face(face_type)]
    if kind.startswith("bottom3"):
        return np.asarray(ref)
    if kind.startswith("all12"):
        return np.arange(12)
    # lower6: the six nodes lowest in the neutral shape resting on the reference face
    from onboard.tracking import estimated_nodes

    q = estimated_nodes(int(reference_face(face_type)), 1.0)
    return np.argsort(q[:, 2])[:6]


def reduced_state(
    q: np.ndarray,
    v: np.ndarray,
    h: Remap,
    subspace: str,
    rest_m: np.ndarray | None = None,
    bar_length_m: float = BAR_LENGTH_M,
    ground: Ground | None = None,
) -> np.ndarray:
    """x-breve for node positions/velocities ``[12, 3]`` in frame ``h`` (a ``+rest`` subspace
    also needs the rest lengths ``[24]``, m, in physical cable order, a ``+ground`` one the
    terrain's height function)."""
    nodes = _node_subset(subspace, h.face_type)
    extras = subspace.split("+")[1:]
    com_vel = h.A @ v.mean(axis=0)
    parts = [com_vel, reduce_positions(q, h)[nodes].ravel()]
    if "vel" in extras:
        parts.append(reduce_node_vectors(v, h)[nodes].ravel())
    if "rest" in extras:
        if rest_m is None:
            raise ValueError(f"the {subspace!r} state needs the rest lengths")
        parts.append(reduce_cables(np.asarray(rest_m) / bar_length_m, h))
    if "ground" in extras:
        if ground is None:
            raise ValueError(f"the {subspace!r} state needs the terrain's heights")
        parts.append(ground_heights(q, h, ground, bar_length_m))
    return np.concatenate(parts)


@dataclass(frozen=True, eq=False)
class Samples:
    x: np.ndarray  # [n, dx]
    u: np.ndarray  # [n, 24]
    x_next: np.ndarray  # [n, dx]
    xi: np.ndarray  # [n] class 0..3
    goal: np.ndarray  # [n, 2] commanded direction in the frame of step t
    obs: np.ndarray  # [n, 45] policy observation at t
    rollout: np.ndarray  # [n] index of the rollout
    step: np.ndarray  # [n] step within it
    # rollouts on onboard sensing (``Rollout.policy_frames``): ``obs`` is in the frame the service
    # chose, which may differ from the true frame the dynamics and the C-step's actions are in;
    # ``obs_perm`` [n, 24] takes an action from the true frame into the observation's
    # (``u[obs_perm]``), ``observed`` [n] says whether the policy saw an observation at all;
    # None: ``obs`` is in the true frame
    obs_perm: np.ndarray | None = None
    observed: np.ndarray | None = None


def reduce_rollouts(
    rollouts: list[Rollout],
    subspace: str = "bottom3",
    symmetry: bool = True,
    behaviour_symmetric: bool = True,
    bar_length_m: float = BAR_LENGTH_M,
    ground: Ground | None = None,
) -> Samples:
    """All steps of ``rollouts`` as reduced dynamics samples (``symmetry=False``: in the
    unreduced frame of the ablation, ``toolchain.controllers.unreduced_frame``; ``ground``: the
    terrain's height function the rollouts ran on, for a ``+ground`` subspace).
    ``behaviour_symmetric``: whether the rollouts' controller used the selection (its recorded
    actions and observations are in those frames) or the unreduced frame."""
    from onboard.robot.layout import build_observation
    from onboard.robot.remap import reduce_cables, restore_cables
    from toolchain.controllers import frame

    convert = symmetry != behaviour_symmetric
    if subspace not in SUBSPACES:
        raise ValueError(f"subspace must be one of {SUBSPACES}")
    xs, us, xn, xi, goal, obs, ri, si = [], [], [], [], [], [], [], []
    onboard = any(r.policy_frames is not None for r in rollouts)
    if onboard and not (symmetry and behaviour_symmetric):
        raise ValueError("rollouts on onboard sensing need the symmetry reduction")
    identity = np.arange(24)
    perms: list[np.ndarray] = []
    seen: list[bool] = []
    for r_id, r in enumerate(rollouts):
        frames = [
            frame(r.node_pos[t], r.goal[min(t, r.steps - 1)], symmetry) for t in range(r.steps + 1)
        ]
        # each state in its own frame: step t's next state is step t + 1's state
        red = [
            reduced_state(
                r.node_pos[t], r.node_vel[t], h, subspace, r.rest[t], bar_length_m, ground
            )
            for t, h in enumerate(frames)
        ]
        for t in range(r.steps):
            h, h1 = frames[t], frames[t + 1]
            xs.append(red[t])
            xn.append(red[t + 1])
            if r.policy_frames is not None:  # onboard sensing: the frame the service chose
                was = r.policy_frames[t]
                same = was.j == h.j
                # the applied action, physically, in the true frame; the observation as seen
                us.append(
                    r.action[t] if same else reduce_cables(restore_cables(r.action[t], was), h)
                )
                obs.append(r.obs[t])
                perms.append(identity if same else reduce_cables(restore_cables(identity, h), was))
                seen.append(bool(r.observed[t]) if r.observed is not None else True)
            else:
                if onboard:  # a true-state rollout among onboard ones
                    perms.append(identity)
                    seen.append(True)
                if convert:  # the applied action, physically, in this reduction's frame
                    was = frame(r.node_pos[t], r.goal[t], behaviour_symmetric)
                    us.append(reduce_cables(restore_cables(r.action[t], was), h))
                    obs.append(
                        build_observation(h, r.rest[t], r.bar_omega[t], r.goal[t], bar_length_m)
                    )
                else:
                    if symmetry and h.j != r.j[t]:
                        raise AssertionError("rollout frame and recomputed frame disagree")
                    us.append(r.action[t])
                    obs.append(r.obs[t])
            changed = h1.j != h.j or h1.face != h.face
            xi.append(2 * (h.face_type != DELTA) + int(changed))
            goal.append(h.reduce_direction(r.goal[t]))
            ri.append(r_id)
            si.append(t)
    return Samples(
        np.array(xs), np.array(us), np.array(xn), np.array(xi), np.array(goal), np.array(obs),
        np.array(ri), np.array(si), np.array(perms) if onboard else None,
        np.array(seen, dtype=bool) if onboard else None,
    )  # fmt: skip
