"""Active Appearance Model fitting of a facecast model to one image.

The fit is Matthews and Baker's *project-out inverse compositional* algorithm
("Active appearance models revisited", IJCV 60(2), 2004, section 4.2): the
appearance variation is projected out of the steepest-descent images once, so
the Hessian and its inverse are constants of the model and an iteration is one
sampling of the image at the warped reference pixels, one matrix-vector product
and a 68-point update. Everything that does not change per frame is computed
here, once per model:

* a *fitting level* per resolution: a regular sub-grid of the fitting
  reference's pixels (every ``stride``-th row and column), the matrix ``B``
  (n, 68) that places them in the image for any landmarks (``B @ landmarks``),
  the blurred gray mean appearance ``A0``, an orthonormal basis ``U`` of the gray
  appearance variation plus a constant (so a change of brightness is ignored),
  and the update matrices ``R = (H + prior)^-1 SD_po^T`` and the prior's pull;
* the warp's directions at the reference shape: the four similarity directions
  (orthonormal) and the model's shape modes mapped into the reference frame.

The gray appearance (``GrayAppearance``) is either implied by the facecast model
(gray is a fixed linear map of RGB, so the gray mean and modes are that map
applied to the model's RGB mean and modes; ``model_appearance``), or a gray PCA
of the model's training frames on a reference grown beyond the face outline
(``appearance.corpus_appearance``, the default where the corpus is at hand: the
jaw is then seen against its background).

The warp update ``W(p) o W(dp)^-1`` composes the similarity part exactly (the
image pose P, the reference pose R: P o R^-1 o S(dp)^-1 o R) and moves the shape
weights by ``-db`` (first order), clamped to 3 standard deviations, so the fit is
always a model shape. (Matthews and Baker's per-vertex composition through the
averaged triangle affines was tried first: with 15 shape modes it walked off.)
A Gaussian prior on the shape weights (Bayesian AAM style, weight in gray levels
squared) keeps the weakly seen modes of a small model from taking huge steps.

The levels (``FitLevel``) are the costly part, two SVDs of the gray modes: about a
second on one BLAS thread, tens of seconds with a thread pool on a loaded machine.
``track/precompute.py`` keeps them beside the model file, so a tracker starts by
reading them; ``FittingModel(..., levels=...)`` takes them as read.
"""

from __future__ import annotations

from dataclasses import dataclass

import time

import cv2
import numpy as np

from facecast.model.combined import Model
from facecast.model.procrustes import align_similarity, apply_pose, compose_poses, invert_pose
from facecast.model.warp import ReferenceFrame
from facecast.errors import ModelError

# ITU-R BT.601 luma: the fit works on gray, a fixed linear map of RGB.
GRAY_WEIGHTS = np.array([0.299, 0.587, 0.114])

# Shape weights are kept within this many standard deviations of the mean.
SHAPE_LIMIT_SD = 3.0

# FittingModel's defaults (see its docstring).
STRIDES, N_SHAPE, N_APPEARANCE, BLUR, PRIOR_WEIGHT = (4, 2), (5, 15), (30, 100), 0.5, 100.0


@dataclass(frozen=True)
class FitLevel:
    """The constants of one resolution of the fit."""

    stride: int                # reference sub-grid spacing, in reference pixels
    sigma: float               # Gaussian blur of template and image, reference pixels
    bary: np.ndarray           # (n, p) float32: image positions = bary @ landmarks
    template: np.ndarray       # (n,) float32: blurred gray mean appearance
    basis: np.ndarray          # (n, k) float32, orthonormal: constant + appearance modes
    update: np.ndarray         # (P, n) float32: dp = update @ (sample - template) + pull @ b
    pull: np.ndarray           # (P, n_shape): the shape prior's pull towards the mean shape
    warp_basis: np.ndarray     # (2p, P): the warp's directions at the reference shape
    n_shape: int               # shape modes updated at this level (P = 4 + n_shape)

    @property
    def n_pixels(self) -> int:
        return len(self.template)

    def positions(self, landmarks: np.ndarray) -> np.ndarray:
        """Image positions (n, 2) of the level's pixels for ``landmarks`` (p, 2).

        One dense float32 product: measured faster than the 3-sparse gather it
        stands for (140 against 300+ us for 2,400 pixels), as the extension ring
        makes every row depend on the centroid anyway.
        """
        return self.bary @ landmarks.astype(np.float32)


