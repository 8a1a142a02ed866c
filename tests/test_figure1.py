"""Tests for Figure 1: Gram-based combined counts against explicit PCAs, and the run."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from facecast.evaluation import figure1 as F
from facecast.model.build import (collect_shapes, combined_pca, hull_area, make_reference,
                                  sample_appearance, shape_weight_of)
from facecast.model.pca import modes_for, pca
from facecast.model.procrustes import apply_pose, generalised_procrustes
from facecast.corpus.reader import open_corpus
from facecast.errors import ModelError
from facecast.corpus.synthetic import write_synthetic_corpus

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- fixtures


def _random_data(n=40, p=10, d=60, seed=0, decay=1.2):
    """Shapes (n, p, 2) under random similarities and correlated appearance (n, d)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(p, 2)) * 30
    modes = rng.normal(size=(3, p, 2))
    shapes = []
    for _ in range(n):
        s = base + np.tensordot(rng.normal(size=3) * [3.0, 1.5, 0.5], modes, axes=1)
        s = s + rng.normal(scale=0.2, size=s.shape)
        a, th = rng.uniform(0.8, 1.2), rng.uniform(-0.2, 0.2)
        pose = np.array([a * np.cos(th), a * np.sin(th), *rng.uniform(50, 100, 2)])
        shapes.append(apply_pose(pose, s))
    spectrum = 1.0 / (1 + np.arange(d)) ** decay
    app = 120 + rng.normal(size=(n, d)) * np.sqrt(spectrum) * 40
    return np.array(shapes), app


def _brute_force_variances(shapes, app, idx):
    """Eigenvalues of cov(Z), Z = [W_s S, A]: explicit Procrustes, PCAs and covariance."""
    _, aligned, _ = generalised_procrustes(shapes[idx])
    m, p, _ = aligned.shape
    s = aligned.reshape(m, 2 * p)
    s = s - s.mean(axis=0)
    a = app[idx] - app[idx].mean(axis=0)
    cov_s = s.T @ s / (m - 1)
    cov_a = a.T @ a / (m - 1)
    w_s = np.sqrt(np.trace(cov_a) / np.trace(cov_s))
    z = np.concatenate([w_s * s, a], axis=1)
    cov = z.T @ z / (m - 1)
    vals = np.linalg.eigvalsh(cov)[::-1]
    return np.maximum(vals, 0.0), float(np.trace(cov)), w_s, z


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("fig1") / "corpus"
    write_synthetic_corpus(root, n_clips=4, n_frames=20, size=(96, 80), progress=False)
    return open_corpus(root)


