"""Building a combined model from a corpus: Procrustes, three PCAs, equation (1).

Two passes over the corpus: the first reads only landmarks (the shape model and
the reference shape need nothing else), the second decodes video clip by clip
and shape-normalises each frame straight into one preallocated float32 matrix,
so memory is the appearance matrix and one decoded clip, never the raw video.

Where that matrix would not fit the memory budget (``memory``, 4 GiB unless told),
the second pass writes the textures to scratch files instead and the appearance PCA
reads them back in blocks (model/outofcore.py); the shape PCA, the reference and the
combined PCA are the same either way. ``choose_textures`` decides, before any video
is decoded.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from facecast.model import outofcore
from facecast.model.combined import Model
from facecast.model.pca import PCA, modes_for, pca
from facecast.model.pointsets import take_points
from facecast.model.procrustes import (align_similarity_batch, generalised_procrustes, invert_pose,
                                      normalise_shape)
from facecast.model.segments import (finish_segments, owned_pixel_weights, plan_segments,
                                     release_owned_pixels, resolve_specs, sample_segments)
from facecast.model.warp import ReferenceFrame, make_reference_frame, sample_frame, triangulate
from facecast.corpus.reader import (Corpus, FrameReport, clip_hash, iter_labelled_frames,
                                     read_landmarks, select_frames)
from facecast.errors import ModelError
from facecast.plugins.reference import check_params, reference_shapes
from facecast.progress import track

# Border, in pixels, around the reference shape inside its texture: room for the
# renderer's 4-pixel ring of edge copies (combined.texture_fill).
REFERENCE_MARGIN = 5

# The memory a build may use unless told (``--memory``): the in-memory build fits it to
# about 12,000 GRID frames; beyond, the textures go to disk.
DEFAULT_MEMORY = 4 * outofcore.GIB
TEXTURES = ("auto", "memory", "disk")


@dataclass(frozen=True)
class TrainingShapes:
    """Landmarks of the usable training frames, and where they came from."""

    shapes: np.ndarray              # (n, p, 2) image coordinates
    frames: list[tuple[str, int]]   # (clip, frame) of each row
    report: FrameReport


def collect_shapes(corpus: Corpus, progress: bool = True,
                   only: Sequence[tuple[str, int]] | None = None,
                   points: tuple[int, ...] | None = None) -> TrainingShapes:
    """Pass 1: the finite landmark rows of every clip; NaN rows are skipped and counted.

    With ``only``, just those (clip, frame) pairs are used (the paper's bootstrap from
    a few labelled frames); a pair past the end of its clip's landmarks is an error.
    With ``points``, only those landmarks of each frame (codec/pointsets.py)."""
    report = FrameReport()
    shapes, frames = [], []
    n_points = None
    wanted = None if only is None else select_frames(corpus, only)
    clips = [c for c in corpus.clips if wanted is None or c.name in wanted]
    for clip in track(clips, "reading landmarks", enabled=progress):
        lm = take_points(points, read_landmarks(clip), str(clip.landmarks))
        if n_points is None:
            n_points = lm.shape[1]
        elif lm.shape[1] != n_points:
            raise ModelError(f"{clip.landmarks}: {lm.shape[1]} points, earlier clips have {n_points}")
        ok = np.all(np.isfinite(lm), axis=(1, 2))
        if wanted is not None:
            listed = np.zeros(len(lm), bool)
            beyond = [i for i in wanted[clip.name] if i >= len(lm)]
            if beyond:
                raise ModelError(f"{clip.landmarks}: labelled frame {beyond[0]} is past the last "
                                 f"of its {len(lm)} landmark rows")
            listed[sorted(wanted[clip.name])] = True
        else:
            listed = np.ones(len(lm), bool)
        bad = listed & ~ok
        ok &= listed
        for i in np.flatnonzero(bad):
            report.skipped.append((clip.name, int(i)))
        report.frames_skipped += int(bad.sum())
        report.frames_used += int(ok.sum())
        shapes.append(lm[ok].astype(np.float64))
        frames.extend((clip.name, int(i)) for i in np.flatnonzero(ok))
    if not frames or len(frames) < 3:
        raise ModelError(f"{corpus.root}: fewer than 3 frames with landmarks; cannot build a model")
    return TrainingShapes(np.concatenate(shapes), frames, report)


def hull_area(points: np.ndarray) -> float:
    return float(cv2.contourArea(cv2.convexHull(points.astype(np.float32))))


def place_reference(shape: np.ndarray, area: float) -> np.ndarray:
    """Scale ``shape`` so its convex hull covers ``area`` pixels, and move it into the first quadrant."""
    scaled = shape * np.sqrt(area / hull_area(shape))
    return scaled - scaled.min(axis=0) + REFERENCE_MARGIN


def make_reference(mean_shape: np.ndarray, name: str, params: Mapping[str, float] | None,
                   area: float) -> tuple[ReferenceFrame, dict[str, float]]:
    """The reference frame from plugin ``name``, triangulated on the mean shape.

    The triangles come from the mean shape whatever the plugin, so every
    reference shares one mesh topology, and all are scaled to the same hull area:
    plugins compare at an equal number of model pixels.
    """
    plugin = reference_shapes.get(name)
    merged = check_params(plugin, params)
    triangles = triangulate(mean_shape)
    shape = np.asarray(plugin.make(mean_shape, **merged), dtype=np.float64)
    if shape.shape != mean_shape.shape or not np.all(np.isfinite(shape)):
        raise ModelError(f"reference {name!r}: returned {shape.shape}, expected {mean_shape.shape}")
    return make_reference_frame(place_reference(shape, area), triangles), merged


def sample_appearance(corpus: Corpus, ref: ReferenceFrame, training: TrainingShapes,
                      progress: bool = True, points: tuple[int, ...] | None = None) -> np.ndarray:
    """Pass 2: every training frame shape-normalised, (n, 3N) float32."""
    n = len(training.frames)
    data = np.empty((n, 3 * ref.n_pixels), dtype=np.float32)
    row = 0
    for clip, index, image, landmarks in iter_labelled_frames(
            corpus, progress=progress, frames=training.frames):
        if row >= n or (clip, index) != training.frames[row]:
            raise ModelError(f"{corpus.root}: frame {clip}:{index} was not in the landmark pass")
        data[row] = sample_frame(ref, image, take_points(points, landmarks, clip)).ravel()
        row += 1
    if row != n:
        raise ModelError(f"{corpus.root}: decoded {row} frames, the landmarks promised {n}")
    return data


def centre_clips(x: np.ndarray, frames: list[tuple[str, int]]) -> None:
    """In place: each clip's rows of ``x`` moved to the mean of all rows (their spread kept).

    What then remains for the PCAs is the variation inside recordings, as in the
    paper's one-sitting corpus; differences between recordings (lighting, camera,
    head placement) are constant within a clip and no longer take the first modes."""
    names = [name for name, _ in frames]
    overall = x.mean(axis=0)
    start = 0
    for end in [i for i in range(1, len(names)) if names[i] != names[i - 1]] + [len(names)]:
        x[start:end] -= (x[start:end].mean(axis=0) - overall).astype(x.dtype)
        start = end


def combined_pca(b_s: np.ndarray, b_a: np.ndarray, shape_weight: float,
                 variance: float | None, count: int | None) -> tuple[np.ndarray, np.ndarray, float]:
    """Q (t_s + t_a, t), its variances, and the total: PCA of [W_s b_s, b_a] (mean zero)."""
    b = np.concatenate([shape_weight * b_s, b_a.astype(np.float64)], axis=1)
    cov = b.T @ b / max(len(b) - 1, 1)
    vals, vecs = np.linalg.eigh(cov)
    vals, vecs = np.maximum(vals[::-1], 0.0), vecs[:, ::-1]
    total = float(np.trace(cov))
    k = modes_for(vals, total, variance, count)
    # Fix each eigenvector's sign (largest entry positive) so builds are reproducible.
    signs = np.sign(vecs[np.abs(vecs).argmax(axis=0), np.arange(vecs.shape[1])])
    vecs = vecs * np.where(signs == 0, 1.0, signs)
    return np.ascontiguousarray(vecs[:, :k]), vals[:k], total


def shape_weight_of(shape: PCA, appearance: PCA) -> float:
    """Cootes' W_s = r I, r^2 = total appearance variance / total shape variance."""
    return float(np.sqrt(appearance.variances.sum() / shape.variances.sum()))


