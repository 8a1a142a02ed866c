"""The tracker's per-model matrices, computed once and kept beside the model file.

A ``FittingModel``'s levels (track/aam.py: the sub-grid placement matrix, the template,
the appearance basis, the update and prior matrices) depend only on the model, the gray
appearance it fits and the fitting options; building them takes two SVDs of the gray
modes (3,029 x 332 on a 20-clip GRID model): 0.3 s quiet on one BLAS thread, 8-20 s with
two threads on a machine whose cores are busy. So they are kept in ``MODEL.fit.npz``
beside the model, like its fitting appearance (``MODEL.aam.npz``):

    fitting, where = fitting_model_for(model, model_path, appearance)

The file holds a format version, the model id and a key (SHA-256 of the format, the
model id, the appearance's arrays and the options); it is read with
``allow_pickle=False`` through ``facecast.files.open_regular`` (a regular file of at most
``MAX_FITTING_FILE_BYTES``), every level's shapes, dtypes and values are checked, and
anything that does not match (another model, another appearance, other options, an old
format, a truncated or foreign file) is silently rebuilt and rewritten atomically. Where
the model's folder is read-only the levels are computed and used without being kept.

``blas_threads(1)`` limits the BLAS thread pools while the live path runs (threadpoolctl
when installed): on a loaded 2-core machine a two-thread OpenBLAS spends its time
waiting for a core for its second thread.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np
from facecast.model.combined import Model
from facecast.track.aam import (
    FitLevel,
    FittingModel,
    GrayAppearance,
    fitting_options,
    model_appearance,
)

from facecast.files import atomic_write, open_regular

__all__ = [
    "FORMAT_VERSION",
    "MAX_FITTING_FILE_BYTES",
    "blas_state",
    "blas_threads",
    "fitting_model_for",
    "fitting_path",
    "levels_key",
    "load_levels",
    "save_levels",
]

# Version 1: the arrays below, one set per level; bump on any change of FitLevel or of
# how a level is computed (track/aam.py ``_make_level``), so old files are rebuilt.
FORMAT_VERSION = 1
# A 20-clip GRID model's levels take 3 MB; a file far larger is not one of ours.
MAX_FITTING_FILE_BYTES = 64 * 1024 * 1024
_ARRAYS = ("bary", "template", "basis", "update", "pull", "warp_basis")


def fitting_path(model_path) -> Path:
    """Where the tracker's matrices for the model file ``model_path`` are kept: ``<model>.fit.npz``."""
    return Path(str(model_path) + ".fit.npz")


