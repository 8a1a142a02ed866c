"""Piecewise-affine warps between a face in an image and the reference shape.

The reference shape is triangulated once (Delaunay); every pixel of the
reference mask lies in one triangle with fixed barycentric coordinates, so
*sampling* a frame into the reference (the encoder's and the builder's step) is
one gather plus one ``cv2.remap``. *Rendering* goes the other way: per frame the
image-side triangles are rasterised into a triangle-index map and every face
pixel is sent back into the reference texture by its triangle's affine map.

References
----------
Cootes, Edwards and Taylor, "Active appearance models", ECCV 1998.
Matthews and Baker, "Active appearance models revisited", IJCV 60(2), 2004
(section 4.1.1: the piecewise affine warp).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from facecast.errors import ModelError

# Fixed-point bits for cv2's polygon rasteriser: vertices land on 1/16 pixel.
_SHIFT = 4
# Bicubic: a frame is resampled twice on its way through the model (into the
# reference, then back), and bilinear twice costs ~4 dB of face PSNR even at
# 100% variance (41.5 against 46.1 dB on four GRID clips).
SAMPLE_INTERPOLATION = cv2.INTER_CUBIC


def triangulate(points: np.ndarray) -> np.ndarray:
    """Delaunay triangles (T, 3) int32 of ``points`` (p, 2), counter-clockwise in (x, y)."""
    from scipy.spatial import Delaunay      # here: scipy.spatial takes seconds to import, and a
                                            # receiver or a live server never triangulates
    tri = Delaunay(points).simplices.astype(np.int32)
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flip = area < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Twice the signed area of each triangle."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def rasterise(points: np.ndarray, triangles: np.ndarray, size: tuple[int, int],
              origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Triangle index of every pixel of an (h, w) grid whose (0, 0) is ``origin``; -1 outside.

    Degenerate triangles (a closed mouth, a shut eye) are skipped: they cover no
    area and their affine maps are singular. Triangles are drawn smallest first.
    """
    h, w = size
    index = np.full((h, w), -1, dtype=np.int32)
    fixed = np.round((points - np.asarray(origin, dtype=np.float64)) * (1 << _SHIFT)).astype(np.int32)
    corners = fixed[triangles]
    areas = np.abs(signed_areas(points, triangles))
    fill = cv2.fillConvexPoly
    # Smallest first: the rasteriser gives a pixel on a shared edge to the triangle
    # drawn last, and a nearly flat triangle (a mouth about to close) has an affine
    # map so steep that its edge pixels would sample far outside the texture.
    order = np.argsort(areas, kind="stable")
    for t in order[areas[order] > 1e-3].tolist():
        fill(index, corners[t], t, cv2.LINE_8, _SHIFT)
    return index


def barycentric(points: np.ndarray, triangles: np.ndarray, tri_index: np.ndarray,
                pixels_xy: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of ``pixels_xy`` (N, 2) in their triangles."""
    a, b, c = (points[triangles[tri_index, k]] for k in range(3))
    v0, v1, v2 = b - a, c - a, pixels_xy - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


@dataclass(frozen=True)
class ReferenceFrame:
    """The reference shape in pixels, its triangles and the pixels of its mask.

    ``pixels`` (N, 2) int32 holds (x, y) of every model pixel in a fixed order:
    the order of the appearance vectors. It is stored in the model file so the
    order never depends on a rasteriser's version.
    """

    points: np.ndarray      # (p, 2) float64, reference shape in pixels
    triangles: np.ndarray   # (T, 3) int32
    size: tuple[int, int]   # (h, w) of the reference image
    pixels: np.ndarray      # (N, 2) int32, (x, y)
    tri_index: np.ndarray   # (N,) int32
    bary: np.ndarray        # (N, 3) float64

    @property
    def n_pixels(self) -> int:
        return len(self.pixels)


def make_reference_frame(points: np.ndarray, triangles: np.ndarray,
                         pixels: np.ndarray | None = None,
                         tri_index: np.ndarray | None = None) -> ReferenceFrame:
    """Build the reference frame for ``points``; ``pixels`` and ``tri_index`` given when loading.

    Both are stored in the model file: the rasteriser decides which triangle owns
    a pixel on a shared edge, and a model must not change when it does.
    """
    points = np.asarray(points, dtype=np.float64)
    if np.any(signed_areas(points, triangles) <= 0):
        raise ModelError("reference shape: a triangle is folded or degenerate; "
                         "the reference plugin's parameters distort the face too far")
    w = int(np.ceil(points[:, 0].max())) + 2
    h = int(np.ceil(points[:, 1].max())) + 2
    if pixels is None:
        index = rasterise(points, triangles, (h, w))
        ys, xs = np.nonzero(index >= 0)
        pixels = np.stack([xs, ys], axis=1).astype(np.int32)
        tri_index = index[ys, xs]
    else:
        pixels = np.asarray(pixels, dtype=np.int32)
        tri_index = np.asarray(tri_index, dtype=np.int32)
    bary = barycentric(points, triangles, tri_index, pixels.astype(np.float64))
    return ReferenceFrame(points, np.asarray(triangles, np.int32), (h, w), pixels,
                          tri_index.astype(np.int32), bary)


def sample_frame(ref: ReferenceFrame, image: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Shape-normalise ``image``: its pixels at the reference mask, (N, C) float32.

    Every reference pixel's position in the image is the same barycentric
    combination of the image landmarks; values are bilinearly interpolated.
    """
    tri = ref.triangles[ref.tri_index]                       # (N, 3)
    src = np.einsum("nk,nkd->nd", ref.bary, landmarks[tri])  # (N, 2)
    mapx = src[:, 0].astype(np.float32).reshape(1, -1)
    mapy = src[:, 1].astype(np.float32).reshape(1, -1)
    out = cv2.remap(image, mapx, mapy, SAMPLE_INTERPOLATION, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(ref.n_pixels, -1).astype(np.float32)


def triangle_affines(src: np.ndarray, dst: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per triangle, the 2x3 affine (T, 2, 3) taking ``src`` vertices to ``dst`` vertices.

    Singular source triangles get a zero matrix; callers never rasterise them.
    """
    s = np.concatenate([src[triangles], np.ones(triangles.shape + (1,))], axis=2)  # (T,3,3)
    d = dst[triangles]                                                           # (T,3,2)
    det = np.linalg.det(s)
    ok = np.abs(det) > 1e-9
    out = np.zeros((len(triangles), 2, 3))
    out[ok] = np.transpose(np.linalg.solve(s[ok], d[ok]), (0, 2, 1))
    return out
