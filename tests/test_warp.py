"""Piecewise-affine warps (model/warp.py) on synthetic talker shapes with known answers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from facecast.model import warp
from facecast.model.warp import (
    barycentric,
    make_reference_frame,
    rasterise,
    sample_frame,
    signed_areas,
    triangle_affines,
    triangulate,
)
from facecast.errors import ModelError
from facecast.corpus.synthetic import pose_shape, talker_shape

IMAGE_H, IMAGE_W = 128, 160

# Exactness on a linear image needs an interpolator that reproduces linear
# functions (bilinear does, to float error). cv2's bicubic (Keys, a = -0.75)
# does not: it moves a ramp by up to 0.0481 px. The looser tests below allow
# that much, so the warp's geometry is checked whichever kernel is in use.
FLOAT_TOL = 1e-3
CUBIC_RAMP_ERROR = 0.0482


@pytest.fixture(scope="module")
def ref():
    """Reference frame of a half-open talker, in pixels, margin 4."""
    points = pose_shape(talker_shape(0.5, 1.0, 0.0), 30.0, 0.0, 0.0, 0.0)
    points = points - points.min(axis=0) + 4.0
    return make_reference_frame(points, triangulate(points))


def linear_image(coef: np.ndarray, size=(IMAGE_H, IMAGE_W)) -> np.ndarray:
    """float32 (h, w, C) image with channel c equal to coef[c, 0] x + coef[c, 1] y + coef[c, 2]."""
    ys, xs = np.mgrid[0:size[0], 0:size[1]].astype(np.float64)
    return np.stack([a * xs + b * ys + c for a, b, c in coef], axis=-1).astype(np.float32)


COEF = np.array([[0.5, 0.3, 10.0], [-0.2, 0.7, 100.0], [0.05, -0.4, 200.0]])


def linear_value(coef: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return xy @ coef[:, :2].T + coef[:, 2]


def tolerance(coef: np.ndarray, position_error: float) -> np.ndarray:
    return (np.abs(coef[:, 0]) + np.abs(coef[:, 1])) * position_error + FLOAT_TOL


def pixel_triangle_affine(ref, landmarks):
    """Per mask pixel, where the piecewise-affine map sends it: solved per triangle, independently."""
    out = np.empty((ref.n_pixels, 2))
    for t, tri in enumerate(ref.triangles):
        src = np.c_[ref.points[tri], np.ones(3)]          # rows (x, y, 1)
        m = np.linalg.solve(src, landmarks[tri])          # (3, 2): [x y 1] @ m = image point
        sel = ref.tri_index == t
        out[sel] = np.c_[ref.pixels[sel].astype(np.float64), np.ones(sel.sum())] @ m
    return out


# --- sampling ----------------------------------------------------------------------

AFFINE = (np.array([[1.1, 0.25], [-0.15, 0.9]]), np.array([25.0, 20.0]))


def affine_case(ref):
    """One affine map for the whole face: rotation, shear and anisotropic scale."""
    a, t = AFFINE
    return ref.points @ a.T + t, ref.pixels.astype(np.float64) @ a.T + t


def piecewise_case(ref):
    """A different expression and pose: each triangle has its own affine map."""
    landmarks = pose_shape(talker_shape(1.0, 0.3, 0.6), 33.0, 0.2, 80.0, 62.0)
    return landmarks, pixel_triangle_affine(ref, landmarks)


def check_linear_sampling(ref, case, position_error):
    landmarks, mapped = case(ref)
    # stay inside the image, where the image really is linear
    assert mapped.min() >= 2 and mapped[:, 0].max() <= IMAGE_W - 3 and mapped[:, 1].max() <= IMAGE_H - 3
    got = sample_frame(ref, linear_image(COEF), landmarks)
    assert got.shape == (ref.n_pixels, 3) and got.dtype == np.float32
    err = np.abs(got - linear_value(COEF, mapped))
    assert np.all(err <= tolerance(COEF, position_error)), err.max(axis=0)


def test_the_piecewise_case_is_not_one_affine_map(ref):
    _, mapped = piecewise_case(ref)
    residual = np.linalg.lstsq(np.c_[ref.pixels, np.ones(ref.n_pixels)], mapped, rcond=None)[1]
    assert residual.max() > 100.0


@pytest.mark.parametrize("case", [affine_case, piecewise_case], ids=["affine", "piecewise-affine"])
def test_sampling_a_linear_image_follows_the_warp(ref, case):
    """Every reference pixel reads the image where its triangle's affine map sends it."""
    check_linear_sampling(ref, case, CUBIC_RAMP_ERROR)


@pytest.mark.parametrize("case", [affine_case, piecewise_case], ids=["affine", "piecewise-affine"])
def test_sampling_a_linear_image_is_exact_with_a_linear_kernel(ref, case, monkeypatch):
    # The geometry is exact: with a kernel that reproduces ramps (bilinear) the
    # sampled values are the ramp at the mapped positions. The default bicubic
    # kernel (Keys, a = -0.75) does not reproduce ramps; the test below bounds it.
    monkeypatch.setattr(warp, "SAMPLE_INTERPOLATION", cv2.INTER_LINEAR)
    check_linear_sampling(ref, case, 0.0)


