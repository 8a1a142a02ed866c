"""Segment appearance models (the design paper's MAM, section 5.2.1): build, project, render.

A model with segments codes a frame as ``d = {c, b_a^i}``. The per-frame
representation the codec carries is, for each segment in model order, either
``None`` (closed: the whole-face model draws it) or a float64 vector of that
segment's weights ``b_a^i`` (length ``len(segment.variances)``):

* ``is_open(model, landmarks) -> list[bool]``: the openness rule of each segment;
* ``segment_weights(model, frame, landmarks) -> list[np.ndarray | None]``: the
  encoder's projection (weights of the open segments);
* ``render_with_segments(model, pose, c, weights, background) -> frame``: the
  whole-face render with every segment whose weights are given blended over it;
* ``segment_variances(model) -> list[np.ndarray]`` and
  ``relative_sensitivities(model) -> list[float]`` for water-filling: a segment
  weight's variance, and its face-region MSE per unit squared relative to that of
  a c weight (``ratecontrol.distortion_weights`` gives the latter).

Each segment has its own reference frame: the mean of its mesh over the
training frames where it is open (the paper's x-bar^si), scaled as the model's
reference shape scales that part of the face (so the canonical reference
magnifies it too). Its pixels are its outline grown by ``feather`` pixels; its
appearance PCA sees only open frames. Rendering warps the segment's texture,
with an alpha channel that ramps from 0 at the patch edge to 1 at ``feather``
pixels in (a distance transform), over the whole-face render.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from facecast.model.combined import Model, texture_fill, check_c, check_landmarks, project, render
from facecast.model.pca import pca
from facecast.model.warp import (ReferenceFrame, make_reference_frame, rasterise, sample_frame,
                                 triangle_affines, triangulate)
from facecast.errors import ModelError
from facecast.plugins.segments import SegmentSpec, check_params, segment_models

# Border, pixels, around a segment's mesh in its texture (room for the edge ring).
SEGMENT_MARGIN = 5
# Fewest open training frames a segment needs for its own PCA.
MIN_OPEN_FRAMES = 10
# How much of a c weight's unit reaches the face-region MSE after the warp smooths it,
# against a segment weight's: measured on GRID (benchmarks/bench_segments.py
# --sensitivity), a segment unit costs 1.5-1.8 times the alpha-weighted estimate
# relative to a c unit (c's texture is smoothed by its warp to about 0.65-0.74 of its
# energy, ratecontrol.sensitivities; a segment's residual modes live inside the patch).
C_SMOOTHING = 0.62


@dataclass(frozen=True, eq=False)
class Segment:
    """A built segment: mesh, openness rule, reference frame, blend and appearance PCA."""

    name: str
    mesh: np.ndarray                        # (m, p) float64: mesh points = mesh @ landmarks
    outline: tuple[int, ...]
    gap_pairs: tuple[tuple[int, int], ...]
    width_pair: tuple[int, int]
    threshold: float
    feather: float
    predict: bool                           # modes code the residual on the whole-face render
    magnification: float                    # reference pixels per image pixel, relative to the face
    n_open: int                             # training frames it was open in
    reference: ReferenceFrame               # mesh in its reference pixels, its pixels
    alpha: np.ndarray                       # (N,) float32 in [0, 1]
    mean: np.ndarray                        # (3N,) float32, pixel-major RGB
    modes: np.ndarray                       # (3N, k) float32, orthonormal
    variances: np.ndarray                   # (k,) float64
    closed: bool = False                    # in use when openness <= threshold (closed lips)
    importance: float = 1.0                 # weight of its pixel error in rate control
    owns: bool = False                      # the whole-face appearance holds its pixels at the mean

    @property
    def n_modes(self) -> int:
        return self.modes.shape[1]


# ---------------------------------------------------------------- openness


def openness(segment, landmarks: np.ndarray) -> float:
    """Mean gap of the segment's gap pairs over its width (``segment``: Segment or SegmentSpec)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    gaps = [np.linalg.norm(lm[a] - lm[b]) for a, b in segment.gap_pairs]
    a, b = segment.width_pair
    width = np.linalg.norm(lm[a] - lm[b])
    return float(np.mean(gaps) / width) if width > 0 else 0.0


