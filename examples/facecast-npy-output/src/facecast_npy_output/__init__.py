"""An example facecast output: every frame the player shows, with its display time, in one .npz.

    facecast play --connect tcp://127.0.0.1:5555 --to npy:frames.npz --frames 250

``frames.npz`` holds ``frames`` (n, h, w, 3) uint8, ``time_s`` (n,) float64 (each
frame's display time in seconds from the first), ``index`` (n,) int64,
``concealed`` (n,) bool and ``fps`` (the output rate). Frames are kept in memory
until the player stops (this is an example: for short recordings), then written
beside the file and renamed, so a failure never leaves half a file.
"""

from __future__ import annotations

import os

import numpy as np

from facecast.errors import PluginError

__all__ = ["NpyOutput", "NpySink"]


class NpyOutput:
    """The plugin: a name, a one-line description, and ``open`` returning a sink."""

    name = "npy"
    description = "PATH: every frame and its display time into one .npz (kept in memory until the end)"

    def open(self, arg, context):
        if not arg:
            raise PluginError(f"{context.option}: needs a file name, npy:PATH")
        return NpySink(arg)


class NpySink:
    """What ``open`` returns: ``write(frame)`` at each display time, ``close()`` at the end."""

    def __init__(self, path):
        self.path = path
        self.frames, self.times, self.index, self.concealed = [], [], [], []
        self.fps = float("nan")

    def write(self, frame) -> None:
        self.frames.append(frame.image.copy())
        self.times.append(frame.time_s)
        self.index.append(frame.index)
        self.concealed.append(frame.concealed)
        self.fps = frame.fps

    def close(self) -> None:
        if not self.frames:
            return                                  # nothing shown: the player says so itself
        part = f"{self.path}.part"
        with open(part, "wb") as f:                 # a file object: numpy adds no .npz suffix
            np.savez(f, frames=np.stack(self.frames), time_s=np.array(self.times, np.float64),
                     index=np.array(self.index, np.int64), concealed=np.array(self.concealed, bool),
                     fps=np.float64(self.fps))
        os.replace(part, self.path)
