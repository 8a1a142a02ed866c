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


def _video_stream(container, frame: np.ndarray, fps: float, crf: int):
    """The H.264 stream of an mp4 whose first frame is ``frame`` (sides made even)."""
    h, w = frame.shape[:2]
    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
    stream.width, stream.height = w + (w % 2), h + (h % 2)
    stream.pix_fmt = "yuv420p"
    stream.options = {"crf": str(crf), "preset": "medium"}
    return stream


def _video_frame(frame: np.ndarray):
    """An RGB frame as PyAV's, padded by its edge to even sides (yuv420p halves them)."""
    if frame.shape[0] % 2 or frame.shape[1] % 2:
        frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)), mode="edge")
    return av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")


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
                    stream = _video_stream(container, frame, fps, crf)
                video_frame = _video_frame(frame)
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


AUDIO_RATE = 48_000          # the sound's rate in the mp4 (the wire's, net/audio.py)
AUDIO_KBPS = 64              # AAC: the mp4's sound is re-encoded from the decoded Opus
MAX_AUDIO_GAP_S = 10.0       # silence filled at most this long at once (a longer gap: a jump)
MAX_EARLY_CHUNKS = 256       # sound chunks kept while waiting for the first frame (5 s of 20 ms)


def write_av_mp4(path: str | os.PathLike, items: Iterable, fps: float = 25.0, crf: int = 18) -> tuple[int, int]:
    """``write_mp4`` with sound: ``items`` are ``("video", image, stream_time)`` and
    ``("audio", chunk)`` (a net/audio.py ``AudioChunk``) in presentation order; returns
    (frames, audio samples) written.

    The sound goes in as AAC (mono, 48 kHz), each chunk at the mp4 time of its source
    instant: the time of the newest video frame written before it plus the chunk's
    stream-time distance from that frame, so it keeps its place beside the pictures
    even where the display skipped frames; a gap is silence, an overlap is cut. Sound
    before the first frame is left out (the video starts the file).
    """
    path = Path(path)
    count = samples = 0
    try:
        with atomic_path(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
            stream = audio = None
            anchor = None                    # (mp4 index, stream time) of the newest frame written
            cursor = None                    # the next audio sample's position in the mp4
            pending = np.zeros(0, np.int16)

            def encode_audio(flush: bool):
                nonlocal pending, samples
                size = audio.codec_context.frame_size or 1024
                while len(pending) >= size or (flush and len(pending)):
                    first = cursor - len(pending)        # the mp4 position of pending[0]
                    part, pending = pending[:size], pending[size:]
                    part = np.pad(part, (0, size - len(part)))
                    frame = av.AudioFrame.from_ndarray((part.astype(np.float32) / 32768.0)[None, :],
                                                       format="fltp", layout="mono")
                    frame.sample_rate, frame.pts = AUDIO_RATE, first
                    frame.time_base = Fraction(1, AUDIO_RATE)
                    for packet in audio.encode(frame):
                        container.mux(packet)
                    samples += size

            def place(chunk):
                nonlocal pending, cursor
                n, s0 = anchor
                pos = round((n / fps + (chunk.stream_time - s0) / chunk.stream_rate) * AUDIO_RATE)
                pcm = np.asarray(chunk.pcm, np.int16)
                if cursor is None:
                    cursor = max(pos, 0)                 # sound before the first frame: left out
                if pos > cursor:
                    gap = min(pos - cursor, int(MAX_AUDIO_GAP_S * AUDIO_RATE))
                    pcm = np.concatenate([np.zeros(gap, np.int16), pcm])
                elif pos < cursor:
                    pcm = pcm[cursor - pos:]
                pending = np.concatenate([pending, pcm])
                cursor += len(pcm)
                encode_audio(False)

            early = []                   # sound handed over before the first frame (the lead)
            for item in items:
                if item[0] == "audio":
                    if anchor is None:
                        if len(early) < MAX_EARLY_CHUNKS:
                            early.append(item[1])
                    else:
                        place(item[1])
                    continue
                _, frame, stream_time = item
                if stream is None:
                    stream = _video_stream(container, frame, fps, crf)
                    audio = container.add_stream("aac", rate=AUDIO_RATE)
                    audio.layout = "mono"
                    audio.bit_rate = AUDIO_KBPS * 1000
                video_frame = _video_frame(frame)
                for packet in stream.encode(video_frame):
                    container.mux(packet)
                if np.isfinite(stream_time):
                    anchor = (count, float(stream_time))
                    for chunk in early:
                        place(chunk)
                    early = []
                count += 1
            if stream is not None:
                for packet in stream.encode(None):
                    container.mux(packet)
                if cursor is not None:
                    encode_audio(True)
                for packet in audio.encode(None):
                    container.mux(packet)
            if count == 0:
                raise VideoWriteError(f"{path}: no frames to write")
    except (av.FFmpegError, OSError) as exc:
        raise VideoWriteError(f"{path}: cannot write video: {exc}") from None
    return count, samples
