"""Similarity alignment and generalised Procrustes analysis (codec/procrustes.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.model.procrustes import (
    IDENTITY_POSE,
    align_similarity,
    align_similarity_batch,
    apply_pose,
    compose_poses,
    generalised_procrustes,
    invert_pose,
    normalise_shape,
)
from facecast.corpus.synthetic import pose_shape, talker_shape

SETTINGS = settings(max_examples=60, deadline=None)

scales = st.floats(0.05, 20.0)
angles = st.floats(-math.pi, math.pi)
shifts = st.floats(-500.0, 500.0)
seeds = st.integers(0, 2**32 - 1)


def pose_of(scale: float, angle: float, tx: float, ty: float) -> np.ndarray:
    return np.array([scale * math.cos(angle), scale * math.sin(angle), tx, ty])


poses = st.builds(pose_of, scales, angles, shifts, shifts)


def random_shape(rng: np.random.Generator, p: int = 20) -> np.ndarray:
    return rng.standard_normal((p, 2)) * 10.0


def shape_set(rng: np.random.Generator, n: int = 8) -> np.ndarray:
    """Talker shapes with varied expression plus a little noise: a realistic training set."""
    out = []
    for _ in range(n):
        s = talker_shape(rng.uniform(0, 1), rng.uniform(0.2, 1), rng.uniform(-0.5, 0.5))
        out.append(s + 0.01 * rng.standard_normal(s.shape))
    return np.stack(out)


# --- apply_pose, align_similarity ------------------------------------------------

@SETTINGS
@given(scales, angles, shifts, shifts, seeds)
def test_apply_pose_is_scaled_rotation_plus_translation(s, theta, tx, ty, seed):
    x = random_shape(np.random.default_rng(seed))
    expected = pose_shape(x, s, theta, tx, ty)  # an independent implementation
    np.testing.assert_allclose(apply_pose(pose_of(s, theta, tx, ty), x), expected,
                               rtol=1e-12, atol=1e-9)


@SETTINGS
@given(scales, angles, shifts, shifts, seeds)
def test_align_similarity_recovers_a_known_similarity(s, theta, tx, ty, seed):
    source = random_shape(np.random.default_rng(seed))
    pose = pose_of(s, theta, tx, ty)
    target = apply_pose(pose, source)
    found = align_similarity(source, target)
    tol = 1e-9 * (1.0 + abs(tx) + abs(ty) + s)
    np.testing.assert_allclose(found, pose, rtol=0, atol=tol)
    np.testing.assert_allclose(apply_pose(found, source), target, rtol=0, atol=10 * tol)


@SETTINGS
@given(poses, seeds)
def test_align_similarity_is_the_least_squares_optimum(pose, seed):
    rng = np.random.default_rng(seed)
    source = random_shape(rng)
    target = apply_pose(pose, source) + rng.standard_normal(source.shape)  # not exactly similar
    best = align_similarity(source, target)

    def cost(p):
        return float(((apply_pose(p, source) - target) ** 2).sum())

    # The cost is a convex quadratic in (a, b, tx, ty): any move raises it.
    c0 = cost(best)
    for k in range(4):
        for step in (1e-3, -1e-3):
            moved = best.copy()
            moved[k] += step * (1.0 + abs(best[k]))
            assert cost(moved) > c0


def test_align_similarity_batch_matches_one_at_a_time():
    rng = np.random.default_rng(3)
    target = random_shape(rng)
    sources = np.stack([apply_pose(pose_of(rng.uniform(0.5, 2), rng.uniform(-3, 3),
                                           *rng.uniform(-50, 50, 2)), target)
                        + rng.standard_normal(target.shape) for _ in range(6)])
    batch = align_similarity_batch(sources, target)
    single = np.stack([align_similarity(s, target) for s in sources])
    np.testing.assert_allclose(batch, single, rtol=1e-12, atol=1e-12)


# --- pose algebra ----------------------------------------------------------------

@SETTINGS
@given(poses, seeds)
def test_invert_pose_undoes_the_pose(pose, seed):
    x = random_shape(np.random.default_rng(seed))
    inv = invert_pose(pose)
    np.testing.assert_allclose(apply_pose(inv, apply_pose(pose, x)), x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(compose_poses(pose, inv), IDENTITY_POSE, rtol=0, atol=1e-10)
    np.testing.assert_allclose(compose_poses(inv, pose), IDENTITY_POSE, rtol=0, atol=1e-10)
    np.testing.assert_allclose(invert_pose(inv), pose, rtol=1e-10, atol=1e-9)


@SETTINGS
@given(poses, poses, poses, seeds)
def test_compose_poses_is_composition_and_associative(p, q, r, seed):
    x = random_shape(np.random.default_rng(seed))
    pq = compose_poses(p, q)
    np.testing.assert_allclose(apply_pose(pq, x), apply_pose(p, apply_pose(q, x)),
                               rtol=1e-10, atol=1e-7)
    np.testing.assert_allclose(compose_poses(pq, r), compose_poses(p, compose_poses(q, r)),
                               rtol=1e-10, atol=1e-7)
    np.testing.assert_array_equal(compose_poses(IDENTITY_POSE, p), p)
    np.testing.assert_array_equal(compose_poses(p, IDENTITY_POSE), p)
    # scales multiply, angles add
    assert math.isclose(math.hypot(*pq[:2]), math.hypot(*p[:2]) * math.hypot(*q[:2]),
                        rel_tol=1e-12)


# --- generalised Procrustes ------------------------------------------------------

def _check_gpa_output(shapes, mean, aligned, poses):
    n, p, _ = shapes.shape
    assert mean.shape == (p, 2) and aligned.shape == (n, p, 2) and poses.shape == (n, 4)
    np.testing.assert_allclose(mean.mean(axis=0), 0.0, atol=1e-12)
    assert math.isclose(np.linalg.norm(mean), 1.0, rel_tol=1e-12)
    # the poses map the aligned shapes exactly back onto the inputs
    for i in range(n):
        np.testing.assert_allclose(apply_pose(poses[i], aligned[i]), shapes[i],
                                   rtol=0, atol=1e-9 * (1 + np.abs(shapes[i]).max()))
    # every aligned shape is the least-squares alignment of its input onto the mean:
    # aligning it once more changes nothing
    for i in range(n):
        np.testing.assert_allclose(align_similarity(aligned[i], mean), IDENTITY_POSE, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_generalised_procrustes_is_invariant_to_similarities_of_its_inputs(seed):
    rng = np.random.default_rng(seed)
    shapes = shape_set(rng)
    moved = np.stack([
        apply_pose(pose_of(rng.uniform(0.1, 50), rng.uniform(-math.pi, math.pi),
                           *rng.uniform(-300, 300, 2)), s)
        for s in shapes])
    mean1, aligned1, poses1 = generalised_procrustes(shapes)
    mean2, aligned2, poses2 = generalised_procrustes(moved)
    _check_gpa_output(shapes, mean1, aligned1, poses1)
    _check_gpa_output(moved, mean2, aligned2, poses2)

    # The two results differ by one global similarity (the mean keeps the first
    # shape's orientation, which the transforms changed); both means are centred
    # and of unit norm, so it is a pure rotation.
    g = align_similarity(aligned1.reshape(-1, 2), aligned2.reshape(-1, 2))
    assert math.isclose(math.hypot(g[0], g[1]), 1.0, rel_tol=1e-7)
    np.testing.assert_allclose(g[2:], 0.0, atol=1e-7)
    np.testing.assert_allclose(apply_pose(g, aligned1), aligned2, rtol=0, atol=1e-7)
    np.testing.assert_allclose(apply_pose(g, mean1), mean2, rtol=0, atol=1e-7)


def test_generalised_procrustes_of_similar_copies_aligns_them_onto_one_shape():
    rng = np.random.default_rng(11)
    base = talker_shape(0.4, 0.9, 0.1)
    shapes = np.stack([apply_pose(pose_of(rng.uniform(0.5, 80), rng.uniform(-3, 3),
                                          *rng.uniform(-100, 100, 2)), base) for _ in range(7)])
    mean, aligned, poses = generalised_procrustes(shapes)
    _check_gpa_output(shapes, mean, aligned, poses)
    np.testing.assert_allclose(aligned, np.broadcast_to(mean, aligned.shape), atol=1e-10)
    # the mean is the shape itself, normalised and in the first shape's orientation
    np.testing.assert_allclose(mean, normalise_shape(shapes[0]), atol=1e-10)


def test_generalised_procrustes_mean_is_a_fixed_point():
    shapes = shape_set(np.random.default_rng(5), n=12)
    mean, aligned, _ = generalised_procrustes(shapes)
    new_mean = normalise_shape(aligned.mean(axis=0))
    new_mean = apply_pose(align_similarity(new_mean, mean), new_mean)
    np.testing.assert_allclose(normalise_shape(new_mean), mean, atol=1e-8)


@pytest.mark.parametrize("bad", [np.zeros((4, 5)), np.zeros((3, 5, 3)), np.zeros((0, 5, 2))],
                         ids=["2-d", "3-columns", "empty"])
def test_generalised_procrustes_names_its_argument(bad):
    with pytest.raises(ValueError, match="shapes"):
        generalised_procrustes(bad)