def openness_batch(spec, shapes: np.ndarray) -> np.ndarray:
    """``openness`` of every shape of (n, p, 2)."""
    gaps = np.mean([np.linalg.norm(shapes[:, a] - shapes[:, b], axis=1) for a, b in spec.gap_pairs],
                   axis=0)
    a, b = spec.width_pair
    width = np.linalg.norm(shapes[:, a] - shapes[:, b], axis=1)
    return np.where(width > 0, gaps / np.where(width > 0, width, 1.0), 0.0)


def owns_pixels(model: Model) -> bool:
    """Whether some segment owns its pixels: the whole-face part then holds them at the mean,
    so the model draws a face only with its segments' weights."""
    return any(getattr(s, "owns", False) for s in getattr(model, "segments", ()))


def in_use(segment, value):
    """The openness rule on an ``openness`` value (or array of them): above the
    threshold, or for a ``closed`` segment at most it (``segment``: Segment or SegmentSpec)."""
    return value <= segment.threshold if segment.closed else value > segment.threshold


def is_open(model: Model, landmarks: np.ndarray) -> list[bool]:
    """For each segment of ``model``, whether it is open (in use) in a face with these landmarks."""
    lm = check_landmarks(model, landmarks)
    return [bool(in_use(s, openness(s, lm))) for s in model.segments]


# ---------------------------------------------------------------- building


@dataclass
class SegmentPlan:
    """A segment between the landmark pass and the appearance pass of a build."""

    spec: SegmentSpec
    open_rows: np.ndarray        # indices of the training frames where it is open
    reference: ReferenceFrame
    alpha: np.ndarray
    magnification: float
    data: np.ndarray             # (n_open, 3N) float32, filled by the appearance pass


def resolve_specs(name: str, params: Mapping[str, float] | None,
                  n_landmarks: int) -> tuple[list[SegmentSpec], dict[str, float]]:
    """The segment declarations of plugin ``name``, checked."""
    plugin = segment_models.get(name)
    merged = check_params(plugin, params)
    specs = list(plugin.segments(n_landmarks, **merged))
    names = set()
    for s in specs:
        where = f"segment model {name!r}, segment {getattr(s, 'name', '?')!r}"
        if not isinstance(s, SegmentSpec):
            raise ModelError(f"segment model {name!r}: segments() must return SegmentSpec objects")
        if not s.name or s.name in names:
            raise ModelError(f"{where}: segment names must be non-empty and unique")
        names.add(s.name)
        mesh = np.asarray(s.mesh, dtype=np.float64)
        if mesh.ndim != 2 or mesh.shape[1] != n_landmarks or len(mesh) < 3 or \
                not np.all(np.isfinite(mesh)):
            raise ModelError(f"{where}: mesh must be a finite (m >= 3, {n_landmarks}) array, "
                             f"got {mesh.shape}")
        if not np.allclose(mesh.sum(axis=1), 1.0, atol=1e-9):
            # Rows summing to one keep mesh points affine combinations of landmarks,
            # so the mesh moves with the face under any pose.
            raise ModelError(f"{where}: every mesh row must sum to 1")
        if len(s.outline) < 3 or any(not 0 <= i < len(mesh) for i in s.outline):
            raise ModelError(f"{where}: outline needs at least 3 mesh rows in 0..{len(mesh) - 1}")
        pairs = list(s.gap_pairs) + [s.width_pair]
        if not s.gap_pairs or any(not (0 <= a < n_landmarks and 0 <= b < n_landmarks)
                                  for a, b in pairs):
            raise ModelError(f"{where}: gap_pairs and width_pair must name landmarks 0..{n_landmarks - 1}")
        if not (1.0 <= s.feather <= 20.0 and 0.0 < s.variance <= 1.0 and s.max_modes >= 1
                and 0.25 <= s.scale <= 4.0):
            raise ModelError(f"{where}: feather 1-20 px, variance (0, 1], max_modes >= 1, "
                             f"scale 0.25-4 (got {s.feather}, {s.variance}, {s.max_modes}, {s.scale})")
        if not 0.01 <= float(s.importance) <= 100.0:
            raise ModelError(f"{where}: importance must be 0.01-100, got {s.importance}")
    return specs, merged


