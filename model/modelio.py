"""Saving and loading a ``Model`` through the model file container (spec/model.md)."""

from __future__ import annotations

import os

import numpy as np

from facecast.model.combined import Model
from facecast.model.modelfile import check_arrays, read_model_file, write_model_file
from facecast.model.warp import make_reference_frame
from facecast.errors import ModelFileError

FORMAT = "facecast-model"
CONTENT_VERSION = 1

# name -> (dtype, ndim): what a reader requires of a model file.
ARRAYS = {
    "mean_shape": ("<f8", 2),
    "shape_modes": ("<f8", 2),
    "shape_variances": ("<f8", 1),
    "reference_points": ("<f8", 2),
    "triangles": ("<i4", 2),
    "pixels": ("<i4", 2),
    "pixel_triangles": ("<i4", 1),
    "appearance_mean": ("<f4", 1),
    "appearance_modes": ("<f4", 2),
    "appearance_variances": ("<f8", 1),
    "combined_modes": ("<f8", 2),
    "combined_variances": ("<f8", 1),
}

# The codec model (facecast.model.compact writes it): the folded basis in float16.
CODEC_FORMAT = "facecast-codec-model"
CODEC_CONTENT_VERSION = 1
CODEC_ARRAYS = {
    "mean_shape": ("<f8", 2),
    "shape_modes": ("<f8", 2),
    "shape_variances": ("<f8", 1),
    "shape_combined": ("<f8", 2),
    "reference_points": ("<f8", 2),
    "triangles": ("<i4", 2),
    "pixels": ("<u2", 2),
    "pixel_triangles": ("<u2", 1),
    "appearance_mean": ("<f4", 1),
    "appearance_basis": ("<f2", 2),
    "combined_variances": ("<f8", 1),
}


# This reader's limits on a model's dimensions (spec/model.md, "Limits"), checked after C4
# (and for each segment, with its C7 checks) before anything is allocated by them: the
# reference texture and its distance transform take ~25 bytes per reference pixel, the
# renderer's folded basis 3N x t floats, a codec model's combined modes a t x t identity.
MAX_LANDMARKS = 1024             # p (iBUG's scheme has 68); also a segment's mesh points m
MAX_MODES = 8192                 # t_s, t_a, t and each segment's k (a full GRID model: 36, 367, 49)
# A codec model's t: its reader expands equation (2)'s [Q_s; I], t^2 float64 (32 MiB here).
MAX_CODEC_COMPONENTS = 2048
MAX_REFERENCE_SIDE = 4096        # width and height of a reference image, ceil(max x or y) + 2
MAX_REFERENCE_AREA = 2**22       # width x height of a reference image (GRID's: ~150 x 150)
MAX_MODEL_PIXELS = 2**20         # N, the model pixels (GRID: 9,682), and each segment's N_i


def check_limits(path, check, landmarks: int, points: np.ndarray, pixels: int, modes: dict,
                 what: str = "") -> None:
    """Refuse dimensions beyond this reader's limits; ``points`` is the reference shape
    (its maximum sets the reference image's size), ``modes`` names each count of modes."""
    at = f"{what}: " if what else ""

    def limit(value, most, name, label):
        check(value <= most, path, f"{at}{label} {value:,} exceeds this reader's limit ({name} = {most:,})")

    limit(landmarks, MAX_LANDMARKS, "MAX_LANDMARKS", "landmarks")
    top = points.max(axis=0) if len(points) else np.zeros(2)
    if np.all(np.isfinite(top)):           # (NaN or infinity: C5 refuses it next)
        w, h = (float(np.ceil(v)) + 2 for v in top)
        check(w <= MAX_REFERENCE_SIDE and h <= MAX_REFERENCE_SIDE, path,
              f"{at}reference image {w:g} x {h:g} px exceeds this reader's limit "
              f"(MAX_REFERENCE_SIDE = {MAX_REFERENCE_SIDE:,})")
        check(w * h <= MAX_REFERENCE_AREA, path, f"{at}reference image of {w * h:,.0f} px exceeds "
              f"this reader's limit (MAX_REFERENCE_AREA = {MAX_REFERENCE_AREA:,})")
    limit(pixels, MAX_MODEL_PIXELS, "MAX_MODEL_PIXELS", "model pixels")
    for name, count in modes.items():
        limit(count, MAX_MODES, "MAX_MODES", name)


