"""The combined shape-and-appearance model of a talker, and its three operations.

A frame is described by a pose (a similarity, see ``procrustes``) and one
vector ``c`` of combined weights. Equation (2) of the design paper::

    x = x_mean + P_s W_s^-1 Q_s c        (shape, in the model frame)
    a = a_mean + P_a Q_a c               (shape-free RGB appearance)

(the paper writes ``W_s`` for the scaling *into* the combined space; undoing it
on the way back is ``W_s^-1``). ``W_s = r I`` with ``r^2`` the ratio of total
appearance variance to total shape variance, Cootes' classic choice: it makes a
unit move in any shape weight cost as much as the same move in pixel values.

* ``project(model, frame, landmarks) -> (pose, c)``
* ``instance(model, pose, c) -> (landmarks, appearance)``
* ``render(model, pose, c, background) -> frame`` (the decoder's hot path; the
  per-model constants live in a cached ``Renderer``)

References
----------
Cootes, Edwards and Taylor, "Active appearance models", IEEE PAMI 23(6), 2001.
Theobald, Bangham, Matthews and Cawley, "Visual speech synthesis using
statistical models of shape and appearance", AVSP 2001 (the design paper).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from facecast.model.pointsets import model_landmarks
from facecast.model.procrustes import align_similarity, apply_pose, invert_pose, normalise_shape
from facecast.model.warp import ReferenceFrame, rasterise, sample_frame, triangle_affines
from facecast.errors import ModelError

# Bicubic for the same reason as warp.SAMPLE_INTERPOLATION.
RENDER_INTERPOLATION = cv2.INTER_CUBIC


@dataclass(frozen=True, eq=False)
class Model:
    """A combined model. Arrays are read-only; build with ``build.build_model``."""

    mean_shape: np.ndarray             # (p, 2), model frame: centred, unit norm
    shape_modes: np.ndarray            # (2p, t_s), orthonormal, rows (x0, y0, x1, y1, ...)
    shape_variances: np.ndarray        # (t_s,)
    reference: ReferenceFrame          # reference shape in pixels, triangles, mask pixels
    appearance_mean: np.ndarray        # (3N,) float32, pixel-major RGB (r0, g0, b0, r1, ...)
    appearance_modes: np.ndarray       # (3N, t_a) float32, orthonormal
    appearance_variances: np.ndarray   # (t_a,)
    shape_weight: float                # r in W_s = r I
    combined_modes: np.ndarray         # (t_s + t_a, t) = [Q_s; Q_a], orthonormal
    combined_variances: np.ndarray     # (t,)
    meta: dict[str, Any] = field(default_factory=dict)
    model_id: str = ""
    # The pose of every training frame, (n, 4), and which frame it is: (n, 2) rows of
    # (index into meta["clips"], frame index). Kept for synthesis and analysis; a
    # decoder needs neither.
    training_poses: np.ndarray | None = None
    training_frames: np.ndarray | None = None
    # Segment appearance models (model/segments.py: Segment), in model order; empty for
    # the conventional "whole" model. render() ignores them; segments.render_with_segments
    # draws them over it.
    segments: tuple[Any, ...] = ()

    @property
    def n_landmarks(self) -> int:
        return len(self.mean_shape)

    @property
    def t_shape(self) -> int:
        return self.shape_modes.shape[1]

    @property
    def t_appearance(self) -> int:
        return self.appearance_modes.shape[1]

    @property
    def t_combined(self) -> int:
        return self.combined_modes.shape[1]

    @property
    def segment_variances(self) -> tuple[np.ndarray, ...]:
        """Each segment's weight variances, in model order (empty without segments)."""
        return tuple(np.asarray(s.variances) for s in self.segments)

    @functools.cached_property
    def renderer(self) -> "Renderer":
        return Renderer(self)

    @functools.cached_property
    def alignment_target(self) -> np.ndarray:
        """The unit-norm Procrustes mean that training shapes were aligned to.

        ``mean_shape`` is the mean of the aligned shapes, a little shorter than the
        Procrustes mean they were aligned to (by the mean cos^2 of their angles);
        aligning new shapes to it instead would bias every b_s.
        """
        return normalise_shape(self.mean_shape)


def check_c(model: Model, c: np.ndarray) -> np.ndarray:
    """``c`` as a float vector of the model's length; a shorter one is zero-padded."""
    c = np.asarray(c, dtype=np.float64).ravel()
    if len(c) > model.t_combined:
        raise ModelError(f"c: has {len(c)} weights, the model has {model.t_combined}")
    if len(c) < model.t_combined:
        c = np.concatenate([c, np.zeros(model.t_combined - len(c))])
    return c


