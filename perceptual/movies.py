"""The movies of the equivalence test: held-out clips, the face cut out, and their rebuilds.

A *view* of a clip is the box round every landmark of the clip (plus a margin), with
everything outside the face hull of each frame painted grey, so the viewer (and the
objective observer) compares faces only: the paper's "face patch extracted directly
from the original video".

*Test movies* (``MovieSpec``) rebuild the clip:

* ``t<N>``: project every frame into the model, keep the first N combined weights
  and zero the rest, render. Because the combined PCA's modes are nested (the
  first N eigenvectors of a covariance do not depend on how many more are kept),
  this is exactly the model of N parameters built from the same data.
* ``kbps<R>``: the same model's parameters through the codec at R kbit/s
  (two-pass plan, ``codec.ratecontrol.plan_two_pass``), decoded, a dropped frame
  holding the last one decoded, and rendered.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from facecast.model.combined import Model, project
from facecast.corpus.reader import Clip, Corpus, iter_video, read_landmarks
from facecast.errors import FacecastError
from facecast.model.regions import hull_mask, region_masks
from facecast.perceptual.measures import Masks

GREY = 128
MARGIN = 10          # pixels round the landmarks of the whole clip
# The shown face stops 2 px inside the landmarks' hull: the jaw points sit on the
# face's edge, and GRID's blue backdrop shows through a full hull.
SHOW_INSET = 2
PAPER_TESTS = ("t1", "t2", "t3", "t6", "t14", "t67", "t217")


class PerceptualError(FacecastError, ValueError):
    """A perceptual test cannot be set up or run with the input given; the message names it."""


@dataclass(frozen=True)
class MovieSpec:
    """One test movie: ``t<N>`` (first N combined parameters) or ``kbps<R>`` (the codec)."""

    key: str
    kind: str          # "t" or "kbps"
    value: float

    @classmethod
    def parse(cls, text: str) -> "MovieSpec":
        m = re.fullmatch(r"\s*(t|kbps)\s*=?\s*([0-9]*\.?[0-9]+)\s*", text)
        if not m:
            raise PerceptualError(f"test {text!r}: expected t<N> (parameters kept) or kbps<R> "
                                  "(codec rate), e.g. t6 or kbps2")
        kind, value = m.group(1), float(m.group(2))
        if kind == "t":
            if value != int(value) or value < 1:
                raise PerceptualError(f"test {text!r}: t must be a whole number >= 1")
            return cls(f"t{int(value)}", "t", int(value))
        if not 0.05 <= value <= 1000:
            raise PerceptualError(f"test {text!r}: kbps must be in 0.05..1000")
        return cls(f"kbps{value:g}", "kbps", value)

    def label(self, model: Model) -> str:
        if self.kind == "t":
            return f"t={int(self.value)} ({100 * variance_share(model, int(self.value)):.0f}%)"
        return f"{self.value:g} kbit/s"

    def sort_key(self) -> tuple:
        return (self.kind != "t", self.value)


def parse_tests(texts, model: Model) -> list[MovieSpec]:
    """Parse and check a list of test names against ``model``; sorted, t first, no repeats."""
    specs = {}
    for text in texts:
        spec = MovieSpec.parse(text)
        if spec.kind == "t" and spec.value > model.t_combined:
            raise PerceptualError(f"test {spec.key}: the model keeps only {model.t_combined} "
                                  "combined parameters")
        specs[spec.key] = spec
    if not specs:
        raise PerceptualError("tests: none given")
    return sorted(specs.values(), key=MovieSpec.sort_key)


def variance_share(model: Model, t: int) -> float:
    """The share of the combined variance the first ``t`` parameters keep."""
    total = float(model.meta.get("combined_variance_total") or model.combined_variances.sum())
    return float(np.sum(model.combined_variances[:t]) / total)


@dataclass
class ClipView:
    """One clip cut to its face: frames, landmarks and masks in the crop's coordinates."""

    name: str
    fps: float
    box: tuple[int, int, int, int]     # x0, y0, x1, y1 in the frame
    frames: np.ndarray                 # (n, H, W, 3) uint8, the whole frames
    landmarks: np.ndarray              # (n, 68, 2) in the frame
    show: np.ndarray                   # (n, h, w) bool: the face hull less 2 px; outside is grey
    masks: Masks                       # measuring masks (face shrunk by 3 px, mouth weights)
    size: float                        # the face's size: sqrt of its mean hull area, pixels

    @property
    def n(self) -> int:
        return len(self.frames)

    def crop(self, frames: np.ndarray) -> np.ndarray:
        x0, y0, x1, y1 = self.box
        return np.ascontiguousarray(frames[:, y0:y1, x0:x1])

    def present(self, crops: np.ndarray) -> np.ndarray:
        """Paint everything outside each frame's face hull grey."""
        out = crops.copy()
        out[~self.show] = GREY
        return out

    @property
    def original(self) -> np.ndarray:
        return self.present(self.crop(self.frames))


def complete_clips(corpus: Corpus) -> list[Clip]:
    """The clips whose every frame has landmarks (a movie must not skip frames)."""
    return [c for c in corpus.clips if np.all(np.isfinite(read_landmarks(c)))]


