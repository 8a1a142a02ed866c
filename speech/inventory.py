"""The triphone inventory: every phone of a corpus in context, with its frames' parameters.

Stored as an ``.npz`` of plain arrays (no pickle; spec/inventory.md). Units are
the phones of the aligned clips in time order, so unit ``i + 1`` follows unit
``i`` in the recording whenever both have the same clip; the frames of a unit
are the clip frames k with ``start <= k / fps < end``, and its triphone is
the unit with its neighbours in the clip.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecast.model.combined import Model
from facecast.corpus.reader import Corpus, iter_video
from facecast.errors import FacecastError
from facecast.speech.lexicon import SILENCE
from facecast.speech.textgrid import read_phones, read_tiers
from facecast.speech.tracks import corpus_tracks

FORMAT = "facecast-inventory"
VERSION = 1
EDGE = "#"          # the context beyond a clip's first or last phone


class InventoryError(FacecastError, ValueError):
    """An inventory file cannot be used. The message names the file and the field."""


@dataclass(frozen=True, eq=False)
class Inventory:
    model_id: str
    fps: float
    clips: np.ndarray           # (C,) str
    clip_start: np.ndarray      # (C + 1,) int64: frames of clip j are rows clip_start[j]:clip_start[j+1]
    pose: np.ndarray            # (F, 4)
    c: np.ndarray               # (F, t)
    valid: np.ndarray           # (F,) bool
    segment_weights: np.ndarray  # (F, s), s = 0 until the model has segments
    phone: np.ndarray           # (U,) str
    left: np.ndarray            # (U,) str
    right: np.ndarray           # (U,) str
    clip: np.ndarray            # (U,) int64
    start: np.ndarray           # (U,) float64 seconds in its clip
    end: np.ndarray             # (U,) float64
    word: np.ndarray            # (U,) str
    background: np.ndarray      # (h, w, 3) uint8: a frame to composite the face into
    background_pose: np.ndarray  # (4,) the pose of the face in that frame
    meta: dict = field(default_factory=dict)

    @property
    def n_units(self) -> int:
        return len(self.phone)

    @property
    def duration(self) -> np.ndarray:
        return self.end - self.start

    def clip_frames(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(c, pose) of clip j, every frame."""
        a, b = self.clip_start[j], self.clip_start[j + 1]
        return self.c[a:b], self.pose[a:b]

    def is_successor(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether unit b directly follows unit a in the same recording (broadcasts)."""
        a, b = np.asarray(a), np.asarray(b)
        return (b == a + 1) & (self.clip[np.minimum(b, self.n_units - 1)] == self.clip[a])


def build_inventory(model: Model, corpus: Corpus, align_dir: str | Path,
                    cache: str | Path | None = "out/speech/cache", progress: bool = True) -> Inventory:
    """Units from the TextGrids in ``align_dir``, parameters from the corpus landmarks."""
    from facecast.model.segments import owns_pixels

    if owns_pixels(model):
        # Units hold pose and c only: the owned pixels would be drawn at their mean.
        raise InventoryError("inventory: the model's segments own pixels (the built-in mam's "
                             "mouth), which synthesis from c alone would leave at the mean; "
                             "build the inventory from a whole-face model (--segments whole)")
    align_dir = Path(align_dir)
    tracks = corpus_tracks(model, corpus, cache, progress)
    fps = 25.0
    names, starts, poses, cs, valids = [], [0], [], [], []
    ph, le, ri, cl, st, en, wd = [], [], [], [], [], [], []
    for j, clip in enumerate(corpus.clips):
        grid = align_dir / f"{clip.name}.TextGrid"
        if not grid.is_file():
            raise InventoryError(f"{grid}: no phone alignment for clip {clip.name} "
                                 f"(run facecast align first)")
        phones = read_phones(grid)
        words = read_tiers(grid).get("words", [])
        t = tracks[clip.name]
        names.append(clip.name)
        poses.append(t.pose)
        cs.append(t.c)
        valids.append(t.valid)
        starts.append(starts[-1] + len(t.c))
        labels = [p.label for p in phones]
        for k, p in enumerate(phones):
            ph.append(p.label)
            le.append(labels[k - 1] if k > 0 else EDGE)
            ri.append(labels[k + 1] if k + 1 < len(labels) else EDGE)
            cl.append(j)
            st.append(p.start)
            en.append(p.end)
            mid = 0.5 * (p.start + p.end)
            wd.append(next((w.label for w in words if w.start <= mid < w.end), ""))
    # The background: the first valid frame of the first clip (its own face is covered
    # by the rendered one, which is drawn at that frame's pose).
    first = corpus.clips[0]
    k0 = int(np.argmax(valids[0]))
    background = next(f for i, f in enumerate(iter_video(first)) if i == k0)
    return Inventory(model.model_id, fps, np.array(names), np.array(starts, np.int64),
                     np.concatenate(poses), np.concatenate(cs), np.concatenate(valids),
                     np.zeros((starts[-1], 0)), np.array(ph), np.array(le), np.array(ri),
                     np.array(cl, np.int64), np.array(st, np.float64), np.array(en, np.float64),
                     np.array(wd), np.ascontiguousarray(background, np.uint8), poses[0][k0].copy(),
                     {"corpus": str(Path(corpus.root).resolve()), "align": str(align_dir.resolve()),
                      "parameters": "corpus landmarks projected into the model"})


_STR_FIELDS = ("clips", "phone", "left", "right", "word")
_FIELDS = ("format", "version", "model_id", "fps", "meta", "clips", "clip_start", "pose", "c",
           "valid", "segment_weights", "phone", "left", "right", "clip", "start", "end", "word",
           "background", "background_pose")


def save_inventory(inv: Inventory, path: str | Path) -> None:
    path = Path(path)
    arrays = dict(format=np.array(FORMAT), version=np.array(VERSION, np.int64),
                  model_id=np.array(inv.model_id), fps=np.array(inv.fps, np.float64),
                  meta=np.array(json.dumps(inv.meta)))
    for name in _FIELDS[5:]:
        value = getattr(inv, name)
        arrays[name] = np.asarray(value, dtype=str) if name in _STR_FIELDS else np.asarray(value)
    from facecast.files import atomic_write
    with atomic_write(path) as f:       # an exclusive temporary file beside it, then renamed
        np.savez_compressed(f, **arrays)


def _need(path, cond: bool, what: str) -> None:
    if not cond:
        raise InventoryError(f"{path}: {what}")


def load_inventory(path: str | Path) -> Inventory:
    """Read and check every field of an inventory file; InventoryError names the field at fault."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise InventoryError(f"{path}: not a readable inventory (.npz): {exc}") from None
    for name in _FIELDS:
        _need(path, name in a, f"no field {name!r} (spec/inventory.md)")
    _need(path, a["format"].shape == () and str(a["format"]) == FORMAT,
          f"format: expected {FORMAT!r}, got {a['format']!r}")
    _need(path, a["version"].dtype.kind in "iu" and int(a["version"]) == VERSION,
          f"version: expected {VERSION}, got {a['version']!r}")
    try:
        meta = json.loads(str(a["meta"]))
        assert isinstance(meta, dict)
    except (ValueError, AssertionError):
        raise InventoryError(f"{path}: meta: not a JSON object") from None
    fps = float(a["fps"]) if a["fps"].shape == () and a["fps"].dtype.kind == "f" else -1.0
    _need(path, 0 < fps <= 1000, f"fps: expected a number in (0, 1000], got {a['fps']!r}")
    for name in _STR_FIELDS + ("model_id",):
        _need(path, a[name].dtype.kind == "U", f"{name}: expected strings, got dtype {a[name].dtype}")
    C = len(a["clips"])
    _need(path, a["clips"].ndim == 1 and C >= 1, "clips: expected a non-empty list of names")
    cs = a["clip_start"]
    _need(path, cs.shape == (C + 1,) and cs.dtype.kind in "iu" and cs[0] == 0 and np.all(np.diff(cs) > 0),
          f"clip_start: expected ({C + 1},) increasing integers from 0")
    F = int(cs[-1])
    for name, width in (("pose", 4), ("c", None), ("segment_weights", None)):
        v = a[name]
        _need(path, v.ndim == 2 and v.shape[0] == F and v.dtype.kind == "f"
              and (width is None or v.shape[1] == width),
              f"{name}: expected ({F}, {width or 'n'}) float, got {v.shape} {v.dtype}")
        _need(path, bool(np.all(np.isfinite(v))), f"{name}: holds NaN or infinity")
    _need(path, a["c"].shape[1] >= 1, "c: no parameters")
    _need(path, a["valid"].shape == (F,) and a["valid"].dtype == bool, f"valid: expected ({F},) bool")
    U = len(a["phone"])
    _need(path, U >= 1, "phone: no units")
    for name in ("phone", "left", "right", "clip", "start", "end", "word"):
        _need(path, a[name].shape == (U,), f"{name}: expected ({U},), got {a[name].shape}")
    _need(path, a["clip"].dtype.kind in "iu" and a["clip"].min() >= 0 and a["clip"].max() < C
          and np.all(np.diff(a["clip"]) >= 0), f"clip: expected non-decreasing indices into clips (< {C})")
    for name in ("start", "end"):
        _need(path, a[name].dtype.kind == "f" and bool(np.all(np.isfinite(a[name]))),
              f"{name}: expected finite float seconds")
    _need(path, bool(np.all(a["end"] > a["start"])) and a["start"].min() >= 0,
          "start, end: every unit needs 0 <= start < end")
    bg = a["background"]
    _need(path, bg.ndim == 3 and bg.shape[2] == 3 and bg.dtype == np.uint8,
          f"background: expected (h, w, 3) uint8, got {bg.shape} {bg.dtype}")
    _need(path, a["background_pose"].shape == (4,) and a["background_pose"].dtype.kind == "f",
          "background_pose: expected (4,) float")
    return Inventory(str(a["model_id"]), fps, a["clips"], cs.astype(np.int64), a["pose"].astype(np.float64),
                     a["c"].astype(np.float64), a["valid"], a["segment_weights"].astype(np.float64),
                     a["phone"], a["left"], a["right"], a["clip"].astype(np.int64),
                     a["start"].astype(np.float64), a["end"].astype(np.float64), a["word"], bg,
                     a["background_pose"].astype(np.float64), meta)


def check_model(inv: Inventory, model: Model, path: str | Path = "inventory") -> None:
    """The inventory's parameters must come from this model."""
    if inv.model_id != model.model_id or inv.c.shape[1] != model.t_combined:
        raise InventoryError(f"{path}: built for model {inv.model_id} (t = {inv.c.shape[1]}), "
                             f"not for model {model.model_id} (t = {model.t_combined})")


def resting_face(c: np.ndarray, first_phone: str, first_end: float, fps: float,
                 margin_frames: int = 3) -> np.ndarray:
    """The mean c over a clip's leading silence (less ``margin_frames`` at its end, since
    the lips start moving before the sound); the whole clip's mean when it does not
    start with at least two frames of silence."""
    k = int(np.floor(first_end * fps)) - margin_frames
    if first_phone == SILENCE and k >= 2:
        return c[:min(k, len(c))].mean(axis=0)
    return c.mean(axis=0)


def clip_rest(inv: Inventory) -> np.ndarray:
    """(C, t): each clip's resting face (``resting_face``).

    Units are concatenated as offsets from their own clip's rest, so that what
    differs between recordings and not with speech (lighting, the head's drift,
    which dominate the first components of c on GRID) does not jump at every join.
    """
    rest = np.zeros((len(inv.clips), inv.c.shape[1]))
    for j in range(len(inv.clips)):
        c, _pose = inv.clip_frames(j)
        first = int(np.searchsorted(inv.clip, j))
        rest[j] = resting_face(c, str(inv.phone[first]), float(inv.end[first]), inv.fps)
    return rest


def subset(inv: Inventory, clip_indices) -> Inventory:
    """The inventory of only some of its clips (in the order given), e.g. for validation."""
    keep = [int(j) for j in clip_indices]
    frames = np.concatenate([np.arange(inv.clip_start[j], inv.clip_start[j + 1]) for j in keep])
    units = np.concatenate([np.nonzero(inv.clip == j)[0] for j in keep])
    new_clip = np.concatenate([np.full(int((inv.clip == j).sum()), n) for n, j in enumerate(keep)])
    starts = np.concatenate([[0], np.cumsum([inv.clip_start[j + 1] - inv.clip_start[j] for j in keep])])
    return Inventory(inv.model_id, inv.fps, inv.clips[keep], starts.astype(np.int64), inv.pose[frames],
                     inv.c[frames], inv.valid[frames], inv.segment_weights[frames], inv.phone[units],
                     inv.left[units], inv.right[units], new_clip.astype(np.int64), inv.start[units],
                     inv.end[units], inv.word[units], inv.background, inv.background_pose, dict(inv.meta))
