"""A gray appearance model for fitting, made from the facecast model's own training frames.

The facecast model's appearance covers the inside of the landmarks' hull only,
and the jaw and brow points lie on that hull: the pixels that show where the
jaw line is (the face's edge against the neck and background) are outside it.
Fitted with the model's appearance alone, the jaw drifts (0.024 nme on the jaw
points against 0.009 on the eyes, GRID, model of 50 frames). This model adds a
ring beyond the outline: every jaw and brow point is pushed out from the
landmarks' centroid by ``grow`` of its distance, a linear function of the
landmarks (``extension``), and the ring is triangulated with the rest. Its
appearance is a gray PCA of the same training frames the facecast model was
built from, sampled at their own landmarks, read back from the corpus.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facecast.model.combined import Model
from facecast.model.warp import make_reference_frame, sample_frame, triangulate
from facecast.corpus.reader import Corpus, iter_labelled_frames
from facecast.errors import CorpusError, ModelError
from facecast.files import atomic_write
from facecast.model.clips import check_training_corpus
from facecast.track.aam import GrayAppearance, fill_outside, model_appearance, to_gray

OUTLINE = list(range(0, 27))        # iBUG jaw 0-16 and brows 17-26
GROW = 0.12
MAX_FRAMES = 800                    # a spread-out subset of a large model's frames
VARIANCE = 0.98


def extension_matrix(n_points: int, grow: float = GROW, outline=OUTLINE) -> np.ndarray:
    """(p + len(outline), p): the landmarks, then each outline point pushed out from the centroid."""
    rows = [np.eye(n_points)]
    centroid = np.full(n_points, 1.0 / n_points)
    for i in outline:
        row = -grow * centroid
        row[i] += 1.0 + grow
        rows.append(row[None, :])
    return np.concatenate(rows, axis=0)


def training_frames(model: Model) -> list[tuple[str, int]]:
    """(clip, frame) of every training frame of ``model``, from its file."""
    clips = model.meta.get("clips") or []
    if model.training_frames is None or not clips:
        raise ModelError("the model records no training frames; cannot build its fitting appearance")
    return [(clips[int(c)], int(i)) for c, i in model.training_frames]


def corpus_appearance(model: Model, corpus: Corpus, grow: float = GROW,
                      max_frames: int = MAX_FRAMES, progress: bool = False) -> GrayAppearance:
    """The gray appearance of ``model``'s training frames on the grown reference."""
    if model.n_landmarks != 68:
        raise ModelError(f"the outline ring needs iBUG 68-point landmarks, the model has {model.n_landmarks}")
    frames = training_frames(model)
    if len(frames) > max_frames:
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
    extension = extension_matrix(model.n_landmarks, grow)
    points = extension @ model.reference.points
    points = points - points.min(axis=0) + 3.0
    ref = make_reference_frame(points, triangulate(points))
    rows = []
    for _clip, _index, image, landmarks in iter_labelled_frames(corpus, progress=progress,
                                                               frames=frames):
        rows.append(sample_frame(ref, to_gray(image), extension @ landmarks).ravel())
    if len(rows) < 3:
        raise ModelError(f"{corpus.root}: found {len(rows)} of the model's training frames")
    data = np.asarray(rows, np.float64)
    mean = data.mean(axis=0)
    u, sv, vt = np.linalg.svd(data - mean, full_matrices=False)
    variances = sv ** 2 / max(len(data) - 1, 1)
    kept = int(np.searchsorted(np.cumsum(variances) / variances.sum(), VARIANCE) + 1)
    kept = min(kept, len(variances))
    residual = _held_out_residual(data, kept)
    return GrayAppearance(ref, extension, fill_outside(ref, mean),
                          fill_outside(ref, vt[:kept].T), variances[:kept], residual)


def _held_out_residual(data: np.ndarray, kept: int) -> float:
    """rms gray error of a fit's appearance on frames the PCA did not see.

    The in-sample residual (the variance the PCA dropped) flatters the model: a
    new frame of the same talker leaves more. Odd frames are projected on a PCA
    of the even ones, at the same share of modes.
    """
    train, test = data[0::2], data[1::2]
    if len(train) < 2 or len(test) < 1:
        return 1.0
    mean = train.mean(axis=0)
    _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
    k = max(1, min(len(vt), round(kept * len(train) / len(data))))
    d = test - mean
    r = d - (d @ vt[:k].T) @ vt[:k]
    return max(float(np.sqrt(np.mean(r * r))), 1.0)


# --------------------------------------------------------------------------- stored beside the model

def appearance_path(model_path) -> Path:
    """Where the fitting appearance of the model file ``model_path`` is kept: ``<model>.aam.npz``."""
    return Path(str(model_path) + ".aam.npz")


def save_appearance(app: GrayAppearance, path, model_id: str, grow: float) -> None:
    ref = app.reference
    arrays = dict(model_id=np.array(model_id), grow=np.array(grow),
                  points=ref.points, triangles=ref.triangles, pixels=ref.pixels,
                  tri_index=ref.tri_index, extension=app.extension, mean=app.mean,
                  modes=app.modes, variances=app.variances, residual=np.array(app.residual))
    with atomic_write(path) as f:      # exclusive temporary file, then renamed
        np.savez(f, **arrays)


def load_appearance(path, model_id: str, grow: float) -> GrayAppearance | None:
    """The stored appearance if it is there and belongs to this model; None otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["model_id"]) != model_id or float(z["grow"]) != grow:
                return None
            ref = make_reference_frame(z["points"], z["triangles"], z["pixels"], z["tri_index"])
            return GrayAppearance(ref, z["extension"], z["mean"], z["modes"], z["variances"],
                                  float(z["residual"]))
    except (OSError, KeyError, ValueError, ModelError):
        return None


def store_fitting_appearance(model: Model, model_path, corpus: Corpus, grow: float = GROW,
                             progress: bool = False) -> Path | None:
    """Build the fitting appearance of a model just written to ``model_path`` from its training
    corpus and keep it beside it; None where it does not apply (not 68 iBUG points)."""
    if model.n_landmarks != 68 or model.training_frames is None or not model.model_id:
        return None
    app = corpus_appearance(model, corpus, grow, progress=progress)
    path = appearance_path(model_path)
    save_appearance(app, path, model.model_id, grow)
    return path


def fitting_appearance(model: Model, model_path=None, corpus: Corpus | None = None,
                       grow: float = GROW, progress: bool = False) -> tuple[GrayAppearance, str]:
    """The best fitting appearance to be had, and where it came from.

    In order: the file beside the model (``facecast build`` writes it); built from the
    model's training frames in ``corpus``, if that corpus holds them (checked against the
    model's clip hashes), then stored beside the model; else the facecast model's own
    appearance (no outline ring).
    """
    # Only a model read from a file has an id to tie the stored appearance to.
    path = appearance_path(model_path) if model_path is not None and model.model_id else None
    if path is not None and path.is_file():
        app = load_appearance(path, model.model_id, grow)
        if app is not None:
            return app, f"{path}"
    if corpus is not None:
        try:
            check_training_corpus(model, corpus)
            app = corpus_appearance(model, corpus, grow, progress=progress)
        except (CorpusError, ModelError) as e:
            return model_appearance(model), f"the model's own appearance (no outline ring: {e})"
        if path is not None:
            try:
                save_appearance(app, path, model.model_id, grow)
            except OSError:
                pass                # a read-only folder: rebuild next time
        return app, f"training frames in {corpus.root}"
    return model_appearance(model), "the model's own appearance (no outline ring)"