@dataclass(frozen=True)
class FitResult:
    """One fit: landmarks in the image and how well the model explains the pixels."""

    landmarks: np.ndarray      # (p, 2) image pixels; always a model shape
    pose: np.ndarray           # (4,) similarity of the model shape (shape_params convention)
    b_s: np.ndarray            # (t_s,) shape weights
    residual: float            # rms gray error left after projecting out the appearance
    contrast: float            # rms gray deviation of the sampled patch about its mean
    iterations: int
    cut_short: bool = False    # stopped at its deadline before converging (a live frame budget)

    @property
    def explained(self) -> float:
        """Fraction of the patch's contrast the model explains, 1 - (residual/contrast)^2."""
        if self.contrast <= 1e-9:
            return 0.0
        return float(max(0.0, 1.0 - (self.residual / self.contrast) ** 2))


class FittingModel:
    """Per-model constants of the AAM fit; build once per model (``fitting_model``).

    Parameters
    ----------
    model : the facecast model.
    strides : the reference sub-grid of each level, coarse to fine (default (4, 2):
        about 600 and 2,400 pixels of a GRID-sized reference).
    n_shape : shape modes each level updates (default (5, 15), menpofit's choice; at
        most the model's t_shape).
    n_appearance : gray appearance directions projected out at each level.
    blur : Gaussian sigma of template and image per unit of stride.
    prior_weight : weight of the Gaussian shape prior (gray levels squared).
    appearance : the gray appearance to fit (``appearance.corpus_appearance`` adds a
        ring beyond the face outline); default the facecast model's own, in gray.
    levels : the levels already computed for these very arguments (``precompute``
        reads them from the file beside the model and checks them); default: computed here.
    """

    def __init__(self, model: Model, strides: tuple[int, ...] = STRIDES,
                 n_shape: tuple[int, ...] = N_SHAPE, n_appearance: tuple[int, ...] = N_APPEARANCE,
                 blur: float = BLUR, prior_weight: float = PRIOR_WEIGHT,
                 appearance: "GrayAppearance | None" = None, *,
                 levels: tuple[FitLevel, ...] | None = None):
        # What the levels are a function of (with the model and the appearance): the cache key.
        self.options = fitting_options(model, strides, n_shape, n_appearance, blur, prior_weight)
        if levels is not None and len(levels) != len(strides):
            raise ValueError(f"levels: {len(levels)} given for {len(strides)} strides")
        from facecast.model.segments import owns_pixels

        if owns_pixels(model):
            # Its whole-face appearance holds the mouth at the mean: the fit would chase that.
            raise ModelError("tracking: the model's segments own the mouth, so its whole-face "
                             "appearance holds it at the mean; track with a whole-face model "
                             "(--segments whole) of the same talker")
        if model.meta.get("points") is not None:
            raise ModelError("tracking: the model covers only some landmarks (built with --points); "
                             "the tracker starts from and returns a whole face: track with a "
                             "whole-face model of the same talker")
        self.model = model
        self.prior_weight = float(prior_weight)
        ref = model.reference
        self.mean_shape = model.mean_shape
        self.alignment_target = model.alignment_target
        self.shape_modes = model.shape_modes                       # (2p, t_s)
        self.shape_limits = SHAPE_LIMIT_SD * np.sqrt(np.maximum(model.shape_variances, 0.0))
        self.ref_points = ref.points
        self._ref_centre = ref.points.mean(axis=0)
        # The pose that places the model frame's mean shape on the reference shape.
        self._ref_pose = align_similarity(self.mean_shape, ref.points)
        self._ref_pose_inverse = invert_pose(self._ref_pose)
        if appearance is None:
            appearance = model_appearance(model)
        self.appearance = appearance
        self.reference_residual = appearance.residual
        if levels is None:
            levels = tuple(
                self._make_level(model, s, blur * s, min(ns, model.t_shape), na, appearance)
                for s, ns, na in zip(strides, n_shape, n_appearance))
        self.levels = tuple(levels)

    # ------------------------------------------------------------------ construction

    def _warp_basis(self, n_shape: int) -> np.ndarray:
        """(2p, 4 + n_shape) shape directions of the warp at the reference shape.

        The first four are a similarity about the reference centroid, orthonormal:
        scale, rotation, x and y translation (``_similarity_of`` turns weights on
        them back into a pose). The others are the model's shape modes mapped into
        the reference frame, one unit of b_j each, so an update speaks of b directly.
        """
        s0 = self.ref_points - self._ref_centre
        p = len(s0)
        norm = np.linalg.norm(s0)
        sim = np.stack([s0.ravel() / norm, np.stack([-s0[:, 1], s0[:, 0]], 1).ravel() / norm,
                        np.tile([1.0, 0.0], p) / np.sqrt(p), np.tile([0.0, 1.0], p) / np.sqrt(p)],
                       axis=1)
        a, b = self._ref_pose[0], self._ref_pose[1]
        modes = self.shape_modes[:, :n_shape].reshape(p, 2, n_shape)
        mx = a * modes[:, 0] - b * modes[:, 1]
        my = b * modes[:, 0] + a * modes[:, 1]
        return np.concatenate([sim, np.stack([mx, my], axis=1).reshape(2 * p, n_shape)], axis=1)

    def _similarity_of(self, dq: np.ndarray) -> np.ndarray:
        """The pose (in the reference frame) whose effect on the reference shape is ``dq``'s."""
        s0 = self.ref_points - self._ref_centre
        norm, root_p = np.linalg.norm(s0), np.sqrt(len(s0))
        a, b = 1.0 + dq[0] / norm, dq[1] / norm
        c = self._ref_centre
        t = c + np.array([dq[2], dq[3]]) / root_p - np.array([a * c[0] - b * c[1], b * c[0] + a * c[1]])
        return np.array([a, b, t[0], t[1]])

    def _make_level(self, model: Model, stride: int, sigma: float, n_shape: int,
                    n_appearance: int, appearance: "GrayAppearance") -> FitLevel:
        ref = appearance.reference
        gray_mean, gray_modes = appearance.mean, appearance.modes
        keep = np.flatnonzero((ref.pixels[:, 0] % stride == 0) & (ref.pixels[:, 1] % stride == 0))
        xs, ys = ref.pixels[keep, 0], ref.pixels[keep, 1]
        bary = np.zeros((len(keep), len(ref.points)))
        tri = ref.triangles[ref.tri_index[keep]]
        np.add.at(bary, (np.arange(len(keep))[:, None], tri), ref.bary[keep])
        bary = bary @ appearance.extension                        # (n, p): on the landmarks

        mean_img = _blur(gray_mean, sigma)
        gy, gx = np.gradient(mean_img)
        template = mean_img[ys, xs]
        # Appearance directions: the gray modes blurred alike, weighted by their
        # standard deviations, re-orthonormalised on this level's pixels.
        modes = np.stack([_blur(gray_modes[..., j], sigma)[ys, xs]
                          for j in range(gray_modes.shape[-1])], axis=1)
        modes *= np.sqrt(np.maximum(appearance.variances, 0.0))[None, :]
        constant = np.ones((len(keep), 1))
        u, sv, _ = np.linalg.svd(modes - constant @ (constant.T @ modes) / len(keep),
                                 full_matrices=False)
        k = int(min(n_appearance, np.sum(sv > sv[0] * 1e-6), len(keep) // 4))
        basis, _ = np.linalg.qr(np.concatenate([constant, u[:, :k]], axis=1))

        warp = self._warp_basis(n_shape)                          # (2p, P)
        wx, wy = warp[0::2], warp[1::2]                           # (p, P)
        sd = gx[ys, xs][:, None] * (bary @ wx) + gy[ys, xs][:, None] * (bary @ wy)
        sd_po = sd - basis @ (basis.T @ sd)
        hessian = sd_po.T @ sd_po
        # Shape prior (a Gaussian on b with the model's variances, weighted by the
        # gray noise variance): without it the weakly seen modes of a small model
        # take Gauss-Newton steps far beyond their spread and the fit walks off.
        prior = np.zeros(warp.shape[1])
        prior[4:] = self.prior_weight / np.maximum(model.shape_variances[:n_shape], 1e-12)
        regularised = hessian + np.diag(prior)
        update = np.linalg.solve(regularised, sd_po.T)
        pull = np.linalg.solve(regularised, np.diag(prior)[:, 4:])   # (P, n_shape)
        return FitLevel(stride, sigma, bary.astype(np.float32),
                        template.astype(np.float32), basis.astype(np.float32),
                        update.astype(np.float32), pull, warp, n_shape)

    # ------------------------------------------------------------------ shapes

    def project_shape(self, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pose, b_s) of the model shape closest to ``landmarks``, weights clamped."""
        to_model = align_similarity(landmarks, self.alignment_target)
        aligned = apply_pose(to_model, landmarks)
        b = self.shape_modes.T @ (aligned - self.mean_shape).ravel()
        np.clip(b, -self.shape_limits, self.shape_limits, out=b)
        return invert_pose(to_model), b

    def shape(self, pose: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Image landmarks (p, 2) of the model shape (pose, b)."""
        return apply_pose(pose, (self.mean_shape.ravel() + self.shape_modes @ b).reshape(-1, 2))

    def shape_from_box(self, box: tuple[float, float, float, float],
                       offset: tuple[float, float], scale: float) -> np.ndarray:
        """The mean shape placed in a detector box (x, y, w, h): centre offset and scale per box width."""
        x, y, w, h = box
        centre = np.array([x + w / 2 + offset[0] * w, y + h / 2 + offset[1] * w])
        return self.alignment_target * scale * w + centre

    def _compose(self, pose: np.ndarray, b: np.ndarray, dp: np.ndarray,
                 n_shape: int) -> tuple[np.ndarray, np.ndarray]:
        """(pose, b) of W(p) o W(dp)^-1: the similarity composed exactly, the shape to first order.

        The warp is P o R^-1 on the similarity part (P the image pose, R the pose of
        the reference shape), so undoing dp's similarity S in the reference frame
        gives the pose P o R^-1 o S^-1 o R; the shape weights move by -db.
        """
        undo = invert_pose(self._similarity_of(dp[:4]))
        pose = compose_poses(pose, compose_poses(self._ref_pose_inverse,
                                                 compose_poses(undo, self._ref_pose)))
        b = b.copy()
        b[:n_shape] -= dp[4:4 + n_shape]
        np.clip(b, -self.shape_limits, self.shape_limits, out=b)
        return pose, b

    # ------------------------------------------------------------------ fitting

    def fit(self, gray: np.ndarray, landmarks: np.ndarray,
            iterations: int | tuple[int, ...] = 15, deadline: float | None = None) -> FitResult:
        """Fit from ``landmarks`` (p, 2) on a gray float32 image; ``iterations`` per level.

        ``deadline`` (a ``time.perf_counter()`` value): no iteration starts after it, and
        the result says ``cut_short`` if one was left undone (a live frame budget).
        """
        if isinstance(iterations, int):
            iterations = (iterations,) * len(self.levels)
        landmarks = np.asarray(landmarks, np.float64)
        # Blur only around the face: the start's box grown by 30% of its size each way
        # (a fit that moves further than that has failed anyway).
        lo, hi = landmarks.min(axis=0), landmarks.max(axis=0)
        pyramid = ImagePyramid(gray, np.concatenate([lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo)]))
        pose, b = self.project_shape(landmarks)
        shape = self.shape(pose, b)
        done, cut_short = 0, False
        for level, n_iter in zip(self.levels, iterations):
            if cut_short:
                break
            image = pyramid.blurred(level.sigma * self.zoom(pose))
            ns = level.n_shape
            for _ in range(n_iter):
                if deadline is not None and time.perf_counter() > deadline:
                    cut_short = True
                    break
                sample = image.sample(level.positions(shape))
                dp = (level.update @ (sample - level.template)).astype(np.float64)
                dp += level.pull @ b[:ns]
                pose, b = self._compose(pose, b, dp, ns)
                shape = self.shape(pose, b)
                done += 1
                if np.abs(dp[:4]).max() < 1e-2 and np.all(np.abs(dp[4:]) < 1e-3 * self.shape_limits[:ns]):
                    break
        last = self.levels[-1]
        image = pyramid.blurred(last.sigma * self.zoom(pose))
        sample = image.sample(last.positions(shape))
        e = sample - last.template
        r = e - last.basis @ (last.basis.T @ e)
        residual = float(np.sqrt(np.mean(r * r)))
        contrast = float(np.std(sample))
        return FitResult(shape, pose, b, residual, contrast, done, cut_short)

    def zoom(self, pose: np.ndarray) -> float:
        """Image pixels per reference pixel for a face of ``pose``."""
        return float(np.hypot(pose[0], pose[1]) / np.hypot(self._ref_pose[0], self._ref_pose[1]))


def fitting_options(model: Model, strides: tuple[int, ...] = STRIDES,
                    n_shape: tuple[int, ...] = N_SHAPE, n_appearance: tuple[int, ...] = N_APPEARANCE,
                    blur: float = BLUR, prior_weight: float = PRIOR_WEIGHT) -> dict:
    """FittingModel's options as plain values, shape modes capped at the model's (a cache key)."""
    if not (len(strides) == len(n_shape) == len(n_appearance)) or not strides:
        raise ValueError("strides, n_shape and n_appearance need one entry per level")
    return {"strides": tuple(int(s) for s in strides),
            "n_shape": tuple(min(int(ns), model.t_shape) for ns in n_shape),
            "n_appearance": tuple(int(na) for na in n_appearance),
            "blur": float(blur), "prior_weight": float(prior_weight)}


class ImagePyramid:
    """Gaussian blurs of one region of a gray image, made on demand and cached by sigma."""

    def __init__(self, gray: np.ndarray, box: np.ndarray | None = None):
        h, w = gray.shape[:2]
        if box is None:
            x0, y0, x1, y1 = 0, 0, w, h
        else:
            x0, y0 = (max(0, min(int(v), lim - 1)) for v, lim in zip(np.floor(box[:2]), (w, h)))
            x1, y1 = (max(1, min(int(v), lim)) for v, lim in zip(np.ceil(box[2:]) + 1, (w, h)))
            x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
        self.region = gray[y0:y1, x0:x1]
        self.origin = np.array([x0, y0], np.float64)
        self._cache: dict[float, BlurredImage] = {}

    def blurred(self, sigma: float) -> "BlurredImage":
        key = round(float(sigma), 1)
        if key not in self._cache:
            image = self.region if key < 0.3 else cv2.GaussianBlur(self.region, (0, 0), key)
            self._cache[key] = BlurredImage(image, self.origin)
        return self._cache[key]


@dataclass(frozen=True)
class BlurredImage:
    """A blurred region of an image and where it sits; samples in whole-image coordinates."""

    image: np.ndarray
    origin: np.ndarray

    def sample(self, positions: np.ndarray) -> np.ndarray:
        local = positions - self.origin
        mapx = local[:, 0].astype(np.float32).reshape(1, -1)
        mapy = local[:, 1].astype(np.float32).reshape(1, -1)
        return cv2.remap(self.image, mapx, mapy, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).ravel()


def to_gray(frame: np.ndarray) -> np.ndarray:
    """RGB uint8 (h, w, 3) to float32 gray with the weights the fitting model uses."""
    if frame.ndim == 2:
        return frame.astype(np.float32)
    return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32) if frame.dtype == np.uint8 \
        else (frame[..., :3] @ GRAY_WEIGHTS).astype(np.float32)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    if sigma < 0.3:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigma)