def save_model(model: Model, path: str | os.PathLike) -> str:
    """Write ``model`` to ``path``; returns the model id (the content hash)."""
    meta = dict(model.meta)
    meta.update(format=FORMAT, content_version=CONTENT_VERSION,
                shape_weight=float(model.shape_weight))
    arrays = {
        "mean_shape": model.mean_shape.astype("<f8"),
        "shape_modes": model.shape_modes.astype("<f8"),
        "shape_variances": model.shape_variances.astype("<f8"),
        "reference_points": model.reference.points.astype("<f8"),
        "triangles": model.reference.triangles.astype("<i4"),
        "pixels": model.reference.pixels.astype("<i4"),
        "pixel_triangles": model.reference.tri_index.astype("<i4"),
        "appearance_mean": model.appearance_mean.astype("<f4"),
        "appearance_modes": model.appearance_modes.astype("<f4"),
        "appearance_variances": model.appearance_variances.astype("<f8"),
        "combined_modes": model.combined_modes.astype("<f8"),
        "combined_variances": model.combined_variances.astype("<f8"),
    }
    if model.training_poses is not None:
        arrays["training_poses"] = model.training_poses.astype("<f8")
        arrays["training_frames"] = model.training_frames.astype("<i4")
    if model.segments:
        from facecast.model.segments import segment_arrays, segment_meta
        arrays.update(segment_arrays(model.segments))
        meta["segment_list"] = segment_meta(model.segments)
    else:
        meta.pop("segment_list", None)
    return write_model_file(path, meta, arrays)


def _check(cond: bool, path, what: str) -> None:
    if not cond:
        raise ModelFileError(f"{path}: not a consistent facecast model: {what}")


# ---------------------------------------------------------------- checks both model forms share
# (this file's full model and codec/compact.py's codec model); ``check(cond, path, what)``
# raises ModelFileError naming the file and the form.


def check_shape_and_reference(a: dict, path, check) -> tuple[int, int, int]:
    """The shape model and reference arrays agree; (landmarks p, shape modes t_s, pixels N)."""
    p = a["mean_shape"].shape[0]
    check(a["mean_shape"].shape == (p, 2) and p >= 3, path, "mean_shape must be (p, 2)")
    ts = a["shape_modes"].shape[1]
    check(a["shape_modes"].shape[0] == 2 * p, path, "shape_modes rows != 2 * landmarks")
    check(a["shape_variances"].shape == (ts,), path, "shape_variances length != shape modes")
    check(a["reference_points"].shape == (p, 2), path, "reference_points must be (p, 2)")
    tri, pixels = a["triangles"], a["pixels"]
    check(tri.ndim == 2 and tri.shape[1] == 3 and len(tri) > 0, path, "triangles must be (T, 3)")
    check(bool(np.all((tri >= 0) & (tri < p))), path, "a triangle names a landmark that does not exist")
    n = len(pixels)
    check(pixels.shape == (n, 2) and n > 0 and bool(np.all(pixels >= 0)), path, "pixels must be (N, 2), >= 0")
    owner = a["pixel_triangles"]
    check(owner.shape == (n,) and bool(np.all((owner >= 0) & (owner < len(tri)))), path,
          "pixel_triangles must give each pixel a triangle")
    # The reference texture is ceil(max) + 2 wide and high (warp.make_reference_frame).
    check(bool(np.all(pixels.max(axis=0) < np.ceil(a["reference_points"].max(axis=0)) + 2)), path,
          "pixels lie outside the reference shape")
    return p, ts, n


def check_finite(a: dict, path, check) -> None:
    for name, arr in a.items():
        if arr.dtype.kind == "f":
            check(bool(np.all(np.isfinite(arr))), path, f"{name} holds NaN or infinity")


