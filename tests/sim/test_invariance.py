"""Dynamics invariance, paper Eq. 6: phi(x) = H^-1 phi(H x), checked in the simulator."""

import numpy as np
import pytest

from onboard.robot import symmetry_group
from onboard.robot.orientation import LATERAL_REFLECTION, rot_z
from sim.physics.episode import Episode
from sim.physics.params import SimConfig
from sim.physics.terrain import flat
from sim.physics.world import matrix_to_rotvec, rotvec_to_matrix

B = 1.94
TOL_M = 0.01  # documented in docs/sim.md
FLIP = np.diag([1.0, -1.0, -1.0])  # turns a bar end for end (proper)
BODY_MIRROR = np.diag([1.0, -1.0, 1.0])  # keeps the bar axis and body x, makes S R D proper


def _start():
    ep = Episode(SimConfig(), flat())
    ep.reset(seed=21)
    rng = np.random.default_rng(8)
    for _ in range(5):  # get it moving
        ep.step(rng.uniform(0.3, 0.7, 24) * B)
    gpos, gvel = ep.physics.generalized()
    cmds = [rng.uniform(0.3, 0.7, 24) * B for _ in range(6)]  # 0.6 s
    return ep, gpos.copy(), gvel.copy(), ep.physics.rest_m.copy(), cmds


def _simulate(ep, gpos, gvel, rest, cmds):
    ep.physics.set_state(gpos, gvel, rest)
    for u in cmds:
        ep.physics.step(u)
    return ep.physics.nodes()[0]


def _transform(gpos, gvel, m):
    """Apply an orthogonal world map ``m`` to every bar (about the world origin)."""
    gp, gv = gpos.copy(), gvel.copy()
    proper = np.linalg.det(m) > 0
    for k in range(6):
        r = rotvec_to_matrix(gpos[6 * k : 6 * k + 3])
        r2 = m @ r if proper else m @ r @ BODY_MIRROR
        gp[6 * k : 6 * k + 3] = matrix_to_rotvec(r2)
        gp[6 * k + 3 : 6 * k + 6] = m @ gpos[6 * k + 3 : 6 * k + 6]
        gv[6 * k : 6 * k + 3] = np.linalg.det(m) * (m @ gvel[6 * k : 6 * k + 3])
        gv[6 * k + 3 : 6 * k + 6] = m @ gvel[6 * k + 3 : 6 * k + 6]
    return gp, gv


@pytest.fixture(scope="module")
def reference():
    ep, gpos, gvel, rest, cmds = _start()
    x = _simulate(ep, gpos, gvel, rest, cmds)
    return ep, gpos, gvel, rest, cmds, x


def test_relabelings(reference):
    ep, gpos, gvel, rest, cmds, x = reference
    g = symmetry_group()
    worst = 0.0
    for j in range(24):
        gp, gv = np.empty(36), np.empty(36)
        for k in range(6):
            src = int(g.bar_perm[j, k])
            r = rotvec_to_matrix(gpos[6 * src : 6 * src + 3])
            if g.bar_flip[j, k]:
                r = r @ FLIP
            gp[6 * k : 6 * k + 3] = matrix_to_rotvec(r)
            gp[6 * k + 3 : 6 * k + 6] = gpos[6 * src + 3 : 6 * src + 6]
            gv[6 * k : 6 * k + 6] = gvel[6 * src : 6 * src + 6]
        perm = g.cable_perm[j]
        xj = _simulate(ep, gp, gv, rest[perm], [u[perm] for u in cmds])
        err = np.abs(xj - x[g.node_perm[j]]).max()
        worst = max(worst, err)
        assert err < TOL_M, f"relabeling {j}: nodes differ by {err * 100:.2f} cm"
        assert np.abs(xj.mean(0) - x.mean(0)).max() < TOL_M
    print(f"worst node difference over 24 relabelings: {worst * 1000:.3f} mm")


@pytest.mark.parametrize("name", ["rotation", "mirror"])
def test_rotation_and_mirror(reference, name):
    ep, gpos, gvel, rest, cmds, x = reference
    m = rot_z(0.7) if name == "rotation" else rot_z(0.3) @ LATERAL_REFLECTION @ rot_z(-0.3)
    gp, gv = _transform(gpos, gvel, m)
    xm = _simulate(ep, gp, gv, rest, cmds)
    back = xm @ m  # m orthogonal: inverse map is m^T
    err = np.abs(back - x).max()
    assert err < TOL_M, f"{name}: nodes differ by {err * 100:.2f} cm"