def test_sampling_through_an_integer_affine_map_is_exact(ref):
    # an integer shear and translation sends pixel centres to pixel centres, where
    # any interpolating kernel returns the sample itself
    a, t = np.array([[1, 1], [0, 1]]), np.array([7, 11])
    landmarks = ref.points @ a.T + t
    mapped = ref.pixels @ a.T + t
    image = np.random.default_rng(2).integers(0, 256, (IMAGE_H, IMAGE_W, 3), dtype=np.uint8)
    got = sample_frame(ref, image, landmarks)
    np.testing.assert_allclose(got, image[mapped[:, 1], mapped[:, 0]], atol=FLOAT_TOL)


def test_sampling_with_the_reference_landmarks_is_the_identity(ref):
    h, w = ref.size
    image = np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)
    got = sample_frame(ref, image, ref.points)
    np.testing.assert_array_equal(got, image[ref.pixels[:, 1], ref.pixels[:, 0]].astype(np.float32))


def test_sampling_reads_the_right_channel_order(ref):
    h, w = ref.size
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 10, 20, 30
    got = sample_frame(ref, image, ref.points)
    np.testing.assert_array_equal(got, np.broadcast_to([10, 20, 30], got.shape))


# --- the reference frame -----------------------------------------------------------

def test_barycentric_coordinates_reproduce_every_mask_pixel(ref):
    tri = ref.triangles[ref.tri_index]
    back = np.einsum("nk,nkd->nd", ref.bary, ref.points[tri])
    np.testing.assert_allclose(back, ref.pixels, atol=1e-9)
    np.testing.assert_allclose(ref.bary.sum(axis=1), 1.0, atol=1e-12)


def test_triangulate_gives_counter_clockwise_triangles(ref):
    assert np.all(signed_areas(ref.points, ref.triangles) > 0)
    assert ref.triangles.dtype == np.int32
    assert set(np.unique(ref.triangles)) == set(range(68))


def test_mask_pixels_are_unique_and_inside_the_image(ref):
    h, w = ref.size
    assert ref.pixels.dtype == np.int32
    flat = ref.pixels[:, 1] * w + ref.pixels[:, 0]
    assert len(np.unique(flat)) == ref.n_pixels
    assert ref.pixels.min() >= 0 and ref.pixels[:, 0].max() < w and ref.pixels[:, 1].max() < h


