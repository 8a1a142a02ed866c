"""The background plate: a still of the talker around the face, that receivers draw the face into.

Without a plate a receiver draws the rebuilt face alone on grey. A codec model
(``facecast compact MODEL -o OUT --plate CORPUS``) may carry one: the training frame
whose landmarks are nearest the model's mean shape placed at the mean training pose (the
face at rest, where the talker's face usually is), as a PNG, and the face's opacity at
every model pixel, feathered to 0 at the edge of the pixel set so the seam between the
rebuilt face and the plate does not show. spec/model.md, "Background plate", is the
format; this module is its reference writer, reader and compositor:

* ``choose_frame(model, corpus, where="image") -> (clip, frame)``: the training frame nearest
  the mean shape;
* ``make_plate(model, corpus) -> Plate``; ``plate_arrays(plate) -> (meta, arrays)``;
* ``read_plate(meta, arrays, n_pixels, where) -> Plate | None``: every check a reader makes;
* ``composite(model, plate, pose, c, background)``: out = plate (1 - alpha) + face alpha.

A loaded model's plate is found with ``plate_of(model)`` (``modelio.load_model`` attaches
it): ``Model`` is a frozen type of the combined model's arrays, and the plate is not part
of equation (2), so it is kept beside the model, not in it.
"""

from __future__ import annotations

import struct
import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from facecast.errors import CorpusError, ModelError, ModelFileError
from facecast.model.combined import Renderer

__all__ = ["FEATHER_PX", "FRAME_CHOICES", "MAX_PLATE_PNG_BYTES", "MAX_PLATE_SIDE", "AlphaRenderer",
           "Plate", "PlateFileError", "alpha_renderer", "attach_plate", "blend", "choose_frame",
           "composite", "encode_png", "face_alpha", "feather_alpha", "make_plate", "plate_arrays",
           "plate_of", "read_corpus_frame", "read_plate"]

# A reader's bounds (spec/model.md, "Background plate"): a 2048 x 2048 RGB plate is 12 MiB
# decoded, and its PNG is checked against both before it is decompressed.
MAX_PLATE_SIDE = 2048
MAX_PLATE_PNG_BYTES = 2 * 2**20
MAX_CLIP_NAME = 1024                 # characters of meta plate "clip"

# Feather width, in reference pixels: alpha rises from 0 on the pixel set's edge to 1 at
# this distance further in. Chosen by measurement (benchmarks/bench_plate.py, 3 held-out
# GRID clips at 2 kbit/s). A visible seam is an edge the original frame does not have: on
# the drawn face's edge where the original is smooth (its luma gradient 19.6 there), the
# output's is 67.9 with a hard edge, 52.5 at 1 px, 44.7 at 2, 40.8 at 3, 39.3 at 4 and
# 37.7 at 8, the rest being the plate's content rather than the seam. 3 px is the
# narrowest within 10 % of the widest, and costs 0.08 dB of whole-frame PSNR (20.80 dB
# hard, 20.72 at 3 px, 20.65 at 8): a wider feather lets the plate's own, differently
# posed brows and jaw show through. (Every measure against the original favours a hard
# edge, since the original has no seam to hide.)
FEATHER_PX = 3.0


class PlateFileError(ModelFileError, ModelError):
    """A model file's plate a reader refuses; the message names the file and the array or meta."""


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IHDR = struct.Struct(">I4sIIBBBBB")         # length, "IHDR", width, height, depth, colour, ...