@pytest.fixture(scope="module")
def tiny_data(tiny_corpus):
    """Shapes, reference and appearance of the tiny synthetic corpus, as run_figure1 has them."""
    training = collect_shapes(tiny_corpus, progress=False)
    mean, _, _ = generalised_procrustes(training.shapes)
    n = len(training.frames)
    area = float(np.mean([hull_area(s) for s in training.shapes[:: max(1, n // 500)]]))
    ref, _ = make_reference(mean, "mean", None, area)
    data = sample_appearance(tiny_corpus, ref, training, progress=False)
    gram = F.appearance_gram(data.copy(), block=17, progress=False)
    return training.shapes, data, gram


# --------------------------------------------------------------------------- pieces


def test_centre_gram_equals_explicit_centring():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(30, 50)) + rng.normal(size=50) * 10
    got = F.centre_gram(x @ x.T)
    xc = x - x.mean(axis=0)
    np.testing.assert_allclose(got, xc @ xc.T, atol=1e-9 * np.abs(xc @ xc.T).max())
    # in place, float64 in and out
    g = x @ x.T
    out = F.centre_gram(g, out=g)
    assert out is g
    np.testing.assert_allclose(g, xc @ xc.T, atol=1e-9 * np.abs(xc @ xc.T).max())


def test_appearance_gram_is_the_centred_gram_in_any_block_size():
    rng = np.random.default_rng(2)
    x = (rng.normal(size=(37, 23)) + 5).astype(np.float32)
    xc = (x - x.mean(axis=0, dtype=np.float64)).astype(np.float64)
    for block in (1, 5, 37, 100):
        g = F.appearance_gram(x.copy(), block=block, progress=False)
        assert g.dtype == np.float32 and g.shape == (37, 37)
        np.testing.assert_allclose(g, xc @ xc.T, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(g, g.T)


def test_counts_equal_brute_force_pca_of_concatenated_data():
    shapes, app = _random_data()
    idx = np.sort(np.random.default_rng(3).choice(len(shapes), 25, replace=False))
    # an uncentred Gram: the subset block must be re-centred exactly
    gram = app @ app.T
    vals, total, w_s, z = _brute_force_variances(shapes, app, idx)
    # the fused gather-centre-add equals the Gram matrix of Z itself
    g, w = F.combined_gram(gram, shapes, idx, out=np.full((len(idx), len(idx)), np.nan))
    assert w == pytest.approx(w_s, rel=1e-9)
    np.testing.assert_allclose(g, z @ z.T, rtol=0, atol=1e-9 * np.abs(z @ z.T).max())
    spec = F.combined_spectrum(gram, shapes, idx, min_count=1)
    assert spec.complete and spec.method == "eigvalsh"
    assert spec.shape_weight == pytest.approx(w_s, rel=1e-9)
    assert spec.total == pytest.approx(total, rel=1e-9)
    k = len(idx) - 1        # the rank: the remaining eigenvalues are zero on both sides
    np.testing.assert_allclose(spec.variances[:k], vals[:k], rtol=1e-7, atol=1e-9 * total)
    fractions = (0.3, 0.5, 0.7, 0.9, 0.95, 0.99)
    expected = [modes_for(vals, total, f, None) for f in fractions]
    got = F.combined_counts(gram, shapes, idx, fractions)
    assert got.tolist() == expected
    # the t table reads the same eigenvalues
    cum = np.cumsum(vals) / total
    np.testing.assert_allclose(F.captured_at(spec, (1, 2, 5)), cum[[0, 1, 4]], rtol=1e-8)
    assert F.captured_at(spec, (200,))[0] == 1.0      # beyond the rank: everything


def test_counts_equal_the_builders_combined_pca_on_the_synthetic_corpus(tiny_data):
    """Known answer: build.py's own PCAs with all modes kept, then combined_pca."""
    shapes, data, gram = tiny_data
    n = len(shapes)
    fractions = F.FRACTIONS + (0.98,)
    for idx in (np.arange(n), np.sort(np.random.default_rng(4).choice(n, 50, replace=False))):
        m = len(idx)
        _, aligned, _ = generalised_procrustes(shapes[idx])
        vec = aligned.reshape(m, -1)
        shape_pca = pca(vec, 1.0, method="exact")
        app_pca = pca(data[idx], 1.0, method="gram")
        b_s = (vec - shape_pca.mean) @ shape_pca.components
        b_a = (data[idx] - app_pca.mean.astype(np.float32)) @ app_pca.components
        w_s = shape_weight_of(shape_pca, app_pca)
        expected = [combined_pca(b_s, b_a, w_s, f, None)[0].shape[1] for f in fractions]
        spec = F.combined_spectrum(gram, shapes, idx, upto=max(fractions), min_count=1)
        assert spec.shape_weight == pytest.approx(w_s, rel=1e-4)
        assert F.counts_for(spec, fractions).tolist() == expected


def test_counts_are_non_decreasing_in_the_fraction(tiny_data):
    shapes, _, gram = tiny_data
    fractions = np.linspace(0.05, 0.99, 40)
    rng = np.random.default_rng(5)
    for m in (5, 20, len(shapes)):
        idx = np.sort(rng.choice(len(shapes), m, replace=False))
        c = F.combined_counts(gram, shapes, idx, fractions)
        assert np.all(np.diff(c) >= 0) and c[0] >= 1 and c[-1] <= m - 1


def test_krylov_and_arpack_agree_with_lapack():
    # a fast-decaying spectrum, so the leading Ritz pairs converge in a small space
    shapes, app = _random_data(n=600, p=12, d=300, seed=6, decay=2.5)
    gram = app @ app.T
    idx = np.arange(600)
    full = F.combined_spectrum(gram, shapes, idx, upto=0.9, min_count=5, method="eigvalsh")
    for method in ("krylov", "eigsh"):
        part = F.combined_spectrum(gram, shapes, idx, upto=0.9, min_count=5, method=method)
        assert part.method == method and not part.complete
        assert len(part.variances) >= 5
        k = len(part.variances)
        # converged to far better than the counts need; Ritz values are lower bounds
        np.testing.assert_allclose(part.variances, full.variances[:k], rtol=1e-4)
        assert np.all(part.variances <= full.variances[:k] * (1 + 1e-9))
        assert F.counts_for(part, (0.3, 0.6, 0.9)).tolist() == \
            F.counts_for(full, (0.3, 0.6, 0.9)).tolist()
        with pytest.raises(ModelError):     # past what was computed
            F.counts_for(part, (0.999,))


def test_krylov_falls_back_to_lapack_when_the_space_would_be_large():
    shapes, app = _random_data(n=60, seed=7)
    spec = F.combined_spectrum(app @ app.T, shapes, np.arange(60), min_count=1, method="krylov")
    assert spec.method == "eigvalsh" and spec.complete


def test_resolve_sizes():
    assert F.resolve_sizes(None, 15000) == [50, 100, 200, 500, 1000, 2000, 5000, 10000, 15000]
    assert F.resolve_sizes([10, 80, 500, 80], 80) == [10, 80]
    with pytest.raises(ModelError):
        F.resolve_sizes([2], 80)


# --------------------------------------------------------------------------- end to end


def test_run_figure1_end_to_end(tiny_corpus, tmp_path):
    out = tmp_path / "fig"
    result = F.run_figure1(tiny_corpus.root, out, sizes=[10, 30, 1000], repeats=3, seed=1,
                           progress=False)
    n = result["frames_used"]
    assert n == 80
    with open(out / "figure1.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["n_images", "variance", "repeats", "mean", "sd", "min", "max"]
    assert len(rows) == 3 * len(F.FRACTIONS)
    assert [int(r["n_images"]) for r in rows[:: len(F.FRACTIONS)]] == [10, 30, n]
    assert {r["repeats"] for r in rows if int(r["n_images"]) < n} == {"3"}
    full = [r for r in rows if int(r["n_images"]) == n]
    assert {r["repeats"] for r in full} == {"1"} and {r["sd"] for r in full} == {"0.00"}
    for size in (10, 30, n):
        means = [float(r["mean"]) for r in rows if int(r["n_images"]) == size]
        assert means == sorted(means)
        for r in rows:
            if int(r["n_images"]) == size:
                assert int(r["min"]) <= float(r["mean"]) <= int(r["max"]) <= size - 1
    with open(out / "figure1_t.csv", newline="") as fh:
        t_rows = list(csv.DictReader(fh))
    assert len(t_rows) == 3 * len(F.T_VALUES)
    assert [int(r["t"]) for r in t_rows[: len(F.T_VALUES)]] == list(F.T_VALUES)
    for r in t_rows:
        assert 0.0 < float(r["mean_fraction"]) <= 1.0
        if int(r["t"]) >= int(r["n_images"]) - 1:
            assert float(r["mean_fraction"]) == 1.0
    with open(out / "figure1_models.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 3 + 3 + 1
    assert (out / "figure1.png").read_bytes()[:8] == PNG_MAGIC
    meta = json.loads((out / "figure1.json").read_text())
    assert meta["sizes"] == [10, 30, n] and meta["repeats"] == {"10": 3, "30": 3, str(n): 1}


def test_run_figure1_is_reproducible_for_a_seed(tiny_corpus, tmp_path):
    a = F.run_figure1(tiny_corpus, tmp_path / "a", sizes=[12], repeats=4, seed=3, progress=False)
    b = F.run_figure1(tiny_corpus, tmp_path / "b", sizes=[12], repeats=4, seed=3, progress=False)
    assert (tmp_path / "a" / "figure1.csv").read_text() == (tmp_path / "b" / "figure1.csv").read_text()
    assert a["stats"] == b["stats"]


def test_run_figure1_rejects_bad_arguments(tiny_corpus, tmp_path):
    with pytest.raises(ModelError):
        F.run_figure1(tiny_corpus, tmp_path, sizes=[10], repeats=0, progress=False)
    with pytest.raises(ModelError):
        F.run_figure1(tiny_corpus, tmp_path, sizes=[10], fractions=(0.5, 1.0), progress=False)
