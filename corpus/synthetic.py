"""A small deterministic synthetic talker with exact ground-truth landmarks.

The project draws this face itself so that the demo runs when no real corpus
is present and so that tests have *exact* ground truth: every frame is a pure
function of its 68 iBUG-ordered landmarks (jaw 0-16, brows 17-26, nose 27-35,
eyes 36-41 / 42-47, outer lip 48-59, inner lip 60-67).

Coordinates: ``x`` to the right, ``y`` **down** (image convention), pixel
centres at integer coordinates.  :func:`base_shape` lives in a unit-ish frame
(jaw width about 2) centred at the origin; :func:`pose_shape` maps it to
pixels.

Rendering: a fixed procedural skin texture (hairline, brows, nose shading,
eye sockets) is painted once in the frame of a reference shape and mapped to
the landmarks by piecewise-affine warping over a fixed triangulation (the
same construction an Active Appearance Model uses).  Lips, mouth interior
(dark, with teeth when open), sclera/iris and lashes are then drawn with
anti-aliased polygons.  The background is static for a given size and seed.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import Delaunay

from facecast.progress import track

__all__ = [
    "base_shape",
    "talker_shape",
    "pose_shape",
    "face_outline",
    "render_face",
    "SyntheticClip",
    "synthetic_clip",
    "write_synthetic_corpus",
    "read_video_frames",
    "lossless_pix_fmt",
    "GRID_VOCABULARY",
    "ALIGN_UNITS_PER_SECOND",
]

N_POINTS = 68
ALIGN_UNITS_PER_SECOND = 25000  # GRID .align: 1/1000 of a frame at 25 fps

GRID_VOCABULARY: tuple[tuple[str, ...], ...] = (
    ("bin", "lay", "place", "set"),
    ("blue", "green", "red", "white"),
    ("at", "by", "in", "with"),
    tuple("abcdefghijklmnopqrstuvxyz"),  # every letter but 'w'
    ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"),
    ("again", "now", "please", "soon"),
)
_SYLLABLES = {"again": 2, "seven": 2, "zero": 2}

# ---------------------------------------------------------------------------
# shape model
# ---------------------------------------------------------------------------

_JAW_CY, _JAW_A, _JAW_B = -0.22, 1.0, 1.22
_JAW_PHI = np.linspace(0.0, np.pi, 17)
_LID_PAIRS = ((37, 41), (38, 40), (43, 47), (44, 46))
_LIP_PAIRS = ((61, 67), (62, 66), (63, 65))
_RIGID = np.array([0, 16, 27, 28, 29, 30, 36, 39, 42, 45])  # unmoved by expression


def _raw_shape(mouth_open: float, eye_open: float, smile: float) -> np.ndarray:
    """The talker in its raw design frame (before centring)."""
    o, e, s = float(mouth_open), float(eye_open), float(smile)
    p = np.zeros((N_POINTS, 2))

    # jaw: lower half of an ellipse from ear (0) via chin (8) to ear (16);
    # the chin drops with the mouth.
    sphi = np.sin(_JAW_PHI)
    p[0:17, 0] = -_JAW_A * np.cos(_JAW_PHI)
    p[0:17, 1] = _JAW_CY + _JAW_B * sphi + 0.20 * o * sphi**4

    # brows (17-21 subject's right = image left, outer to inner; 22-26 inner to outer)
    bx = np.array([-0.82, -0.66, -0.48, -0.31, -0.16])
    by = np.array([-0.55, -0.64, -0.67, -0.65, -0.60])
    p[17:22] = np.c_[bx, by]
    p[22:27] = np.c_[-bx[::-1], by[::-1]]

    # nose: bridge 27-30 down to the tip, nostril base 31-35
    p[27:31] = np.c_[np.zeros(4), [-0.40, -0.27, -0.14, 0.0]]
    p[31:36] = np.c_[[-0.20, -0.10, 0.0, 0.10, 0.20], [0.10, 0.13, 0.15, 0.13, 0.10]]

    # eyes: corners fixed, lids meet on a line just below the eye centre
    def eye(ix, outer_x, inner_x, up_x):
        # ix: (corner_a, up1, up2, corner_b, low2, low1) following iBUG order
        p[ix[0]] = (outer_x, -0.30)
        p[ix[3]] = (inner_x, -0.29)
        for (u, l), x in zip(((ix[1], ix[5]), (ix[2], ix[4])), up_x):
            mid = -0.28
            p[u] = (x, mid - 0.09 * e)
            p[l] = (x, mid + 0.03 * e)

    eye((36, 37, 38, 39, 40, 41), -0.68, -0.24, (-0.56, -0.36))
    eye((45, 44, 43, 42, 47, 46), 0.68, 0.24, (0.56, 0.36))

    # mouth: lips meet on y = 0.45 when closed
    yc = 0.45
    sm_x, sm_y = 0.06 * s, -0.06 * s  # corners go out and up with a smile
    half = 0.5 * sm_x
    # corners
    for i, x0 in ((48, -0.40), (54, 0.40), (60, -0.32), (64, 0.32)):
        sign = np.sign(x0)
        p[i] = (x0 - sign * 0.04 * o + sign * sm_x, yc + 0.06 * o + sm_y)
    # outer upper lip 49-53 (cupid's bow)
    for i, x0, y0, lift in ((49, -0.26, 0.36, 0.02), (50, -0.10, 0.32, 0.03),
                            (51, 0.0, 0.34, 0.03), (52, 0.10, 0.32, 0.03),
                            (53, 0.26, 0.36, 0.02)):
        side = abs(x0) > 0.2
        p[i] = (x0 + (np.sign(x0) * half if side else 0.0),
                y0 - lift * o + (0.5 * sm_y if side else 0.0))
    # outer lower lip 55-59
    for i, x0, y0, drop in ((55, 0.26, 0.55, 0.12), (56, 0.12, 0.59, 0.19),
                            (57, 0.0, 0.60, 0.22), (58, -0.12, 0.59, 0.19),
                            (59, -0.26, 0.55, 0.12)):
        side = abs(x0) > 0.2
        p[i] = (x0 + (np.sign(x0) * half if side else 0.0),
                y0 + drop * o + (0.5 * sm_y if side else 0.0))
    # inner lips: upper 61-63, lower 67-65 (61/67, 62/66, 63/65 coincide when closed)
    for (u, l), x0, up, down in (((61, 67), -0.14, 0.04, 0.18),
                                 ((62, 66), 0.0, 0.05, 0.22),
                                 ((63, 65), 0.14, 0.04, 0.18)):
        side = x0 != 0.0
        dx = np.sign(x0) * half if side else 0.0
        dy = 0.5 * sm_y if side else 0.0
        p[u] = (x0 + dx, yc - up * o + dy)
        p[l] = (x0 + dx, yc + down * o + dy)
    return p


_CENTRE = _raw_shape(0.0, 1.0, 0.0).mean(axis=0)


def _check_unit(name: str, v: float, lo: float, hi: float) -> float:
    v = float(v)
    if not np.isfinite(v) or v < lo - 1e-9 or v > hi + 1e-9:
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
    return min(max(v, lo), hi)


def base_shape() -> np.ndarray:
    """The neutral frontal talker: (68, 2) float64, centroid at the origin.

    Mouth closed (inner lips coincide), eyes open, no smile; jaw width 2,
    ``y`` pointing down.  Equal to ``talker_shape(0, 1, 0)``.
    """
    return talker_shape(0.0, 1.0, 0.0)


def talker_shape(mouth_open: float, eye_open: float, smile: float = 0.0) -> np.ndarray:
    """The talker's (68, 2) float64 shape in the frame of :func:`base_shape`.

    ``mouth_open`` in [0, 1]: 0 closes the lips (points 61/67, 62/66, 63/65
    coincide), 1 is wide open (jaw drops too).  ``eye_open`` in [0, 1]: 0
    closes both lids (37/41, 38/40, 43/47, 44/46 coincide).  ``smile`` in
    [-1, 1] moves the mouth corners out and up (negative: in and down).
    """
    o = _check_unit("mouth_open", mouth_open, 0.0, 1.0)
    e = _check_unit("eye_open", eye_open, 0.0, 1.0)
    s = _check_unit("smile", smile, -1.0, 1.0)
    return _raw_shape(o, e, s) - _CENTRE


def pose_shape(shape, scale: float, angle: float, tx: float, ty: float) -> np.ndarray:
    """Apply the similarity ``x -> scale * R(angle) @ x + (tx, ty)``.

    ``R = [[cos, -sin], [sin, cos]]`` about the origin, ``angle`` in radians
    (with ``y`` down, a positive angle turns the face clockwise on screen).
    Returns float64 of the same shape as ``shape`` (``(..., 2)``).
    """
    pts = np.asarray(shape, dtype=np.float64)
    if pts.shape[-1] != 2:
        raise ValueError(f"shape must have a last axis of 2, got {pts.shape}")
    c, s = np.cos(angle), np.sin(angle)
    m = float(scale) * np.array([[c, -s], [s, c]])
    return pts @ m.T + np.array([tx, ty], dtype=np.float64)


def _fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (2x3) taking src points to dst points (Umeyama)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    # complex-number form: dst ~ z * src, z = sum(conj(a) b) / sum(|a|^2)
    za = a[:, 0] + 1j * a[:, 1]
    zb = b[:, 0] + 1j * b[:, 1]
    z = np.vdot(za, zb) / np.vdot(za, za).real
    m = np.array([[z.real, -z.imag], [z.imag, z.real]])
    return np.c_[m, md - m @ ms]


# forehead: upper half-ellipse joining the ends of the jaw, in the raw frame
_FOREHEAD_PHI = np.linspace(np.pi, 2 * np.pi, 9)[1:-1]
_FOREHEAD = np.c_[np.cos(_FOREHEAD_PHI), _JAW_CY + 0.92 * np.sin(_FOREHEAD_PHI)] - _CENTRE


def _extend(landmarks: np.ndarray) -> np.ndarray:
    """The 68 landmarks plus virtual forehead points that follow the head."""
    t = _fit_similarity(_BASE[_RIGID], landmarks[_RIGID])
    fore = _FOREHEAD @ t[:, :2].T + t[:, 2]
    return np.vstack([landmarks, fore])


_BASE = talker_shape(0.0, 1.0, 0.0)


def face_outline(landmarks) -> np.ndarray:
    """Closed outline (K, 2) of the drawn head (jaw 0..16 then the forehead)."""
    pts = _extend(np.asarray(landmarks, dtype=np.float64))
    return np.vstack([pts[0:17], pts[68:][::-1]])


# ---------------------------------------------------------------------------
# texture and mesh (computed once)
# ---------------------------------------------------------------------------

_TEX_SCALE = 80.0  # texture pixels per shape unit
_TEX_HALF = 1.45  # texture covers [-1.45, 1.45]^2 around the base centroid
_TEX_SIZE = int(round(2 * _TEX_HALF * _TEX_SCALE))


def _to_tex(pts: np.ndarray) -> np.ndarray:
    return (np.asarray(pts) + _TEX_HALF) * _TEX_SCALE


@lru_cache(maxsize=1)
def _mesh():
    """Reference points (texture px), triangles, and the outline index order."""
    ref = _extend(talker_shape(0.5, 1.0, 0.0))
    tri = Delaunay(ref).simplices.astype(np.int64)
    # orient every triangle counter-clockwise (in x-right, y-down maths terms)
    a, b, c = ref[tri[:, 0]], ref[tri[:, 1]], ref[tri[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    tri.setflags(write=False)
    ref_tex = _to_tex(ref)
    ref_tex.setflags(write=False)
    return ref_tex, tri


def _soft(img_shape, draw, blur: float = 0.0) -> np.ndarray:
    """A float32 [0,1] mask produced by ``draw(mask_uint8)``; optionally blurred."""
    m = np.zeros(img_shape, np.uint8)
    draw(m)
    f = m.astype(np.float32) / 255.0
    if blur > 0:
        f = cv2.GaussianBlur(f, (0, 0), blur)
    return f


def _ipts(pts, shift: int = 4) -> np.ndarray:
    return np.round(np.asarray(pts, dtype=np.float64) * (1 << shift)).astype(np.int32)


def _noise(rng: np.random.Generator, shape, sigma: float) -> np.ndarray:
    n = rng.standard_normal(shape).astype(np.float32)
    if sigma > 0:
        n = cv2.GaussianBlur(n, (0, 0), sigma)
    return n / (n.std() + 1e-12)


@lru_cache(maxsize=8)
def _texture(seed: int) -> np.ndarray:
    """The skin texture (float32 RGB, 0..255) in the reference frame."""
    rng = np.random.default_rng([0xFACE, int(seed)])
    n = _TEX_SIZE
    ref_tex, _ = _mesh()
    ref = ref_tex / _TEX_SCALE - _TEX_HALF  # shape units
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    ux, uy = xx / _TEX_SCALE - _TEX_HALF, yy / _TEX_SCALE - _TEX_HALF  # shape units
    cy0 = _JAW_CY - _CENTRE[1]

    tone = np.array([222.0, 168.0, 138.0]) * (1.0 + 0.05 * rng.uniform(-1, 1, 3))
    img = np.empty((n, n, 3), np.float32)
    img[:] = tone
    # rounded-head shading: darker towards the rim
    r2 = ux**2 + ((uy - cy0 - 0.05) / 1.15) ** 2
    img *= (1.0 - 0.22 * np.clip(r2, 0, 1.6) ** 1.5)[..., None]
    # mottled skin at three scales
    mott = 5.0 * _noise(rng, (n, n), 9) + 3.0 * _noise(rng, (n, n), 3) + 2.0 * _noise(rng, (n, n), 0.7)
    img += mott[..., None] * np.array([1.0, 0.85, 0.8], np.float32)
    # cheeks
    for sx in (-1, 1):
        g = np.exp(-((ux - 0.55 * sx) ** 2 + (uy - (0.15 - _CENTRE[1])) ** 2) / (2 * 0.16**2))
        img += g[..., None] * np.array([14.0, -6.0, -4.0], np.float32)
    # eye sockets and lid creases
    for eye_ix in ((36, 37, 38, 39, 40, 41), (42, 43, 44, 45, 46, 47)):
        c = ref[list(eye_ix)].mean(0)
        g = np.exp(-(((ux - c[0]) / 0.26) ** 2 + ((uy - c[1]) / 0.16) ** 2) / 2)
        img *= (1.0 - 0.16 * g)[..., None]
        crease = ref[list(eye_ix[:4])] + np.array([0.0, -0.05])
        m = _soft((n, n), lambda mm: cv2.polylines(mm, [_ipts(_to_tex(crease))], False, 255,
                                                    2, cv2.LINE_AA, 4), blur=1.2)
        img *= (1.0 - 0.25 * m)[..., None]
    # nose: side shadows, tip highlight, nostrils
    for sx in (-1, 1):
        side = np.array([[0.07 * sx, -0.36], [0.09 * sx, -0.18], [0.13 * sx, -0.02], [0.19 * sx, 0.07]])
        side = side + np.array([0.0, ref[27, 1] + 0.40])
        m = _soft((n, n), lambda mm: cv2.polylines(mm, [_ipts(_to_tex(side))], False, 255,
                                                    3, cv2.LINE_AA, 4), blur=3.0)
        img *= (1.0 - 0.28 * m)[..., None]
        nost = np.array([0.10 * sx, ref[32, 1] - 0.025])
        m = _soft((n, n), lambda mm: cv2.ellipse(mm, tuple(int(v) for v in _ipts(_to_tex(nost))),
                                                  (int(0.05 * _TEX_SCALE * 16), int(0.022 * _TEX_SCALE * 16)),
                                                  20 * sx, 0, 360, 255, -1, cv2.LINE_AA, 4), blur=1.0)
        img *= (1.0 - 0.55 * m)[..., None]
    g = np.exp(-((ux - ref[30, 0]) ** 2 + (uy - ref[30, 1] + 0.02) ** 2) / (2 * 0.05**2))
    img += 18.0 * g[..., None]
    g = np.exp(-(ux**2 / (2 * 0.03**2) + (uy - (ref[28, 1] + ref[29, 1]) / 2) ** 2 / (2 * 0.12**2)))
    img += 10.0 * g[..., None]
    # shadow under the lower lip and philtrum groove
    g = np.exp(-((ux / 0.20) ** 2 + ((uy - (0.70 - _CENTRE[1])) / 0.05) ** 2) / 2)
    img *= (1.0 - 0.12 * g)[..., None]
    # brows: tapered dark strokes with hairy noise
    hair_noise = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 0.8)
    hair_noise = cv2.blur(hair_noise, (9, 1))
    hair_noise /= hair_noise.std() + 1e-12
    brow_col = np.array([62.0, 42.0, 30.0], np.float32)
    for ix in ((17, 18, 19, 20, 21), (22, 23, 24, 25, 26)):
        pts = ref[list(ix)]
        upper = pts + np.array([0.0, -0.035])
        lower = pts + np.array([0.0, 0.035])
        thin = 0 if ix[0] == 17 else 4  # taper towards the outer end
        upper[thin] += (0, 0.025)
        lower[thin] -= (0, 0.025)
        poly = np.vstack([upper, lower[::-1]])
        m = _soft((n, n), lambda mm: cv2.fillPoly(mm, [_ipts(_to_tex(poly))], 255, cv2.LINE_AA, 4), blur=1.0)
        a = np.clip(m * (0.85 + 0.15 * hair_noise), 0, 1)[..., None]
        img = img * (1 - a) + brow_col * a
    # hair above a hairline
    hairline = (-0.80 - _CENTRE[1]) + 0.22 * ux**2
    a = np.clip((hairline - uy) / 0.05 + 0.5, 0, 1)[..., None]
    hair_col = np.array([58.0, 38.0, 26.0], np.float32) + 10.0 * hair_noise[..., None]
    img = img * (1 - a) + hair_col * a
    out = np.clip(img, 0, 255).astype(np.float32)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _background(w: int, h: int, seed: int) -> np.ndarray:
    """Static non-uniform background: colour gradient, stripes, blobs, grain."""
    rng = np.random.default_rng([0xBAC6, int(seed)])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = xx / max(w - 1, 1), yy / max(h - 1, 1)
    c0 = np.array([70.0, 95.0, 130.0]) + rng.uniform(-15, 15, 3)
    c1 = np.array([150.0, 160.0, 120.0]) + rng.uniform(-15, 15, 3)
    t = (0.6 * u + 0.4 * v)[..., None]
    img = c0 * (1 - t) + c1 * t
    period = 0.09 * max(w, h)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * 0.8 + yy * 0.6) / period + rng.uniform(0, 6.3))
    img += (18.0 * stripes)[..., None]
    checker = ((xx // max(w // 10, 1) + yy // max(h // 8, 1)) % 2).astype(np.float32)
    img += (8.0 * checker - 4.0)[..., None]
    for _ in range(5):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rad = rng.uniform(0.05, 0.15) * max(w, h)
        g = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * rad**2))
        img += g[..., None] * rng.uniform(-30, 30, 3)
    img += 3.0 * rng.standard_normal((h, w, 1))
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------

def _warp_texture(tex: np.ndarray, dst: np.ndarray, roi) -> np.ndarray:
    """Piecewise-affine warp of the reference texture onto the points ``dst``.

    Returns the float32 RGB patch for ``roi = (x0, y0, x1, y1)`` (exclusive ends).
    """
    x0, y0, x1, y1 = roi
    ref_tex, tri = _mesh()
    # default mapping (pixels outside every triangle): the global similarity
    glob = _fit_similarity(dst[_RIGID], ref_tex[_RIGID])
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    ids = np.zeros((y1 - y0, x1 - x0), np.int32)
    d = dst[tri]  # (T, 3, 2)
    idst = _ipts(d - (x0, y0))
    for k in range(len(tri)):
        cv2.fillPoly(ids, [idst[k]], k + 1, cv2.LINE_8, 4)
    # per-triangle affine dst -> ref
    s = ref_tex[tri]
    a = np.concatenate([d, np.ones((len(tri), 3, 1))], axis=2)  # (T,3,3)
    det = np.linalg.det(a)
    ok = np.abs(det) > 1e-9
    sol = np.zeros((len(tri), 3, 2))
    sol[ok] = np.linalg.solve(a[ok], s[ok])  # a @ sol = s
    mats = np.empty((len(tri) + 1, 2, 3))
    mats[0] = glob
    mats[1:] = np.transpose(sol, (0, 2, 1))
    mats[1:][~ok] = glob
    m = mats.astype(np.float32)[ids]  # (h, w, 2, 3)
    mapx = m[..., 0, 0] * xx + m[..., 0, 1] * yy + m[..., 0, 2]
    mapy = m[..., 1, 0] * xx + m[..., 1, 1] * yy + m[..., 1, 2]
    return cv2.remap(tex, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _along(poly: np.ndarray, fracs: np.ndarray) -> np.ndarray:
    """Points at arc-length fractions ``fracs`` along an open polyline."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(poly[:1], len(fracs), axis=0)
    d = np.asarray(fracs) * cum[-1]
    return np.c_[np.interp(d, cum, poly[:, 0]), np.interp(d, cum, poly[:, 1])]


