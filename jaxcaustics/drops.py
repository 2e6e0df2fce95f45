"""Built-in droplets: the default pool's drops."""

from __future__ import annotations

import numpy as np

from ._checks import check_int
from .water import Drops


FIXED_HALF_RUN = 90
"""The fixed drops' fall steps 0, 20, 45 lie in the first half of a run of this many steps;
shorter runs compress them proportionally (`default_drops`)."""


def default_drops(count: int = 3, seed: int | None = None, steps: int = 200) -> Drops:
    """The default pool's droplets: `count` drops of radius 0.08 and strength 0.04.

    With `seed=None` the first three sit at fixed, asymmetric places and fall at steps 0, 20
    and 45 (more drops cycle through random places); with a seed they are placed at random
    inside the pool and fall during the first quarter of the run.

    Every drop falls inside the run, in its first half: for runs shorter than 90 steps the
    fixed fall steps are compressed, `⌊t · steps / 90⌋` (so 0, 8, 20 for a 40-step run; the
    default 200-step run and anything from 90 steps on keep 0, 20, 45). A 0-step run has its
    drops at step 0 (they never fall: `simulate` adds a drop before update `t` only).
    """
    count = check_int("count", count, minimum=0)
    steps = check_int("steps", steps, minimum=0)
    if seed is not None:
        seed = check_int("seed", seed, minimum=0)
    fixed = np.array([[-0.35, -0.2], [0.3, 0.25], [0.05, -0.45]])
    rng = np.random.default_rng(seed if seed is not None else 12345)
    centers = rng.uniform(-0.7, 0.7, size=(count, 2))
    when = rng.integers(0, max(1, steps // 4), size=count)
    if seed is None:
        k = min(count, 3)
        centers[:k] = fixed[:k]
        fixed_when = np.array([0, 20, 45])[:k]
        when[:k] = np.minimum(fixed_when, fixed_when * steps // FIXED_HALF_RUN)
    return Drops(centers, np.full(count, 0.08), np.full(count, 0.04), when.astype(np.int32))