def held_out_clips(model: Model, corpus: Corpus, count: int) -> list[Clip]:
    """``count`` complete clips the model was not trained on, spread evenly over the corpus."""
    trained = set(model.meta.get("clips", []))
    pool = complete_clips(Corpus(corpus.root, tuple(c for c in corpus.clips if c.name not in trained)))
    if not pool:
        raise PerceptualError(f"{corpus.root}: no held-out clip with landmarks on every frame")
    if count >= len(pool):
        return pool
    picks = np.linspace(0, len(pool) - 1, count).round().astype(int)
    return [pool[i] for i in sorted(set(picks))]


def load_view(clip: Clip, fps: float = 25.0, max_frames: int | None = None) -> ClipView:
    landmarks = read_landmarks(clip).astype(np.float64)
    frames = np.stack(list(iter_video(clip)))
    if len(frames) != len(landmarks):
        raise PerceptualError(f"{clip.video}: {len(frames)} frames, {clip.landmarks}: {len(landmarks)}")
    if max_frames:
        frames, landmarks = frames[:max_frames], landmarks[:max_frames]
    h, w = frames.shape[1:3]
    lo = np.floor(landmarks.reshape(-1, 2).min(axis=0)) - MARGIN
    hi = np.ceil(landmarks.reshape(-1, 2).max(axis=0)) + MARGIN
    x0, y0 = int(max(lo[0], 0)), int(max(lo[1], 0))
    x1, y1 = int(min(hi[0], w)), int(min(hi[1], h))
    x1 -= (x1 - x0) % 2                  # even sizes suit every video codec
    y1 -= (y1 - y0) % 2
    local = landmarks - [x0, y0]
    size = (y1 - y0, x1 - x0)
    show = np.stack([hull_mask(lm, size, -SHOW_INSET) for lm in local])
    regions = [region_masks(lm, size) for lm in local]
    masks = Masks.of(np.stack([r["face"] for r in regions]), np.stack([r["mouth"] for r in regions]))
    area = float(np.mean([hull_mask(lm, size).sum() for lm in local]))
    return ClipView(clip.name, fps, (x0, y0, x1, y1), frames, landmarks, show, masks, float(np.sqrt(area)))


def project_view(model: Model, view: ClipView) -> tuple[np.ndarray, np.ndarray]:
    """(pose (n, 4), c (n, t)) of every frame of the view's clip."""
    pairs = [project(model, f, lm) for f, lm in zip(view.frames, view.landmarks)]
    return np.array([p for p, _ in pairs]), np.array([c for _, c in pairs])


def codec_params(model: Model, pose: np.ndarray, c: np.ndarray, kbps: float,
                 fps: float = 25.0) -> tuple[np.ndarray, np.ndarray, float]:
    """(pose, c, kbit/s achieved) after the codec at ``kbps``; dropped frames hold the last."""
    from facecast.codec.bitstream import Decoder, split_stream, stream_bytes
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.params import Sequence

    n = len(pose)
    seq = Sequence(pose, c, np.arange(n), n)
    settings, schedule = plan_two_pass(model, kbps, seq, Fraction(fps).limit_denominator(1001))
    _, packets = encode_all(settings, seq.frames(), schedule)
    data = stream_bytes(settings.header, packets)
    header, packet_bytes = split_stream(data)
    decoder = Decoder(header, model)
    decoded = {f.pts: f for p in packet_bytes for f in decoder.decode(p)}
    out_pose, out_c = np.array(pose, dtype=np.float64), np.zeros_like(c, dtype=np.float64)
    last = None
    for i in range(n):
        f = decoded.get(i, last)
        last = f
        if f is None:                    # nothing decoded yet: the mean face at the true pose
            continue
        out_pose[i] = f.pose
        out_c[i, :len(f.c)] = f.c
    return out_pose, out_c, 8 * len(data) / (n / fps) / 1000


def make_test_movie(model: Model, view: ClipView, spec: MovieSpec, params=None) -> tuple[np.ndarray, dict]:
    """The presented test movie (n, h, w, 3) uint8 of ``spec`` for ``view``, and facts about it.

    ``params`` is the view's (pose, c), if already projected.
    """
    pose, c = params if params is not None else project_view(model, view)
    info: dict = {}
    if spec.kind == "t":
        c = c.copy()
        c[:, int(spec.value):] = 0.0
        info["variance_share"] = variance_share(model, int(spec.value))
    else:
        pose, c, achieved = codec_params(model, pose, c, spec.value, view.fps)
        info["kbps_achieved"] = achieved
    renderer = model.renderer
    frames = np.stack([renderer.render(p, ci, f) for p, ci, f in zip(pose, c, view.frames)])
    return view.present(view.crop(frames)), info


def degraded(view: ClipView, degradation: str, level: float) -> np.ndarray:
    """The presented reference degraded by ``degradation`` at ``level``.

    The whole crop is degraded (so a blur reads real surroundings, not grey) and
    then cut to the face, exactly as the test movies are.
    """
    from facecast.plugins.degradations import degrade

    return view.present(degrade(degradation, view.crop(view.frames), level, view.size, view.fps))
