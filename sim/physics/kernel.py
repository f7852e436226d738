"""The simulator's hot kernel: cable forces and actuators for one physics step (numba).

Called once per physics step (1 kHz by default), so it takes everything in as a few flat arrays to
keep the call overhead small. Numba is used because the same code in numpy costs about 90 us per
step against 1.5 us compiled (docs/platform-facts.md section 2) and the step budget is about 30 us.

Generalised coordinates follow dartpy 6.20's FreeJoint: per bar ``[rotation vector, position]``,
velocities ``[omega_world, v_world]``, forces ``[world torque about the bar centre, world force]``.
Bar k's local z axis runs from node 2k (at -b/2) to node 2k+1 (at +b/2).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# layout of the ``p`` parameter vector
P_HALF_LEN, P_K, P_C, P_RATE_DT, P_LO, P_HI, P_TMAX, P_SPIN, P_ROLL_K = range(9)
N_PARAMS = 9


@njit(cache=True, fastmath=False)
def _rotation(rv: np.ndarray, out: np.ndarray) -> None:
    """Rodrigues: rotation vector ``[3]`` -> matrix ``out[3, 3]``."""
    th = np.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2])
    if th < 1e-12:
        for i in range(3):
            for j in range(3):
                out[i, j] = 1.0 if i == j else 0.0
        return
    kx, ky, kz = rv[0] / th, rv[1] / th, rv[2] / th
    c, s = np.cos(th), np.sin(th)
    v = 1.0 - c
    out[0, 0] = c + kx * kx * v
    out[0, 1] = kx * ky * v - kz * s
    out[0, 2] = kx * kz * v + ky * s
    out[1, 0] = ky * kx * v + kz * s
    out[1, 1] = c + ky * ky * v
    out[1, 2] = ky * kz * v - kx * s
    out[2, 0] = kz * kx * v - ky * s
    out[2, 1] = kz * ky * v + kx * s
    out[2, 2] = c + kz * kz * v


@njit(cache=True)
def node_states(
    gpos: np.ndarray, gvel: np.ndarray, half_len: float, x: np.ndarray, v: np.ndarray
) -> None:
    """Node positions ``x[12, 3]`` and velocities ``v[12, 3]`` from the generalised state ``[36]``."""
    rot = np.empty((3, 3))
    for k in range(6):
        _rotation(gpos[6 * k : 6 * k + 3], rot)
        for s in range(2):
            sign = -1.0 if s == 0 else 1.0
            n = 2 * k + s
            rx, ry, rz = (
                sign * half_len * rot[0, 2],
                sign * half_len * rot[1, 2],
                sign * half_len * rot[2, 2],
            )
            wx, wy, wz = gvel[6 * k], gvel[6 * k + 1], gvel[6 * k + 2]
            x[n, 0] = gpos[6 * k + 3] + rx
            x[n, 1] = gpos[6 * k + 4] + ry
            x[n, 2] = gpos[6 * k + 5] + rz
            v[n, 0] = gvel[6 * k + 3] + wy * rz - wz * ry
            v[n, 1] = gvel[6 * k + 4] + wz * rx - wx * rz
            v[n, 2] = gvel[6 * k + 5] + wx * ry - wy * rx


# layout of the ``buf`` working vector (views of it are the Physics' rest/target/tension/forces)
B_REST, B_TARGET, B_TENSION, B_FORCES, B_X, B_V, B_F = 0, 24, 48, 72, 108, 144, 180
N_BUF = 216


@njit(cache=True)
def cable_step(
    gpos: np.ndarray, gvel: np.ndarray, buf: np.ndarray, p: np.ndarray, cables: np.ndarray
) -> None:
    """One physics step of the 24 cables and their actuators.

    Cable law (NTRT): T = k (L - L0) + c dL/dt, zero when slack (L <= L0), the damping term capped
    at |k (L - L0)|, never negative. Actuator: L0 moves toward the target (clipped to [lo, hi]) by
    at most rate * dt; it does not shorten while the tension is at the motor limit and, above
    the limit, is back-driven and pays out cable at the rate (so other cables shortening cannot
    push a stalled one far past the limit).

    Args:
        gpos, gvel: ``[36]`` generalised positions and velocities.
        buf: ``[N_BUF]`` working vector: rest lengths (m, updated in place by the actuator step),
            targets (m), tensions (N, output, before this step's actuator move), generalised
            forces (output) and scratch, at the ``B_*`` offsets. One array keeps the call cheap.
        p: ``[9]`` parameters, see ``P_*``.
        cables: ``[24, 2]`` node indices.
    """
    rest = buf[B_REST:B_TARGET]
    target = buf[B_TARGET:B_TENSION]
    tension = buf[B_TENSION:B_FORCES]
    forces = buf[B_FORCES:B_X]
    x = buf[B_X:B_V].reshape((12, 3))
    v = buf[B_V:B_F].reshape((12, 3))
    f = buf[B_F:N_BUF].reshape((12, 3))
    f[:] = 0.0
    half_len, k, c = p[P_HALF_LEN], p[P_K], p[P_C]
    rot = np.empty((3, 3))
    node_states(gpos, gvel, half_len, x, v)
    for i in range(24):
        a, b = cables[i, 0], cables[i, 1]
        dx, dy, dz = x[b, 0] - x[a, 0], x[b, 1] - x[a, 1], x[b, 2] - x[a, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        t = 0.0
        stretch = length - rest[i]
        if stretch > 0.0 and length > 1e-9:
            ux, uy, uz = dx / length, dy / length, dz / length
            rate = (v[b, 0] - v[a, 0]) * ux + (v[b, 1] - v[a, 1]) * uy + (v[b, 2] - v[a, 2]) * uz
            elastic = k * stretch
            damp = c * rate
            if damp > elastic:
                damp = elastic
            elif damp < -elastic:
                damp = -elastic
            t = elastic + damp
            f[a, 0] += t * ux
            f[a, 1] += t * uy
            f[a, 2] += t * uz
            f[b, 0] -= t * ux
            f[b, 1] -= t * uy
            f[b, 2] -= t * uz
        tension[i] = t
        # actuator
        goal = min(max(target[i], p[P_LO]), p[P_HI])
        step = goal - rest[i]
        if step > p[P_RATE_DT]:
            step = p[P_RATE_DT]
        elif step < -p[P_RATE_DT]:
            step = -p[P_RATE_DT]
        if t > p[P_TMAX]:  # over the motor's limit: it is back-driven and pays cable out
            step = p[P_RATE_DT]
        elif step < 0.0 and t >= p[P_TMAX]:
            step = 0.0
        rest[i] = min(rest[i] + step, p[P_HI])
    for kbar in range(6):
        fx = fy = fz = tx = ty = tz = 0.0
        cx = 0.5 * (x[2 * kbar, 0] + x[2 * kbar + 1, 0])
        cy = 0.5 * (x[2 * kbar, 1] + x[2 * kbar + 1, 1])
        cz = 0.5 * (x[2 * kbar, 2] + x[2 * kbar + 1, 2])
        for s in range(2):
            n = 2 * kbar + s
            rx, ry, rz = x[n, 0] - cx, x[n, 1] - cy, x[n, 2] - cz
            fx += f[n, 0]
            fy += f[n, 1]
            fz += f[n, 2]
            tx += ry * f[n, 2] - rz * f[n, 1]
            ty += rz * f[n, 0] - rx * f[n, 2]
            tz += rx * f[n, 1] - ry * f[n, 0]
        # Roll about the bar's own axis. On the robot the cables attach off-axis at the caps and
        # hold each bar's roll; here they attach on the axis, so a torsional spring keeps the bar's
        # body x axis toward its parallel partner bar (either way: sin 2 phi, which is mirror-
        # symmetric) and a damper stands in for the cables' damping.
        ax, ay, az = x[2 * kbar + 1, 0] - cx, x[2 * kbar + 1, 1] - cy, x[2 * kbar + 1, 2] - cz
        inv = 1.0 / (ax * ax + ay * ay + az * az)
        spin = (
            (gvel[6 * kbar] * ax + gvel[6 * kbar + 1] * ay + gvel[6 * kbar + 2] * az)
            * inv
            * p[P_SPIN]
        )
        pb = kbar ^ 1
        rx = 0.5 * (x[2 * pb, 0] + x[2 * pb + 1, 0]) - cx
        ry = 0.5 * (x[2 * pb, 1] + x[2 * pb + 1, 1]) - cy
        rz = 0.5 * (x[2 * pb, 2] + x[2 * pb + 1, 2]) - cz
        ra = (rx * ax + ry * ay + rz * az) * inv
        rx, ry, rz = rx - ra * ax, ry - ra * ay, rz - ra * az
        rn = np.sqrt(rx * rx + ry * ry + rz * rz)
        _rotation(gpos[6 * kbar : 6 * kbar + 3], rot)
        bx, by, bz = rot[0, 0], rot[1, 0], rot[2, 0]
        roll = 0.0
        if rn > 1e-9:
            # sin(phi) along the axis and cos(phi), phi = angle from r to the body x axis
            an = np.sqrt(ax * ax + ay * ay + az * az)
            sn = (
                (ry * bz - rz * by) * ax + (rz * bx - rx * bz) * ay + (rx * by - ry * bx) * az
            ) / (rn * an)
            cs = (rx * bx + ry * by + rz * bz) / rn
            roll = p[P_ROLL_K] * 2.0 * sn * cs / an  # torque -k sin(2 phi), per unit axis length
        forces[6 * kbar + 0] = tx - spin * ax - roll * ax
        forces[6 * kbar + 1] = ty - spin * ay - roll * ay
        forces[6 * kbar + 2] = tz - spin * az - roll * az
        forces[6 * kbar + 3] = fx
        forces[6 * kbar + 4] = fy
        forces[6 * kbar + 5] = fz


def warm_up() -> None:
    """Compile (or load from cache) the kernels so the first real step is not slow."""
    gpos = np.zeros(36)
    gvel = np.zeros(36)
    buf = np.zeros(N_BUF)
    p = np.zeros(N_PARAMS)
    p[P_HALF_LEN] = 1.0
    cables = np.zeros((24, 2), dtype=np.int64)
    cables[:, 1] = 1
    cable_step(gpos, gvel, buf, p, cables)
    node_states(gpos, gvel, 1.0, np.zeros((12, 3)), np.zeros((12, 3)))