def distance_to_triangles(points, triangles, xy):
    """Distance (N, T) from each point to each (filled) triangle; 0 inside."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    p = xy[:, None, :]
    inside = np.ones((len(xy), len(triangles)), bool)
    dist = np.full((len(xy), len(triangles)), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        cross = e[None, :, 0] * (p[..., 1] - u[None, :, 1]) - e[None, :, 1] * (p[..., 0] - u[None, :, 0])
        inside &= cross >= 0                     # counter-clockwise: inside is on the left
        t = np.clip(((p - u[None]) * e[None]).sum(-1) / (e ** 2).sum(-1)[None], 0, 1)
        closest = u[None] + t[..., None] * e[None]
        dist = np.minimum(dist, np.linalg.norm(p - closest, axis=-1))
    return np.where(inside, 0.0, dist)


def test_rasterise_covers_each_pixel_once_and_nothing_outside(ref):
    h, w = ref.size
    index = rasterise(ref.points, ref.triangles, (h, w))
    assert index.shape == (h, w) and index.dtype == np.int32
    ys, xs = np.mgrid[0:h, 0:w]
    xy = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    d = distance_to_triangles(ref.points, ref.triangles, xy)
    owner = index.ravel()
    to_union = d.min(axis=1)
    # inside the union by more than a pixel: covered, by the one triangle holding it
    deep = to_union == 0
    for n in np.flatnonzero(deep):
        holders = np.flatnonzero(d[n] == 0)
        edge = distance_to_edges_min(ref.points, ref.triangles[holders], xy[n])
        if edge > 1.0:
            assert owner[n] == holders[0], (xy[n], owner[n], holders)
    # covered pixels belong to a triangle within a pixel of them
    covered = np.flatnonzero(owner >= 0)
    assert np.all(d[covered, owner[covered]] <= 1.0)
    # nothing more than a pixel outside the union
    assert np.all(owner[to_union > 1.0] == -1)
    # the mask of the reference frame is exactly the covered pixels
    assert ref.n_pixels == len(covered)
    np.testing.assert_array_equal(index[ref.pixels[:, 1], ref.pixels[:, 0]], ref.tri_index)
    # and its area is the triangles' area, give or take the boundary
    area = signed_areas(ref.points, ref.triangles).sum() / 2
    perimeter = 2 * (ref.points.max(axis=0) - ref.points.min(axis=0)).sum() * 1.5
    assert abs(ref.n_pixels - area) < perimeter


def distance_to_edges_min(points, triangles, xy):
    """Distance from one point to the nearest edge of the given triangles."""
    best = np.inf
    for tri in triangles:
        for i in range(3):
            u, v = points[tri[i]], points[tri[(i + 1) % 3]]
            e = v - u
            t = np.clip(np.dot(xy - u, e) / np.dot(e, e), 0, 1)
            best = min(best, float(np.linalg.norm(xy - (u + t * e))))
    return best


def test_rasterise_with_an_origin_is_a_shifted_grid(ref):
    h, w = ref.size
    whole = rasterise(ref.points, ref.triangles, (h, w))
    larger = rasterise(ref.points, ref.triangles, (h + 10, w + 12), origin=(-5, -7))
    np.testing.assert_array_equal(larger[7:7 + h, 5:5 + w], whole)
    assert (larger[:7] == -1).all() and (larger[:, :5] == -1).all()
    # a window that cuts triangles may move an edge pixel between neighbours (cv2
    # clips the polygons), never more
    crop = rasterise(ref.points, ref.triangles, (30, 40), origin=(17, 21))
    sub = whole[21:51, 17:57]
    ys, xs = np.nonzero(crop != sub)
    assert len(ys) <= 0.02 * crop.size
    xy = np.c_[xs + 17, ys + 21].astype(np.float64)
    for p in xy:
        assert distance_to_edges_min(ref.points, ref.triangles, p) <= 1.0


def test_rasterise_skips_degenerate_triangles():
    points = np.array([[2.0, 2.0], [20.0, 2.0], [2.0, 20.0],       # a real triangle
                       [25.0, 5.0], [30.0, 10.0], [35.0, 15.0]])   # three collinear points
    triangles = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int32)
    index = rasterise(points, triangles, (40, 40))
    assert 1 not in index
    assert (index == 0).sum() > 100


def test_rasterise_skips_the_collapsed_triangles_of_a_closed_mouth(ref):
    # triangulated with the mouth open, drawn with the lips and lids shut
    closed = pose_shape(talker_shape(0.0, 0.0, 0.0), 30.0, 0.0, 60.0, 55.0)
    areas = signed_areas(closed, ref.triangles)
    flat = np.flatnonzero(np.abs(areas) <= 1e-3)
    assert len(flat) >= 4                                # inner lips and both eyes
    index = rasterise(closed, ref.triangles, (IMAGE_H, IMAGE_W))
    assert not np.isin(index, flat).any()
    assert np.isin(np.flatnonzero(areas > 100), index).all()   # >= 50 px^2: drawn
    # their affine maps are singular: zero, never a NaN
    affines = triangle_affines(closed, ref.points, ref.triangles)
    assert np.all(np.isfinite(affines))
    np.testing.assert_array_equal(affines[flat], 0.0)


def test_triangle_affines_take_vertices_to_vertices(ref):
    dst = pose_shape(talker_shape(0.8, 0.6, -0.3), 28.0, -0.3, 70.0, 60.0)
    affines = triangle_affines(ref.points, dst, ref.triangles)
    for t, tri in enumerate(ref.triangles):
        src = np.c_[ref.points[tri], np.ones(3)]
        np.testing.assert_allclose(src @ affines[t].T, dst[tri], atol=1e-9)


def test_barycentric_of_vertices_is_the_unit_basis(ref):
    t = np.arange(len(ref.triangles))
    for k in range(3):
        b = barycentric(ref.points, ref.triangles, t, ref.points[ref.triangles[:, k]])
        np.testing.assert_allclose(b, np.eye(3)[np.full(len(t), k)], atol=1e-9)


# --- refusals ----------------------------------------------------------------------

def test_make_reference_frame_refuses_a_folded_shape(ref):
    folded = ref.points.copy()
    tri = ref.triangles[len(ref.triangles) // 2]
    # reflect one vertex through the opposite edge's midpoint: its triangle turns over
    folded[tri[0]] = folded[tri[1]] + folded[tri[2]] - folded[tri[0]]
    assert (signed_areas(folded, ref.triangles) < 0).any()
    with pytest.raises(ModelError, match="folded"):
        make_reference_frame(folded, ref.triangles)


def test_make_reference_frame_refuses_a_degenerate_shape(ref):
    closed = pose_shape(talker_shape(0.0, 1.0, 0.0), 30.0, 0.0, 40.0, 40.0)  # lips shut
    with pytest.raises(ModelError, match="degenerate"):
        make_reference_frame(closed, ref.triangles)


def test_make_reference_frame_reuses_stored_pixels(ref):
    again = make_reference_frame(ref.points, ref.triangles, ref.pixels, ref.tri_index)
    np.testing.assert_array_equal(again.pixels, ref.pixels)
    np.testing.assert_array_equal(again.tri_index, ref.tri_index)
    np.testing.assert_allclose(again.bary, ref.bary)
    assert again.size == ref.size