@dataclass(frozen=True)
class _BuildOptions:
    """What ``build_model`` was asked for, as its steps and the meta read it (``sub_variance``
    resolved). Not the plugins' parameters: the meta records those as the plugins resolve them."""

    variance: float
    count: int | None
    sub_variance: float
    reference: str
    pca_method: str
    frames: Sequence[tuple[str, int]] | None
    segments: str
    points: tuple[int, ...] | None
    centre: bool
    memory: int = DEFAULT_MEMORY
    textures: str = "auto"
    runner: object | None = None
    scratch: object | None = None


def choose_textures(textures: str, n: int, d: int, memory: int, pca_method: str,
                    distributed: bool) -> str:
    """Where the build keeps its training textures: "memory" (one matrix, today's build,
    and its Gram or randomised PCA) or "disk" (scratch files, the out-of-core PCA).

    "auto" keeps them in memory while the in-memory build's peak (``in_memory_bytes``)
    fits ``memory`` and on disk beyond; a Dask build (``distributed``) is always on disk,
    where its workers write them. A choice that breaks the budget, or a PCA method that
    needs the matrix with the textures on disk, is an error naming the argument."""
    if textures not in TEXTURES:
        raise ModelError(f"textures: expected auto, memory or disk, got {textures!r}")
    need = outofcore.in_memory_bytes(n, d)
    explicit_pca = pca_method != "auto"
    if distributed:
        if textures == "memory" or explicit_pca:
            raise ModelError("scheduler: a build on a Dask cluster keeps its textures on disk "
                             "(out of core); --textures memory and --pca gram|randomized need "
                             "them in this process")
        return "disk"
    if textures == "disk":
        if explicit_pca:
            raise ModelError(f"pca: {pca_method!r} needs the textures in memory; with --textures "
                             "disk the appearance PCA is the out-of-core one (leave --pca auto)")
        return "disk"
    if textures == "memory" or explicit_pca:
        if need > memory:
            raise ModelError(f"memory: the in-memory build of {n} frames needs about "
                             f"{outofcore.describe(need)}, over the budget of "
                             f"{outofcore.describe(memory)}; raise --memory, or leave --textures "
                             "and --pca at auto to build out of core")
        return "memory"
    return "memory" if need <= memory else "disk"


