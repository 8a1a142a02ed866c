"""The codec model: a compact variant of a model file for senders and receivers (under 4 MB).

A full model file keeps the appearance PCA's modes P_a (3N x t_a, float32: 42 MB
on GRID) because building and analysis need them. Encoding and decoding need
only equation (2) folded: the appearance basis ``P_a Q_a`` (3N x t, t the kept
combined components) and the shape basis. Stored in float16 (11 significant
bits; each entry is about 1/sqrt(3N), so the rendered error is hundredths of a
grey level) that is 3 MB for GRID's 9,682 pixels and 52 components. Projection
needs no more, because ``c = Q_s^T W_s b_s + (P_a Q_a)^T (g - a_mean)``.

The container is spec/model.md's, with meta ``format = "facecast-codec-model"``.
Its arrays (beyond the model's reference and shape arrays, and combined_variances):

| array | dtype | shape | meaning |
|---|---|---|---|
| `appearance_basis` | `<f2` | (3N, t) | P_a Q_a, equation (2)'s folded appearance basis |
| `appearance_mean` | `<f4` | (3N,) | a_mean |
| `shape_combined` | `<f8` | (t_s, t) | Q_s |
| `training_poses` | `<f4` | (n, 4) | optional, as in the model file (rate control's pose statistics) |
| `plate_png`, `plate_alpha` | `<u1` | (nbytes,), (N,) | optional: the background plate (spec/model.md "Background plate") |

Meta ``source_model_id`` names the full model it came from. It is a model of its
own: its id is its own content hash, and streams made with it name it.

``facecast.model.modelio.load_model`` returns a ``Model`` in which the appearance "modes" are the
folded basis and the combined modes are ``[Q_s; I]``: the same equation (2), so
``project``, ``instance`` and ``render`` work unchanged. (``Model`` documents its
combined modes as orthonormal; no operation relies on it, but a cleaner change,
which this issue may not make, would give ``Model`` an optional folded form and
let ``codec/modelio.load_model`` read both formats, dispatching on meta
``format``: see benchmarks/codec_notes.md.)

    facecast compact MODEL -o CODEC_MODEL [--components N] [--plate CORPUS]

With ``--plate CORPUS`` (the corpus the model was built from; its clips are checked
against the model's ``clip_hashes``) the codec model also carries a background plate
(model/plate.py; arrays ``plate_png``, ``plate_alpha`` and meta ``plate``), about 0.1 MB
for GRID (a 90 KB PNG of a 360 x 288 frame; 3.37 MB in all): receivers then draw the face
into a still of the talker instead of onto grey.
A plate is never inherited from the model compacted; its id changes with the plate.

For ``facecast serve`` (net/models.py ``served_model``), the least surprising rule, since
a plate puts a picture of the talker's room into a file broadcast to every receiver:
a plate is served only when one was asked for. A codec model kept beside the model as
``MODEL.codec.fcm`` is served as it is, plate or not, while it names this model, so
``facecast compact MODEL -o MODEL.codec.fcm --plate CORPUS`` once makes every later serve
send the plate. When serve must make the codec model itself, ``served_plate_corpus(model,
source)`` says whether the source it streams is a corpus holding the model's training clips
(its plate's clip among them), the one case where the plate could be made there and then;
serve (net/models.py, cli/net.py) does not ask it yet: until it does, a codec model serve
makes has no plate.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from facecast.model.combined import Model
from facecast.model.modelfile import MAX_MODEL_BYTES, write_model_file
from facecast.model.modelio import CODEC_CONTENT_VERSION, CODEC_FORMAT
from facecast.errors import ModelError

CODEC_SUFFIX = ".codec.fcm"            # MODEL.codec.fcm: the codec model kept beside MODEL


def codec_model_path(model_path) -> Path:
    """Where the codec model of ``model_path`` is kept: beside it, as ``MODEL.codec.fcm``
    (``serve MODEL`` looks there; ``enrol --compact`` writes there)."""
    return Path(f"{os.fspath(model_path)}{CODEC_SUFFIX}")

def compact_arrays(model: Model, components: int | None = None, plate=None) -> tuple[dict, dict]:
    """(meta, arrays) of the codec model of ``model``, keeping its first ``components`` c,
    with the background ``plate`` (model/plate.py ``Plate``) if one is given."""
    from facecast.model.segments import owns_pixels

    if owns_pixels(model):
        # A codec model keeps the whole-face part only, which holds an owned mouth at its mean.
        raise ModelError("the codec model holds no segment sub-models, and this model's segments "
                         "own pixels (the mam's mouth): compact a whole-face model, or build the "
                         "mam with --segment-param closed_mouth=0")
    t = model.t_combined if components is None else components
    if not 1 <= t <= model.t_combined:
        raise ModelError(f"components: {t}, the model has 1..{model.t_combined}")
    if model.reference.n_pixels >= 65536 or len(model.reference.triangles) >= 65536:
        raise ModelError("the codec model stores pixels and their triangles as uint16: "
                         f"{model.reference.n_pixels} pixels is too many")
    ts = model.t_shape
    q = model.combined_modes[:, :t]
    basis = model.appearance_modes.astype(np.float64) @ q[ts:]
    if np.abs(basis).max() >= 65504:
        raise ModelError("appearance basis out of float16 range")
    meta = dict(model.meta)
    meta.update(format=CODEC_FORMAT, content_version=CODEC_CONTENT_VERSION, shape_weight=float(model.shape_weight),
                source_model_id=model.model_id, components=t)
    arrays = {
        "mean_shape": model.mean_shape.astype("<f8"),
        "shape_modes": model.shape_modes.astype("<f8"),
        "shape_variances": model.shape_variances.astype("<f8"),
        "shape_combined": np.ascontiguousarray(q[:ts]).astype("<f8"),
        "reference_points": model.reference.points.astype("<f8"),
        "triangles": model.reference.triangles.astype("<i4"),
        "pixels": model.reference.pixels.astype("<u2"),
        "pixel_triangles": model.reference.tri_index.astype("<u2"),
        "appearance_mean": model.appearance_mean.astype("<f4"),
        "appearance_basis": basis.astype("<f2"),
        "combined_variances": model.combined_variances[:t].astype("<f8"),
    }
    if model.training_poses is not None:
        arrays["training_poses"] = model.training_poses.astype("<f4")
        arrays["training_frames"] = model.training_frames.astype("<i4")
    # The background plate (model/plate.py), only when one is given: never inherited.
    meta.pop("plate", None)
    if plate is not None:
        from facecast.model.plate import plate_arrays
        meta["plate"], more = plate_arrays(plate)
        arrays.update(more)
    return meta, arrays


def save_compact(model: Model, path: str | os.PathLike, components: int | None = None,
                 plate_corpus=None) -> str:
    """Write the codec model of ``model``; returns its id. A codec model is for receivers, so
    one larger than a reader accepts (``MAX_MODEL_BYTES``, spec/model.md "Limits") is refused
    before it is written. With ``plate_corpus`` (the corpus ``model`` was built from, checked
    by its clip hashes) it carries a background plate (model/plate.py)."""
    plate = None
    if plate_corpus is not None:
        from facecast.model.plate import make_plate
        plate = make_plate(model, plate_corpus)
    meta, arrays = compact_arrays(model, components, plate)
    payload = sum(-(-a.nbytes // 64) * 64 for a in arrays.values())
    if payload > MAX_MODEL_BYTES:
        raise ModelError(f"the codec model would be over {payload:,} bytes, more than a receiver "
                         f"accepts (MAX_MODEL_BYTES = {MAX_MODEL_BYTES:,}): use fewer --components")
    return write_model_file(path, meta, arrays)


def served_plate_corpus(model: Model, source):
    """The corpus to make ``model``'s plate from when serve streams ``source``: the source
    itself if it is a corpus folder holding every training clip of ``model`` with the content
    its ``clip_hashes`` record; else None (a parameter file, a camera, another corpus)."""
    from facecast.corpus.reader import open_corpus
    from facecast.errors import CorpusError
    from facecast.model.clips import check_training_corpus

    if source is None or not Path(source).is_dir() or model.training_frames is None \
            or not model.meta.get("clip_hashes"):
        return None
    try:
        corpus = open_corpus(source)
        check_training_corpus(model, corpus)
    except (CorpusError, ModelError, OSError):
        return None
    return corpus
