"""Shared factory for the evaluation tests: small planning GT arrays."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest


def _gt_arrays(n: int = 3, seed: int = 0) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    tokens = [f"tok{i}" for i in range(n)]
    traj = np.cumsum(rng.normal(0, 1, (n, 6, 2)), axis=1)
    mask = np.ones((n, 6, 2), np.uint8)
    mask[0, 4:] = 0
    occ = np.zeros((n, 6, 200, 200), np.uint8)
    occ[:, :, 10, 20] = 1
    return tokens, traj, mask, occ


@pytest.fixture
def gt_arrays() -> Callable[..., tuple[list[str], np.ndarray, np.ndarray, np.ndarray]]:
    """``gt_arrays(n=3, seed=0) -> (tokens, traj (n, 6, 2), mask (n, 6, 2) with tok0 masked from step 4, occ)``."""
    return _gt_arrays
