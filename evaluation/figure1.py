"""The design paper's Figure 1: combined-model parameters against training images.

Theobald et al. (AVSP 2001), section 5, Figure 1: for random training sets of a
growing number of images, the number of combined-model parameters needed to
capture {30, 70, 90, 91, 92, 93, 94, 95}% of the variance, 20 models per point,
mean and +-2 SD.

Definition
----------
A *model of m images* is the combined model as ``model/build.py`` builds it from
those m frames, except that the shape and the appearance sub-models keep ALL
their modes (so the combined PCA sees all the variance):

* shapes: generalised Procrustes alignment of the m landmark sets, all shape
  modes;
* appearance: the m frames shape-normalised into the reference frame, all
  appearance modes;
* shape weight ``W_s = r I`` with ``r^2 = total appearance variance / total
  shape variance`` of the m frames (Cootes' choice, ``build.shape_weight_of``);
* the combined PCA of ``[W_s b_s, b_a]``.

The *count* for a fraction f is the fewest leading combined eigenvalues whose
sum reaches f of the combined total (``pca.modes_for``, as the builder picks t).

Method (exact, and cheap enough for 161 models of up to 15,000 frames)
---------------------------------------------------------------------
With every sub-model mode kept, ``b_s`` and ``b_a`` are orthogonal rotations of
the centred aligned shape vectors S and appearance vectors A, so the combined
eigenvalues are those of the covariance of ``Z = [W_s S, A]``, and the non-zero
ones are the eigenvalues of its m-by-m Gram matrix divided by (m - 1)::

    Z Z^T = W_s^2 S S^T + A A^T,    W_s^2 = trace(A A^T) / trace(S S^T).

1. Pass 1 (:func:`~facecast.model.build.collect_shapes`): the landmarks of every
   usable frame. Pass 2: the appearance vectors of ALL usable frames, sampled
   into ONE reference frame, the ``mean`` reference built on the Procrustes
   mean of all frames, scaled as the builder scales it. *Approximation*: every
   subset's appearance is shape-normalised to the all-frames mean shape rather
   than to the subset's own Procrustes mean; the difference is a sub-pixel
   change of the reference mesh (on GRID s1, placed at the reference's scale
   and aligned, the farthest landmark of a random subset's mean moves 0.5 px
   on average, 0.7 px at worst, at m = 50; 0.1 px at m = 1,000), not a change
   of the model's definition.
2. The appearance vectors are centred on their global mean and the full Gram
   matrix ``G_A = X X^T`` (n x n, float32) is formed in row blocks, lower
   triangle only (:func:`appearance_gram`); the (n, 3N) data are then freed.
3. Per subset ``idx`` of size m (:func:`combined_spectrum`): Procrustes on the
   subset's shapes, ``G_S`` from its centred aligned shape vectors; the subset's
   appearance Gram ``G_A[idx][:, idx]`` (float64) centred exactly as
   ``H G H`` with ``H = I - 1 1^T / m``, computed as G - row means - column
   means + grand mean (:func:`centre_gram`); then ``W_s^2 G_S + H G H`` and its
   leading eigenvalues.
4. Random subsets: ``numpy.random.default_rng(seed)``; for each size in the
   order given and each repeat, ``m`` frames drawn without replacement from all
   usable frames. A size that is not smaller than the number of usable frames is
   the whole set and is computed once (1 repeat; no random draw).

Eigen-solver (measured on this project's 2-core machine on GRID s1; see
``benchmarks/figure1_notes.md``): only the eigenvalues up to 95% of the trace
(and up to the largest t of the perceptual test, 217) are needed.

* Up to ``EIGH_LIMIT`` (2,500) images: all eigenvalues from LAPACK
  (``scipy.linalg.eigvalsh``, driver ``ev``): 0.2 s at m = 1,000, 0.7 s at
  2,000, 0.9 s at 2,500, where the solver below breaks even.
* Above: block Lanczos (:func:`_krylov_leading`): a block Krylov space of
  ``g`` (block 128, random start, full re-orthogonalisation, BLAS-3 products),
  Rayleigh-Ritz, grown until the Ritz values reach 95% and every Ritz pair up
  to the last one needed has relative residual <= 0.02. Ritz values are lower
  bounds of the eigenvalues (interlacing), so a count can only err upwards;
  against LAPACK on GRID s1 (m = 3,000 and 10,000, and the full 14,964) every
  count matched and the cumulative fraction at t = 217 differed by < 1e-7.
  About 2.5 s per model at m = 5,000 and 7 s at 10,000 (gather and centring
  included), where LAPACK takes 270 s and ARPACK (``scipy.sparse.linalg.eigsh``,
  k = 600, memory-bound matrix-vector products) 250 s.

``method`` forces one solver ("eigvalsh", "krylov", or "eigsh" for ARPACK).

Outputs (in the output folder)
------------------------------
``figure1.csv``
    one row per (n_images, variance): ``n_images, variance, repeats, mean, sd,
    min, max`` -- the count statistics over the repeats; ``variance`` is the
    fraction (0.9 = 90%); ``sd`` is the sample SD (ddof 1), 0 for one repeat.
``figure1_t.csv``
    one row per (n_images, t) for the perceptual test's t = 1, 2, 3, 6, 14, 67,
    217: ``n_images, t, repeats, mean_fraction, sd_fraction, min_fraction,
    max_fraction`` -- the fraction of the combined variance the first t
    parameters capture (1.0 once t reaches the rank m - 1).
``figure1_models.csv``
    one row per model: ``n_images, repeat, shape_weight, combined_total``, a
    count per fraction (``count_0.30``...) and a fraction per t
    (``captured_t1``...).
``figure1.png``
    the figure: log x axis, one curve per fraction, error bars +-2 SD.
``figure1.json``
    the run's settings, corpus sizes, solver per size and step timings.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse.linalg

from facecast.model.build import (collect_shapes, make_reference, reference_area,
                                  sample_appearance)
from facecast.model.pca import modes_for
from facecast.model.procrustes import generalised_procrustes
from facecast.corpus.reader import Corpus, open_corpus
from facecast.errors import ModelError
from facecast.progress import Progress

__all__ = [
    "FRACTIONS", "T_VALUES", "DEFAULT_SIZES", "EIGH_LIMIT",
    "Spectrum", "appearance_gram", "centre_gram", "aligned_shape_vectors",
    "combined_gram", "combined_spectrum", "counts_for", "captured_at",
    "combined_counts", "resolve_sizes", "run_figure1", "plot_figure1",
]

FRACTIONS = (0.30, 0.70, 0.90, 0.91, 0.92, 0.93, 0.94, 0.95)
T_VALUES = (1, 2, 3, 6, 14, 67, 217)
DEFAULT_SIZES: tuple[int | None, ...] = (50, 100, 200, 500, 1000, 2000, 5000, 10000, None)
DEFAULT_REPEATS = 20

# Above this many images the leading eigenvalues come from ARPACK rather than a
# full LAPACK decomposition (measured; see the module docstring).
EIGH_LIMIT = 2500

# Block Lanczos: block size, and the largest relative residual accepted for a
# Ritz pair the counts depend on.
KRYLOV_BLOCK = 128
KRYLOV_RTOL = 0.02

# Rows per block when gathering and centring a subset's Gram matrix.
ROW_BLOCK = 512

# Rows of the appearance matrix per block of the Gram product.
GRAM_BLOCK = 1024


@dataclass(frozen=True)
class Spectrum:
    """Leading combined variances of one model, descending, and the total."""

    variances: np.ndarray   # (k,) eigenvalues of cov(Z), descending
    total: float            # trace of cov(Z): all the combined variance
    complete: bool          # all m eigenvalues, or only the leading k
    shape_weight: float     # W_s of the subset
    method: str             # the solver used: "eigvalsh", "krylov" or "eigsh"

    def captured(self, t: int) -> float:
        """Fraction of the total captured by the first ``t`` parameters."""
        return captured_at(self, (t,))[0]


# --------------------------------------------------------------------------- Gram matrices


def appearance_gram(data: np.ndarray, block: int = GRAM_BLOCK,
                    progress: bool = True) -> np.ndarray:
    """The Gram matrix (n, n) float32 of ``data`` centred on its mean.

    ``data`` (n, d) is centred IN PLACE (it is the caller's 1.7 GB scratch
    matrix; a copy would double the peak). Only the blocks on and below the
    diagonal are multiplied, and mirrored, so the cost is n^2 d flops and the
    result is exactly symmetric on every processor.
    """
    if data.ndim != 2:
        raise ValueError(f"data: expected (n, d), got {data.shape}")
    n = len(data)
    mean = data.mean(axis=0, dtype=np.float64)
    data -= mean.astype(data.dtype)
    gram = np.empty((n, n), dtype=np.float32)
    starts = list(range(0, n, block))
    # Work in a block is proportional to its stop index; count it that way.
    with Progress("appearance Gram", total=sum(min(s + block, n) for s in starts),
                  enabled=progress) as bar:
        for start in starts:
            stop = min(start + block, n)
            gram[start:stop, :stop] = data[start:stop] @ data[:stop].T
            # Mirror from one triangle, so the result is symmetric to the last bit:
            # whether a product's diagonal block comes out exactly symmetric
            # depends on the BLAS kernel the processor selects.
            diagonal = gram[start:stop, start:stop]
            upper = np.triu_indices(stop - start, 1)
            diagonal[upper] = diagonal.T[upper]
            gram[:start, start:stop] = gram[start:stop, :start].T
            bar.update(stop)
    return gram


def centre_gram(gram: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``H G H`` with ``H = I - 1 1^T / m``, as G - row means - column means + grand mean.

    Equals the Gram matrix of the rows re-centred on their own mean. Returns a
    float64 array (``out`` if given, which may be ``gram`` itself).
    """
    g = np.asarray(gram)
    if out is None:
        out = g.astype(np.float64, copy=True)
    elif out is not g:
        out[...] = g
    rows = out.mean(axis=1)
    cols = out.mean(axis=0)
    grand = rows.mean()
    out -= rows[:, None]
    out -= cols[None, :]
    out += grand
    return out