def build_model(corpus: Corpus, variance: float = 0.95, count: int | None = None,
                reference: str = "mean", reference_params: Mapping[str, float] | None = None,
                sub_variance: float | None = None, pca_method: str = "auto",
                progress: bool = True, frames: Sequence[tuple[str, int]] | None = None,
                segments: str = "whole", segment_params: Mapping[str, float] | None = None,
                points: tuple[int, ...] | None = None, centre: bool = False,
                memory: int | None = None, textures: str = "auto", runner=None,
                scratch=None) -> tuple[Model, FrameReport]:
    """Build the combined model of ``corpus``.

    Parameters
    ----------
    variance : fraction of the combined variance kept (the paper's choice of t).
    count : keep exactly this many combined modes instead (overrides ``variance``).
    reference, reference_params : the reference-shape plugin and its parameters.
    sub_variance : fraction kept by the shape and the appearance PCAs before the
        combined PCA; default ``variance``, the classic choice (one fraction for
        all three PCAs). A higher value lets the combined truncation alone set
        the quality, at the cost of a slower build and more parameters.
    pca_method : "auto", "gram" or "randomized" for the appearance PCA.
    frames : build from only these (clip, frame) pairs (``facecast build --labels``).
    segments, segment_params : the segment-model plugin (plugins/segments.py) and its
        parameters; each segment's appearance PCA is trained on the frames where
        it is open (design paper 5.2.1).
    points : build on only these landmarks of each frame, a region model
        (codec/pointsets.py); stored in ``meta["points"]``.
    centre : remove each clip's mean (aligned shape and texture) before the PCAs,
        so the modes describe variation within recordings (``centre_clips``).
    memory : bytes the build may use (default ``DEFAULT_MEMORY``, 4 GiB).
    textures : "auto", "memory" or "disk": where the training textures are kept
        (``choose_textures``); "disk" is the out-of-core build (model/outofcore.py).
    runner : where the out-of-core work runs: None for this process, or a
        ``facecast.model.engine.DaskRunner`` (a Dask cluster).
    scratch : folder for the textures on disk (default: the system's temporary folder).
    """
    options = _BuildOptions(variance=variance, count=count,
                            sub_variance=variance if sub_variance is None else sub_variance,
                            reference=reference, pca_method=pca_method, frames=frames,
                            segments=segments, points=points, centre=centre,
                            memory=DEFAULT_MEMORY if memory is None else int(memory),
                            textures=textures, runner=runner, scratch=scratch)
    if centre and frames is not None:
        raise ModelError("centre: a clip's mean needs its whole recording, not a few labelled frames")
    training = collect_shapes(corpus, progress, only=frames, points=points)
    used = [c for c in corpus.clips if c.name in {name for name, _ in training.frames}]
    mean, aligned = _aligned_shapes(training, centre)
    n, p, _ = aligned.shape
    shape_pca = pca(aligned.reshape(n, 2 * p), options.sub_variance, method="exact")
    ref, params = make_reference(mean, reference, reference_params, reference_area(training.shapes))
    specs, seg_params = resolve_specs(segments, segment_params, p)
    plans = plan_segments(specs, aligned, mean, ref.points)
    where = choose_textures(options.textures, n, 3 * ref.n_pixels, options.memory, pca_method,
                            runner is not None)
    if where == "memory":
        app_pca, b_a = _appearance_model(corpus, ref, training, specs, aligned, options, progress)
        out_of_core = None
    else:
        outofcore.check_out_of_core_fits(n, 3 * ref.n_pixels, len(used), centre, options.memory)
        app_pca, b_a, out_of_core = outofcore.appearance_out_of_core(
            corpus, ref, training.frames, owned_pixel_weights(specs, ref, aligned), centre, points,
            options.sub_variance, runner or outofcore.LocalRunner(), options.scratch, progress)
    b_s = (aligned.reshape(n, 2 * p) - shape_pca.mean) @ shape_pca.components
    w_s = shape_weight_of(shape_pca, app_pca)
    q, q_var, q_total = combined_pca(b_s, b_a, w_s, variance, count)
    meta = _model_meta(corpus, training, used, options, params, seg_params,
                       shape_pca, app_pca, q_var, q_total)
    if out_of_core is not None:
        # Only here, so a model built in memory has the meta (and the id) it always had.
        meta["appearance_pca"] = out_of_core
    model = _assemble_model(shape_pca, app_pca, ref, w_s, q, q_var, meta, training, used)
    if plans:
        c_all = np.concatenate([w_s * b_s, b_a], axis=1) @ q
        model = _with_segment_models(model, corpus, plans, training, c_all, pca_method, progress)
    return model, training.report