@dataclass(frozen=True)
class GrayAppearance:
    """The gray appearance model the fit uses, on its own reference frame.

    ``reference`` holds points ``extension @ model reference points`` (shifted to
    positive coordinates): the landmarks themselves, or with a ring of points
    beyond the jaw and brows so the fit sees the face's outline. ``mean`` (h, w)
    and ``modes`` (h, w, k) are images filled outside the mask with their nearest
    mask pixel; ``residual`` is the rms gray error the model leaves on the frames
    it was made of (a good fit's residual).
    """

    reference: ReferenceFrame
    extension: np.ndarray      # (q, p): reference points = extension @ landmarks
    mean: np.ndarray           # (h, w) float32
    modes: np.ndarray          # (h, w, k) float32, orthonormal over the mask pixels
    variances: np.ndarray      # (k,)
    residual: float


def model_appearance(model: Model) -> GrayAppearance:
    """The gray appearance implied by the facecast model's RGB appearance (no corpus needed)."""
    mean, modes = _gray_images(model)
    # The rms error per RGB value the appearance model leaves on its own training
    # frames (the variance its PCA dropped): the scale of a good fit's residual.
    total = float(model.meta.get("appearance_variance_total", 0.0))
    dropped = max(total - float(np.sum(model.appearance_variances)), 0.0)
    residual = max(float(np.sqrt(dropped / (3 * model.reference.n_pixels))), 1.0)
    return GrayAppearance(model.reference, np.eye(model.n_landmarks), mean, modes,
                          np.asarray(model.appearance_variances, np.float64), residual)


