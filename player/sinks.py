"""Where the player's frames go: an mp4 file, raw frames on a pipe, the live view.

Each sink has ``write(frame, state)`` (frame: RGB uint8 (h, w, 3)) and ``close()``.
"""

from __future__ import annotations

import queue
import sys
import threading

import numpy as np

from facecast.player.mp4 import VideoWriteError, write_mp4

__all__ = ["Mp4Sink", "RawSink", "ViewSink"]


class Mp4Sink:
    """H.264 mp4 through ``write_mp4``, encoding in its own thread so rendering never waits on x264."""

    def __init__(self, path, fps, crf: int = 18):
        """``fps``: a number, or a callable asked at the first frame (the stream's rate is known then)."""
        self.path, self.fps, self.crf = path, fps, crf
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.count = 0

    def _start(self) -> None:
        fps = self.fps() if callable(self.fps) else self.fps

        def frames():
            while True:
                item = self._queue.get()
                if item is None:
                    return
                yield item

        def work():
            try:
                self.count = write_mp4(self.path, frames(), fps=fps, crf=self.crf)
            except BaseException as exc:      # reported by close(), in the player's thread
                self._error = exc
                while self._queue.get() is not None:   # drain so write() never blocks forever
                    pass

        self._thread = threading.Thread(target=work, name="facecast-mp4", daemon=True)
        self._thread.start()

    def write(self, frame: np.ndarray, state: dict) -> None:
        if self._thread is None:
            self._start()
        if self._error is None:
            self._queue.put(frame)

    def close(self) -> None:
        if self._thread is None:
            return                             # no frame arrived: the player reports that itself
        self._queue.put(None)
        self._thread.join()
        if isinstance(self._error, VideoWriteError) and "no frames" in str(self._error):
            return                             # nothing arrived: the player reports that itself
        if self._error is not None:
            raise self._error


class RawSink:
    """Raw rgb24 frames, one after another, on stdout (for ``| ffplay -f rawvideo ...``)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout.buffer
        self.count = 0
        self.closed_pipe = False

    def write(self, frame: np.ndarray, state: dict) -> None:
        if self.closed_pipe:
            return
        try:
            self.stream.write(np.ascontiguousarray(frame).tobytes())
            self.count += 1
        except BrokenPipeError:
            self.closed_pipe = True             # the reader went away; keep playing elsewhere

    def close(self) -> None:
        try:
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            pass


class ViewSink:
    """Frames and state to a LiveView."""

    def __init__(self, view):
        self.view = view

    def write(self, frame: np.ndarray, state: dict) -> None:
        self.view.update(frame, state)

    def close(self) -> None:
        pass