def _blend(img: np.ndarray, alpha: np.ndarray, colour) -> None:
    """In place: ``img = (1 - alpha) * img + alpha * colour``."""
    a = alpha[..., None]
    img -= a * (img - np.asarray(colour, np.float32))


def _roi(pts: np.ndarray, pad: float, w: int, h: int):
    """Integer box (x0, y0, x1, y1) around ``pts`` grown by ``pad``, clipped; None if empty."""
    x0 = max(int(np.floor(pts[:, 0].min() - pad)), 0)
    y0 = max(int(np.floor(pts[:, 1].min() - pad)), 0)
    x1 = min(int(np.ceil(pts[:, 0].max() + pad)) + 1, w)
    y1 = min(int(np.ceil(pts[:, 1].max() + pad)) + 1, h)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _poly_mask(shape, poly) -> np.ndarray:
    return _soft(shape, lambda m: cv2.fillPoly(m, [_ipts(poly)], 255, cv2.LINE_AA, 4))


def _circle_mask(shape, centre, radius) -> np.ndarray:
    c = tuple(int(v) for v in _ipts(centre))
    return _soft(shape, lambda m: cv2.circle(m, c, int(round(radius * 16)), 255, -1, cv2.LINE_AA, 4))


def _draw_mouth(img: np.ndarray, lm: np.ndarray, down: np.ndarray) -> None:
    """Lips, cavity, tongue and teeth onto ``img`` (a patch; ``lm`` in its coordinates)."""
    shape = img.shape[:2]
    # lips: darker, redder, keeping the skin texture
    a_lip = _poly_mask(shape, lm[48:60])
    tint = np.array([0.80, 0.50, 0.52], np.float32)
    img *= 1.0 - a_lip[..., None] * (1.0 - tint)
    # interior: when closed it degenerates to a thin anti-aliased seam
    a_in = _poly_mask(shape, lm[60:68])
    if not a_in.any():
        return
    layer = np.empty(img.shape, np.float32)
    layer[:] = (48.0, 14.0, 20.0)
    gap = float(np.linalg.norm(lm[66] - lm[62]))
    mw = float(np.linalg.norm(lm[64] - lm[60]))
    if gap > 0.5:
        tongue_c = 0.5 * (lm[62] + lm[66]) + down * 0.30 * gap
        axes = (max(0.30 * mw, 0.5), max(0.30 * gap, 0.5))
        ang = float(np.degrees(np.arctan2(-down[0], down[1])))
        c = tuple(int(v) for v in _ipts(tongue_c))
        ax = tuple(int(round(v * 16)) for v in axes)
        a_t = _soft(shape, lambda m: cv2.ellipse(m, c, ax, ang, 0, 360, 255, -1, cv2.LINE_AA, 4), blur=0.6)
        _blend(layer, a_t, (150.0, 62.0, 70.0))
    upper = lm[60:65]
    lower = np.vstack([lm[64], lm[65:68], lm[60]])
    for lip, frac, col in ((upper, 0.38, (238.0, 234.0, 222.0)), (lower, -0.22, (214.0, 208.0, 196.0))):
        th = frac * min(gap, 0.16 * mw)
        if abs(th) < 0.05:
            continue
        band = np.vstack([lip, (lip + down * th)[::-1]])
        a_teeth = _poly_mask(shape, band)
        _blend(layer, a_teeth, col)
        seps = [_ipts(np.array([q, q + down * th])) for q in _along(lip, np.linspace(0.0, 1.0, 9)[1:-1])]
        a_sep = _soft(shape, lambda m: cv2.polylines(m, seps, False, 255, 1, cv2.LINE_AA, 4))
        _blend(layer, 0.35 * a_sep * a_teeth, (120.0, 100.0, 90.0))
    _blend(img, a_in, 0.0)
    img += a_in[..., None] * layer