def levels_key(model_id: str, appearance: GrayAppearance, options: dict) -> str:
    """SHA-256 (hex) of everything the levels are a function of."""
    h = hashlib.sha256()
    h.update(f"facecast fitting levels v{FORMAT_VERSION}\0{model_id}\0".encode())
    h.update(repr(sorted(options.items())).encode())
    ref = appearance.reference
    for array in (ref.points, ref.triangles, ref.pixels, ref.tri_index, appearance.extension,
                  appearance.mean, appearance.modes, appearance.variances,
                  np.array(appearance.residual)):
        a = np.ascontiguousarray(array)
        h.update(f"\0{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


def save_levels(path, fitting: FittingModel, model_id: str, key: str) -> None:
    """Write ``fitting``'s levels to ``path`` through an exclusive temporary file."""
    arrays = {"format": np.array(FORMAT_VERSION), "model_id": np.array(model_id),
              "key": np.array(key), "n_levels": np.array(len(fitting.levels))}
    for i, level in enumerate(fitting.levels):
        arrays[f"{i}_stride"] = np.array(level.stride)
        arrays[f"{i}_sigma"] = np.array(level.sigma)
        arrays[f"{i}_n_shape"] = np.array(level.n_shape)
        for name in _ARRAYS:
            arrays[f"{i}_{name}"] = getattr(level, name)
    with atomic_write(path) as f:
        np.savez(f, **arrays)


def _level_pixels(appearance: GrayAppearance, stride: int) -> int:
    px = appearance.reference.pixels
    return int(np.count_nonzero((px[:, 0] % stride == 0) & (px[:, 1] % stride == 0)))


def _check_level(z, i: int, appearance: GrayAppearance, options: dict) -> FitLevel | None:
    """Level ``i`` from the open file ``z`` if every array has the shape and dtype these
    options give, and finite values; None otherwise."""
    stride, ns = options["strides"][i], options["n_shape"][i]
    if int(z[f"{i}_stride"]) != stride or int(z[f"{i}_n_shape"]) != ns:
        return None
    sigma = float(z[f"{i}_sigma"])
    if sigma != options["blur"] * stride:
        return None
    n, p, n_params = _level_pixels(appearance, stride), appearance.extension.shape[1], 4 + ns
    arrays = {name: z[f"{i}_{name}"] for name in _ARRAYS}
    basis = arrays["basis"]
    expected = {"bary": ((n, p), np.float32), "template": ((n,), np.float32),
                "basis": ((n, basis.shape[-1] if basis.ndim == 2 else -1), np.float32),
                "update": ((n_params, n), np.float32), "pull": ((n_params, ns), np.float64),
                "warp_basis": ((2 * p, n_params), np.float64)}
    for name, (shape, dtype) in expected.items():
        a = arrays[name]
        if a.shape != shape or a.dtype != dtype or not np.all(np.isfinite(a)):
            return None
    if not 1 <= basis.shape[1] <= n:
        return None
    return FitLevel(stride, sigma, n_shape=ns, **arrays)


def load_levels(path, model_id: str, key: str, appearance: GrayAppearance,
                options: dict) -> tuple[FitLevel, ...] | None:
    """The levels kept at ``path`` if they are this model's for this appearance and these
    options, checked array by array; None if absent, foreign, stale or damaged."""
    try:
        f, _size = open_regular(path, MAX_FITTING_FILE_BYTES)
        with f, np.load(f, allow_pickle=False) as z:
            if int(z["format"]) != FORMAT_VERSION or str(z["model_id"]) != model_id \
                    or str(z["key"]) != key or int(z["n_levels"]) != len(options["strides"]):
                return None
            levels = tuple(_check_level(z, i, appearance, options)
                           for i in range(len(options["strides"])))
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile):
        # Absent, unreadable, not an npz (or a truncated one), a member missing or of the
        # wrong kind (np.load raises ValueError for an object array without pickle): rebuild.
        return None
    return None if any(level is None for level in levels) else levels


def fitting_model_for(model: Model, model_path=None, appearance: GrayAppearance | None = None,
                      **options) -> tuple[FittingModel, str]:
    """``FittingModel(model, appearance=appearance, **options)``, its levels read from beside
    ``model_path`` when they are there and match, else computed and kept there.

    Returns the fitting model and where its levels came from, in words. A model with no
    file (or no id) has nothing to tie the file to: its levels are computed.
    """
    if appearance is None:
        appearance = model_appearance(model)
    if model_path is None or not model.model_id:
        return FittingModel(model, appearance=appearance, **options), "computed (no model file)"
    path = fitting_path(model_path)
    normalised = fitting_options(model, **options)
    key = levels_key(model.model_id, appearance, normalised)
    levels = load_levels(path, model.model_id, key, appearance, normalised)
    if levels is not None:
        return FittingModel(model, appearance=appearance, **options, levels=levels), f"read from {path}"
    fitting = FittingModel(model, appearance=appearance, **options)
    try:
        save_levels(path, fitting, model.model_id, key)
    except OSError as exc:
        # A read-only folder (or a full disk): track all the same, computing them each start.
        return fitting, f"computed ({path} not written: {exc.strerror or exc})"
    return fitting, f"computed, kept in {path}"


@contextmanager
def blas_threads(limit: int | None):
    """Within the block, at most ``limit`` threads in each BLAS pool (numpy's OpenBLAS and
    OpenCV's); ``None``: as they are. Needs threadpoolctl; without it the block runs as is
    (set ``OPENBLAS_NUM_THREADS=1`` before starting instead)."""
    if limit is None:
        yield
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        context = nullcontext()
    else:
        context = threadpool_limits(limits=limit, user_api="blas")
    with context:
        yield


def blas_state() -> str:
    """The BLAS pools' threads as they are now, in words (for the serve command's start line)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        setting = os.environ.get("OPENBLAS_NUM_THREADS")
        return ("threadpoolctl not installed: OPENBLAS_NUM_THREADS="
                + (setting if setting is not None else "unset (one thread per core)"))
    pools = [f"{p.get('internal_api', '?')} {p.get('num_threads')}" for p in threadpool_info()
             if p.get("user_api") == "blas"]
    return "threads: " + (", ".join(pools) or "no BLAS pool found")