def check_landmarks(model: Model, landmarks: np.ndarray) -> np.ndarray:
    """The model's points of ``landmarks`` as float64 (p, 2); ModelError if they do not fit."""
    lm = np.asarray(model_landmarks(model, np.asarray(landmarks)), dtype=np.float64)
    if lm.shape != (model.n_landmarks, 2):
        raise ModelError(f"landmarks: expected ({model.n_landmarks}, 2), got {lm.shape}")
    if not np.all(np.isfinite(lm)):
        raise ModelError("landmarks: contain NaN or infinity")
    return lm


def shape_params(model: Model, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose, b_s): the similarity from the model frame to the image, and the shape weights."""
    lm = check_landmarks(model, landmarks)
    to_model = align_similarity(lm, model.alignment_target)
    aligned = apply_pose(to_model, lm)
    b_s = model.shape_modes.T @ (aligned - model.mean_shape).ravel()
    return invert_pose(to_model), b_s


def appearance_params(model: Model, image: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """b_a: the appearance weights of ``image`` sampled at ``landmarks``."""
    g = sample_frame(model.reference, image, model_landmarks(model, landmarks)).ravel()
    return model.appearance_modes.T @ (g - model.appearance_mean)


def combine(model: Model, b_s: np.ndarray, b_a: np.ndarray) -> np.ndarray:
    """c = Q^T [W_s b_s; b_a]."""
    b = np.concatenate([model.shape_weight * b_s, b_a.astype(np.float64)])
    return model.combined_modes.T @ b


def project(model: Model, frame: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pose, c) of a frame whose face has the given landmarks."""
    pose, b_s = shape_params(model, landmarks)
    b_a = appearance_params(model, frame, landmarks)
    return pose, combine(model, b_s, b_a)