def _draw_eye(img: np.ndarray, eye: np.ndarray, down: np.ndarray, px: float) -> None:
    """Sclera, iris, pupil, glint and lashes for one eye (6 points, iBUG order)."""
    shape = img.shape[:2]
    openness = 0.5 * (np.linalg.norm(eye[1] - eye[5]) + np.linalg.norm(eye[2] - eye[4]))
    fade = float(np.clip(openness / 1.5, 0.0, 1.0))  # no white line when shut
    if fade > 0:
        a_eye = _poly_mask(shape, eye) * fade
        layer = np.empty(img.shape, np.float32)
        layer[:] = (236.0, 232.0, 226.0)
        ew = float(np.linalg.norm(eye[3] - eye[0]))
        c = 0.5 * (eye[0] + eye[3]) - down * 0.03 * ew
        for rad, col in ((0.27, (72.0, 52.0, 36.0)), (0.20, (104.0, 76.0, 50.0)),
                         (0.11, (14.0, 10.0, 10.0))):
            _blend(layer, _circle_mask(shape, c, rad * ew), col)
        g = c - down * 0.08 * ew + np.array([0.07 * ew, 0.0])
        _blend(layer, 0.8 * _circle_mask(shape, g, max(0.05 * ew, 0.4)), (250.0, 250.0, 250.0))
        _blend(img, a_eye, 0.0)
        img += a_eye[..., None] * layer
    lid = _ipts(eye[[0, 1, 2, 3]])
    thick = max(1, int(round(0.025 * px)))
    a_lash = _soft(shape, lambda m: cv2.polylines(m, [lid], False, 255, thick, cv2.LINE_AA, 4))
    _blend(img, 0.85 * a_lash, (30.0, 20.0, 18.0))


