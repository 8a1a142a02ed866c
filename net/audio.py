"""Sound in the broadcast (spec/wire.md, "Audio"): Opus packets in AUDIO messages, on the video's clock.

    feed = file_audio("clip.mpg", periods=75, rate=Fraction(25), kbps=16)   # the publisher's side
    for pts, packet in feed.take(until_s=1.0): ...                          # 20 ms Opus packets
    msg = audio_message(counter, send_ms, pts, packets)                     # one AUDIO message
    parse_audio(msg[0], now_ms)                                             # checked, WireError

    playout = AudioPlayout()                      # the player's side: packets in, PCM and sync out

**One time base.** An audio pts counts samples at ``SAMPLE_RATE`` (48 kHz, Opus's own
rate) on the session's timeline: sample 0 is the instant of video pts 0 (pts offset
included), so audio pts ``A`` and video pts ``p`` (frame periods at the stream header's
rate ``r``) are the same source instant when ``A / 48000 == p / r``. A looped file's
audio goes on counting, as its video's pts offset does; nothing is ever re-timed.

**What a packet holds.** One Opus packet (RFC 6716) of ``frame_samples`` samples
(20 ms by default); the first decoded sample of the packet with pts ``A`` is source
sample ``A``. The encoder's priming (its pre-skip, 312 samples) makes the first packet
start before time 0: it is not sent (13.5 ms of sound at the very start is lost, the
decoder starts on the next packet, which Opus allows).

**Loss.** A gap in the pts of the packets a receiver presents is filled with silence
(``AudioPlayout``; counted in ``audio_concealed_ms``): FFmpeg's libopus decoder, which
is what PyAV gives, has no call for packet-loss concealment or in-band FEC.

Bounds (input from the network): at most ``MAX_AUDIO_PACKETS`` packets a message, each
1..``MAX_AUDIO_PACKET_BYTES`` bytes (RFC 6716's limit for one frame), pts at most
``MAX_AUDIO_PTS``; a player holds at most ``MAX_QUEUED_PACKETS`` packets waiting for
their time (5 s) and drops older ones (``audio_dropped``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
# The AUDIO message itself is net/wire.py's, with the other messages (wire imports nothing
# of audio's); re-exported here for the code that sends and plays sound.
from facecast.net.wire import (AUDIO_KIND_BYTE, MAX_AUDIO_PACKET_BYTES, MAX_AUDIO_PACKETS,
                               MAX_AUDIO_PTS, AudioMessage, audio_message, parse_audio)

from facecast.errors import FacecastError

__all__ = [
    "AUDIO_KIND_BYTE",
    "DEFAULT_KBPS",
    "FRAME_SAMPLES",
    "MAX_AUDIO_PACKETS",
    "MAX_AUDIO_PACKET_BYTES",
    "MAX_AUDIO_PTS",
    "MAX_QUEUED_PACKETS",
    "SAMPLE_RATE",
    "AudioChunk",
    "AudioFeed",
    "AudioMessage",
    "AudioPlayout",
    "AudioSourceError",
    "OpusDecoder",
    "OpusEncoder",
    "audio_info",
    "audio_message",
    "count_video_frames",
    "file_audio",
    "has_audio",
    "parse_audio",
    "read_pcm",
]

SAMPLE_RATE = 48_000               # the audio time base: samples a second
FRAME_SAMPLES = 960                # 20 ms, Opus's usual frame and the encoder's here
DEFAULT_KBPS = 16.0
MAX_QUEUED_PACKETS = 250           # 5 s of 20 ms packets waiting in a player for their time
KBPS_RANGE = (6.0, 128.0)          # what --audio-kbps accepts (libopus: 6..510)
PRIMING = 312                      # libopus's pre-skip at 48 kHz: packet pts = input sample - 312


class AudioSourceError(FacecastError, ValueError):
    """A media file's sound cannot be read; names the file."""


def audio_info(kbps: float, channels: int = 1) -> dict:
    """The info-map keys that announce a stream's audio (spec/wire.md, "Audio")."""
    return {"audio_codec": "opus", "audio_rate": SAMPLE_RATE, "audio_channels": int(channels),
            "audio_kbps": float(kbps)}


