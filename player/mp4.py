"""Writing frames to an H.264 mp4 with PyAV."""

from __future__ import annotations

import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from facecast.errors import FacecastError
from facecast.files import atomic_path


class VideoWriteError(FacecastError, OSError):
    """An output video could not be written."""


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 25.0,
              crf: int = 18) -> int:
    """Encode RGB uint8 frames (h, w, 3) to ``path``; returns the number written.

    Odd sizes are padded by one pixel (yuv420p needs even sizes). The file is
    written beside its final name and renamed at the end, so a failure never
    leaves a half-written mp4 under the requested name.
    """
    path = Path(path)
    count = 0
    try:
        # An exclusive temporary name beside the target: a planted symlink is never followed.
        with atomic_path(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
            stream = None
            for frame in frames:
                if stream is None:
                    h, w = frame.shape[:2]
                    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                    stream.width, stream.height = w + (w % 2), h + (h % 2)
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf), "preset": "medium"}
                if frame.shape[0] % 2 or frame.shape[1] % 2:
                    frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge")
                video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                for packet in stream.encode(video_frame):
                    container.mux(packet)
                count += 1
            if stream is not None:
                for packet in stream.encode(None):
                    container.mux(packet)
            if count == 0:
                raise VideoWriteError(f"{path}: no frames to write")
    except (av.FFmpegError, OSError) as exc:
        raise VideoWriteError(f"{path}: cannot write video: {exc}") from None
    return count