def render_face(landmarks: np.ndarray, size=(160, 128), seed: int = 0) -> np.ndarray:
    """Draw the talker for 68 pixel landmarks; uint8 RGB (H, W, 3).

    ``size`` is (W, H).  The output is a deterministic function of
    ``(landmarks, size, seed)``; ``seed`` picks the skin texture and the
    static background (the synthetic corpus uses seed 0 throughout: one
    talker, one room).  Pixels outside :func:`face_outline` (beyond a one
    pixel anti-aliasing rim) are the background, untouched.
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape != (N_POINTS, 2) or not np.all(np.isfinite(lm)):
        raise ValueError(f"landmarks must be a finite (68, 2) array, got shape {lm.shape}")
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ValueError(f"size must be positive (W, H), got {size!r}")
    out = _background(w, h, seed).copy()
    pts = _extend(lm)
    roi = _roi(pts, 2.0, w, h)
    if roi is None:
        return out
    x0, y0, x1, y1 = roi
    off = np.array([x0, y0], np.float64)
    img = out[y0:y1, x0:x1].astype(np.float32)

    glob = _fit_similarity(_BASE[_RIGID], lm[_RIGID])
    px = float(np.hypot(glob[0, 0], glob[1, 0]))  # pixels per shape unit
    down = np.array([glob[0, 1], glob[1, 1]]) / max(px, 1e-12)  # image direction of face "down"

    # skin: the warped texture inside the head outline
    warped = _warp_texture(_texture(seed), pts, roi)
    outline = np.vstack([pts[0:17], pts[68:][::-1]]) - off
    a_face = _poly_mask(img.shape[:2], outline)
    img += a_face[..., None] * (warped - img)

    local = lm - off
    mroi = _roi(local[48:68], 2.0, x1 - x0, y1 - y0)
    if mroi is not None:
        mx0, my0, mx1, my1 = mroi
        patch = img[my0:my1, mx0:mx1]
        _draw_mouth(patch, local - (mx0, my0), down)
    for ix in (slice(36, 42), slice(42, 48)):
        ew = float(np.linalg.norm(local[ix][3] - local[ix][0]))
        eroi = _roi(local[ix], 0.3 * ew + 0.05 * px + 2.0, x1 - x0, y1 - y0)
        if eroi is not None:
            ex0, ey0, ex1, ey1 = eroi
            _draw_eye(img[ey0:ey1, ex0:ex1], local[ix] - (ex0, ey0), down, px)

    out[y0:y1, x0:x1] = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return out


# ---------------------------------------------------------------------------
# clips
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SyntheticClip:
    """One synthetic sentence: frames, their exact landmarks, and word times.

    ``frames``: (n, H, W, 3) uint8 RGB.  ``landmarks``: (n, 68, 2) float32
    pixels; ``frames[i] == render_face(landmarks[i], (W, H))`` exactly.
    ``words``: contiguous ``(start_s, end_s, word)`` covering the clip,
    ``'sil'`` first and last, six GRID words between.
    """

    name: str
    frames: np.ndarray
    landmarks: np.ndarray
    words: list[tuple[float, float, str]]


def _smooth_signal(rng: np.random.Generator, t: np.ndarray, fmin=0.1, fmax=0.6, k=3) -> np.ndarray:
    """A smooth random signal in [-1, 1] (sum of k sinusoids)."""
    amps = rng.uniform(0.5, 1.0, k)
    freqs = rng.uniform(fmin, fmax, k)
    phases = rng.uniform(0, 2 * np.pi, k)
    sig = (amps[:, None] * np.sin(2 * np.pi * freqs[:, None] * t[None] + phases[:, None])).sum(0)
    return sig / amps.sum()


def _sentence(rng: np.random.Generator, total_units: int) -> list[tuple[int, int, str]]:
    words = [group[int(rng.integers(len(group)))] for group in GRID_VOCABULARY]
    weights = np.array([_SYLLABLES.get(wd, 1) + 0.6 for wd in words]) * rng.uniform(0.8, 1.25, 6)
    lead, tail = rng.uniform(0.08, 0.16), rng.uniform(0.08, 0.16)
    inner = (1.0 - lead - tail) * weights / weights.sum()
    fracs = np.concatenate([[0.0, lead], lead + np.cumsum(inner)])
    fracs[-1] = 1.0 - tail
    bounds = np.concatenate([np.round(fracs * total_units), [total_units]]).astype(np.int64)
    for i in range(1, len(bounds)):  # strictly increasing
        bounds[i] = max(bounds[i], bounds[i - 1] + 1)
    if bounds[-1] != total_units:
        raise ValueError("clip too short for a six-word sentence")
    labels = ["sil", *words, "sil"]
    return [(int(bounds[i]), int(bounds[i + 1]), labels[i]) for i in range(len(labels))]


def synthetic_clip(index: int, n_frames: int = 50, size=(160, 128), fps: float = 25) -> SyntheticClip:
    """Deterministic synthetic sentence number ``index``.

    The mouth follows a smooth random "syllable" signal aligned with the
    words (exactly closed during 'sil'), the eyes blink, and the head drifts
    (translation, small rotation, scale).  The face spans about half of the
    image width.  ``size`` is (W, H).
    """
    index, n_frames = int(index), int(n_frames)
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng([0x5E7A, index])
    duration = n_frames / float(fps)
    total_units = int(round(duration * ALIGN_UNITS_PER_SECOND))
    segs = _sentence(rng, total_units)
    words = [(a / ALIGN_UNITS_PER_SECOND, b / ALIGN_UNITS_PER_SECOND, wd) for a, b, wd in segs]

    t = (np.arange(n_frames) + 0.5) / float(fps)  # frame centres
    mouth = np.zeros(n_frames)
    for a, b, wd in words:
        if wd == "sil":
            continue
        n_syl = _SYLLABLES.get(wd, 1)
        cuts = np.linspace(a, b, n_syl + 1)
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            amp = rng.uniform(0.45, 1.0)
            inside = (t > s0) & (t < s1)
            mouth[inside] = amp * np.sin(np.pi * (t[inside] - s0) / (s1 - s0)) ** 2

    eyes = 0.96 + 0.04 * _smooth_signal(rng, t, 0.2, 0.5)
    c = int(rng.integers(2, max(3, n_frames - 3)))
    while c < n_frames + 3:
        d = np.abs(np.arange(n_frames) - c)
        close = np.where(d < 3, np.cos(0.5 * np.pi * d / 3.0) ** 2, 0.0)
        eyes = np.minimum(eyes, 1.0 - close)
        c += int(rng.integers(55, 100))
    eyes = np.clip(eyes, 0.0, 1.0)
    smile = 0.25 * _smooth_signal(rng, t, 0.05, 0.3) + 0.05

    base_px = 0.24 * min(w, 1.25 * h)
    scale = base_px * (1.0 + 0.04 * _smooth_signal(rng, t))
    angle = 0.06 * _smooth_signal(rng, t)
    tx = w / 2.0 + 0.05 * w * _smooth_signal(rng, t)
    ty = h / 2.0 - 0.04 * base_px + 0.035 * h * _smooth_signal(rng, t)

    lms = np.empty((n_frames, N_POINTS, 2), np.float32)
    frames = np.empty((n_frames, h, w, 3), np.uint8)
    for i in range(n_frames):
        shp = talker_shape(mouth[i], eyes[i], smile[i])
        lms[i] = pose_shape(shp, scale[i], angle[i], tx[i], ty[i])
        frames[i] = render_face(lms[i], (w, h), seed=0)
    return SyntheticClip(name=f"syn{index:03d}", frames=frames, landmarks=lms, words=words)


# ---------------------------------------------------------------------------
# corpus on disk
# ---------------------------------------------------------------------------

_PIX_FMT_PREFERENCE = ("rgb24", "gbrp", "bgr0", "bgra")


def _encode(target, frames: np.ndarray, fps, pix_fmt: str) -> None:
    import av

    n, h, w, _ = frames.shape
    with av.open(target, "w", format="matroska") as out:
        rate = Fraction(fps).limit_denominator(1001) if not float(fps).is_integer() else int(fps)
        st = out.add_stream("ffv1", rate=rate)
        st.width, st.height, st.pix_fmt = w, h, pix_fmt
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            for pkt in st.encode(vf):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def read_video_frames(path) -> np.ndarray:
    """Decode every frame of a video file to (n, H, W, 3) uint8 RGB."""
    import av

    with av.open(str(path) if isinstance(path, Path) else path) as inp:
        return np.stack([fr.to_ndarray(format="rgb24") for fr in inp.decode(video=0)])


@lru_cache(maxsize=1)
def lossless_pix_fmt() -> str:
    """The ffv1 pixel format that round-trips RGB24 exactly (checked once)."""
    import av

    supported = {f.name for f in av.codec.Codec("ffv1", "w").video_formats}
    probe = np.random.default_rng(7).integers(0, 256, (3, 18, 22, 3), dtype=np.uint8)
    for fmt in _PIX_FMT_PREFERENCE:
        if fmt not in supported:
            continue
        try:
            buf = io.BytesIO()
            _encode(buf, probe, 25, fmt)
            buf.seek(0)
            if np.array_equal(read_video_frames(buf), probe):
                return fmt
        except Exception:  # noqa: BLE001 - try the next format
            continue
    raise RuntimeError("no ffv1 pixel format round-trips RGB losslessly with this FFmpeg")


def write_align(path, words) -> None:
    """Write GRID-style ``start end word`` lines (1/25000 s integer units)."""
    lines = [f"{int(round(a * ALIGN_UNITS_PER_SECOND))} {int(round(b * ALIGN_UNITS_PER_SECOND))} {wd}"
             for a, b, wd in words]
    Path(path).write_text("\n".join(lines) + "\n")


def write_synthetic_corpus(root, n_clips: int = 6, n_frames: int = 50, size=(160, 128),
                           progress: bool = True, fps: int = 25) -> Path:
    """Write clips ``syn000``... under ``root`` in the corpus layout, at ``fps``; returns ``root``.

    ``video/<name>.mkv`` (FFV1, lossless; see :func:`lossless_pix_fmt`),
    ``landmarks/<name>.npy`` (float32 (n, 68, 2)) and ``align/<name>.align``
    (GRID format).  Existing files of the same names are overwritten.
    """
    root = Path(root)
    dirs = {k: root / k for k in ("video", "landmarks", "align")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    fmt = lossless_pix_fmt()
    for i in track(range(int(n_clips)), "synthetic corpus", enabled=progress):
        clip = synthetic_clip(i, n_frames=n_frames, size=size, fps=fps)
        video = dirs["video"] / f"{clip.name}.mkv"
        tmp = video.with_suffix(".mkv.tmp")
        _encode(str(tmp), clip.frames, fps, fmt)
        tmp.replace(video)
        np.save(dirs["landmarks"] / f"{clip.name}.npy", np.asarray(clip.landmarks, np.float32))
        write_align(dirs["align"] / f"{clip.name}.align", clip.words)
    return root