# ---------------------------------------------------------------- Opus through PyAV

class OpusEncoder:
    """PCM (int16, mono, 48 kHz) in, ``(pts, packet)`` out: 20 ms Opus packets, VBR at ``kbps``.

    ``pts`` is the packet's first sample in the input's sample count (the first packet's
    is negative: the encoder's priming)."""

    def __init__(self, kbps: float = DEFAULT_KBPS):
        import av

        if not KBPS_RANGE[0] <= kbps <= KBPS_RANGE[1]:
            raise ValueError(f"--audio-kbps: {kbps}, must be {KBPS_RANGE[0]:g}..{KBPS_RANGE[1]:g}")
        self._av = av
        self.ctx = av.CodecContext.create("libopus", "w")
        self.ctx.sample_rate, self.ctx.layout, self.ctx.format = SAMPLE_RATE, "mono", "s16"
        self.ctx.bit_rate = int(kbps * 1000)
        self.ctx.time_base = Fraction(1, SAMPLE_RATE)
        # voip: the speech mode; 20 ms frames: the frame the wire's messages state.
        self.ctx.options = {"frame_duration": "20", "application": "voip"}
        self.ctx.open()
        self._buffer = np.zeros(0, np.int16)
        self._next = 0                       # the input sample the buffer starts at

    def encode(self, pcm: np.ndarray | None) -> list[tuple[int, bytes]]:
        """Packets completed by ``pcm`` (None: the rest, padded with silence, and the flush)."""
        av = self._av
        if pcm is not None:
            self._buffer = np.concatenate([self._buffer, np.asarray(pcm, np.int16).ravel()])
        elif len(self._buffer) % FRAME_SAMPLES:
            pad = FRAME_SAMPLES - len(self._buffer) % FRAME_SAMPLES
            self._buffer = np.concatenate([self._buffer, np.zeros(pad, np.int16)])
        out = []
        while len(self._buffer) >= FRAME_SAMPLES:
            chunk, self._buffer = self._buffer[:FRAME_SAMPLES], self._buffer[FRAME_SAMPLES:]
            frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(chunk[None, :]), format="s16",
                                               layout="mono")
            frame.sample_rate, frame.pts, frame.time_base = SAMPLE_RATE, self._next, Fraction(1, SAMPLE_RATE)
            self._next += FRAME_SAMPLES
            out += [(int(p.pts), bytes(p)) for p in self.ctx.encode(frame)]
        if pcm is None:
            out += [(int(p.pts), bytes(p)) for p in self.ctx.encode(None)]
        return out


class OpusDecoder:
    """Opus packets in, int16 mono PCM out (a packet that does not decode: silence, counted)."""

    def __init__(self):
        import av

        self._av = av
        self.ctx = av.CodecContext.create("libopus", "r")
        self.ctx.sample_rate, self.ctx.layout = SAMPLE_RATE, "mono"
        self.errors = 0

    def decode(self, packet: bytes, samples: int) -> np.ndarray:
        """``samples`` samples of the packet's sound (its own length, cut or padded)."""
        try:
            frames = self.ctx.decode(self._av.Packet(bytes(packet)))
            pcm = np.concatenate([f.to_ndarray().reshape(-1, f.samples)[0] for f in frames]) \
                if frames else np.zeros(0, np.int16)
        except (self._av.FFmpegError, ValueError):
            self.errors += 1
            pcm = np.zeros(0, np.int16)
        if pcm.dtype != np.int16:                     # a float decoder format, should one appear
            pcm = np.clip(np.round(pcm * 32767), -32768, 32767).astype(np.int16)
        return np.pad(pcm[:samples], (0, max(0, samples - len(pcm))))


# ---------------------------------------------------------------- the publisher's side

