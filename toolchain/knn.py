"""Bottom-triangle classifier (paper Sec. 8.1): k-nearest neighbours on the 72 accelerometer
features (``onboard.features``), trained on simulated rollouts labelled with the true mu.

Data: rollouts of a controller on the evaluation task (meandering waypoints, exploration noise),
every control step a sample. Train and held-out sets come from disjoint reset seeds.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.robot.selection import SelectionRule
from onboard.robot.topology import topology
from sim.physics.worldspec import WorldSpec
from toolchain.controllers import SimulatorSpec, quickstep
from toolchain.pool import run_parallel
from toolchain.rollout import SENSE_SUBSTEPS, collect
from toolchain.seeds import KNN_TEST, KNN_TRAIN

DEFAULT_K = 5  # the CLI's default and the shipped classifier's
# reset seeds of the classifier's rollouts: training and held-out sets disjoint from each other,
# from the evaluation's (1,000,000 + i), the validation's (4,000,000 + i) and training's
TRAIN_SEED_BASE, TEST_SEED_BASE = KNN_TRAIN, KNN_TEST
CONTROL_DT_S = 0.1


def _samples(
    ep: Any,
    u_bar: np.ndarray | None,
    seed: int,
    steps: int,
    selection: dict[str, float] | None = None,
    controller: SimulatorSpec | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    if controller is not None:  # e.g. a bundle's: the policy the classifier will serve
        ctrl = controller.build(ep)
    else:
        ctrl = quickstep(np.asarray(u_bar), ep.cfg.robot.b, SelectionRule.from_dict(selection))
    r = collect(ep, ctrl, seed, steps, sense_substeps=SENSE_SUBSTEPS)
    return r.features, r.face


def collect_samples(
    spec: WorldSpec,
    u_bar: np.ndarray | None,
    seeds: list[int],
    steps: int,
    workers: int | None = None,
    progress: Any = None,
    selection: dict[str, float] | None = None,
    controller: SimulatorSpec | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[n, 72]`` and true faces ``[n]`` from rollouts with the given seeds of the
    QuickStep shape ``u_bar`` (``selection``: the QuickStep JSON's frame rule; None: Eq. 10) or
    of ``controller`` (a ``toolchain.controllers.SimulatorSpec``, e.g. a bundle's policy on the
    true state), with the rollouts' exploration noise."""
    xs, ys = [], []
    args = [(u_bar, s, steps, selection, controller) for s in seeds]
    for x, y in run_parallel(spec, _samples, args, workers):
        xs.append(x)
        ys.append(y)
        if progress is not None:
            progress.update(1)
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.int64)


def train(x: np.ndarray, y: np.ndarray, k: int = DEFAULT_K, weights: str = "uniform") -> Any:
    from sklearn.neighbors import KNeighborsClassifier

    return KNeighborsClassifier(n_neighbors=k, weights=weights).fit(x, y)


def report(model: Any, x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Held-out accuracy and which faces it confuses (and whether they are neighbours)."""
    topo = topology()
    pred = model.predict(x)
    wrong = pred != y
    pairs = Counter((int(a), int(b)) for a, b in zip(y[wrong], pred[wrong], strict=True))
    neighbour = sum(n for (a, b), n in pairs.items() if b in topo.face_neighbors[a])
    per_face = {int(f): float(np.mean(pred[y == f] == f)) for f in np.unique(y)}
    return {
        "samples": int(len(y)),
        "accuracy": float(np.mean(~wrong)),
        "errors": int(wrong.sum()),
        "errors_between_neighbouring_faces": int(neighbour),
        "top_confusions": [
            {"true": a, "predicted": b, "count": n} for (a, b), n in pairs.most_common(8)
        ],
        "per_face_accuracy": per_face,
    }


@dataclass(frozen=True)
class Source:
    """Whose rollouts the classifier is trained on: a QuickStep shape ``u_bar`` (with its JSON's
    frame rule ``selection``) or a ``toolchain.controllers.SimulatorSpec`` (a bundle's policy)."""

    u_bar: np.ndarray | None = None
    selection: dict[str, float] | None = None
    controller: SimulatorSpec | None = None


@dataclass(frozen=True)
class Plan:
    train_rollouts: int
    test_rollouts: int
    seconds: float
    subsample: int = 1
    k: int = DEFAULT_K
    weights: str = "uniform"


def build_classifier(
    spec: WorldSpec, source: Source, plan: Plan, workers: int | None = None, progress: Any = None
) -> tuple[bytes, dict[str, Any]]:
    """Collect the rollouts, train the kNN, export its ONNX graph and check it against
    scikit-learn on the held-out samples, one row at a time as on the robot. Returns the graph
    and the report (``report`` plus the export check and the plan)."""
    from onboard.bundle import run_onnx_each
    from onboard.bundle_writer import knn_graph
    from toolchain.export import skl2onnx_knn

    steps = round(plan.seconds / CONTROL_DT_S)
    train_seeds = [TRAIN_SEED_BASE + i for i in range(plan.train_rollouts)]
    test_seeds = [TEST_SEED_BASE + i for i in range(plan.test_rollouts)]
    args = (steps, workers, progress, source.selection, source.controller)
    x, y = collect_samples(spec, source.u_bar, train_seeds, *args)
    xt, yt = collect_samples(spec, source.u_bar, test_seeds, *args)
    # consecutive control steps are strongly correlated: for a given number of rows (= bundle
    # size and onboard time), more rollouts sampled sparser win (flat/normal, 14,424 rows:
    # 48 rollouts every 2nd step 91.3 %, 144 rollouts every 6th 92.7 %)
    x, y = x[:: plan.subsample], y[:: plan.subsample]
    model = train(x, y, plan.k, plan.weights)
    rep = report(model, xt, yt)
    # the graph from the rows and labels the model was fitted on (weighted votes: skl2onnx)
    uniform = plan.weights == "uniform"
    blob = knn_graph(x, y, plan.k) if uniform else skl2onnx_knn(model)
    onnx_pred = run_onnx_each(blob, xt).reshape(-1)
    rep["onnx_equals_sklearn"] = int(np.sum(onnx_pred == model.predict(xt)))
    rep |= {"train_samples": int(len(y)), "k": plan.k, "weights": plan.weights}
    rep["subsample"] = plan.subsample
    return blob, rep
