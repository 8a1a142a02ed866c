"""The labelling page's state, kept in the labels folder so that work survives a reload of
the page and a restart of the server.

``LABELS/session.json`` holds what the labels themselves do not: the videos, the frames
chosen and their order (``label_frames``), each frame's state (``todo``, ``draft``:
points moved but not done, ``done``, ``skip``) with its points, and the frame on show.
It is rewritten whole, atomically, after every change. The labels proper are
``LABELS/labelled.txt`` and ``LABELS/pts/`` (``enrol.labels``), written before the
session file, so that they are never older than it; on loading, they decide which
frames are done (a frame listed there is done, with its .pts points; a frame the
session calls done that is not listed there goes back to draft). A frame listed in
``labelled.txt`` but not among the chosen ones (labels made elsewhere) is added, done.

``LABELS/frames/<clip>/<frame>.jpg`` are the chosen frames as the page shows them, made
once when the session begins.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.corpus.reader import iter_video
from facecast.enrol.label_frames import (DESCRIPTOR_DIMS, Candidate, Video, choose_candidates,
                                         encode_jpeg, find_face, frame_jpeg_path)
from facecast.enrol.labels import LIST_NAME, N_POINTS, read_labels, write_labels
from facecast.errors import CorpusError
from facecast.files import read_regular, write_bytes, write_text
from facecast.track.aam import to_gray

__all__ = ["MAX_SESSION_BYTES", "SESSION_NAME", "STATES", "Session"]

SESSION_NAME = "session.json"
FORMAT = "facecast-label-session"
VERSION = 1
STATES = ("todo", "draft", "done", "skip")
MAX_SESSION_BYTES = 64 << 20     # 5,000 frames of points is about 10 MB


@dataclass
class FrameState:
    state: str = "todo"
    points: np.ndarray | None = None   # (68, 2) facecast's convention (pixels from 0)
    sequence: int = 0                  # when it was last marked done (the labels' order)


def _points_json(points: np.ndarray | None):
    return None if points is None else [[round(float(x), 3), round(float(y), 3)] for x, y in points]


class Session:
    """The state of one labels folder; every method holds ``lock``."""

    def __init__(self, folder: Path, videos: list[Video], facts: dict, candidates: list[Candidate],
                 order: list[int], frames: dict[int, FrameState], current: int):
        self.folder = Path(folder)
        self.videos = videos
        self.facts = facts
        self.candidates = candidates
        self.order = order
        self.frames = frames
        self.current = current
        self.lock = threading.RLock()
        self.changes = 0                 # counts changes of done frames (the predictor watches it)
        self._index = {(c.clip, c.frame): i for i, c in enumerate(candidates)}

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, folder, videos: list[Video], max_frames: int, progress: bool = True) -> Session:
        """The session in ``folder``, or a new one on ``videos`` (frames chosen now)."""
        folder = Path(folder)
        path = folder / SESSION_NAME
        if path.exists():
            session = cls._load(path, videos)
        else:
            folder.mkdir(parents=True, exist_ok=True)
            candidates, order, facts = choose_candidates(videos, max_frames, folder / "frames",
                                                         progress)
            session = cls(folder, videos, facts, candidates, order, {}, order[0])
        session._merge_labels()
        session.save()
        return session

    @classmethod
    def _load(cls, path: Path, videos: list[Video]) -> Session:
        try:
            data = json.loads(read_regular(path, MAX_SESSION_BYTES, "MAX_SESSION_BYTES"))
        except OSError as exc:
            raise CorpusError(f"{path}: cannot read: {exc.strerror}") from None
        except ValueError as exc:
            raise CorpusError(f"{path}: not JSON ({exc}); move it away to start afresh") from None
        try:
            if data.get("format") != FORMAT or data.get("version") != VERSION:
                raise ValueError("not a facecast label session of version 1")
            facts = {str(k): {"frames": int(v["frames"]), "width": int(v["width"]),
                              "height": int(v["height"])} for k, v in data["clips"].items()}
            given = {v.clip: v for v in videos}
            if sorted(given) != sorted(facts):
                missing = sorted(set(facts) - set(given))
                extra = sorted(set(given) - set(facts))
                raise CorpusError(
                    f"{path}: the session was begun on other videos ("
                    + (f"not given now: {', '.join(missing[:5])}" if missing else "")
                    + ("; " if missing and extra else "")
                    + (f"new: {', '.join(extra[:5])}" if extra else "")
                    + "); give the same videos, or another -o folder")
            candidates = []
            for c in data["candidates"]:
                box = None if c["box"] is None else tuple(float(b) for b in c["box"])
                if box is not None and len(box) != 4:
                    raise ValueError("a candidate's box is not (x, y, w, h)")
                clip, frame = str(c["clip"]), int(c["frame"])
                if clip not in facts or not 0 <= frame < facts[clip]["frames"]:
                    raise ValueError(f"candidate {clip} {frame} is not a frame of the videos")
                descriptor = tuple(float(d) for d in c["descriptor"])
                if len(descriptor) != DESCRIPTOR_DIMS:
                    raise ValueError("a candidate's descriptor has the wrong length")
                candidates.append(Candidate(clip, frame, box, descriptor))
            order = [int(i) for i in data["order"]]
            if sorted(order) != list(range(len(candidates))):
                raise ValueError("order is not a permutation of the candidates")
            frames = {}
            for key, f in data["frames"].items():
                i = int(key)
                if not 0 <= i < len(candidates) or f["state"] not in STATES:
                    raise ValueError(f"frame {key}: unknown frame or state")
                points = None if f.get("points") is None else np.asarray(f["points"], np.float64)
                if points is not None and (points.shape != (N_POINTS, 2)
                                           or not np.all(np.isfinite(points))):
                    raise ValueError(f"frame {key}: points are not 68 finite (x, y)")
                frames[i] = FrameState(f["state"], points, int(f.get("sequence", 0)))
            current = int(data.get("current", order[0]))
            if not 0 <= current < len(candidates):
                current = order[0]
        except CorpusError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CorpusError(f"{path}: malformed session ({exc}); move it away to start "
                              "afresh (the labels in labelled.txt are kept)") from None
        folder = path.parent
        return cls(folder, [given[name] for name in sorted(given)], facts, candidates, order,
                   frames, current)

    def _merge_labels(self) -> None:
        """Make the done frames exactly those of labelled.txt (see the module's docstring)."""
        if not (self.folder / LIST_NAME).is_file():
            labels = {}
        else:
            labels = read_labels(self.folder)
        for (clip, frame) in labels:
            if clip not in self.facts:
                raise CorpusError(f"{self.folder / LIST_NAME}: lists clip {clip!r}, which is not "
                                  "among the videos given; give its video too, or another -o folder")
            if not 0 <= frame < self.facts[clip]["frames"]:
                raise CorpusError(f"{self.folder / LIST_NAME}: frame {frame} of {clip!r} is past "
                                  f"the end of its video ({self.facts[clip]['frames']} frames)")
        for i, state in self.frames.items():
            c = self.candidates[i]
            if state.state == "done" and (c.clip, c.frame) not in labels:
                state.state = "draft"
        for sequence, ((clip, frame), points) in enumerate(labels.items(), 1):
            i = self._index.get((clip, frame))
            if i is None:
                i = self._add_candidate(clip, frame)
            self.frames[i] = FrameState("done", np.asarray(points, np.float64), sequence)

    def _add_candidate(self, clip: str, frame: int) -> int:
        """A labelled frame that was not chosen: its face found and its picture cached."""
        video = next(v for v in self.videos if v.clip == clip)
        for index, rgb in enumerate(iter_video(video.path)):
            if index == frame:
                break
        else:
            raise CorpusError(f"{video.path}: has no frame {frame} (listed in "
                              f"{self.folder / LIST_NAME})")
        gray = to_gray(rgb)
        box = find_face(gray)
        path = frame_jpeg_path(self.folder / "frames", clip, frame)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, encode_jpeg(rgb))
        # Not described: its place in the order is the end, and the descriptors'
        # components were fitted to the chosen frames.
        self.candidates.append(Candidate(clip, frame, box, (0.0,) * DESCRIPTOR_DIMS))
        i = len(self.candidates) - 1
        self.order.append(i)
        self._index[(clip, frame)] = i
        return i

    # ------------------------------------------------------------------ reading

    def state_of(self, i: int) -> FrameState:
        with self.lock:
            return self.frames.get(i) or FrameState()

    def counts(self) -> dict:
        with self.lock:
            states = [self.state_of(i).state for i in range(len(self.candidates))]
            return {s: states.count(s) for s in STATES} | {"total": len(states)}

    def done_labels(self) -> dict[tuple[str, int], np.ndarray]:
        """(clip, frame) -> points of the done frames, in the order they were done."""
        with self.lock:
            done = sorted((f.sequence, i) for i, f in self.frames.items() if f.state == "done")
            return {(self.candidates[i].clip, self.candidates[i].frame): self.frames[i].points.copy()
                    for _, i in done}

    def next_todo(self, after: int) -> int | None:
        """The first frame after ``after`` in page order (wrapping) still to do or a draft."""
        with self.lock:
            start = self.order.index(after) if after in self.order else -1
            n = len(self.order)
            for k in range(1, n + 1):
                i = self.order[(start + k) % n]
                if self.state_of(i).state in ("todo", "draft"):
                    return i
            return None

    def size(self, i: int) -> tuple[int, int]:
        f = self.facts[self.candidates[i].clip]
        return f["width"], f["height"]

    # ------------------------------------------------------------------ changing

    def set_frame(self, i: int, state: str, points: np.ndarray | None) -> None:
        """Give frame ``i`` a state and points, and save (labels first, then the session)."""
        with self.lock:
            old = self.state_of(i)
            if points is None:
                points = old.points
            if state == "done" and points is None:
                raise CorpusError("points: a frame is done only with its points")
            sequence = old.sequence
            if state == "done" and old.state != "done":
                sequence = max([f.sequence for f in self.frames.values()] + [0]) + 1
            self.frames[i] = FrameState(state, None if points is None else np.array(points, np.float64),
                                        sequence)
            if state == "done" or old.state == "done":
                self.changes += 1
                write_labels(self.folder, self.done_labels())
            self.save()

    def set_current(self, i: int) -> None:
        with self.lock:
            if i != self.current:
                self.current = i
                self.save()

    def save(self) -> None:
        with self.lock:
            data = {
                "format": FORMAT, "version": VERSION,
                "clips": self.facts,
                "videos": {v.clip: str(v.path) for v in self.videos},
                "candidates": [{"clip": c.clip, "frame": c.frame,
                                "box": None if c.box is None else list(c.box),
                                "descriptor": list(c.descriptor)} for c in self.candidates],
                "order": self.order,
                "frames": {str(i): {"state": f.state, "points": _points_json(f.points),
                                    "sequence": f.sequence}
                           for i, f in sorted(self.frames.items()) if f.state != "todo"
                           or f.points is not None},
                "current": self.current,
            }
            write_text(self.folder / SESSION_NAME, json.dumps(data, separators=(",", ":")) + "\n")