def fill_outside(ref: ReferenceFrame, values: np.ndarray) -> np.ndarray:
    """Per-pixel ``values`` (N, ...) as a reference image, each outside pixel its nearest mask pixel's."""
    h, w = ref.size
    xs, ys = ref.pixels[:, 0], ref.pixels[:, 1]
    mask = np.zeros((h, w), np.uint8)
    mask[ys, xs] = 1
    _, labels = cv2.distanceTransformWithLabels(1 - mask, cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    owner = np.full((h, w), -1, np.int64)
    owner[ys, xs] = np.arange(ref.n_pixels)
    scan = np.flatnonzero(mask.ravel())
    label_to_pixel = np.zeros(labels.max() + 1, np.int64)
    label_to_pixel[labels.ravel()[scan]] = owner.ravel()[scan]
    nearest = label_to_pixel[labels.ravel()].reshape(h, w)
    return values[nearest].astype(np.float32)


def _gray_images(model: Model) -> tuple[np.ndarray, np.ndarray]:
    """The model's mean and appearance modes in gray, as reference images (h, w) and (h, w, t_a)."""
    n = model.reference.n_pixels
    mean = np.asarray(model.appearance_mean, np.float64).reshape(n, 3) @ GRAY_WEIGHTS
    modes = np.einsum("nct,c->nt", np.asarray(model.appearance_modes, np.float64)
                      .reshape(n, 3, -1), GRAY_WEIGHTS)
    return fill_outside(model.reference, mean), fill_outside(model.reference, modes)
