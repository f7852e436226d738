"""Every seed base of the toolchain, in one place (``docs/results.md``): which reset and rollout
seeds a result used says whether it may be reported, or only chosen on.

| base | used for |
|---|---|
| ``STANDARD`` 1,000,000 | reported evaluations: trial i runs reset seed STANDARD + i |
| ``KNN_TRAIN`` 2,000,000 / ``KNN_TEST`` 3,000,000 | the bottom-triangle classifier's rollouts |
| ``VALIDATION`` 4,000,000 | every choice (settings, iterations, recipes) is made on these |
| ``TRAINING`` 10,000,000 | GPS-SyNC rollouts: TRAINING + 100,000 seed + 1,000 iteration + i |
| ``REALISE`` 20,000,000 | ``toolchain.research.realise``'s rollouts (the C-step check) |
| ``OBSERVABILITY`` 30,000,000 | ``toolchain.research.observability``'s rollouts |
| ``DISTIL`` 40,000,000 | ``toolchain.research.distil``'s planner rollouts |

Each range holds 1,000,000 seeds; a training run stays in its own while its config's ``seed`` is
below 100 and it has fewer than 100 iterations of fewer than 1,000 rollouts.
"""

from __future__ import annotations

STANDARD = 1_000_000
KNN_TRAIN = 2_000_000
KNN_TEST = 3_000_000
VALIDATION = 4_000_000
TRAINING = 10_000_000
REALISE = 20_000_000
OBSERVABILITY = 30_000_000
DISTIL = 40_000_000
BASES = {
    "standard": STANDARD,
    "knn_train": KNN_TRAIN,
    "knn_test": KNN_TEST,
    "validation": VALIDATION,
    "training": TRAINING,
    "realise": REALISE,
    "observability": OBSERVABILITY,
    "distil": DISTIL,
}


def training_rollout(seed: int, iteration: int, i: int) -> int:
    """The reset seed of rollout ``i`` of iteration ``iteration`` of a run with config ``seed``."""
    return TRAINING + 100_000 * seed + 1000 * iteration + i


def kind_of(seed: int) -> str | None:
    """Which range a reset seed is from (None: none of them)."""
    for name, base in sorted(BASES.items(), key=lambda kv: -kv[1]):
        if base <= seed < base + (10_000_000 if name == "training" else 1_000_000):
            return name
    return None