def reference_area(shapes: np.ndarray) -> float:
    """The mean convex-hull area of ``shapes`` (n, p, 2), the area the reference is scaled to;
    taken with a stride of n // 500, so never over 1,000 hulls."""
    return float(np.mean([hull_area(s) for s in shapes[:: max(1, len(shapes) // 500)]]))


def _aligned_shapes(training: TrainingShapes, centre: bool) -> tuple[np.ndarray, np.ndarray]:
    """(Procrustes mean, aligned shapes (n, p, 2)), each clip's mean removed if ``centre``."""
    mean, aligned, _ = generalised_procrustes(training.shapes)
    if centre:
        n, p, _ = aligned.shape
        flat = aligned.reshape(n, 2 * p)
        centre_clips(flat, training.frames)
        aligned = flat.reshape(n, p, 2)
    return mean, aligned


def _appearance_model(corpus: Corpus, ref: ReferenceFrame, training: TrainingShapes, specs,
                      aligned: np.ndarray, options: _BuildOptions,
                      progress: bool) -> tuple[PCA, np.ndarray]:
    """Pass 2 and the appearance PCA: (the PCA, b_a (n, t_a) float64 of every training frame)."""
    owned = owned_pixel_weights(specs, ref, aligned)
    data = sample_appearance(corpus, ref, training, progress, options.points)
    # Pixels that segments own in every frame are theirs to code: c leaves them alone.
    release_owned_pixels(data, owned)
    if options.centre:
        centre_clips(data, training.frames)
    app_pca = pca(data, options.sub_variance, method=options.pca_method,
                  label="appearance PCA" if progress else None)
    # b_a in blocks, to avoid a second (n, 3N) temporary
    n = len(data)
    b_a = np.empty((n, app_pca.components.shape[1]), dtype=np.float64)
    mean32 = app_pca.mean.astype(np.float32)
    for start in range(0, n, 2048):
        block = data[start:start + 2048] - mean32
        b_a[start:start + 2048] = block @ app_pca.components
    return app_pca, b_a


def _model_meta(corpus: Corpus, training: TrainingShapes, used, options: _BuildOptions,
                reference_params: dict[str, float], segment_params, shape_pca: PCA, app_pca: PCA,
                q_var: np.ndarray, q_total: float) -> dict:
    """The model file's meta: how the model was built and from what."""
    meta = {
        "format": "facecast-model",
        "n_train": len(training.frames),
        "frames_skipped": training.report.frames_skipped,
        "clips": [c.name for c in used],
        "labelled_frames": None if options.frames is None else len(training.frames),
        # What the data was, never where it was: see corpus.reader.clip_hash.
        "clip_hashes": [clip_hash(c) for c in used],
        "variance": float(options.variance),
        "count": options.count,
        "sub_variance": float(options.sub_variance),
        "reference": {"name": options.reference, "params": reference_params},
        "shape_variance_total": float(shape_pca.total_variance),
        "appearance_variance_total": float(app_pca.total_variance),
        "combined_variance_total": q_total,
        "combined_explained": float(q_var.sum() / q_total),
        "pca_method": options.pca_method,
        "segments": options.segments,
    }
    if options.points is not None:
        meta["points"] = [int(i) for i in options.points]
    if options.centre:
        meta["centred_clips"] = True
    if options.segments != "whole" or segment_params:
        meta["segment_params"] = segment_params
    return meta


def _assemble_model(shape_pca: PCA, app_pca: PCA, ref: ReferenceFrame, w_s: float, q: np.ndarray,
                    q_var: np.ndarray, meta: dict, training: TrainingShapes, used) -> Model:
    """The whole-face model, with every training frame's pose and (clip, frame)."""
    # The model's mean is the mean of the aligned shapes (so b_s = 0 is the mean
    # shape); new shapes are aligned to its unit-norm version, the Procrustes mean,
    # exactly as the training shapes were (Model.alignment_target).
    mean_shape = shape_pca.mean.reshape(-1, 2)
    # Every training frame's pose, by the same convention as model.shape_params.
    poses = np.stack([invert_pose(q_) for q_ in
                      align_similarity_batch(training.shapes, normalise_shape(mean_shape))])
    clip_index = {c.name: i for i, c in enumerate(used)}
    frame_refs = np.array([(clip_index[c], i) for c, i in training.frames], dtype=np.int32)
    return Model(
        mean_shape=mean_shape,
        shape_modes=shape_pca.components,
        shape_variances=shape_pca.variances,
        reference=ref,
        appearance_mean=app_pca.mean.astype(np.float32),
        appearance_modes=app_pca.components.astype(np.float32),
        appearance_variances=app_pca.variances,
        shape_weight=w_s,
        combined_modes=q,
        combined_variances=q_var,
        meta=meta,
        training_poses=poses,
        training_frames=frame_refs,
    )


def _with_segment_models(model: Model, corpus: Corpus, plans, training: TrainingShapes,
                         c_all: np.ndarray, pca_method: str, progress: bool) -> Model:
    """Pass 3, over the frames where a segment is open: each segment sampled where
    the decoder draws it, from the frame's own c (model/segments.py), and its PCA."""
    wanted = sorted(set(np.concatenate([pl.open_rows for pl in plans]).tolist()))
    row_of = {f: i for i, f in enumerate(training.frames)}
    frames_iter = ((row_of[(clip, index)], image) for clip, index, image, _lm in
                   iter_labelled_frames(corpus, progress=progress,
                                        frames=[training.frames[i] for i in wanted]))
    sample_segments(model, plans, frames_iter, model.training_poses, c_all)
    return dataclasses.replace(model, segments=finish_segments(plans, pca_method))