def aligned_shape_vectors(shapes: np.ndarray) -> np.ndarray:
    """Generalised Procrustes of ``shapes`` (m, p, 2), as centred (m, 2p) vectors.

    Rows are (x0, y0, x1, y1, ...), the builder's shape-vector layout; the
    column mean is removed, as the shape PCA removes it.
    """
    _, aligned, _ = generalised_procrustes(shapes)
    m, p, _ = aligned.shape
    vec = aligned.reshape(m, 2 * p)
    return vec - vec.mean(axis=0)


def combined_gram(gram_app: np.ndarray, shapes: np.ndarray, idx: np.ndarray,
                  out: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Gram matrix (m, m) float64 of ``Z = [W_s S, A]`` for the frames ``idx``, and W_s.

    ``gram_app`` is the appearance Gram of all frames (any common centring:
    the subset block is re-centred exactly, :func:`centre_gram`'s formula);
    ``shapes`` are the image-space landmarks (n, p, 2) of all frames,
    re-aligned here on the subset alone. ``out``: an (m, m) float64 buffer to
    reuse (saves page-faulting a fresh 0.8 GB per model at m = 10,000). The
    gather, the centring and the shape term go through it in row blocks.
    """
    idx = np.asarray(idx)
    m = len(idx)
    if idx.ndim != 1 or m < 2:
        raise ModelError(f"a model needs at least 2 images, got {m}")
    if out is None:
        out = np.empty((m, m))
    elif out.shape != (m, m) or out.dtype != np.float64:
        raise ValueError(f"out: expected ({m}, {m}) float64, got {out.shape} {out.dtype}")
    for a in range(0, m, ROW_BLOCK):
        out[a:a + ROW_BLOCK] = gram_app[idx[a:a + ROW_BLOCK]][:, idx]
    rows = out.mean(axis=1)
    cols = out.mean(axis=0)
    grand = float(rows.mean())
    s = aligned_shape_vectors(np.asarray(shapes, dtype=np.float64)[idx])
    shape_total = float(np.einsum("ij,ij->", s, s))
    # trace of the centred block: sum of G_ii - r_i - c_i + grand
    app_total = float(np.trace(out) - rows.sum() - cols.sum() + m * grand)
    if shape_total <= 0 or app_total <= 0:
        raise ModelError("a subset with no shape or no appearance variation has no combined model")
    w2 = app_total / shape_total
    tmp = np.empty((min(ROW_BLOCK, m), m))
    for a in range(0, m, ROW_BLOCK):
        b = min(a + ROW_BLOCK, m)
        t = tmp[:b - a]
        np.matmul(s[a:b], s.T, out=t)
        t *= w2
        t -= cols[None, :]
        t += (grand - rows[a:b])[:, None]
        out[a:b] += t
    return out, float(np.sqrt(w2))


# --------------------------------------------------------------------------- spectra


def _eigsh_leading(g: np.ndarray, target: float, min_count: int, k: int) -> np.ndarray:
    """Leading eigenvalues of symmetric ``g`` by ARPACK (descending), enough to reach ``target``."""
    m = len(g)
    while True:
        k = int(min(max(k, min_count, 8), m - 1))
        vals = scipy.sparse.linalg.eigsh(g, k=k, which="LA", return_eigenvectors=False)
        vals = np.sort(np.maximum(vals, 0.0))[::-1]
        if (vals.sum() >= target and k >= min_count) or k >= m - 1:
            return vals
        k = int(1.5 * k) + 16


def _orthonormalise(z: np.ndarray) -> np.ndarray:
    """Orthonormal columns spanning ``z`` (m, b): Cholesky QR twice, else Householder.

    CholQR2 is a few BLAS-3 products, several times faster than LAPACK's QR on
    a tall block, and as accurate once repeated (Yamamoto et al. 2015); a
    nearly rank-deficient block (Cholesky fails) goes to ``numpy.linalg.qr``.
    """
    try:
        for _ in range(2):
            chol = np.linalg.cholesky(z.T @ z)
            z = scipy.linalg.solve_triangular(chol, z.T, lower=True, check_finite=False).T
        return np.ascontiguousarray(z)
    except np.linalg.LinAlgError:
        return np.linalg.qr(z)[0]


def _krylov_leading(g: np.ndarray, target: float, min_count: int, k: int,
                    block: int = KRYLOV_BLOCK, rtol: float = KRYLOV_RTOL,
                    seed: int = 0) -> np.ndarray | None:
    """Leading eigenvalues of symmetric ``g`` by block Lanczos, or None if it would not pay.

    Block Krylov space ``[V, gV, g^2 V, ...]`` (random start, full
    re-orthogonalisation, every product a BLAS-3 matrix product), then
    Rayleigh-Ritz. Blocks are added until (a) the Ritz values reach
    ``target``, and (b) every Ritz pair up to the last one needed (the count
    for ``target`` or ``min_count``, plus a margin) has a relative residual
    ``|g y - theta y| / theta <= rtol``. Ritz values never exceed the
    eigenvalues they approximate (interlacing), and their error is of the
    order of the residual squared over the gap; see the module docstring
    for the check against LAPACK. Returns None when the space would have to
    grow past half of ``g``'s order (then a full decomposition is cheaper).
    """
    m = len(g)
    limit = m // 2
    dim0 = int(1.5 * max(k, min_count)) + block
    if dim0 > limit:
        return None
    rng = np.random.default_rng(seed)
    cap = min(limit, 2 * dim0) + block
    basis = np.empty((m, cap))
    products = np.empty((m, cap))
    q = _orthonormalise(rng.standard_normal((m, block)))
    basis[:, :block] = q
    products[:, :block] = g @ q
    dim = block
    check_at = dim0
    while True:
        if dim >= check_at:
            t = basis[:, :dim].T @ products[:, :dim]
            theta, s = np.linalg.eigh((t + t.T) * 0.5)
            theta, s = theta[::-1], s[:, ::-1]
            cum = np.cumsum(theta)
            if cum[-1] >= target:
                need = max(int(np.searchsorted(cum, target)) + 1, min_count) + 8
                need = min(need, dim)
                y = s[:, :need]
                resid = products[:, :dim] @ y - (basis[:, :dim] @ y) * theta[:need]
                rel = np.linalg.norm(resid, axis=0) / np.maximum(theta[:need], 1e-300)
                if rel.max() <= rtol:
                    return np.maximum(theta[:need], 0.0)
            check_at = dim + block
        if dim + block > limit:
            return None
        if dim + block > basis.shape[1]:        # grow the workspace
            cap = min(limit, 2 * basis.shape[1]) + block
            basis = np.concatenate([basis, np.empty((m, cap - basis.shape[1]))], axis=1)
            products = np.concatenate([products, np.empty((m, cap - products.shape[1]))], axis=1)
        z = products[:, dim - block:dim].copy()
        for _ in range(2):                      # twice is enough (Kahan)
            z -= basis[:, :dim] @ (basis[:, :dim].T @ z)
        q = _orthonormalise(z)
        basis[:, dim:dim + block] = q
        products[:, dim:dim + block] = g @ q
        dim += block


def combined_spectrum(gram_app: np.ndarray, shapes: np.ndarray, idx: np.ndarray,
                      upto: float = max(FRACTIONS), min_count: int = max(T_VALUES),
                      method: str = "auto", k_hint: int | None = None,
                      out: np.ndarray | None = None) -> Spectrum:
    """The combined variances of the model of frames ``idx``: see the module docstring.

    Only the leading eigenvalues are guaranteed: enough to reach ``upto`` of
    the total and at least ``min_count`` of them (when the rank allows).
    ``method``: "auto" (LAPACK up to ``EIGH_LIMIT`` images, else "krylov"),
    "eigvalsh" (all eigenvalues, LAPACK), "krylov" (leading ones, block
    Lanczos; falls back to LAPACK where that is cheaper) or "eigsh" (leading
    ones, ARPACK). ``k_hint`` is a first guess of the number needed; ``out``
    an (m, m) float64 scratch buffer (overwritten).
    """
    if method not in ("auto", "eigvalsh", "krylov", "eigsh"):
        raise ModelError(f"method: expected auto, eigvalsh, krylov or eigsh, got {method!r}")
    g, w_s = combined_gram(gram_app, shapes, idx, out=out)
    m = len(g)
    trace = float(np.trace(g))
    if method == "auto":
        method = "eigvalsh" if m <= EIGH_LIMIT else "krylov"
    if m <= min_count + 2:
        method = "eigvalsh"
    # A margin over the target, so rounding never stops an iteration one short.
    target = upto * trace * (1 + 1e-9)
    vals = None
    if method == "krylov":
        vals = _krylov_leading(g, target, min_count, k_hint or min_count)
        if vals is None:
            method = "eigvalsh"
    elif method == "eigsh":
        vals = _eigsh_leading(g, target, min_count, k_hint or 2 * min_count)
    if vals is None:
        vals = scipy.linalg.eigvalsh(g, overwrite_a=True, check_finite=False, driver="ev")
        vals = np.maximum(vals[::-1], 0.0)
        complete = True
    else:
        complete = len(vals) >= m - 1
    scale = 1.0 / (m - 1)
    return Spectrum(vals * scale, trace * scale, complete, w_s, method)


def counts_for(spectrum: Spectrum, fractions: Iterable[float] = FRACTIONS) -> np.ndarray:
    """For each fraction, the fewest leading combined parameters reaching it (int array)."""
    vals, total = spectrum.variances, spectrum.total
    covered = vals.sum() / total if total > 0 else 1.0
    out = []
    for f in fractions:
        if not spectrum.complete and covered < f * (1 - 1e-12):
            raise ModelError(f"spectrum: the {len(vals)} leading eigenvalues cover "
                             f"{covered:.4f}, not {f}")
        out.append(modes_for(vals, total, float(f), None))
    return np.array(out, dtype=np.int64)


def captured_at(spectrum: Spectrum, ts: Iterable[int] = T_VALUES) -> np.ndarray:
    """For each t, the fraction of the combined variance the first t parameters capture."""
    vals, total = spectrum.variances, spectrum.total
    cum = np.cumsum(vals) / total if total > 0 else np.ones(len(vals))
    out = []
    for t in ts:
        if t <= len(cum):
            out.append(min(float(cum[t - 1]), 1.0))
        elif spectrum.complete:
            out.append(1.0)   # beyond the rank: everything
        else:
            raise ModelError(f"spectrum: only {len(vals)} leading eigenvalues, t = {t} asked")
    return np.array(out)


def combined_counts(gram_app: np.ndarray, shapes: np.ndarray, idx,
                    fractions: Sequence[float] = FRACTIONS, method: str = "auto") -> np.ndarray:
    """The counts for ``fractions`` of the model of frames ``idx`` (see the module docstring)."""
    spec = combined_spectrum(gram_app, shapes, np.asarray(idx), upto=max(fractions),
                             min_count=1, method=method)
    return counts_for(spec, fractions)


# --------------------------------------------------------------------------- the run


def resolve_sizes(sizes: Iterable[int | None] | None, n: int) -> list[int]:
    """Sizes as image counts: None or anything >= n means all n; sorted, without repeats."""
    if sizes is None:
        sizes = DEFAULT_SIZES
    out = set()
    for s in sizes:
        if s is None or s >= n:
            out.add(n)
        elif s < 3:
            raise ModelError(f"sizes: a model needs at least 3 images, got {s}")
        else:
            out.add(int(s))
    return sorted(out)


def _summary(values: np.ndarray) -> tuple[float, float, float, float]:
    values = np.asarray(values, dtype=np.float64)
    sd = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return float(values.mean()), sd, float(values.min()), float(values.max())


def _frac(f: float) -> str:
    """0.3 -> "0.30", 0.905 -> "0.905": two decimals unless more are needed."""
    return f"{f:.2f}" if abs(round(f, 2) - f) < 1e-12 else f"{f:g}"


def _pct(f: float) -> str:
    return f"{100 * f:g}%"


def plot_figure1(stats: dict[int, dict[float, tuple]], path: str | Path,
                 title: str = "Combined-model parameters against training images",
                 subtitle: str = "") -> Path:
    """Draw Figure 1: ``stats[n_images][fraction] = (mean, sd, ...)``; writes a PNG."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    sizes = sorted(stats)
    fractions = sorted({f for row in stats.values() for f in row}, reverse=True)
    fig, ax = plt.subplots(figsize=(8, 6), dpi=120)
    cmap = plt.get_cmap("viridis")
    for i, f in enumerate(fractions):
        mean = np.array([stats[s][f][0] for s in sizes])
        sd = np.array([stats[s][f][1] for s in sizes])
        ax.errorbar(sizes, mean, yerr=2 * sd, marker="o", markersize=3, capsize=3,
                    linewidth=1.2, elinewidth=0.8,
                    color=cmap(0.85 * i / max(len(fractions) - 1, 1)), label=_pct(f))
    ax.set_xscale("log")
    ax.set_xticks(sizes)
    ax.set_xticklabels([str(s) for s in sizes], fontsize=8)
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("number of training images")
    ax.set_ylabel("combined-model parameters")
    ax.set_title(title + (f"\n{subtitle}" if subtitle else ""), fontsize=11)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(title="variance", loc="upper left", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    os.replace(tmp, path)


def run_figure1(corpus: Corpus | str | Path, output: str | Path,
                sizes: Iterable[int | None] | None = None, repeats: int = DEFAULT_REPEATS,
                seed: int = 0, progress: bool = True,
                fractions: Sequence[float] = FRACTIONS,
                ts: Sequence[int] = T_VALUES, method: str = "auto") -> dict:
    """Compute Figure 1 for ``corpus`` and write it into the folder ``output``.

    ``sizes``: training-set sizes (default 50 ... 10000 and all; None or a
    size >= the usable frames means all of them, done once). ``repeats``:
    random models per size. Returns a dict of the output paths, the summary
    statistics and the timings (also written to ``figure1.json``).
    """
    if repeats < 1:
        raise ModelError(f"repeats: must be at least 1, got {repeats}")
    fractions, ts = _check_targets(fractions, ts)
    if not isinstance(corpus, Corpus):
        corpus = open_corpus(corpus)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.monotonic()
    training, n_pixels, dim, gram = _shapes_and_gram(corpus, progress, timings)
    n = len(training.frames)
    plan = [(m, 1 if m >= n else repeats) for m in resolve_sizes(sizes, n)]
    t = time.monotonic()
    runs = _run_models(gram, training.shapes, plan, np.random.default_rng(seed), fractions, ts,
                       method, progress)
    timings["models_s"] = time.monotonic() - t
    del gram

    stats, count_rows = _count_table(plan, fractions, runs.counts)
    t_stats, t_rows = _captured_table(plan, ts, runs.captured)
    paths = _write_tables(output, fractions, ts, count_rows, t_rows, runs.per_model)
    paths["png"] = plot_figure1(
        stats, output / "figure1.png",
        subtitle=(f"{Path(corpus.root).name}: {n} frames, {training.shapes.shape[1]} landmarks, "
                  f"{n_pixels} pixels; {repeats} models per point, error bars \u00b12 SD"))
    timings["total_s"] = time.monotonic() - t0
    result = _run_record(corpus, training, n_pixels, dim, plan, seed, fractions, ts, runs, stats,
                         timings)
    paths["json"] = output / "figure1.json"
    paths["json"].write_text(json.dumps(result, indent=2) + "\n")
    if progress:
        print(f"wrote {paths['csv']}, {paths['t_csv']}, {paths['models_csv']}, {paths['png']}, "
              f"{paths['json']} ({n} frames, {sum(r for _, r in plan)} models, "
              f"{timings['total_s']:.0f} s)", file=sys.stderr)
    result.update(paths, stats=stats, t_stats=t_stats)
    return result


def _check_targets(fractions: Sequence[float], ts: Sequence[int]) -> tuple[tuple, tuple]:
    """``fractions`` and ``ts`` sorted as tuples, each checked."""
    fractions = tuple(sorted(float(f) for f in fractions))
    ts = tuple(sorted(int(t) for t in ts))
    if not fractions or not all(0.0 < f < 1.0 for f in fractions):
        raise ModelError(f"fractions: each must be in (0, 1), got {fractions}")
    if not ts or ts[0] < 1:
        raise ModelError(f"ts: each must be a positive whole number, got {ts}")
    return fractions, ts


def _shapes_and_gram(corpus: Corpus, progress: bool, timings: dict[str, float]):
    """(training shapes, reference pixels, appearance dimension, appearance Gram) of every
    usable frame: pass 1, the single reference frame (as build_model makes it), pass 2."""
    t = time.monotonic()
    training = collect_shapes(corpus, progress)
    mean, _, _ = generalised_procrustes(training.shapes)
    ref, _ = make_reference(mean, "mean", None, reference_area(training.shapes))
    timings["shapes_s"] = time.monotonic() - t
    # The appearance matrix is freed as soon as its Gram matrix is formed.
    t = time.monotonic()
    data = sample_appearance(corpus, ref, training, progress)
    dim = data.shape[1]
    timings["appearance_s"] = time.monotonic() - t
    t = time.monotonic()
    gram = appearance_gram(data, progress=progress)
    del data
    timings["gram_s"] = time.monotonic() - t
    return training, ref.n_pixels, dim, gram


@dataclass(frozen=True)
class _ModelRuns:
    """What every model of the run gave, by size m."""

    per_model: list[list]              # rows of figure1_models.csv
    counts: dict[int, np.ndarray]      # (repeats, fractions) counts
    captured: dict[int, np.ndarray]    # (repeats, ts) captured fractions
    solver: dict[int, set[str]]        # the solvers used
    size_time: dict[int, float]        # seconds


def _run_models(gram: np.ndarray, shapes: np.ndarray, plan: list[tuple[int, int]],
                rng: np.random.Generator, fractions: tuple, ts: tuple, method: str,
                progress: bool) -> _ModelRuns:
    """The combined spectrum of every random model of ``plan`` [(size, repeats)], in order."""
    n = len(gram)
    runs = _ModelRuns([], {}, {}, {}, {})
    k_hint = None
    with Progress("figure 1 models", total=sum(r for _, r in plan), enabled=progress) as bar:
        for m, reps in plan:
            ts_m = time.monotonic()
            c_rows, f_rows = [], []
            buffer = None       # free the last size's scratch before the next
            buffer = np.empty((m, m))
            for r in range(reps):
                idx = np.arange(n) if m >= n else np.sort(rng.choice(n, size=m, replace=False))
                spec = combined_spectrum(gram, shapes, idx, upto=max(fractions),
                                         min_count=max(ts), method=method, k_hint=k_hint,
                                         out=buffer)
                c = counts_for(spec, fractions)
                f = captured_at(spec, ts)
                if not spec.complete:
                    # the next model (same size or larger) needs about as many
                    k_hint = int(c.max()) + 8
                c_rows.append(c)
                f_rows.append(f)
                runs.solver.setdefault(m, set()).add(spec.method)
                runs.per_model.append([m, r, f"{spec.shape_weight:.6g}", f"{spec.total:.6g}",
                                       *c.tolist(), *(f"{x:.6f}" for x in f)])
                bar.update()
            runs.counts[m] = np.array(c_rows)
            runs.captured[m] = np.array(f_rows)
            runs.size_time[m] = time.monotonic() - ts_m
        del buffer
    return runs


def _count_table(plan, fractions: tuple, counts: dict[int, np.ndarray]):
    """(stats[m][fraction] = (mean, sd, min, max), the rows of figure1.csv)."""
    stats: dict[int, dict[float, tuple]] = {}
    rows = []
    for m, _ in plan:
        stats[m] = {}
        for j, f in enumerate(fractions):
            s = _summary(counts[m][:, j])
            stats[m][f] = s
            rows.append([m, _frac(f), len(counts[m]), f"{s[0]:.2f}", f"{s[1]:.2f}",
                         int(s[2]), int(s[3])])
    return stats, rows


def _captured_table(plan, ts: tuple, captured: dict[int, np.ndarray]):
    """(t_stats[m][t] = (mean, sd, min, max), the rows of figure1_t.csv)."""
    t_stats: dict[int, dict[int, tuple]] = {}
    rows = []
    for m, _ in plan:
        t_stats[m] = {}
        for j, tv in enumerate(ts):
            s = _summary(captured[m][:, j])
            t_stats[m][tv] = s
            rows.append([m, tv, len(captured[m]), *(f"{x:.6f}" for x in s)])
    return t_stats, rows


def _write_tables(output: Path, fractions: tuple, ts: tuple, count_rows: list, t_rows: list,
                  per_model: list) -> dict[str, Path]:
    """The three CSV files; their paths under the result's keys csv, t_csv and models_csv."""
    paths = {"csv": output / "figure1.csv", "t_csv": output / "figure1_t.csv",
             "models_csv": output / "figure1_models.csv"}
    _write_csv(paths["csv"], ["n_images", "variance", "repeats", "mean", "sd", "min", "max"],
               count_rows)
    _write_csv(paths["t_csv"], ["n_images", "t", "repeats", "mean_fraction", "sd_fraction",
                                "min_fraction", "max_fraction"], t_rows)
    _write_csv(paths["models_csv"], ["n_images", "repeat", "shape_weight", "combined_total",
                                     *(f"count_{_frac(f)}" for f in fractions),
                                     *(f"captured_t{tv}" for tv in ts)], per_model)
    return paths


def _run_record(corpus: Corpus, training, n_pixels: int, dim: int, plan, seed: int,
                fractions: tuple, ts: tuple, runs: _ModelRuns, stats: dict,
                timings: dict[str, float]) -> dict:
    """The run's settings, corpus sizes, solver per size and timings (``figure1.json``)."""
    return {
        "corpus": str(corpus.root),
        "frames_used": len(training.frames),
        "frames_skipped": training.report.frames_skipped,
        "n_landmarks": int(training.shapes.shape[1]),
        "n_pixels": int(n_pixels),
        "appearance_dim": int(dim),
        "sizes": [m for m, _ in plan],
        "repeats": {str(m): r for m, r in plan},
        "seed": seed,
        "fractions": list(fractions),
        "ts": list(ts),
        "solver": {str(m): "+".join(sorted(runs.solver[m])) for m, _ in plan},
        "eigh_limit": EIGH_LIMIT,
        "timings": {k: round(v, 2) for k, v in timings.items()},
        "size_seconds": {str(m): round(v, 2) for m, v in runs.size_time.items()},
        "mean_counts": {str(m): {_pct(f): round(stats[m][f][0], 2) for f in fractions}
                        for m, _ in plan},
    }
