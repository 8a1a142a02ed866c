"""The audio track of a clip, and MFCC features for the aligner (numpy and scipy only).

Features: 25 ms Hamming windows every 5 ms (a short hop, so that a three-state
phone model fits in GRID's shortest phones: "at" can last 60 ms), pre-emphasis
0.97, 26 mel bands from 60 Hz to 8 kHz, log energies, DCT to 13 cepstra (c0
included), cepstral mean and variance normalisation per clip, then deltas and
accelerations (regression over +-2 frames): 39 numbers per frame.
"""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
from scipy.fft import dct, rfft

from facecast.errors import CorpusError

HOP_SECONDS = 0.005
WINDOW_SECONDS = 0.025
N_MELS = 26
N_CEPS = 13


def read_audio(path: str | Path) -> tuple[np.ndarray, int]:
    """(mono float32 samples in [-1, 1], sample rate) of the first audio stream of ``path``."""
    path = Path(path)
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise CorpusError(f"{path}: no audio stream")
            stream = container.streams.audio[0]
            rate = stream.codec_context.sample_rate
            chunks = []
            for frame in container.decode(stream):
                a = frame.to_ndarray()
                scale = float(np.iinfo(a.dtype).max) if a.dtype.kind == "i" else 1.0
                if frame.format.is_planar:
                    a = a.mean(axis=0)
                else:
                    a = a.reshape(-1, len(frame.layout.channels)).mean(axis=1)
                chunks.append((a / scale).astype(np.float32))
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise CorpusError(f"{path}: cannot read audio: {exc}") from None
    if not chunks:
        raise CorpusError(f"{path}: the audio stream is empty")
    return np.concatenate(chunks), int(rate)


def _mel(hz):
    return 2595.0 * np.log10(1.0 + np.asarray(hz) / 700.0)


def _mel_inv(mel):
    return 700.0 * (10.0 ** (np.asarray(mel) / 2595.0) - 1.0)


def mel_filterbank(rate: int, n_fft: int, n_mels: int = N_MELS, low: float = 60.0,
                   high: float = 8000.0) -> np.ndarray:
    """(n_mels, n_fft // 2 + 1) triangular filters, equally spaced on the mel scale."""
    high = min(high, rate / 2)
    edges = _mel_inv(np.linspace(_mel(low), _mel(high), n_mels + 2))
    freqs = np.arange(n_fft // 2 + 1) * rate / n_fft
    bank = np.zeros((n_mels, len(freqs)))
    for m in range(n_mels):
        lo, mid, hi = edges[m], edges[m + 1], edges[m + 2]
        rising = (freqs - lo) / (mid - lo)
        falling = (hi - freqs) / (hi - mid)
        bank[m] = np.clip(np.minimum(rising, falling), 0.0, None)
    return bank


def deltas(x: np.ndarray, width: int = 2) -> np.ndarray:
    """HTK-style regression deltas over +-``width`` frames (edges repeated)."""
    padded = np.pad(x, ((width, width), (0, 0)), mode="edge")
    n = len(x)
    num = sum(k * (padded[width + k:width + k + n] - padded[width - k:width - k + n])
              for k in range(1, width + 1))
    return num / (2 * sum(k * k for k in range(1, width + 1)))


def mfcc(samples: np.ndarray, rate: int) -> np.ndarray:
    """(frames, 39) features; frame j covers the window centred at j * HOP_SECONDS."""
    hop = int(round(HOP_SECONDS * rate))
    win = int(round(WINDOW_SECONDS * rate))
    n_fft = 1 << (win - 1).bit_length()
    x = np.append(samples[0], samples[1:] - 0.97 * samples[:-1]).astype(np.float64)
    # Centre frame j at sample j * hop, so feature times line up with label times.
    x = np.pad(x, (win // 2, win // 2 + hop))
    n_frames = 1 + (len(samples) - 1) // hop
    idx = np.arange(win)[None, :] + hop * np.arange(n_frames)[:, None]
    frames = x[idx] * np.hamming(win)[None, :]
    power = np.abs(rfft(frames, n=n_fft, axis=1)) ** 2
    energies = power @ mel_filterbank(rate, n_fft).T
    ceps = dct(np.log(energies + 1e-10), type=2, axis=1, norm="ortho")[:, :N_CEPS]
    ceps = (ceps - ceps.mean(axis=0)) / (ceps.std(axis=0) + 1e-8)
    d = deltas(ceps)
    return np.hstack([ceps, d, deltas(d)]).astype(np.float32)


def clip_features(path: str | Path) -> np.ndarray:
    """MFCC features of the audio track of the video at ``path``."""
    samples, rate = read_audio(path)
    return mfcc(samples, rate)