def check_training(a: dict, meta: dict, path, check) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(training poses float64, training frames int32) if the file has them, both checked."""
    poses, refs = a.get("training_poses"), a.get("training_frames")
    if poses is None and refs is None:
        return None, None
    check(poses is not None and refs is not None and poses.dtype.kind == "f"
          and refs.dtype.kind == "i" and poses.ndim == 2 and poses.shape[1:] == (4,)
          and refs.shape == (len(poses), 2), path,
          "training_poses (n, 4) and training_frames (n, 2) must come together")
    check(bool(np.all((refs[:, 0] >= 0) & (refs[:, 0] < len(meta.get("clips", []))))), path,
          "training_frames names a clip not in meta 'clips'")
    return poses.astype(np.float64), refs.astype(np.int32)


def reference_of(a: dict, path):
    """The reference frame of checked arrays (``check_shape_and_reference`` first)."""
    try:
        return make_reference_frame(a["reference_points"], a["triangles"], a["pixels"].astype(np.int32),
                                    a["pixel_triangles"].astype(np.int32))
    except ValueError as exc:
        raise ModelFileError(f"{path}: reference frame: {exc}") from None


def load_model(path: str | os.PathLike, max_bytes: int | None = None) -> Model:
    """Read any model file, a full model or a codec model (``facecast compact``), checking
    the hash, every array's dtype, the shapes that must agree and this reader's limits
    (``max_bytes`` for the file, default ``modelfile.MAX_MODEL_FILE_BYTES``). The file is read once."""
    meta, a, model_id = read_model_file(path, max_bytes=max_bytes)
    if meta.get("format") == CODEC_FORMAT:
        return codec_model_of(meta, a, model_id, path)
    check_arrays(a, ARRAYS, str(path))
    _check(meta.get("format") == FORMAT, path, f"meta 'format' is {meta.get('format')!r}")
    version = meta.get("content_version")
    _check(version == CONTENT_VERSION, path,
           f"content version {version!r}, this facecast reads {CONTENT_VERSION}")
    w_s = meta.get("shape_weight")
    _check(isinstance(w_s, float) and w_s > 0 and np.isfinite(w_s), path, "meta 'shape_weight'")
    p, ts, n = check_shape_and_reference(a, path, _check)
    ta = a["appearance_modes"].shape[1]
    _check(a["appearance_mean"].shape == (3 * n,), path, "appearance_mean length != 3 * pixels")
    _check(a["appearance_modes"].shape[0] == 3 * n, path, "appearance_modes rows != 3 * pixels")
    _check(a["appearance_variances"].shape == (ta,), path, "appearance_variances length != appearance modes")
    q = a["combined_modes"]
    _check(q.shape[0] == ts + ta and q.shape[1] >= 1, path, "combined_modes rows != shape + appearance modes")
    _check(a["combined_variances"].shape == (q.shape[1],), path, "combined_variances length != combined modes")
    check_limits(path, _check, p, a["reference_points"], n,
                 {"shape modes": ts, "appearance modes": ta, "combined modes": q.shape[1]})
    check_finite(a, path, _check)
    poses, refs = check_training(a, meta, path, _check)
    segments = _load_segments(meta, a, p, path)
    _check_points(meta, p, path)
    ref = reference_of(a, path)
    return Model(
        mean_shape=np.array(a["mean_shape"]),
        shape_modes=np.array(a["shape_modes"]),
        shape_variances=np.array(a["shape_variances"]),
        reference=ref,
        appearance_mean=a["appearance_mean"],
        appearance_modes=a["appearance_modes"],
        appearance_variances=np.array(a["appearance_variances"]),
        shape_weight=w_s,
        combined_modes=np.array(q),
        combined_variances=np.array(a["combined_variances"]),
        meta=meta,
        model_id=model_id,
        training_poses=poses,
        training_frames=refs,
        segments=segments,
    )


def _check_codec(cond: bool, path, what: str) -> None:
    if not cond:
        raise ModelFileError(f"{path}: not a consistent facecast codec model: {what}")


def codec_model_of(meta: dict, a: dict, model_id: str, path) -> Model:
    """A codec model's arrays as a ``Model`` (facecast.model.compact describes its form)."""
    _check = _check_codec
    check_arrays(a, CODEC_ARRAYS, str(path))
    _check(meta.get("content_version") == CODEC_CONTENT_VERSION, path, "unknown content version")
    w_s = meta.get("shape_weight")
    _check(isinstance(w_s, float) and w_s > 0 and np.isfinite(w_s), path, "meta 'shape_weight'")
    p, ts, n = check_shape_and_reference(a, path, _check)
    basis = a["appearance_basis"]
    t = basis.shape[1]
    _check(a["shape_combined"].shape == (ts, t), path, "shape_combined must be (t_s, t)")
    _check(basis.shape == (3 * n, t) and t >= 1 and a["appearance_mean"].shape == (3 * n,), path,
           "appearance_basis must be (3N, t) and appearance_mean (3N,)")
    _check(a["combined_variances"].shape == (t,), path, "combined_variances must be (t,)")
    check_limits(path, _check, p, a["reference_points"], n, {"shape modes": ts})
    _check(t <= MAX_CODEC_COMPONENTS, path, f"{t:,} combined modes exceed this reader's limit "
           f"(MAX_CODEC_COMPONENTS = {MAX_CODEC_COMPONENTS:,})")
    check_finite(a, path, _check)
    poses, frames = check_training(a, meta, path, _check)
    ref = reference_of(a, path)
    # Equation (2) unchanged: appearance "modes" P_a Q_a, combined modes [Q_s; I].
    combined = np.concatenate([a["shape_combined"], np.eye(t)], axis=0)
    # The background plate (optional; spec/model.md "Background plate"), checked before use.
    from facecast.model.plate import attach_plate, read_plate
    plate = read_plate(meta, a, n, str(path))
    model = Model(
        mean_shape=np.array(a["mean_shape"]), shape_modes=np.array(a["shape_modes"]),
        shape_variances=np.array(a["shape_variances"]), reference=ref,
        appearance_mean=np.array(a["appearance_mean"]),
        appearance_modes=basis.astype(np.float32),
        appearance_variances=np.array(a["combined_variances"]), shape_weight=w_s,
        combined_modes=combined, combined_variances=np.array(a["combined_variances"]),
        meta=meta, model_id=model_id,
        training_poses=poses, training_frames=frames)
    attach_plate(model, plate)
    return model