@dataclass(frozen=True, eq=False)
class Plate:
    """A background plate: the image (h, w, 3) uint8 RGB, and the face's opacity (N,) uint8
    at each model pixel (255 opaque); ``clip`` and ``frame`` say which training frame it is."""

    image: np.ndarray
    alpha: np.ndarray
    clip: str
    frame: int

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the plate, as meta ``plate`` records it."""
        return int(self.image.shape[1]), int(self.image.shape[0])


# ---------------------------------------------------------------- choosing and making a plate


# Where choose_frame measures the distance to the mean shape (see its docstring).
FRAME_CHOICES = ("image", "model")


def choose_frame(model, corpus, where: str = "image") -> tuple[str, int]:
    """The training frame (clip name, frame index) whose shape is nearest the mean shape.

    Each training frame's landmarks are read from ``corpus`` (checked against the model's
    clip hashes) and compared with the mean shape by squared distance; the least wins (the
    first, in training order, on a tie). ``where``:

    ========= ==============================================================================
    "image"   (default) in the image: against the mean shape placed at the mean training
              pose, so the plate's own face sits where the talker's face usually is and
              expression and position both count. On 3 held-out GRID clips
              (benchmarks/bench_plate.py) the whole-frame PSNR is ~3 dB higher than with
              "model" (20.8 against 17.7 dB), because a decoded face that lands off the
              plate's own face leaves a second jaw and ear showing beside it.
    "model"   in the model frame: each frame's landmarks taken there by the inverse of its
              training pose, against ``mean_shape``: the most neutral expression, wherever
              the head was.
    ========= ==============================================================================
    """
    from facecast.corpus.reader import read_landmarks
    from facecast.model.pointsets import model_landmarks
    from facecast.model.procrustes import apply_pose, invert_pose
    from facecast.model.clips import check_training_corpus

    if where not in FRAME_CHOICES:
        raise ValueError(f"where: {where!r}, expected one of {', '.join(map(repr, FRAME_CHOICES))}")
    frames, poses = model.training_frames, model.training_poses
    if frames is None or poses is None or len(frames) == 0:
        raise ModelError("the model keeps no training frames (training_frames), so it cannot "
                         "say which frame is nearest its mean shape: use a model from facecast build")
    check_training_corpus(model, corpus)
    poses = np.asarray(poses, dtype=np.float64)
    target = apply_pose(poses.mean(axis=0), model.mean_shape)     # the mean shape, in the image
    clips = model.meta.get("clips") or []
    best, best_d = None, np.inf
    for ci in sorted({int(c) for c, _ in frames}):
        rows = np.flatnonzero(frames[:, 0] == ci)
        marks = read_landmarks(corpus.clip(clips[ci]))
        idx = frames[rows, 1]
        if idx.max() >= len(marks):
            raise CorpusError(f"{corpus.root}: clip {clips[ci]!r} has {len(marks)} landmark frames, "
                              f"the model trained on frame {int(idx.max())}")
        for row, lm in zip(rows, model_landmarks(model, marks[idx].astype(np.float64))):
            if where == "image":
                d = float(((lm - target) ** 2).sum())
            else:
                aligned = apply_pose(invert_pose(poses[row]), lm)
                d = float(((aligned - model.mean_shape) ** 2).sum())
            if d < best_d:                           # strict: the first of equals is kept
                best, best_d = row, d
    return clips[int(frames[best, 0])], int(frames[best, 1])


def feather_alpha(reference, width: float = FEATHER_PX) -> np.ndarray:
    """The face's opacity (N,) uint8 at each model pixel: 0 on the pixel set's edge, rising
    linearly with the distance d from outside it to 255 at d >= 1 + ``width`` (0: opaque)."""
    if not (np.isfinite(width) and 0 <= width <= 64):
        raise ModelError(f"feather width: {width!r}, expected 0..64 reference pixels")
    if width == 0:
        return np.full(reference.n_pixels, 255, np.uint8)
    h, w = reference.size
    xs, ys = reference.pixels[:, 0], reference.pixels[:, 1]
    mask = np.zeros((h + 2, w + 2), np.uint8)        # a margin: the image border is outside too
    mask[ys + 1, xs + 1] = 1
    d = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[ys + 1, xs + 1]
    alpha = np.clip((d - 1.0) / width, 0.0, 1.0)
    return np.round(255.0 * alpha).astype(np.uint8)


def read_corpus_frame(corpus, clip_name: str, frame: int) -> np.ndarray:
    """Frame ``frame`` of clip ``clip_name`` of ``corpus``, RGB uint8."""
    from facecast.corpus.reader import iter_video

    for i, image in enumerate(iter_video(corpus.clip(clip_name))):
        if i == frame:
            return np.ascontiguousarray(image)
    raise CorpusError(f"{corpus.root}: clip {clip_name!r} has no video frame {frame}")


def make_plate(model, corpus, feather: float = FEATHER_PX, where: str = "image") -> Plate:
    """The plate of ``model`` from the corpus it was built from (``choose_frame``)."""
    clip, frame = choose_frame(model, corpus, where)
    image = read_corpus_frame(corpus, clip, frame)
    h, w = image.shape[:2]
    if max(h, w) > MAX_PLATE_SIDE:
        raise ModelError(f"plate: the corpus frames are {w} x {h}, more than a reader accepts "
                         f"(MAX_PLATE_SIDE = {MAX_PLATE_SIDE})")
    return Plate(image, feather_alpha(model.reference, feather), clip, frame)


# ---------------------------------------------------------------- the arrays and meta


def encode_png(image: np.ndarray) -> np.ndarray:
    """``image`` (h, w, 3) uint8 RGB as PNG bytes (u1), 8-bit RGB, not interlaced."""
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]),
                            [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ModelError("plate: cv2 could not encode the PNG")
    return np.asarray(data, dtype=np.uint8).ravel()


def plate_arrays(plate: Plate) -> tuple[dict, dict]:
    """(meta ``plate`` entry, the arrays ``plate_png`` and ``plate_alpha``) of ``plate``;
    ModelError if the PNG is beyond a reader's bounds."""
    png = encode_png(plate.image)
    if png.nbytes > MAX_PLATE_PNG_BYTES:
        raise ModelError(f"plate: the PNG is {png.nbytes:,} bytes, more than a reader accepts "
                         f"(MAX_PLATE_PNG_BYTES = {MAX_PLATE_PNG_BYTES:,})")
    w, h = plate.size
    meta = {"width": w, "height": h, "clip": str(plate.clip), "frame": int(plate.frame)}
    return meta, {"plate_png": png, "plate_alpha": np.asarray(plate.alpha, dtype="<u1")}


