"""The random-number streams: the Sobol' set of the particle paths."""

from __future__ import annotations

import lightslice_mi  # noqa: F401  (selects libLLVM before mitsuba loads drjit)

# isort: split
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from lightslice_mi.core.rng import SOBOL_DIRECTIONS, sobol  # noqa: E402


def test_sobol_is_stratified_in_every_dimension_and_pair_and_shifted_by_the_seed():
    mi.set_variant("llvm_ad_rgb")
    n = 1 << 10
    dims = len(SOBOL_DIRECTIONS)
    u = np.array([np.asarray(x) for x in sobol(3, 2, n, dims)])
    assert u.shape == (dims, n) and u.min() >= 0.0 and u.max() < 1.0
    for d in range(dims):  # a (0, m, 1)-net: one point in each interval of length 1 / n
        assert np.all(np.bincount((u[d] * n).astype(int), minlength=n) == 1)
    # every pair of the first four dimensions (position x direction of a particle): in an 8 x 8 grid
    # each cell holds n / 64 points to within the net's t-value (2^t <= 4 here)
    for a in range(4):
        for b in range(a + 1, 4):
            cells = np.bincount((u[a] * 8).astype(int) * 8 + (u[b] * 8).astype(int), minlength=64)
            assert cells.min() >= n // 64 // 4 and cells.max() <= 4 * n // 64
    v = np.array([np.asarray(x) for x in sobol(4, 2, n, dims)])
    assert not np.allclose(u, v)  # another seed, another digital shift
    w = np.array([np.asarray(x) for x in sobol(3, 2, n, dims)])
    assert np.array_equal(u, w)  # deterministic