def _check_points(meta: dict, p: int, path) -> None:
    """meta "points" (optional): the corpus landmark indices of a region model's p points."""
    points = meta.get("points")
    if points is None:
        return
    ok = (isinstance(points, list) and len(points) == p
          and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 10_000 for i in points)
          and len(set(points)) == p)
    _check(ok, path, f"meta 'points' must list {p} distinct landmark indices, one per model point")


def _segment_entry(e: dict, path, where: str) -> dict:
    """The scalar fields of one 'segment_list' entry, typed; the error names the segment."""
    try:
        outline = tuple(int(v) for v in e["outline"])
        gap_pairs = tuple((int(x), int(y)) for x, y in e["gap_pairs"])
        wa, wb = (int(v) for v in e["width_pair"])
        threshold, feather = float(e["threshold"]), float(e["feather"])
        predict = e["predict"]
        if not isinstance(predict, bool):
            raise TypeError
        magnification, n_open = float(e["magnification"]), int(e["n_open"])
        # Optional (absent in files written before them): the rule's direction and
        # the segment's rate-control importance.
        closed = e.get("closed", False)
        if not isinstance(closed, bool):
            raise TypeError
        importance = float(e.get("importance", 1.0))
        owns = e.get("owns", False)
        if not isinstance(owns, bool):
            raise TypeError
    except (KeyError, TypeError, ValueError):
        raise ModelFileError(f"{path}: not a consistent facecast model: {where}: entry needs "
                             "outline, gap_pairs, width_pair, threshold, feather, predict (bool), "
                             "magnification and n_open; closed (bool), importance and owns (bool) are optional") from None
    return dict(outline=outline, gap_pairs=gap_pairs, width_pair=(wa, wb), threshold=threshold,
                feather=feather, predict=predict, magnification=magnification, n_open=n_open,
                closed=closed, importance=importance, owns=owns)


def _check_segment_arrays(a: dict, key: str, f: dict, p: int, path, where: str) -> None:
    """The arrays of one segment agree with each other, with its entry and with the model."""
    outline, gap_pairs, (wa, wb) = f["outline"], f["gap_pairs"], f["width_pair"]
    threshold, feather, magnification = f["threshold"], f["feather"], f["magnification"]
    importance = f["importance"]
    mesh, pts, tri = a[key + "mesh"], a[key + "points"], a[key + "triangles"]
    pixels, owner, alpha = a[key + "pixels"], a[key + "pixel_triangles"], a[key + "alpha"]
    mean, modes, var = a[key + "mean"], a[key + "modes"], a[key + "variances"]
    m = len(mesh)
    _check(mesh.shape == (m, p) and m >= 3 and pts.shape == (m, 2), path,
           f"{where}: mesh must be (m, {p}) and points (m, 2)")
    _check(bool(np.all(np.abs(mesh.sum(axis=1) - 1.0) < 1e-6)), path,
           f"{where}: mesh rows must each sum to 1")
    _check(all(0 <= v < m for v in outline) and len(outline) >= 3, path,
           f"{where}: outline names a mesh point that does not exist")
    _check(all(0 <= v < p for pair in gap_pairs + ((wa, wb),) for v in pair) and gap_pairs,
           path, f"{where}: gap_pairs / width_pair name a landmark that does not exist")
    _check(tri.ndim == 2 and tri.shape[1] == 3 and len(tri) > 0
           and bool(np.all((tri >= 0) & (tri < m))), path, f"{where}: triangles out of range")
    n = len(pixels)
    _check(pixels.shape == (n, 2) and n > 0 and bool(np.all(pixels >= 0)), path,
           f"{where}: pixels must be (N, 2), >= 0")
    _check(owner.shape == (n,) and bool(np.all((owner >= 0) & (owner < len(tri)))), path,
           f"{where}: pixel_triangles must give each pixel a triangle")
    _check(alpha.shape == (n,) and bool(np.all((alpha >= 0) & (alpha <= 1))), path,
           f"{where}: alpha must be (N,) in [0, 1]")
    _check(mean.shape == (3 * n,) and modes.ndim == 2 and modes.shape[0] == 3 * n
           and var.shape == (modes.shape[1],), path,
           f"{where}: mean (3N,), modes (3N, k) and variances (k,) disagree")
    _check(feather > 0 and magnification > 0 and np.isfinite(threshold), path,
           f"{where}: feather and magnification must be > 0, threshold finite")
    _check(0.01 <= importance <= 100.0, path, f"{where}: importance must be 0.01-100")
    _check(bool(np.all(pixels.max(axis=0) < np.ceil(pts.max(axis=0)) + 2)), path,
           f"{where}: pixels lie outside the segment's mesh")
    check_limits(path, _check, m, pts, n, {"modes": modes.shape[1]}, where)