def _png_size(data: bytes, where: str) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR, refusing any PNG but 8-bit RGB, not interlaced."""
    if len(data) < len(_PNG_SIGNATURE) + _IHDR.size or not data.startswith(_PNG_SIGNATURE):
        raise PlateFileError(f"{where}: array 'plate_png' is not a PNG (no PNG signature and IHDR)")
    length, kind, w, h, depth, colour, _, _, interlace = _IHDR.unpack_from(data, len(_PNG_SIGNATURE))
    if length != 13 or kind != b"IHDR":
        raise PlateFileError(f"{where}: array 'plate_png': the first chunk is not a 13-byte IHDR")
    if depth != 8 or colour != 2 or interlace != 0:
        raise PlateFileError(f"{where}: array 'plate_png' must be 8-bit RGB, not interlaced (bit "
                             f"depth {depth}, colour type {colour}, interlace {interlace})")
    if w < 1 or h < 1:
        raise PlateFileError(f"{where}: array 'plate_png' is {w} x {h} pixels: it has none")
    if w > MAX_PLATE_SIDE or h > MAX_PLATE_SIDE:
        raise PlateFileError(f"{where}: array 'plate_png' is {w} x {h} pixels, which exceeds this "
                             f"reader's limit (MAX_PLATE_SIDE = {MAX_PLATE_SIDE})")
    return w, h


def _plate_meta(meta: dict, where: str) -> tuple[int, int, str, int]:
    entry = meta.get("plate")
    ok = isinstance(entry, dict) and set(entry) == {"width", "height", "clip", "frame"}
    if ok:
        w, h, clip, frame = entry["width"], entry["height"], entry["clip"], entry["frame"]
        ints = all(isinstance(v, int) and not isinstance(v, bool) for v in (w, h, frame))
        ok = ints and isinstance(clip, str) and len(clip) <= MAX_CLIP_NAME and frame >= 0 \
            and 1 <= w <= MAX_PLATE_SIDE and 1 <= h <= MAX_PLATE_SIDE
    if not ok:
        raise PlateFileError(f"{where}: meta 'plate' must be {{'width', 'height' (1..{MAX_PLATE_SIDE}), "
                             f"'clip' (str), 'frame' (int >= 0)}}, not {entry!r:.200}")
    return w, h, clip, frame


def read_plate(meta: dict, arrays: dict, n_pixels: int, where: str) -> Plate | None:
    """The plate of a model file's meta and arrays, None if it has none. PlateFileError (a
    ModelFileError and a ModelError) naming ``where`` and the array or meta at fault for any
    plate a writer could not have written; the PNG's size is checked before it is decoded."""
    names = [n for n in ("plate_png", "plate_alpha") if n in arrays]
    if not names and "plate" not in meta:
        return None
    if len(names) < 2 or "plate" not in meta:
        missing = [n for n in ("plate_png", "plate_alpha") if n not in arrays] + \
            ([] if "plate" in meta else ["meta 'plate'"])
        raise PlateFileError(f"{where}: a plate needs arrays 'plate_png', 'plate_alpha' and meta "
                             f"'plate' together; missing {', '.join(missing)}")
    png, alpha = arrays["plate_png"], arrays["plate_alpha"]
    if png.dtype != np.uint8 or png.ndim != 1:
        raise PlateFileError(f"{where}: array 'plate_png' must be <u1 with 1 dimension")
    if png.nbytes > MAX_PLATE_PNG_BYTES:
        raise PlateFileError(f"{where}: array 'plate_png' is {png.nbytes:,} bytes, which exceeds this "
                             f"reader's limit (MAX_PLATE_PNG_BYTES = {MAX_PLATE_PNG_BYTES:,})")
    if alpha.dtype != np.uint8 or alpha.shape != (n_pixels,):
        raise PlateFileError(f"{where}: array 'plate_alpha' must be <u1 of shape ({n_pixels},), one "
                             f"value per model pixel, not {alpha.dtype.str} {alpha.shape}")
    w, h, clip, frame = _plate_meta(meta, where)
    data = png.tobytes()
    pw, ph = _png_size(data, where)           # checked before anything is decompressed
    if (pw, ph) != (w, h):
        raise PlateFileError(f"{where}: array 'plate_png' is {pw} x {ph}, meta 'plate' says {w} x {h}")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if bgr is None or bgr.dtype != np.uint8 or bgr.shape != (h, w, 3):
        raise PlateFileError(f"{where}: array 'plate_png' does not decode as a {w} x {h} RGB PNG")
    image = np.ascontiguousarray(bgr[..., ::-1])
    image.flags.writeable = False
    return Plate(image, np.array(alpha, dtype=np.uint8), clip, frame)


