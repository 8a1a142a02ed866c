"""The recordings ``facecast enrol`` is given: found, counted, split, linked into corpora.

Inputs are video files and folders, listed as ``facecast landmarks`` lists them
(``enrol.detect``): a folder gives its video files (by suffix) in name order, a corpus
folder those of its ``video/``. A clip is named after its video's file name without
the suffix, as in a corpus; two videos of one name are an error.

**The held-out tail.** The recordings, in the order given, are taken as one timeline,
and its last ``HELD_OUT_PERCENT`` % of frames (rounded up, at least one) are held out:
never labelled, never detected on, never in either model's training set, only
measured. So one long recording holds out its last 10 %, a 3-second clip its last 8
frames, and a set of 20 clips the last two. Why not the last 10 % of each recording:
those frames lie 40 ms from a training frame of the same sentence (on GRID every
clip also ends in the same closed-mouth silence), which flatters the figure; the
tail of the whole set is what an enrolled model meets in use, the talker's next
words, later in the session.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facecast.corpus.reader import count_frames, list_videos

from facecast.errors import CorpusError
from facecast.files import atomic_write, write_text
from facecast.progress import track

HELD_OUT_PERCENT = 10
COUNTS_FILE = "recordings.json"


@dataclass(frozen=True)
class Recording:
    """One video given to enrol, and its place in the split."""

    name: str          # the clip name: the file name without its suffix
    video: Path        # the video file, absolute
    frames: int        # its frames (corpus.reader.count_frames)
    train: int         # frames [0, train) may be trained on; [train, frames) are held out

    @property
    def held_out(self) -> int:
        return self.frames - self.train


def find_videos(inputs) -> list[Path]:
    """The video files of ``inputs`` (files and folders; a corpus folder stands for its
    ``video/``), absolute, in the order given."""
    return [p.resolve() for p in list_videos(inputs)]


def video_signature(video: Path) -> dict:
    """What identifies a video file's content cheaply: path, size and modification time."""
    st = video.stat()
    return {"video": str(video), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def count_recordings(videos: list[Path], work: Path, progress: bool = True) -> list[tuple[str, Path, int]]:
    """(name, video, frames) of each video; counts are kept in ``work`` for the next run."""
    work.mkdir(parents=True, exist_ok=True)
    cache_path = work / COUNTS_FILE
    try:
        cache = json.loads(cache_path.read_text())
    except (OSError, ValueError):
        cache = {}
    out, fresh = [], {}
    for video in track(videos, "counting frames", enabled=progress):
        sig = video_signature(video)
        old = cache.get(video.stem) if isinstance(cache, dict) else None
        if isinstance(old, dict) and {k: old.get(k) for k in sig} == sig and \
                isinstance(old.get("frames"), int) and old["frames"] > 0:
            frames = old["frames"]
        else:
            frames = count_frames(video)        # a CorpusError naming the file if unreadable
        fresh[video.stem] = dict(sig, frames=frames)
        out.append((video.stem, video, frames))
    write_text(cache_path, json.dumps(fresh, indent=1) + "\n")
    return out


def held_out_count(total: int) -> int:
    """Frames held out of ``total``: ``HELD_OUT_PERCENT`` %, rounded up (integer arithmetic,
    so 10 % of 750 is 75, not 76)."""
    return -(-total * HELD_OUT_PERCENT // 100)


def split_recordings(counted: list[tuple[str, Path, int]]) -> list[Recording]:
    """Each recording with its training part: the timeline's last 10 % held out (module doc)."""
    total = sum(n for _, _, n in counted)
    if total < 2:
        raise CorpusError(f"{counted[0][1]}: {total} frame; enrolment needs at least 2 "
                          f"(one to train on, one to hold out)")
    boundary = total - held_out_count(total)
    out, start = [], 0
    for name, video, frames in counted:
        out.append(Recording(name, video, frames, min(frames, max(0, boundary - start))))
        start += frames
    return out


def link_videos(folder: Path, recordings) -> None:
    """``folder`` holds exactly a link to each recording's video (a corpus's ``video/``).

    Links to videos no longer given are removed; anything but a link is never touched."""
    folder.mkdir(parents=True, exist_ok=True)
    wanted = {rec.name + rec.video.suffix: rec.video for rec in recordings}
    for entry in folder.iterdir():
        if entry.is_symlink() and (entry.name not in wanted or Path(os.readlink(entry)) != wanted[entry.name]):
            entry.unlink()
    for name, target in wanted.items():
        link = folder / name
        if link.is_symlink():
            continue
        if link.exists():
            raise CorpusError(f"{link}: exists and is not a link to a video; "
                              f"use an empty --work folder")
        link.symlink_to(target)


def save_npy(path: Path, array: np.ndarray) -> None:
    """``array`` as a .npy file, written through an exclusive temporary file and a rename."""
    with atomic_write(path) as f:
        np.save(f, array, allow_pickle=False)


def write_corpus(folder: Path, recordings, landmarks_of) -> None:
    """A corpus at ``folder``: links to the recordings' videos and ``landmarks_of(rec)``
    ((frames, 68, 2) float32, NaN = no face) as each one's landmarks."""
    link_videos(folder / "video", recordings)
    (folder / "landmarks").mkdir(parents=True, exist_ok=True)
    for rec in recordings:
        save_npy(folder / "landmarks" / f"{rec.name}.npy", np.asarray(landmarks_of(rec), np.float32))
