"""The seed bases (``toolchain.seeds``): reported, chosen-on and trained-on seeds never meet."""

from __future__ import annotations

from toolchain import seeds
from toolchain.evaluate import eval_seeds
from toolchain.gps import train


def test_the_seed_ranges_are_disjoint_within_their_documented_sizes():
    ranges = sorted(
        (b, b + (10_000_000 if n == "training" else 1_000_000)) for n, b in seeds.BASES.items()
    )
    assert all(hi <= lo2 for (_, hi), (lo2, _) in zip(ranges, ranges[1:], strict=False))
    last = seeds.training_rollout(99, 99, 999)  # the largest documented training seed
    assert seeds.kind_of(last) == "training" and last < seeds.REALISE
    assert seeds.kind_of(eval_seeds(64)[-1]) == "standard"
    assert seeds.kind_of(seeds.VALIDATION + 63) == "validation"
    assert seeds.kind_of(5) is None


def test_training_rollouts_use_the_one_formula():
    assert seeds.training_rollout(0, 0, 0) == 10_000_000  # unchanged: committed runs repeat
    assert seeds.training_rollout(2, 3, 4) == 10_203_004
    assert train.training_rollout is seeds.training_rollout
