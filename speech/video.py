"""Writing synthesised frames to an mp4, with an audio track muxed in when given.

Video is H.264 (as player.mp4.write_mp4); the audio of any file PyAV reads (a
WAV, or a corpus .mpg's MP2 track) is re-encoded to AAC in the same mp4. Like
write_mp4, the file is written beside its name and renamed at the end.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from facecast.player.mp4 import VideoWriteError


def _audio_frames(audio_path: Path, seconds: float | None):
    """Decoded audio of ``audio_path`` resampled to stereo float planar, cut at ``seconds``."""
    try:
        src = av.open(str(audio_path))
    except (av.error.FFmpegError, OSError) as exc:
        raise VideoWriteError(f"{audio_path}: cannot read audio: {exc}") from None
    with src:
        if not src.streams.audio:
            raise VideoWriteError(f"{audio_path}: no audio stream")
        stream = src.streams.audio[0]
        rate = stream.codec_context.sample_rate
        resampler = av.AudioResampler(format="fltp", layout="stereo", rate=rate)
        chunks = []
        for frame in src.decode(stream):
            for out in resampler.resample(frame):
                chunks.append(out.to_ndarray())
        for out in resampler.resample(None):
            chunks.append(out.to_ndarray())
    if not chunks:
        raise VideoWriteError(f"{audio_path}: the audio stream is empty")
    samples = np.concatenate(chunks, axis=1).astype(np.float32)
    if seconds is not None:
        samples = samples[:, :int(round(seconds * rate))]
    return samples, rate


def has_audio(path: str | os.PathLike) -> bool:
    """Whether PyAV finds an audio stream in ``path``."""
    try:
        with av.open(str(path)) as c:
            return bool(c.streams.audio)
    except (av.error.FFmpegError, OSError):
        return False


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 25.0,
                audio=None, crf: int = 18) -> int:
    """Encode RGB uint8 frames to ``path`` (mp4), muxing audio if given.

    ``audio``: a file whose audio is cut to the video's length, or a list of
    (file, seconds) whose pieces, each cut or padded with silence to its
    seconds, are played one after another (a montage of clips); a piece whose
    file is None is silence, and a list of only such pieces writes no audio. Returns the
    number of frames written.
    """
    path = Path(path)
    frames = list(frames)
    if not frames:
        raise VideoWriteError(f"{path}: no frames to write")
    samples = rate = None
    if audio is not None:
        pieces = [(audio, len(frames) / fps)] if isinstance(audio, (str, os.PathLike)) else list(audio)
        decoded = [(None if source is None else _audio_frames(Path(source), seconds), seconds)
                   for source, seconds in pieces]
        rates = {d[1] for d, _s in decoded if d is not None}
        if len(rates) > 1:
            raise VideoWriteError(f"audio pieces at different rates: {sorted(rates)} Hz")
        if rates:
            rate = rates.pop()
            parts = []
            for d, seconds in decoded:     # a piece without a source is silence
                part = d[0] if d is not None else np.zeros((2, 0), np.float32)
                want = int(round(seconds * rate))
                if part.shape[1] < want:
                    part = np.pad(part, ((0, 0), (0, want - part.shape[1])))
                parts.append(part)
            samples = np.concatenate(parts, axis=1)
    from facecast.files import atomic_path
    try:
        # An exclusive temporary file beside it (a planted symlink is never followed),
        # renamed over ``path`` once the container is closed.
        with atomic_path(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
            h, w = frames[0].shape[:2]
            vs = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            vs.width, vs.height = w + (w % 2), h + (h % 2)
            vs.pix_fmt = "yuv420p"
            vs.options = {"crf": str(crf), "preset": "medium"}
            aus = None
            if samples is not None:
                aus = container.add_stream("aac", rate=rate)
                aus.layout = "stereo"
            for frame in frames:
                if frame.shape[0] % 2 or frame.shape[1] % 2:
                    frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)),
                                   mode="edge")
                vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                for packet in vs.encode(vf):
                    container.mux(packet)
            for packet in vs.encode(None):
                container.mux(packet)
            if aus is not None:
                step = 1024                    # AAC frame size
                for start in range(0, samples.shape[1], step):
                    chunk = np.ascontiguousarray(samples[:, start:start + step])
                    af = av.AudioFrame.from_ndarray(chunk, format="fltp", layout="stereo")
                    af.sample_rate = rate
                    af.pts = start
                    af.time_base = Fraction(1, rate)
                    for packet in aus.encode(af):
                        container.mux(packet)
                for packet in aus.encode(None):
                    container.mux(packet)
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise VideoWriteError(f"{path}: cannot write video: {exc}") from None
    return len(frames)