def instance(model: Model, pose: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(landmarks (p, 2) in the image, shape-free appearance (N, 3) float32) by equation (2)."""
    r = model.renderer
    c = check_c(model, c)
    return r.landmarks(pose, c), r.appearance(c).reshape(-1, 3)


def render(model: Model, pose: np.ndarray, c: np.ndarray, background: np.ndarray) -> np.ndarray:
    """A copy of ``background`` (h, w, 3) uint8 with the face of (pose, c) composited in."""
    return model.renderer.render(pose, check_c(model, c), background)


class Renderer:
    """Per-model constants of the decoder's hot path, computed once.

    Equation (2) is folded into two matrices, ``P_s W_s^-1 Q_s`` and ``P_a Q_a``,
    so a frame costs two matrix-vector products; the appearance is scattered
    into a reference texture padded by a ring of copies of its edge pixels (so
    bicubic sampling at the face border never reads black), and each image
    pixel inside the face is mapped into that texture by its triangle's affine.
    """

    def __init__(self, model: Model):
        ts = model.t_shape
        q = model.combined_modes
        self.triangles = model.reference.triangles
        self.ref_points = model.reference.points
        self.shape_mean = model.mean_shape.ravel()
        self.shape_basis = model.shape_modes @ (q[:ts] / model.shape_weight)   # (2p, t)
        app_basis = (model.appearance_modes.astype(np.float64) @ q[ts:]).astype(np.float32)
        h, w = model.reference.size
        mask_dst, ring_dst, ring_src = texture_fill(model.reference)
        order = np.argsort(mask_dst)      # write the texture in memory order
        # Rows of the folded basis arranged in texture order, so equation (2)
        # writes the texture with one sequential scatter; the ring around the mask
        # is then copied from its nearest mask pixels, outside the matrix product.
        rows = (3 * order[:, None] + np.arange(3)).ravel()
        self.tex_mean = np.asarray(model.appearance_mean, np.float32)[rows]
        self.tex_basis = np.ascontiguousarray(app_basis[rows])
        self.app_mean = np.asarray(model.appearance_mean, dtype=np.float32)
        self.app_basis = app_basis
        channels = np.arange(3)
        self.tex_rows = (3 * mask_dst[order][:, None] + channels).ravel()
        self.ring_rows = (3 * ring_dst[:, None] + channels).ravel()
        self.ring_src_rows = (3 * mask_dst[ring_src][:, None] + channels).ravel()
        self._tex = np.zeros((h, w, 3), dtype=np.uint8)
        corners = model.reference.points[self.triangles]          # (T, 3, 2)
        self._table = np.zeros((10, len(self.triangles) + 1), dtype=np.float32)
        self._table[6] = np.append(corners[..., 0].min(axis=1) - 1.0, -1.0)
        self._table[7] = np.append(corners[..., 0].max(axis=1) + 1.0, -1.0)
        self._table[8] = np.append(corners[..., 1].min(axis=1) - 1.0, -1.0)
        self._table[9] = np.append(corners[..., 1].max(axis=1) + 1.0, -1.0)
        self._table[2, -1] = self._table[5, -1] = -1.0
        self.n_triangles = len(self.triangles)

    def landmarks(self, pose: np.ndarray, c: np.ndarray) -> np.ndarray:
        shape = (self.shape_mean + self.shape_basis @ c).reshape(-1, 2)
        return apply_pose(np.asarray(pose, dtype=np.float64), shape)

    def appearance(self, c: np.ndarray) -> np.ndarray:
        return self.app_mean + self.app_basis @ c.astype(np.float32)

    def texture(self, c: np.ndarray) -> np.ndarray:
        """The reference texture (h, w, 3) uint8 of ``c``, edge ring filled."""
        g = self.tex_basis @ c.astype(np.float32)
        g += self.tex_mean
        np.clip(g, 0.0, 255.0, out=g)
        g += 0.5
        flat = self._tex.reshape(-1)
        flat[self.tex_rows] = g.astype(np.uint8)
        flat[self.ring_rows] = flat[self.ring_src_rows]
        return self._tex

    def render(self, pose: np.ndarray, c: np.ndarray, background: np.ndarray) -> np.ndarray:
        out = np.array(background, dtype=np.uint8, copy=True)
        lm = self.landmarks(pose, c)
        h, w = out.shape[:2]
        x0, y0 = np.floor(lm.min(axis=0)).astype(int)
        x1, y1 = np.ceil(lm.max(axis=0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return out                                   # the face is off the frame
        index = rasterise(lm, self.triangles, (y1 - y0, x1 - x0), (x0, y0))
        affines = triangle_affines(lm, self.ref_points, self.triangles)
        # Columns: the six affine coefficients of each triangle, then the bounds of
        # its reference triangle. Outside pixels get an all-zero affine and bounds
        # that map them to (-1, -1): remap's constant border, which the mask drops.
        table = self._table
        table[:6, :-1] = affines.reshape(-1, 6).T
        a = table[:, index]                              # index -1 selects the last column
        xs = np.arange(x0, x1, dtype=np.float32)[None, :]
        ys = np.arange(y0, y1, dtype=np.float32)[:, None]
        mapx = a[0] * xs
        mapx += a[1] * ys
        mapx += a[2]
        mapy = a[3] * xs
        mapy += a[4] * ys
        mapy += a[5]
        # A nearly flat image triangle (a sliver along the jaw, a closing mouth) has
        # so steep a map that its edge pixels land far outside its reference
        # triangle, off the texture; hold every pixel to its triangle's box.
        np.clip(mapx, a[6], a[7], out=mapx)
        np.clip(mapy, a[8], a[9], out=mapy)
        face = cv2.remap(self.texture(c), mapx, mapy, RENDER_INTERPOLATION,
                         borderMode=cv2.BORDER_CONSTANT)
        np.copyto(out[y0:y1, x0:x1], face, where=(index >= 0)[..., None])
        return out


def texture_fill(ref: ReferenceFrame, ring: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the model pixels go in the flat texture, and the ring that pads them.

    Returns the flat texture index of every model pixel (in model order), the flat
    indices of a ``ring`` of pixels around the mask, and for each ring pixel the
    model pixel nearest to it (one distance transform). Bicubic sampling reads two
    pixels beyond a position and the rasteriser's edge pixels land up to a pixel or
    so outside the reference triangles; a 4-pixel ring keeps all of them off black.
    """
    h, w = ref.size
    xs, ys = ref.pixels[:, 0].astype(np.int64), ref.pixels[:, 1].astype(np.int64)
    mask = np.zeros((h, w), dtype=np.uint8)
    mask[ys, xs] = 1
    owner = np.full((h, w), -1, dtype=np.int64)
    owner[ys, xs] = np.arange(ref.n_pixels)
    _, labels = cv2.distanceTransformWithLabels(1 - mask, cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # labels number the zero pixels of (1 - mask), i.e. the mask pixels, in scan order
    label_to_pixel = np.zeros(labels.max() + 1, dtype=np.int64)
    scan = np.flatnonzero(mask.ravel())
    label_to_pixel[labels.ravel()[scan]] = owner.ravel()[scan]
    grown = cv2.dilate(mask, np.ones((2 * ring + 1, 2 * ring + 1), np.uint8))
    ring_flat = np.flatnonzero((grown > 0) & (mask == 0))
    return ys * w + xs, ring_flat.astype(np.int64), label_to_pixel[labels.ravel()[ring_flat]]