def read_pcm(path, start_s: float | None = None) -> np.ndarray | None:
    """The first audio stream of a media file as int16 mono 48 kHz PCM, sample 0 at the
    first video frame (``start_s``: that frame's time, default the video stream's start);
    None if the file has no audio stream."""
    import av

    with av.open(str(path)) as container:
        if not container.streams.audio:
            return None
        stream = container.streams.audio[0]
        if start_s is None:
            video = container.streams.video[0] if container.streams.video else None
            start_s = float(video.start_time * video.time_base) if video is not None and \
                video.start_time is not None else 0.0
        resampler = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
        chunks, first = [], None
        for frame in container.decode(stream):
            if first is None and frame.pts is not None:
                first = float(frame.pts * frame.time_base)
            chunks += [f.to_ndarray().ravel() for f in resampler.resample(frame)]
        chunks += [f.to_ndarray().ravel() for f in resampler.resample(None)]
    pcm = np.concatenate(chunks).astype(np.int16) if chunks else np.zeros(0, np.int16)
    lead = round(((first if first is not None else start_s) - start_s) * SAMPLE_RATE)
    return np.pad(pcm, (lead, 0)) if lead > 0 else pcm[-lead:]


class AudioFeed:
    """A source's sound as Opus packets with pts on the session's timeline, made as the
    stream time advances (``take``); a looped source's passes follow one another, each
    ``pass_samples`` long (the video's length: the audio is cut or padded with silence to
    it, so the sound keeps its place beside the pictures however many passes)."""

    def __init__(self, pcm: np.ndarray, pass_samples: int | None, loop: bool = False,
                 kbps: float = DEFAULT_KBPS, name: str = ""):
        pcm = np.asarray(pcm, np.int16).ravel()
        if pass_samples is not None:
            pcm = np.pad(pcm[:pass_samples], (0, max(0, pass_samples - len(pcm))))
        self.pcm, self.loop, self.kbps, self.name = pcm, bool(loop and pass_samples), float(kbps), name
        self.encoder = OpusEncoder(kbps)
        self._fed = 0                  # input samples handed to the encoder
        self._ready: deque[tuple[int, bytes]] = deque()
        self._done = len(pcm) == 0
        self.packets = self.bytes = 0

    def info(self) -> dict:
        return audio_info(self.kbps)

    def _feed(self, upto: int) -> None:
        """Encode the input up to sample ``upto`` (a loop wraps around to its first sample)."""
        n = len(self.pcm)
        while not self._done and self._fed < upto:
            if not self.loop and self._fed >= n:
                break
            at = self._fed % n
            take = min(upto - self._fed, n - at)
            self._ready.extend(self.encoder.encode(self.pcm[at:at + take]))
            self._fed += take
        if not self.loop and self._fed >= n and not self._done:
            self._ready.extend(self.encoder.encode(None))
            self._done = True

    def _ahead(self, until_s: float) -> int:
        # A packet of pts P needs the input to P + priming + a frame: read that far ahead
        # (a file, not a microphone), so a packet goes when its last sample is due.
        return int(until_s * SAMPLE_RATE) + PRIMING + 2 * FRAME_SAMPLES

    def next_ready_s(self) -> float | None:
        """The stream time (seconds from video pts 0) at which the next packet is complete;
        None when the sound is over."""
        step = 0.0
        while not self._ready and not self._done:
            self._feed(self._ahead(self._fed / SAMPLE_RATE + step))
            step += FRAME_SAMPLES / SAMPLE_RATE
        if self._ready:
            return (self._ready[0][0] + FRAME_SAMPLES) / SAMPLE_RATE
        return None

    def take(self, until_s: float) -> Iterator[tuple[int, bytes]]:
        """The packets complete by stream time ``until_s``: (pts, Opus packet); the
        primed first packet (pts < 0) is left out."""
        self._feed(self._ahead(until_s))
        while self._ready and (self._ready[0][0] + FRAME_SAMPLES) / SAMPLE_RATE <= until_s + 1e-9:
            pts, data = self._ready.popleft()
            if pts < 0 or pts > MAX_AUDIO_PTS or not 1 <= len(data) <= MAX_AUDIO_PACKET_BYTES:
                continue
            self.packets += 1
            self.bytes += len(data)
            yield pts, data


def has_audio(path) -> bool:
    """Whether a media file has an audio stream (False for one that cannot be opened)."""
    import av

    try:
        with av.open(str(path)) as container:
            return bool(container.streams.audio)
    except (av.FFmpegError, OSError):
        return False


