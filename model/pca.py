"""Principal component analysis for the three models: exact, Gram-matrix and randomised.

The appearance data of a talker is tall and wide (7,500+ frames by ~28,000 RGB
values), so the full covariance is out of reach. Two routes are offered:

* ``gram``: eigen-decomposition of the n-by-n matrix ``X X^T`` (exact; cost
  n^2 d + n^3, fine to a few thousand frames);
* ``randomized``: Halko, Martinsson and Tropp's range finder with power
  iterations, growing the rank until the variance target is met (cost ~ n d k).

``benchmarks/bench_pca.py`` measures both side by side; ``auto`` picks ``gram``
for small n and ``randomized`` above, the cross-over it found.

References
----------
Halko, Martinsson and Tropp, "Finding structure with randomness", SIAM Review
53(2), 2011.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facecast.errors import ModelError
from facecast.progress import Progress

GRAM_LIMIT = 3000


@dataclass(frozen=True)
class PCA:
    """A fitted PCA: ``x ~ mean + components @ weights``."""

    mean: np.ndarray         # (d,)
    components: np.ndarray   # (d, k), orthonormal columns
    variances: np.ndarray    # (k,), eigenvalues, descending
    total_variance: float    # trace of the full covariance

    @property
    def explained(self) -> np.ndarray:
        """Cumulative fraction of the total variance explained by the first 1..k modes."""
        return np.cumsum(self.variances) / self.total_variance


def modes_for(variances: np.ndarray, total: float, variance: float | None,
              count: int | None) -> int:
    """How many leading modes to keep: ``count`` if given, else the fewest reaching ``variance``."""
    available = int(np.sum(variances > total * 1e-12))
    if count is not None:
        if count < 1:
            raise ModelError(f"count: must be at least 1, got {count}")
        return min(count, available)
    if variance is None or not 0.0 < variance <= 1.0:
        raise ModelError(f"variance: must be in (0, 1], got {variance}")
    if variance >= 1.0:
        return available
    frac = np.cumsum(variances) / total
    return min(int(np.searchsorted(frac, variance * (1 - 1e-12)) + 1), available)


def _center(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = data.mean(axis=0, dtype=np.float64)
    return data - mean.astype(data.dtype), mean


def _truncate(mean, components, variances, total, variance, count) -> PCA:
    order = np.argsort(variances)[::-1]
    variances, components = variances[order], components[:, order]
    variances = np.maximum(variances, 0.0)
    k = modes_for(variances, total, variance, count)
    return PCA(mean, np.ascontiguousarray(components[:, :k]), variances[:k], float(total))


def pca_exact(data: np.ndarray, variance: float | None = 0.95,
              count: int | None = None) -> PCA:
    """PCA by the eigen-decomposition of the (d, d) covariance: for small d (shapes, b vectors)."""
    x, mean = _center(np.asarray(data, dtype=np.float64))
    n = len(x)
    cov = x.T @ x / max(n - 1, 1)
    vals, vecs = np.linalg.eigh(cov)
    return _truncate(mean, vecs, vals, float(np.trace(cov)), variance, count)


def pca_gram(data: np.ndarray, variance: float | None = 0.95,
             count: int | None = None, bar: Progress | None = None) -> PCA:
    """PCA through the (n, n) Gram matrix: exact, for n up to a few thousand."""
    x, mean = _center(data)
    n = len(x)
    gram = (x @ x.T).astype(np.float64)
    if bar:
        bar.update()
    vals, vecs = np.linalg.eigh(gram)
    if bar:
        bar.update()
    keep = vals > vals.max() * 1e-10
    vals, vecs = vals[keep], vecs[:, keep]
    components = (x.T @ vecs.astype(x.dtype)) / np.sqrt(vals).astype(x.dtype)
    total = float(np.trace(gram)) / max(n - 1, 1)
    return _truncate(mean, components, vals / max(n - 1, 1), total, variance, count)


def _rank_guess(x: np.ndarray, variance: float | None, count: int | None, seed: int) -> int:
    """A starting sketch rank: the modes a Gram PCA of a subsample needs, with headroom.

    A subsample needs fewer modes than the whole set for the same fraction
    (the design paper's Figure 1), so the guess is raised by half; the caller
    still checks the coverage and grows the rank if it falls short.
    """
    if count is not None:
        return count
    n = len(x)
    take = min(n, 1500)
    rows = np.sort(np.random.default_rng(seed).choice(n, take, replace=False))
    sub = pca_gram(x[rows], variance)
    return int(1.5 * sub.components.shape[1]) + 16


def pca_randomized(data: np.ndarray, variance: float | None = 0.95,
                   count: int | None = None, rank: int | None = None, power_iter: int = 2,
                   seed: int = 0, bar: Progress | None = None) -> PCA:
    """Randomised PCA; grows the sketch rank until ``variance`` (or ``count``) is covered."""
    x, mean = _center(data)
    n, d = x.shape
    total = float(np.einsum("ij,ij->", x, x, dtype=np.float64)) / max(n - 1, 1)
    rng = np.random.default_rng(seed)
    limit = min(n, d)
    k = min(rank or _rank_guess(x, variance, count, seed), limit)
    if bar:
        bar.update()
    while True:
        sketch = min(k + 16, limit)
        omega = rng.standard_normal((d, sketch)).astype(x.dtype)
        y = x @ omega
        del omega
        for _ in range(power_iter):
            q, _ = np.linalg.qr(y)
            q, _ = np.linalg.qr(x.T @ q)
            y = x @ q
            if bar:
                bar.update()
        q, _ = np.linalg.qr(y)
        small = q.T @ x                                  # (sketch, d)
        _, s, vt = np.linalg.svd(small, full_matrices=False)
        vals = (s.astype(np.float64) ** 2) / max(n - 1, 1)
        if bar:
            bar.update()
        covered = vals[:k].sum() / total if total > 0 else 1.0
        enough = (count is not None and k >= min(count, limit)) or (
            count is None and variance is not None and covered >= variance)
        if enough or k >= limit:
            return _truncate(mean, vt[:k].T, vals[:k], total, variance, count)
        k = min(int(1.5 * k) + 16, limit)


def pca(data: np.ndarray, variance: float | None = 0.95, count: int | None = None,
        method: str = "auto", label: str | None = None) -> PCA:
    """PCA of the rows of ``data`` by ``method``: "auto", "exact", "gram" or "randomized".

    With ``label``, a progress line counts the method's steps on stderr.
    """
    n, d = data.shape
    if n < 2:
        raise ModelError(f"PCA needs at least 2 samples, got {n}")
    if method == "auto":
        method = "exact" if d <= 512 else ("gram" if n <= GRAM_LIMIT else "randomized")
    if method == "exact":
        return pca_exact(data, variance, count)
    if method not in ("gram", "randomized"):
        raise ModelError(f"method: expected auto, exact, gram or randomized, got {method!r}")
    with Progress(f"{label} ({method})" if label else "", enabled=label is not None) as bar:
        if method == "gram":
            return pca_gram(data, variance, count, bar)
        return pca_randomized(data, variance, count, bar=bar)