# ---------------------------------------------------------------- a loaded model's plate

_PLATES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def attach_plate(model, plate: Plate | None) -> None:
    """Keep ``plate`` as ``model``'s (``modelio.load_model`` calls it)."""
    if plate is None:
        _PLATES.pop(model, None)
        return
    if len(plate.alpha) != model.reference.n_pixels:
        raise ModelError(f"plate: alpha has {len(plate.alpha)} values, the model "
                         f"{model.reference.n_pixels} pixels")
    _PLATES[model] = plate


def plate_of(model) -> Plate | None:
    """The plate of a loaded model, None if it has none."""
    try:
        return _PLATES.get(model)
    except TypeError:                 # not a weak-referenceable model: it has no plate
        return None


# ---------------------------------------------------------------- compositing


def _alpha_texture_rows(model) -> np.ndarray:
    """Flat rows (3N,) of each model pixel's channels in the reference texture, in model order."""
    h, w = model.reference.size
    xs, ys = model.reference.pixels[:, 0].astype(np.int64), model.reference.pixels[:, 1].astype(np.int64)
    return (3 * (ys * w + xs)[:, None] + np.arange(3)).ravel()


class AlphaRenderer(Renderer):
    """The model's own renderer with the alpha texture in place of the colour one.

    ``combined.Renderer.render`` does the whole warp (landmarks, rasterised triangles,
    each pixel's affine map, its clamp to its triangle's box, bicubic ``remap``, the
    face mask); this subclass's ``texture`` is the alpha (three equal channels, the edge
    ring filled from the nearest model pixel as the colour's is), so alpha is sampled
    through exactly the same maps and interpolation as colour, by construction."""

    def __init__(self, model, alpha: np.ndarray):
        super().__init__(model)
        tex = np.zeros_like(self._tex)
        flat = tex.reshape(-1)
        flat[_alpha_texture_rows(model)] = np.repeat(np.asarray(alpha, np.uint8), 3)
        flat[self.ring_rows] = flat[self.ring_src_rows]
        tex.flags.writeable = False
        self.alpha_texture = tex

    def texture(self, c: np.ndarray) -> np.ndarray:
        return self.alpha_texture


_ALPHA_RENDERERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def alpha_renderer(model, plate: Plate):
    """The cached alpha renderer of ``model`` and ``plate``."""
    held = _ALPHA_RENDERERS.get(model)
    if held is not None and held[0] is plate:
        return held[1]
    r = AlphaRenderer(model, plate.alpha)
    _ALPHA_RENDERERS[model] = (plate, r)
    return r


def face_alpha(model, plate: Plate, pose: np.ndarray, c: np.ndarray,
               size: tuple[int, int]) -> np.ndarray:
    """The face's opacity (h, w) uint8 in a frame of ``size`` (h, w) at (pose, c); 0 off the face."""
    r = alpha_renderer(model, plate)
    return r.render(np.asarray(pose, np.float64), c, np.zeros(size + (3,), np.uint8))[..., 0]


def blend(background: np.ndarray, face: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """background (1 - a) + face a, a = alpha / 255, rounded to nearest: exactly the background
    where alpha is 0 and exactly the face where it is 255. Only the box around alpha > 0 is
    computed (the face is a small part of a frame)."""
    out = np.array(background, dtype=np.uint8, copy=True)
    rows, cols = np.flatnonzero(alpha.any(axis=1)), np.flatnonzero(alpha.any(axis=0))
    if len(rows) == 0:
        return out
    box = np.s_[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    a = alpha[box].astype(np.uint16)[..., None]
    mixed = background[box].astype(np.uint16) * (255 - a) + face[box].astype(np.uint16) * a + 127
    out[box] = mixed // 255          # at most 255 * 255 + 127 = 65,152: fits uint16
    return out


def composite(model, plate: Plate, pose: np.ndarray, c: np.ndarray,
              background: np.ndarray) -> np.ndarray:
    """The face of (pose, c) drawn into ``background`` (the plate's image, for a receiver)
    with the plate's alpha through the warp. ``c`` has the model's length."""
    background = np.asarray(background, dtype=np.uint8)
    face = model.renderer.render(np.asarray(pose, np.float64), c, background)
    alpha = face_alpha(model, plate, pose, c, background.shape[:2])
    return blend(background, face, alpha)