def count_video_frames(path) -> int | None:
    """The video frames of a media file, counted by demuxing (no decoding); None without video."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                return None
            return sum(1 for p in container.demux(container.streams.video[0]) if p.size)
    except (av.FFmpegError, OSError) as exc:
        raise AudioSourceError(f"{path}: cannot read: {exc}") from None


def file_audio(path, periods: int | None, rate: Fraction, kbps: float = DEFAULT_KBPS,
               loop: bool = False, start_s: float | None = None) -> AudioFeed | None:
    """The sound of a media file for a stream of ``periods`` frame periods at ``rate``
    (None: as long as the sound); None when the file has none."""
    import av

    try:
        pcm = read_pcm(path, start_s)
    except (av.FFmpegError, OSError) as exc:
        raise AudioSourceError(f"{path}: cannot read its sound: {exc}") from None
    if pcm is None or len(pcm) == 0:
        return None
    pass_samples = None if periods is None else round(periods * SAMPLE_RATE / Fraction(rate))
    return AudioFeed(pcm, pass_samples, loop, kbps, Path(str(path)).name)


# ---------------------------------------------------------------- the player's side

@dataclass(frozen=True)
class AudioChunk:
    """Sound handed to an output: int16 mono PCM at 48 kHz starting at ``stream_time``
    (frame periods of the stream, as ``OutputFrame.stream_time``), at ``stream_rate`` fps."""

    pcm: np.ndarray
    stream_time: float
    stream_rate: float
    due: float = float("nan")       # when its first sample is to be heard: time.monotonic() seconds


class AudioPlayout:
    """Received Opus packets waiting for their time, decoded when presented; gaps silenced.

    The player ``add``s each packet (pts on the session's timeline); ``head`` is the
    next one due; ``present`` pops and decodes it. ``stats`` counts what happened."""

    def __init__(self, max_queued: int = MAX_QUEUED_PACKETS, max_gap: int = SAMPLE_RATE):
        self.max_queued, self.max_gap = max_queued, max_gap
        self.queue: deque[tuple[int, int, bytes, int]] = deque()   # (session, pts, packet, samples)
        self.decoder: OpusDecoder | None = None
        self.session: int | None = None
        self.next_pts: int | None = None       # where the last presented packet ended
        self.stats = {"audio_presented": 0, "audio_dropped": 0, "audio_late": 0,
                      "audio_concealed_ms": 0.0, "audio_decode_errors": 0}

    def add(self, session: int, pts: int, packet: bytes, samples: int = FRAME_SAMPLES) -> None:
        if self.queue and self.queue[-1][0] == session and pts <= self.queue[-1][1]:
            self.stats["audio_late"] += 1       # a duplicate or out of order: never played twice
            return
        if session == self.session and self.next_pts is not None and pts < self.next_pts:
            self.stats["audio_late"] += 1       # its time was played already
            return
        self.queue.append((session, pts, packet, samples))
        while len(self.queue) > self.max_queued:
            self.queue.popleft()
            self.stats["audio_dropped"] += 1

    def head(self) -> tuple[int, int, bytes, int] | None:
        return self.queue[0] if self.queue else None

    def drop(self) -> None:
        """Pass over the next packet unplayed (too late, or of another session)."""
        self.queue.popleft()
        self.stats["audio_late"] += 1

    def present(self) -> tuple[int, int, np.ndarray]:
        """(session, pts of its first sample, PCM) of the next packet, led by silence for a
        gap since the last one (a gap over ``max_gap`` samples is a jump: not filled)."""
        session, pts, packet, samples = self.queue.popleft()
        if session != self.session or self.decoder is None:
            self.session, self.decoder, self.next_pts = session, OpusDecoder(), None
        gap = 0 if self.next_pts is None else pts - self.next_pts
        pcm = self.decoder.decode(packet, samples)
        self.stats["audio_decode_errors"] = self.decoder.errors
        self.stats["audio_presented"] += 1
        self.next_pts = pts + samples
        if 0 < gap <= self.max_gap:
            self.stats["audio_concealed_ms"] += round(gap * 1000 / SAMPLE_RATE, 3)
            return session, pts - gap, np.concatenate([np.zeros(gap, np.int16), pcm])
        return session, pts, pcm
