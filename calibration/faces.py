"""Bottom-triangle data (wizard step 6): this robot's accelerometers on known faces, and the
bottom-triangle kNN retrained for it (``docs/calibration.md``).

The shipped classifier was trained in simulation on modules mounted exactly as designed
(``onboard.sensing.module_mounts``). A real robot's modules sit on their end caps turned by
whatever angle they were clamped at, so their accelerometer axes differ from the design by a
rotation per module -- and a kNN on raw module-frame readings degrades quickly with it (measured:
93.5 % held out at design mounting, 84 % with +-90 degrees of clocking, 43 % with any clocking).

Recording the robot at rest on known faces gives, for every module, pairs of (designed-frame,
actual-frame) directions of "up". Per module the rotation between the two frames is the
Wahba problem (SVD), first on per-face mean directions (global: needs no initial guess), then
refined twice by pairing each recorded sample with its nearest training row of the same face
(iterative closest point), which removes the bias of comparing resting samples with rolling
means. The retrained classifier's rows are the shipped classifier's rows turned into this
robot's module frames plus the recorded samples themselves.

Only numpy here; training and export (scikit-learn, onnx) are imported by the caller from
``toolchain``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.features import N_FEATURES, classifier_features
from onboard.robot.topology import face_adjacency_matrix, topology

N_MODULES = N_FEATURES // 3
REFINE_ITERATIONS = 2
MAX_FACE_RESIDUAL_DEG = 12.0  # median over modules, recorded vs expected direction
MAX_MODULE_RESIDUAL_DEG = 15.0  # RMS over faces of one module


def face_order(n: int = 20) -> list[int]:
    """``n`` faces in an order where each follows from the previous by rolling over one edge
    (a Hamiltonian path of the face graph from face 0), so the technician tips the robot once
    between recordings."""
    adj = face_adjacency_matrix()
    total = len(adj)
    path = [0]
    seen = {0}

    def extend() -> bool:
        if len(path) == total:
            return True
        for face in np.flatnonzero(adj[path[-1]]):
            f = int(face)
            if f not in seen:
                path.append(f)
                seen.add(f)
                if extend():
                    return True
                path.pop()
                seen.discard(f)
        return False

    if not extend():  # pragma: no cover - the icosahedron's face graph has one
        raise RuntimeError("no rolling order over the faces")
    return path[:n]


def face_nodes(face: int) -> tuple[int, int, int]:
    a, b, c = (int(x) for x in topology().faces[face])
    return a, b, c


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 1e-9)


def _modules(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(len(x), N_MODULES, 3)


def _wahba(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Per module the rotation ``R`` minimising sum |dst - R src|^2; ``src``, ``dst``
    ``[n, 24, 3]`` -> ``[24, 3, 3]``."""
    b = np.einsum("nmi,nmj->mij", dst, src)
    u, _, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.ones((N_MODULES, 3))
    fix[:, 2] = d
    return np.einsum("mij,mj,mjk->mik", u, fix, vt)