def _rms_radius(points: np.ndarray) -> float:
    return float(np.sqrt(((points - points.mean(axis=0)) ** 2).sum(axis=1).mean()))


def segment_reference(spec: SegmentSpec, mean_points: np.ndarray,
                      pixel_scale: float) -> tuple[ReferenceFrame, np.ndarray]:
    """The segment's reference frame and blend alpha, from its mean mesh (model frame)."""
    pts = mean_points * pixel_scale
    pts = pts - pts.min(axis=0) + SEGMENT_MARGIN
    triangles = triangulate(pts)
    w = int(np.ceil(pts[:, 0].max())) + 2
    h = int(np.ceil(pts[:, 1].max())) + 2
    index = rasterise(pts, triangles, (h, w))
    outline = np.zeros((h, w), dtype=np.uint8)
    poly = np.round(pts[list(spec.outline)] * 16).astype(np.int32)
    cv2.fillPoly(outline, [poly], 1, cv2.LINE_8, 4)
    r = int(np.ceil(spec.feather))
    grown = cv2.dilate(outline, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))
    mask = ((grown > 0) & (index >= 0)).astype(np.uint8)
    ys, xs = np.nonzero(mask)
    if len(xs) < 4:
        raise ModelError(f"segment {spec.name!r}: covers only {len(xs)} reference pixels")
    # Distance to the nearest pixel outside the patch: 1 at its edge, so alpha is
    # 1/(2 feather) there and 1 from feather pixels in.
    dist = cv2.distanceTransform(np.pad(mask, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    alpha = np.clip((dist[ys, xs] - 0.5) / spec.feather, 0.0, 1.0).astype(np.float32)
    pixels = np.stack([xs, ys], axis=1).astype(np.int32)
    ref = make_reference_frame(pts, triangles, pixels, index[ys, xs])
    return ref, alpha


def plan_segments(specs: Sequence[SegmentSpec], aligned: np.ndarray, mean_shape: np.ndarray,
                  reference_points: np.ndarray) -> list[SegmentPlan]:
    """Open frames, reference frame and blend of each segment, from the training shapes.

    ``aligned`` (n, p, 2) are the Procrustes-aligned training shapes (model frame),
    ``reference_points`` (p, 2) the model's reference shape in pixels.
    """
    plans = []
    face_scale = _rms_radius(reference_points) / _rms_radius(mean_shape)
    for spec in specs:
        mesh = np.asarray(spec.mesh, dtype=np.float64)
        rows = np.flatnonzero(in_use(spec, openness_batch(spec, aligned)))
        if len(rows) < MIN_OPEN_FRAMES:
            raise ModelError(f"segment {spec.name!r}: open in only {len(rows)} training frames "
                             f"(threshold {spec.threshold}); it needs {MIN_OPEN_FRAMES}")
        mean_points = np.einsum("mp,npd->md", mesh, aligned[rows]) / len(rows)
        outline = list(spec.outline)
        # The reference plugin's scale at this segment: how large the segment's
        # outline is in the reference shape against the mean shape.
        local = _rms_radius((mesh @ reference_points)[outline]) / _rms_radius((mesh @ mean_shape)[outline])
        scale = local * spec.scale
        ref, alpha = segment_reference(spec, mean_points, scale)
        plans.append(SegmentPlan(spec, rows, ref, alpha, scale / face_scale,
                                 np.empty((len(rows), 3 * ref.n_pixels), dtype=np.float32)))
    return plans


def owned_pixel_weights(specs: Sequence[SegmentSpec], ref: ReferenceFrame,
                        aligned: np.ndarray) -> np.ndarray | None:
    """How much each whole-face reference pixel belongs to owning segments, (N,) in [0, 1].

    1 inside an owning segment's outline (placed in the reference shape) from
    ``feather`` pixels in, ramping to 0 at the outline, as a segment's own alpha
    ramps outside it, so the whole-face texture and the segment hand over
    smoothly. None if no segment owns its pixels. Refused unless every training
    frame (``aligned`` shapes) has an owning segment in use: elsewhere the face
    would be left at the mean.
    """
    owners = [s for s in specs if s.owns]
    if not owners:
        return None
    covered = np.zeros(len(aligned), dtype=bool)
    for s in owners:
        covered |= np.asarray(in_use(s, openness_batch(s, aligned)), dtype=bool)
    if not covered.all():
        names = ", ".join(repr(s.name) for s in owners)
        raise ModelError(f"segments {names} own their pixels, but none of them is in use in "
                         f"{int((~covered).sum())} training frames; an owned region needs a "
                         "segment in every frame (e.g. an open and a closed mouth)")
    h, w = ref.size
    weight = np.zeros(ref.n_pixels, dtype=np.float32)
    for s in owners:
        poly = np.zeros((h, w), dtype=np.uint8)
        outline = (np.asarray(s.mesh, dtype=np.float64) @ ref.points)[list(s.outline)]
        cv2.fillPoly(poly, [np.round(outline * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
        dist = cv2.distanceTransform(np.pad(poly, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        ramp = np.clip((dist - 0.5) / s.feather, 0.0, 1.0)
        weight = np.maximum(weight, ramp[ref.pixels[:, 1], ref.pixels[:, 0]].astype(np.float32))
    return weight


def release_owned_pixels(data: np.ndarray, weight: np.ndarray | None) -> None:
    """Pull the owned pixels of the (n, 3N) training textures to their mean, in place.

    The whole-face PCA then finds (nearly) no variance there, and the owning
    segments, which code the residual on the whole-face render, get all of it.
    """
    if weight is None:
        return
    keep = np.repeat(1.0 - weight, 3)
    cols = np.flatnonzero(keep < 1.0)
    mean = data[:, cols].mean(axis=0, dtype=np.float64).astype(np.float32)
    for start in range(0, len(data), 2048):          # in blocks: no second (n, 3N) copy
        block = data[start:start + 2048, cols]
        data[start:start + 2048, cols] = mean + keep[cols] * (block - mean)


def sample_segments(model: Model, plans: Sequence[SegmentPlan], frames: Iterable,
                    poses: np.ndarray, c_all: np.ndarray) -> None:
    """The build's third pass: every open segment of every training frame, as an encoder codes it.

    ``frames`` yields (row, image) for the training frames in row order (at least
    those where some segment is open). A segment is sampled at its mesh placed by
    the landmarks of the frame's own c, where the decoder will draw it (so the
    shape model's truncation error is the segment's to correct, not to repeat); a
    predictive segment keeps the residual on the whole-face render of (pose, c).
    """
    cursors = [0] * len(plans)
    r = model.renderer
    for row, image in frames:
        wanted = [k for k, pl in enumerate(plans)
                  if cursors[k] < len(pl.open_rows) and pl.open_rows[cursors[k]] == row]
        if not wanted:
            continue
        lm = r.landmarks(poses[row], c_all[row])
        whole = None
        for k in wanted:
            pl = plans[k]
            pts = np.asarray(pl.spec.mesh) @ lm
            g = sample_frame(pl.reference, image, pts).ravel()
            if pl.spec.predict:
                if whole is None:
                    whole = r.render(poses[row], c_all[row], image)
                g -= sample_frame(pl.reference, whole, pts).ravel()
            pl.data[cursors[k]] = g
            cursors[k] += 1
    for k, pl in enumerate(plans):
        if cursors[k] != len(pl.open_rows):
            raise ModelError(f"segment {pl.spec.name!r}: sampled {cursors[k]} of its "
                             f"{len(pl.open_rows)} open frames")


def finish_segments(plans: Sequence[SegmentPlan], pca_method: str = "auto") -> tuple[Segment, ...]:
    """Each segment's appearance PCA over its open frames."""
    out = []
    for plan in plans:
        spec = plan.spec
        fit = pca(plan.data, spec.variance, method=pca_method)
        k = min(fit.components.shape[1], spec.max_modes)
        out.append(Segment(
            name=spec.name, mesh=np.asarray(spec.mesh, dtype=np.float64),
            outline=tuple(int(i) for i in spec.outline),
            gap_pairs=tuple((int(a), int(b)) for a, b in spec.gap_pairs),
            width_pair=(int(spec.width_pair[0]), int(spec.width_pair[1])),
            threshold=float(spec.threshold), feather=float(spec.feather),
            predict=bool(spec.predict), magnification=float(plan.magnification), n_open=len(plan.open_rows),
            reference=plan.reference, alpha=plan.alpha,
            mean=fit.mean.astype(np.float32), modes=np.ascontiguousarray(fit.components[:, :k], np.float32),
            variances=np.asarray(fit.variances[:k], dtype=np.float64),
            closed=bool(spec.closed), importance=float(spec.importance), owns=bool(spec.owns)))
        plan.data = np.empty((0, 0), np.float32)          # free the matrix
    return tuple(out)


# ---------------------------------------------------------------- projecting (the encoder's side)


def segment_weights(model: Model, frame: np.ndarray, landmarks: np.ndarray,
                    pose: np.ndarray | None = None, c: np.ndarray | None = None,
                    open_flags: Sequence[bool] | None = None) -> list[np.ndarray | None]:
    """b_a^i of every open segment of ``frame`` (None for a closed one), in model order.

    A predictive segment codes the residual on the whole-face render of (pose, c):
    pass the c the *decoder* will hold (the reconstructed, quantised one) so the
    residual is the one it adds to; by default (pose, c) is ``project``'s.
    ``open_flags`` overrides the openness rule (e.g. to project every segment).
    """
    lm = check_landmarks(model, landmarks)
    flags = is_open(model, lm) if open_flags is None else list(open_flags)
    if len(flags) != len(model.segments):
        raise ModelError(f"open_flags: {len(flags)} flags for {len(model.segments)} segments")
    out: list[np.ndarray | None] = [None] * len(flags)
    if not any(flags):
        return out
    if pose is None or c is None:
        pose, c = project(model, frame, lm)
    c = check_c(model, c)
    # Sampled where the decoder draws the segment: at the landmarks of c (build pass 3).
    lm_c = model.renderer.landmarks(pose, c)
    whole = None
    for i, (seg, flag) in enumerate(zip(model.segments, flags)):
        if not flag:
            continue
        pts = seg.mesh @ lm_c
        g = sample_frame(seg.reference, frame, pts).ravel()
        if seg.predict:
            if whole is None:
                whole = model.renderer.render(pose, c, frame)
            g -= sample_frame(seg.reference, whole, pts).ravel()
        out[i] = seg.modes.T.astype(np.float64) @ (g - seg.mean).astype(np.float64)
    return out


def segment_variances(model: Model) -> list[np.ndarray]:
    """Each segment's weight variances (its PCA eigenvalues), for water-filling."""
    return [np.array(s.variances) for s in model.segments]


def relative_sensitivities(model: Model) -> list[np.ndarray]:
    """Face-region MSE per unit squared of each segment weight, relative to a c weight's.

    One array (k_i,) per segment. A c weight's unit moves the whole-face texture by
    a unit-norm vector, drawn at about one reference pixel per image pixel. Segment
    mode j's unit moves its own texture by the unit-norm vector u_j, which reaches
    the image scaled by alpha and spread over 1 / magnification**2 image pixels per
    texture pixel: sum_p alpha_p**2 |u_jp|**2 / magnification**2 (per mode, since a
    mouth mode lives mostly inside the lips, where alpha is 1), over C_SMOOTHING,
    the share of a c unit that survives the whole-face warp.
    """
    out = []
    for s in model.segments:
        a2 = np.repeat(s.alpha.astype(np.float64) ** 2, 3)
        energy = a2 @ (s.modes.astype(np.float64) ** 2)
        out.append(energy / s.magnification ** 2 / C_SMOOTHING)
    return out


def check_weights(model: Model, weights: Sequence[np.ndarray | None] | None) -> list[np.ndarray | None]:
    """``weights`` as one entry per segment, each None or a vector no longer than its modes."""
    if weights is None:
        return [None] * len(model.segments)
    weights = list(weights)
    if len(weights) != len(model.segments):
        raise ModelError(f"segment weights: {len(weights)} entries for {len(model.segments)} segments")
    out: list[np.ndarray | None] = []
    for seg, w in zip(model.segments, weights):
        if w is None:
            out.append(None)
            continue
        w = np.asarray(w, dtype=np.float64).ravel()
        if len(w) > seg.n_modes:
            raise ModelError(f"segment {seg.name!r}: {len(w)} weights, it has {seg.n_modes} modes")
        if len(w) < seg.n_modes:
            w = np.concatenate([w, np.zeros(seg.n_modes - len(w))])
        if not np.all(np.isfinite(w)):
            raise ModelError(f"segment {seg.name!r}: weights contain NaN or infinity")
        out.append(w)
    return out


# ---------------------------------------------------------------- rendering (the decoder's side)


class SegmentRenderer:
    """Per-segment constants: the texture layout with an alpha channel, and its mesh."""

    def __init__(self, seg: Segment):
        ref = seg.reference
        self.triangles = ref.triangles
        self.ref_points = ref.points
        self.mesh = seg.mesh
        h, w = ref.size
        mask_dst, ring_dst, ring_src = texture_fill(ref)
        self.pix_rows = (4 * mask_dst[:, None] + np.arange(3)).ravel()
        self.ring_rows = (4 * ring_dst[:, None] + np.arange(3)).ravel()
        self.ring_src_rows = (4 * mask_dst[ring_src][:, None] + np.arange(3)).ravel()
        self.mean = seg.mean
        self.modes = seg.modes
        self.predict = seg.predict
        self.reference = ref
        # float32: a predictive segment's texture is a signed residual.
        self._tex = np.zeros((h, w, 4), dtype=np.float32)
        # Alpha lives in the texture's fourth channel, 0 outside the patch, so one
        # remap carries colour and blend together.
        self._tex.reshape(-1)[4 * mask_dst + 3] = seg.alpha

    def texture(self, weights: np.ndarray) -> np.ndarray:
        """The (h, w, 4) float32 texture: RGB (or, predictive, the RGB residual) and alpha."""
        g = self.modes @ weights.astype(np.float32)
        g += self.mean
        if not self.predict:
            np.clip(g, 0.0, 255.0, out=g)
        flat = self._tex.reshape(-1)
        flat[self.pix_rows] = g
        flat[self.ring_rows] = flat[self.ring_src_rows]
        return self._tex

    def composite(self, out: np.ndarray, landmarks: np.ndarray, weights: np.ndarray) -> None:
        """Blend the segment of ``weights`` into ``out`` in place, placed by ``landmarks``.

        A predictive segment adds alpha times its warped residual to the whole-face
        render (never resampling that render, which would blur it); a replacing one
        blends its own appearance over it with alpha.
        """
        pts = self.mesh @ landmarks
        h, w = out.shape[:2]
        x0, y0 = np.floor(pts.min(axis=0)).astype(int)
        x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return
        index = rasterise(pts, self.triangles, (y1 - y0, x1 - x0), (x0, y0))
        inside = index >= 0
        if not inside.any():
            return
        affines = triangle_affines(pts, self.ref_points, self.triangles).reshape(-1, 6)
        a = affines[np.where(inside, index, 0)]                  # (hh, ww, 6)
        xs = np.arange(x0, x1, dtype=np.float64)[None, :]
        ys = np.arange(y0, y1, dtype=np.float64)[:, None]
        mapx = (a[..., 0] * xs + a[..., 1] * ys + a[..., 2]).astype(np.float32)
        mapy = (a[..., 3] * xs + a[..., 4] * ys + a[..., 5]).astype(np.float32)
        mapx[~inside] = -10.0
        mapy[~inside] = -10.0
        patch = cv2.remap(self.texture(weights), mapx, mapy, cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_CONSTANT)
        alpha = np.clip(patch[..., 3:4], 0.0, 1.0)
        region = out[y0:y1, x0:x1].astype(np.float32)
        if self.predict:
            region += alpha * patch[..., :3]
        else:
            region += alpha * (patch[..., :3] - region)
        out[y0:y1, x0:x1] = np.clip(region + 0.5, 0, 255).astype(np.uint8)


_RENDERERS: "weakref.WeakKeyDictionary[Model, list[SegmentRenderer]]" = weakref.WeakKeyDictionary()


def segment_renderers(model: Model) -> list[SegmentRenderer]:
    renderers = _RENDERERS.get(model)
    if renderers is None:
        renderers = [SegmentRenderer(s) for s in model.segments]
        _RENDERERS[model] = renderers
    return renderers


def sequence_with_segments(model: Model, seq, images, landmarks, decoded: dict | None = None):
    """``seq`` with each frame's segment weights (None where a segment is closed).

    The weights are residuals on the render of a (pose, c): by default the sequence's
    own; with ``decoded`` (pts -> (pose, c) a decoder reconstructs, c possibly shorter)
    those, which is what the decoder will add them to.
    """
    from dataclasses import replace

    weights = []
    for k, (image, lm) in enumerate(zip(images, landmarks)):
        pose, c = seq.pose[k], seq.c[k]
        if decoded is not None and int(seq.pts[k]) in decoded:
            pose, cd = decoded[int(seq.pts[k])]
            c = np.concatenate([cd, np.zeros(model.t_combined - len(cd))])
        weights.append(tuple(segment_weights(model, image, lm, pose, c, is_open(model, lm))))
    return replace(seq, segments=weights)


def render_with_segments(model: Model, pose: np.ndarray, c: np.ndarray,
                         weights: Sequence[np.ndarray | None] | None,
                         background: np.ndarray) -> np.ndarray:
    """``render(model, pose, c, background)`` with each segment whose weights are given over it.

    ``weights``: one entry per segment in model order, None where the segment is
    closed (the whole-face model draws it) or a vector of its weights (a shorter
    one is zero-padded); ``None`` for all of them is the plain render.
    """
    c = check_c(model, c)
    weights = check_weights(model, weights)
    out = render(model, pose, c, background)
    if all(w is None for w in weights):
        return out
    lm = model.renderer.landmarks(pose, c)
    for r, w in zip(segment_renderers(model), weights):
        if w is not None:
            r.composite(out, lm, w)
    return out


# ---------------------------------------------------------------- the model file (modelio)


def segment_arrays(segments: Sequence[Segment]) -> dict[str, np.ndarray]:
    """The arrays a model file holds for its segments, ``segment<i>_<field>``."""
    arrays = {}
    for i, s in enumerate(segments):
        key = f"segment{i:02d}_"
        arrays.update({
            key + "mesh": s.mesh.astype("<f8"),
            key + "points": s.reference.points.astype("<f8"),
            key + "triangles": s.reference.triangles.astype("<i4"),
            key + "pixels": s.reference.pixels.astype("<i4"),
            key + "pixel_triangles": s.reference.tri_index.astype("<i4"),
            key + "alpha": s.alpha.astype("<f4"),
            key + "mean": s.mean.astype("<f4"),
            key + "modes": s.modes.astype("<f4"),
            key + "variances": s.variances.astype("<f8"),
        })
    return arrays


SEGMENT_ARRAYS = {"mesh": ("<f8", 2), "points": ("<f8", 2), "triangles": ("<i4", 2),
                  "pixels": ("<i4", 2), "pixel_triangles": ("<i4", 1), "alpha": ("<f4", 1),
                  "mean": ("<f4", 1), "modes": ("<f4", 2), "variances": ("<f8", 1)}


def segment_meta(segments: Sequence[Segment]) -> list[dict]:
    return [{"name": s.name, "outline": list(s.outline),
             "gap_pairs": [list(p) for p in s.gap_pairs], "width_pair": list(s.width_pair),
             "threshold": s.threshold, "feather": s.feather, "predict": s.predict,
             "magnification": s.magnification,
             "n_open": s.n_open, "closed": s.closed, "importance": s.importance, "owns": s.owns}
            for s in segments]
