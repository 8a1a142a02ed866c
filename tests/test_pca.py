"""PCA by three routes (model/pca.py): agreement on a known spectrum, mode selection, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import subspace_angles

from facecast.model.pca import modes_for, pca, pca_exact, pca_gram, pca_randomized
from facecast.errors import ModelError

METHODS = ["exact", "gram", "randomized"]


def known_spectrum(n: int = 300, d: int = 80, variances=None, seed: int = 0):
    """Data whose sample covariance has exactly ``variances`` along known directions.

    Returns (data, variances, directions (d, k), mean).
    """
    rng = np.random.default_rng(seed)
    if variances is None:
        variances = 50.0 * 0.6 ** np.arange(12)
    variances = np.asarray(variances, dtype=np.float64)
    k = len(variances)
    u = rng.standard_normal((n, k))
    u -= u.mean(axis=0)
    u, _ = np.linalg.qr(u)                     # orthonormal, still centred columns
    v, _ = np.linalg.qr(rng.standard_normal((d, k)))
    mean = rng.uniform(-5, 5, d)
    data = mean + (u * np.sqrt(variances * (n - 1))) @ v.T
    return data, variances, v, mean


@pytest.fixture(scope="module")
def spectrum():
    return known_spectrum()


@pytest.mark.parametrize("method", METHODS)
def test_each_method_recovers_a_known_spectrum(spectrum, method):
    data, variances, directions, mean = spectrum
    k = len(variances)
    fit = pca(data, count=k, method=method)
    np.testing.assert_allclose(fit.mean, mean, atol=1e-10)
    np.testing.assert_allclose(fit.variances, variances, rtol=1e-8)
    assert np.isclose(fit.total_variance, variances.sum(), rtol=1e-10)
    # orthonormal components spanning the known subspace
    np.testing.assert_allclose(fit.components.T @ fit.components, np.eye(k), atol=1e-8)
    assert subspace_angles(fit.components, directions).max() < 1e-6
    # distinct eigenvalues: each component is its direction, up to sign
    np.testing.assert_allclose(np.abs((fit.components * directions).sum(axis=0)), 1.0, atol=1e-8)


@pytest.mark.parametrize("fraction", [0.5, 0.8, 0.95, 0.999])
def test_methods_agree_on_variances_and_subspace(fraction):
    # full-rank data: the known spectrum plus small isotropic noise
    data, _, _, _ = known_spectrum(n=250, d=60, seed=4)
    data = data + 0.05 * np.random.default_rng(9).standard_normal(data.shape)
    fits = {m: pca(data, fraction, method=m) for m in METHODS}
    k = fits["exact"].components.shape[1]
    for m in ("gram", "randomized"):
        fit = fits[m]
        assert fit.components.shape[1] == k, m
        np.testing.assert_allclose(fit.variances, fits["exact"].variances, rtol=1e-6)
        assert np.isclose(fit.total_variance, fits["exact"].total_variance, rtol=1e-10)
        assert subspace_angles(fit.components, fits["exact"].components).max() < 1e-4
    assert fits["exact"].explained[-1] >= fraction
    if k > 1:
        assert fits["exact"].explained[-2] < fraction


def test_randomized_grows_its_rank_until_the_fraction_is_covered(spectrum):
    data, variances, directions, _ = spectrum
    target = 0.999
    need = int(np.searchsorted(np.cumsum(variances) / variances.sum(), target) + 1)
    fit = pca_randomized(data, target, rank=2)       # a sketch far too small to start with
    assert fit.components.shape[1] == need
    assert fit.explained[-1] >= target
    assert subspace_angles(fit.components, directions[:, :need]).max() < 1e-6


def test_explained_is_the_cumulative_fraction(spectrum):
    data, variances, _, _ = spectrum
    fit = pca_exact(data, count=5)
    np.testing.assert_allclose(fit.explained, np.cumsum(variances[:5]) / variances.sum(),
                               rtol=1e-10)


@pytest.mark.parametrize("method", METHODS)
def test_full_variance_keeps_every_nonzero_mode(method):
    # rank 5 in 40 dimensions: 1.0 keeps exactly the 5 real modes, no numerical noise
    data, variances, directions, _ = known_spectrum(n=60, d=40, variances=[9, 4, 3, 2, 1], seed=2)
    fit = pca(data, 1.0, method=method)
    assert fit.components.shape[1] == 5
    np.testing.assert_allclose(fit.variances, variances, rtol=1e-8)
    assert subspace_angles(fit.components, directions).max() < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_count_overrides_variance(spectrum, method):
    data = spectrum[0]
    assert pca(data, 0.01, count=7, method=method).components.shape[1] == 7
    assert pca(data, None, count=3, method=method).components.shape[1] == 3


# --- modes_for -------------------------------------------------------------------

def test_modes_for_picks_the_fewest_modes_reaching_the_fraction():
    v = np.array([4.0, 3.0, 2.0, 1.0])
    assert modes_for(v, 10.0, 0.4, None) == 1        # 0.4 is reached by one mode exactly
    assert modes_for(v, 10.0, 0.41, None) == 2
    assert modes_for(v, 10.0, 0.7, None) == 2
    assert modes_for(v, 10.0, 0.71, None) == 3
    assert modes_for(v, 10.0, 0.9, None) == 3
    assert modes_for(v, 10.0, 0.95, None) == 4
    assert modes_for(v, 10.0, 1.0, None) == 4


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(1e-6, 1e3), min_size=1, max_size=30),
       st.floats(1e-6, 1.0, exclude_min=False))
def test_modes_for_is_minimal(values, fraction):
    v = np.sort(np.array(values))[::-1]
    total = float(v.sum())
    k = modes_for(v, total, fraction, None)
    frac = np.cumsum(v) / total
    assert 1 <= k <= len(v)
    assert frac[k - 1] >= fraction * (1 - 1e-9)
    if k > 1:
        assert frac[k - 2] < fraction


def test_modes_for_count_overrides_and_is_capped_at_the_nonzero_modes():
    v = np.array([5.0, 3.0, 2.0, 0.0, 0.0])
    assert modes_for(v, 10.0, 0.5, 3) == 3
    assert modes_for(v, 10.0, None, 2) == 2           # no variance needed with a count
    assert modes_for(v, 10.0, 0.5, 5) == 3            # zero modes are never kept
    assert modes_for(v, 10.0, 1.0, None) == 3         # nor by "everything"


@pytest.mark.parametrize("variance", [0.0, -0.1, 1.5, None, float("nan")])
def test_modes_for_rejects_a_bad_variance_by_name(variance):
    with pytest.raises(ModelError, match="variance"):
        modes_for(np.array([2.0, 1.0]), 3.0, variance, None)


@pytest.mark.parametrize("count", [0, -3])
def test_modes_for_rejects_a_bad_count_by_name(count):
    with pytest.raises(ModelError, match="count"):
        modes_for(np.array([2.0, 1.0]), 3.0, 0.9, count)


def test_pca_errors_name_the_argument(spectrum):
    data = spectrum[0]
    with pytest.raises(ModelError, match="method.*'svd'"):
        pca(data, method="svd")
    with pytest.raises(ModelError, match="variance"):
        pca(data, 1.5)
    with pytest.raises(ModelError, match="count"):
        pca(data, count=0, method="gram")
    with pytest.raises(ModelError, match="2 samples"):
        pca(data[:1])
    assert issubclass(ModelError, ValueError)


def test_gram_accepts_float32_data(spectrum):
    data = spectrum[0]
    fit = pca_gram(data.astype(np.float32), count=4)
    ref = pca_exact(data, count=4)
    np.testing.assert_allclose(fit.variances, ref.variances, rtol=1e-3)
    assert subspace_angles(fit.components.astype(np.float64), ref.components).max() < 1e-2