def rotate_rows(x: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Feature rows ``[n, 72]`` in designed module frames -> the same directions in the frames
    ``rot`` ``[24, 3, 3]`` describes (``actual = rot @ designed`` per module)."""
    return np.einsum("mij,nmj->nmi", rot, _modules(x)).reshape(len(x), N_FEATURES)


@dataclass(frozen=True)
class MountFit:
    """Per module: ``rotation`` ``[24, 3, 3]`` (actual = rotation @ designed), its angle in
    degrees ``[24]``; ``residual_deg`` ``[faces, 24]`` the angle between each recorded mean
    direction and the rotated training data's (``faces`` in the order given)."""

    faces: list[int]
    rotation: np.ndarray
    angle_deg: np.ndarray
    residual_deg: np.ndarray

    def bad_faces(self) -> list[int]:
        """Faces whose recording does not fit the others (the robot was elsewhere)."""
        med = np.median(self.residual_deg, axis=1)
        return [f for f, m in zip(self.faces, med, strict=True) if m > MAX_FACE_RESIDUAL_DEG]

    def problems(self) -> list[str]:
        out = []
        bad = self.bad_faces()
        for f in bad:
            med = float(np.median(self.residual_deg[self.faces.index(f)]))
            out.append(
                f"face {f}: the readings do not match the face (median module residual "
                f"{med:.0f} deg > {MAX_FACE_RESIDUAL_DEG:.0f}); was the robot resting on "
                f"face {f}?"
            )
        good = [i for i, f in enumerate(self.faces) if f not in bad]
        rms = np.sqrt(np.mean(self.residual_deg[good] ** 2, axis=0))
        for m in np.flatnonzero(rms > MAX_MODULE_RESIDUAL_DEG):
            out.append(
                f"module {m}: its accelerometer does not follow the robot (RMS residual "
                f"{rms[m]:.0f} deg > {MAX_MODULE_RESIDUAL_DEG:.0f})"
            )
        return out


def fit_mounts(base_x: np.ndarray, base_y: np.ndarray, recorded: dict[int, np.ndarray]) -> MountFit:
    """Each module's mounting rotation from the training rows (``base_x`` ``[n, 72]`` in designed
    frames, labels ``base_y``) and the rows recorded on known faces (face -> ``[k, 72]``).

    Robust to a face recorded while the robot was on another one: while the worst face's median
    residual is above ``MAX_FACE_RESIDUAL_DEG`` (and more than three faces are left), it is left
    out and the rest are fitted again; the residuals are then those of every face against the
    final fit, so the left-out faces are the ones ``problems`` names."""
    faces = sorted(recorded)
    missing = [f for f in faces if not np.any(base_y == f)]
    if missing:
        raise ValueError(f"the shipped classifier has no rows for faces {missing}")
    base = {f: _modules(base_x[base_y == f]) for f in faces}
    rec = {f: _modules(recorded[f]) for f in faces}
    src = {f: _unit(base[f].mean(axis=0)) for f in faces}
    dst = {f: _unit(rec[f].mean(axis=0)) for f in faces}

    def fit(use: list[int]) -> np.ndarray:
        rot = _wahba(np.stack([src[f] for f in use]), np.stack([dst[f] for f in use]))
        for _ in range(REFINE_ITERATIONS):
            pairs_s, pairs_d = [], []
            for f in use:
                turned = np.einsum("mij,nmj->nmi", rot, base[f]).reshape(len(base[f]), -1)
                r = rec[f].reshape(len(rec[f]), -1)
                d2 = (r**2).sum(1)[:, None] - 2 * r @ turned.T + (turned**2).sum(1)[None, :]
                pairs_s.append(base[f][np.argmin(d2, axis=1)])
                pairs_d.append(rec[f])
            rot = _wahba(np.concatenate(pairs_s), np.concatenate(pairs_d))
        return rot

    def residuals(rot: np.ndarray) -> np.ndarray:
        expected = _unit(np.einsum("mij,fmj->fmi", rot, np.stack([src[f] for f in faces])))
        cos = np.einsum("fmi,fmi->fm", expected, np.stack([dst[f] for f in faces]))
        return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))

    use = list(faces)
    while True:
        rot = fit(use)
        res = residuals(rot)
        med = {f: float(np.median(res[faces.index(f)])) for f in use}
        worst = max(use, key=med.__getitem__)
        if med[worst] <= MAX_FACE_RESIDUAL_DEG or len(use) <= 3:
            break
        use.remove(worst)
    angle = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return MountFit(faces, rot, angle, res)


def retrained_rows(
    base_x: np.ndarray, base_y: np.ndarray, recorded: dict[int, np.ndarray], fit: MountFit
) -> tuple[np.ndarray, np.ndarray]:
    """The classifier's new training rows: the shipped rows turned into this robot's module
    frames, then the recorded rows; float32 features and int64 labels."""
    faces = sorted(recorded)
    xs = [rotate_rows(base_x, fit.rotation)] + [recorded[f] for f in faces]
    ys = [np.asarray(base_y)] + [np.full(len(recorded[f]), f) for f in faces]
    # the same features the service computes (unit directions), from the turned rows
    x = classifier_features(np.concatenate(xs).reshape(-1, N_MODULES, 3))
    return x, np.concatenate(ys).astype(np.int64)
