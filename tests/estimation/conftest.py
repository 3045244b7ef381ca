"""Shared test tools for the estimation tests: random stable linear-Gaussian systems (numpy, float64)."""

from __future__ import annotations

import types

import numpy as np
import pytest


def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + 0.3 * np.eye(n))


def random_stable_system(rng: np.random.Generator, d: int, m: int):
    """(m0, P0, F, Q, H, R) with F's spectral radius below 1."""
    a = rng.normal(size=(d, d))
    radius = max(np.abs(np.linalg.eigvals(a)))
    f = a / radius * rng.uniform(0.5, 0.98)
    q = random_spd(rng, d, 0.3)
    h = rng.normal(size=(m, d))
    r = random_spd(rng, m, 0.5)
    m0 = rng.normal(size=d)
    p0 = random_spd(rng, d)
    return m0, p0, f, q, h, r


def simulate(rng: np.random.Generator, system, steps: int) -> np.ndarray:
    """Measurements ``[T, M]`` of the system, with the state starting from N(m0, P0)."""
    m0, p0, f, q, h, r = system
    x = rng.multivariate_normal(m0, p0)
    ys = []
    for _ in range(steps):
        ys.append(h @ x + rng.multivariate_normal(np.zeros(len(r)), r))
        x = f @ x + rng.multivariate_normal(np.zeros(len(x)), q)
    return np.array(ys)


@pytest.fixture(scope="session")
def lgssm():
    """Namespace with ``random_spd``, ``random_stable_system`` and ``simulate``."""
    return types.SimpleNamespace(random_spd=random_spd, random_stable_system=random_stable_system,
                                 simulate=simulate)