def _load_segments(meta: dict, a: dict, p: int, path) -> tuple:
    """The segment models of a model file (spec/model.md, "Segments"), checked."""
    from facecast.model.segments import SEGMENT_ARRAYS, Segment

    entries = meta.get("segment_list")
    stray = sorted(n for n in a if n.startswith("segment"))
    if entries is None:
        _check(not stray, path, f"arrays {stray[:3]} without meta 'segment_list'")
        return ()
    _check(isinstance(entries, list) and len(entries) <= 99, path,
           "meta 'segment_list' must be a list of at most 99 segments")
    expected = {f"segment{i:02d}_{f}" for i in range(len(entries)) for f in SEGMENT_ARRAYS}
    _check(set(stray) == expected, path, "segment arrays do not match meta 'segment_list' "
           f"(extra {sorted(set(stray) - expected)[:3]}, missing {sorted(expected - set(stray))[:3]})")
    out = []
    for i, e in enumerate(entries):
        key = f"segment{i:02d}_"
        where = f"segment {i}"
        for field, (dtype, ndim) in SEGMENT_ARRAYS.items():
            arr = a[key + field]
            _check(arr.dtype == np.dtype(dtype) and arr.ndim == ndim, path,
                   f"{key + field} must be {dtype} with {ndim} dimensions")
        _check(isinstance(e, dict) and isinstance(e.get("name"), str) and e["name"], path,
               f"{where}: entry needs a 'name'")
        where = f"segment {e['name']!r}"
        fields = _segment_entry(e, path, where)
        _check_segment_arrays(a, key, fields, p, path, where)
        pts, tri = a[key + "points"], a[key + "triangles"]
        pixels, owner = a[key + "pixels"], a[key + "pixel_triangles"]
        try:
            ref = make_reference_frame(pts, tri, pixels, owner)
        except ValueError as exc:
            raise ModelFileError(f"{path}: {where}: reference frame: {exc}") from None
        out.append(Segment(name=e["name"], mesh=np.array(a[key + "mesh"]), reference=ref,
                           alpha=a[key + "alpha"], mean=a[key + "mean"], modes=a[key + "modes"],
                           variances=np.array(a[key + "variances"]), **fields))
    return tuple(out)


def model_info(model: Model) -> dict:
    """The summary ``facecast info`` prints. Of a codec model (``facecast compact``) too: its
    ``t_appearance`` is then the folded basis's width, t, and ``source_model_id`` names the
    full model it was made from."""
    meta = model.meta
    codec = meta.get("format") == CODEC_FORMAT
    return {
        "model_id": model.model_id,
        "format": "codec model" if codec else "model",
        "source_model_id": meta.get("source_model_id") if codec else None,
        "n_train": meta.get("n_train"),
        "n_landmarks": model.n_landmarks,
        "n_pixels": model.reference.n_pixels,
        "t_shape": model.t_shape,
        "t_appearance": model.t_appearance,
        "t_combined": model.t_combined,
        "variance": meta.get("variance"),
        "sub_variance": meta.get("sub_variance"),
        "combined_explained": meta.get("combined_explained"),
        "reference": meta.get("reference"),
        "segments": meta.get("segments", "whole"),
        "segment_modes": {s.name: s.n_modes for s in model.segments},
        "points": "all" if meta.get("points") is None else f"{len(meta['points'])} of the corpus's",
        "centred_clips": bool(meta.get("centred_clips", False)),
        "shape_weight": model.shape_weight,
        "clips": len(meta.get("clips", [])),
        "frames_skipped": meta.get("frames_skipped"),
        "reference_size": list(model.reference.size),
        "plate": meta.get("plate") if codec else None,      # {width, height, clip, frame}
    }
