"""recon.linalg.ransac with ``batch``: the same model, inliers and random stream as one sample
at a time, whether the search stops inside a batch or runs to its iteration bound."""

import numpy as np
import pytest

from recon.linalg import ransac


def _lines(rng, inlier_fraction, n=200):
    """Points (n, 2) near the line y = 0.5 x + 1 (noise 0.01), the others uniform in the box."""
    x = rng.uniform(-5, 5, n)
    y = 0.5 * x + 1 + rng.normal(0, 0.01, n)
    out = rng.random(n) > inlier_fraction
    y[out] = rng.uniform(-5, 5, out.sum())
    return np.c_[x, y]


def _fit(P):
    """Line (3,) through points (k, 2), k >= 2: the null vector of [x y 1]."""
    return np.linalg.svd(np.c_[P, np.ones(len(P))], full_matrices=True)[2][..., -1, :]


def _search(P, rng, batched, max_iterations):
    def errors(line):
        return np.abs(np.c_[P, np.ones(len(P))] @ line) / np.linalg.norm(line[:2])

    def batch(samples):  # (B, 2) -> lines (B, 3) and their distances (B, n), as _fit and errors
        lines = np.linalg.svd(np.concatenate([P[samples], np.ones(samples.shape + (1,))], axis=-1),
                              full_matrices=True)[2][:, -1, :]
        return lines, np.abs(lines @ np.c_[P, np.ones(len(P))].T) / np.linalg.norm(lines[:, :2], axis=1)[:, None]

    return ransac(len(P), 2, lambda k: _fit(P[k]), errors, 0.05, rng, max_iterations=max_iterations,
                  batch=batch if batched else None)


@pytest.mark.parametrize("inlier_fraction, max_iterations", [(0.8, 1000), (0.1, 75)])
def test_batched_samples_give_the_same_search(inlier_fraction, max_iterations):
    """0.8 inliers: the adaptive count stops the search after a few samples, inside the first
    batch (the stream is rewound); 0.1: it runs to max_iterations, 75, over part of a batch."""
    P = _lines(np.random.default_rng(1), inlier_fraction)
    runs = []
    for batched in (False, True):
        rng = np.random.default_rng(7)
        line, inl = _search(P, rng, batched, max_iterations)
        runs.append((line, inl, rng.random()))  # the next draw: the stream left as it was
    (l0, i0, r0), (l1, i1, r1) = runs
    assert np.array_equal(l0, l1) and np.array_equal(i0, i1) and r0 == r1
    assert i0.sum() >= 0.8 * inlier_fraction * len(P)  # the line was found (not a vacuous match)
