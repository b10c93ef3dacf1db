"""Coefficient samplers. Sample ``i`` depends only on ``(seed, i)``, so shards of one dataset can
be drawn on different machines and merged, and a resumed run draws the same values.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np

#: indices of held-out samples start here, far beyond any training set (sample i depends only on (seed, i))
HELD_OUT_OFFSET = 10_000_000


def held_out_coefficients(model: Any, space: str, count: int, seed: int = 0) -> np.ndarray:
    """``(count, D)`` coefficients drawn by the space's sampler at indices no dataset uses."""
    sampler = model.spaces[space].sampler
    return sampler.sample(np.arange(HELD_OUT_OFFSET, HELD_OUT_OFFSET + count), seed)


def sample_rngs(indices: Sequence[int] | np.ndarray, seed: int) -> list[np.random.Generator]:
    """One generator per sample index, keyed on ``(seed, index)``."""
    from semantify.errors import InputError

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise InputError(f"the seed must be a whole number of at least 0, not {seed!r}; pass e.g. --seed 0")
    return [np.random.default_rng(np.random.SeedSequence([int(seed), int(i)])) for i in indices]


class Sampler(ABC):
    """Draws coefficient vectors of one space. ``describe()`` goes into the dataset manifest."""

    dim: int

    @abstractmethod
    def sample(self, indices: Sequence[int] | np.ndarray, seed: int) -> np.ndarray:
        """``(len(indices), dim)`` float32; row ``j`` depends only on ``(seed, indices[j])``."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """A JSON-able description (kind and parameters)."""

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-coefficient ``(low, high)``, used for raw-coefficient sliders."""
        return np.full(self.dim, -3.0, np.float32), np.full(self.dim, 3.0, np.float32)


class ClippedNormal(Sampler):
    """Standard normal per coefficient, limited to ``[-k, k]`` standard deviations.

    ``method="clip"`` clamps values beyond ``k``; ``"resample"`` redraws them (a truncated normal).
    The paper uses k=2 for body shape and k=4 for face expression.
    """

    def __init__(self, dim: int, k: float = 2.0, method: str = "clip"):
        if method not in ("clip", "resample"):
            raise ValueError(f"method must be 'clip' or 'resample', not {method!r}")
        self.dim, self.k, self.method = int(dim), float(k), method

    def sample(self, indices, seed):
        out = np.empty((len(indices), self.dim), np.float64)
        for row, rng in enumerate(sample_rngs(indices, seed)):
            x = rng.standard_normal(self.dim)
            if self.method == "resample":
                bad = np.abs(x) > self.k
                while bad.any():
                    x[bad] = rng.standard_normal(int(bad.sum()))
                    bad = np.abs(x) > self.k
            out[row] = np.clip(x, -self.k, self.k)
        return out.astype(np.float32)

    def describe(self):
        return {"kind": "clipped_normal", "dim": self.dim, "k": self.k, "method": self.method}

    def bounds(self):
        return np.full(self.dim, -self.k, np.float32), np.full(self.dim, self.k, np.float32)


class Uniform(Sampler):
    """Independent uniform values in ``[low, high]`` per coefficient (e.g. Anny's phenotypes)."""

    def __init__(self, dim: int, low: float | Sequence[float] = 0.0, high: float | Sequence[float] = 1.0):
        self.dim = int(dim)
        self.low = np.broadcast_to(np.asarray(low, np.float64), (self.dim,)).copy()
        self.high = np.broadcast_to(np.asarray(high, np.float64), (self.dim,)).copy()
        if np.any(self.high <= self.low):
            raise ValueError("every high must be above its low")

    def sample(self, indices, seed):
        out = np.empty((len(indices), self.dim), np.float64)
        for row, rng in enumerate(sample_rngs(indices, seed)):
            out[row] = rng.uniform(self.low, self.high)
        return out.astype(np.float32)

    def describe(self):
        return {"kind": "uniform", "dim": self.dim, "low": self.low.tolist(), "high": self.high.tolist()}

    def bounds(self):
        return self.low.astype(np.float32), self.high.astype(np.float32)


class GaussianFamilies(Sampler):
    """A mixture of named Gaussians (e.g. SMAL's cat, dog, horse, cow, hippo clusters).

    Each sample picks a family (uniformly, or by ``weights``), then draws from its
    ``N(mean, cov)``. ``families`` limits which are used.
    """

    def __init__(
        self,
        means: np.ndarray,
        covs: np.ndarray,
        names: Sequence[str],
        weights: Sequence[float] | None = None,
        k: float | None = None,
    ):
        self.means = np.asarray(means, np.float64)
        self.covs = np.asarray(covs, np.float64)
        self.names = tuple(names)
        n, self.dim = self.means.shape
        if self.covs.shape != (n, self.dim, self.dim) or len(self.names) != n:
            raise ValueError("means (F, D), covs (F, D, D) and names (F) do not agree")
        w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
        self.weights = w / w.sum()
        self.k = k
        # Cholesky factors, made positive definite if a stored covariance is only semi-definite.
        self._chol = np.stack([_safe_cholesky(c) for c in self.covs])

    def sample(self, indices, seed):
        out = np.empty((len(indices), self.dim), np.float64)
        for row, rng in enumerate(sample_rngs(indices, seed)):
            f = rng.choice(len(self.names), p=self.weights)
            z = rng.standard_normal(self.dim)
            if self.k is not None:
                z = np.clip(z, -self.k, self.k)
            out[row] = self.means[f] + self._chol[f] @ z
        return out.astype(np.float32)

    def describe(self):
        return {
            "kind": "gaussian_families",
            "dim": self.dim,
            "families": list(self.names),
            "weights": self.weights.tolist(),
            "k": self.k,
        }

    def bounds(self):
        std = np.sqrt(np.einsum("fii->fi", self.covs))
        low = (self.means - 3 * std).min(0)
        high = (self.means + 3 * std).max(0)
        return low.astype(np.float32), high.astype(np.float32)


def _safe_cholesky(cov: np.ndarray) -> np.ndarray:
    cov = (cov + cov.T) / 2
    jitter = 0.0
    for _ in range(8):
        try:
            return np.linalg.cholesky(cov + jitter * np.eye(len(cov)))
        except np.linalg.LinAlgError:
            jitter = max(jitter * 10, 1e-9 * max(float(np.trace(cov)) / len(cov), 1e-12))
    w, v = np.linalg.eigh(cov)
    return v * np.sqrt(np.clip(w, 0, None))
