"""The receiver's core: broadcast messages in, decoded frames out, every bad message counted.

``Receiver`` holds no socket (the player and the tests feed it frames), so the
same code runs on a live SUB socket, in benchmarks and under fuzzing. It reads wire
versions 1 and 2 (spec/wire.md). Per message:

1. size and envelope checks (facecast/net/wire.py); a malformed message is counted
   in ``stats["malformed"]`` and dropped; every message's bytes, malformed or not, are
   counted in ``stats["wire_bytes"]`` (what came off the socket);
2. a new ``session`` (a publisher restart) resets the decoder and the loss count. A
   version-2 PACKET names no session: it belongs to the current one, which a version-2
   HEADER or END set; before any, its packets are ``orphan_packets``;
3. a HEADER whose stream header differs from the current one is parsed, its model
   resolved through ``model_for(header, info)`` (which may fetch it, or refuse the
   stream by raising ``ForeignModelError``: the one error that is fatal; any other
   ``FacecastError`` drops the HEADER, counted in ``model_errors``, and
   ``ModelPendingError`` (the model is on its way) in ``model_pending``), and a
   Decoder made. ``info`` is the session's: every HEADER's map merged into the ones
   before it (a version-2 HEADER may carry only some keys, or none). A header that does
   not fit the model (more components or segments, or longer segments, than the model
   has: checks M1..M4 of spec/bitstream.md) or that ``fits(header, model)`` refuses (the
   player: a frame rate it cannot show) is dropped and counted in ``unfit_headers``; the
   decoder the receiver had, if any, goes on, and the next HEADER that fits is taken;
4. a PACKET message's counter is checked against the one expected (gaps are
   ``lost_packets``: a lost message of n packets counts n; version 2 counts mod 2**16)
   and its packets decoded in order; one the decoder rejects (its predecessor was lost,
   or its bytes are bad) is counted in ``undecodable_packets``.

Each decoded frame's ``send_us`` is its message's send time; ``ready_us`` is when the
frame itself was ready at the publisher: the send time less the frame's distance, in
frame periods, from the newest frame of its message (the time a packet waited to be
aggregated, or a frame waited for the rest of its packet).

An AUDIO message (spec/wire.md "Audio") yields no frame: its Opus packets go to
``on_audio`` as ``ReceivedAudio`` (pts in 48 kHz samples on the session's timeline),
counted in ``audio_stats`` (``audio_lost`` by the audio counter, as PACKET's by theirs).

``handle`` raises nothing but ``ForeignModelError`` (spec/wire.md: drop, never die).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from facecast.codec.bitstream import Decoder, StreamHeader
from facecast.net import wire

from facecast.errors import BitstreamError, FacecastError
from facecast.params import FrameParams

__all__ = ["ForeignModelError", "LossModel", "ModelPendingError", "Received", "ReceivedAudio", "Receiver"]


class ForeignModelError(FacecastError, LookupError):
    """The stream names a model other than the one this receiver holds: the stream is refused."""


class ModelPendingError(FacecastError, LookupError):
    """The model a HEADER names is being fetched or loaded: that HEADER is dropped for now."""


@dataclass(frozen=True, eq=False)
class Received:
    """One decoded frame, its pts moved onto the session's timeline, and when it came."""

    session: int
    frame: FrameParams    # the decoder's frame; pts counts the stream header's time base
    send_us: int          # publisher clock when its message left
    arrival: float        # receiver's clock (the caller's) when its message arrived
    ready_us: int | None = None   # publisher clock when this frame was ready (default send_us)
    guessed: bool = False         # decoded from a guess at a lost reference (Decoder conceal=True)


@dataclass(frozen=True, eq=False)
class ReceivedAudio:
    """One Opus packet of an AUDIO message: ``pts`` in 48 kHz samples on the session's
    timeline (sample 0 is video pts 0, spec/wire.md "Audio"), ``samples`` long."""

    session: int
    pts: int
    data: bytes
    samples: int
    send_us: int
    arrival: float


class LossModel:
    """Simulated loss of PACKET messages: independent with probability ``rate``, in bursts of ``burst``.

    A loss event starts at a packet with probability ``rate / burst`` and takes
    ``burst`` consecutive packets, so the long-run loss rate is about ``rate``
    (``burst = 1``: independent losses). Seeded, so runs compare exactly.
    """

    def __init__(self, rate: float = 0.0, burst: int = 1, seed: int = 0):
        if not 0.0 <= rate < 1.0 or burst < 1:
            raise ValueError(f"loss: rate {rate} must be in [0, 1), burst {burst} at least 1")
        self.rate, self.burst = rate, burst
        self._rng = np.random.default_rng(seed)
        self._left = 0
        self.dropped = 0

    def drop(self, envelope=None) -> bool:
        """Whether to drop this PACKET message (``envelope`` unused here; filters may use it)."""
        if self._left == 0 and self.rate > 0 and self._rng.random() < self.rate / self.burst:
            self._left = self.burst
        if self._left:
            self._left -= 1
            self.dropped += 1
            return True
        return False


# How far behind the expected seq a packet may be and still continue the stream: intra
# repeats (`encode --repeat-intra`) carry their original's seq, and a lost repeat is
# counted by the wire counter without taking a seq.
SEQ_REPEAT_SLACK = 16


class Receiver:
    """Messages of one broadcast in, ``Received`` frames out (see the module docstring).

    ``wall_ms`` is the receiver's wall clock (ms since the Unix epoch), against which a
    version-2 message's 16-bit send time is unwrapped (offline simulations pass theirs).
    """

    def __init__(self, model_for: Callable[[StreamHeader, dict], object],
                 loss: LossModel | None = None,
                 fits: Callable[[StreamHeader, object], str | None] | None = None,
                 wall_ms: Callable[[], int] | None = None):
        self.model_for = model_for
        self.loss = loss
        self.fits = fits              # (header, model) -> None, or why this receiver cannot play it
        self.wall_ms = wall_ms or (lambda: time.time_ns() // 1_000_000)
        self.session: int | None = None
        self.version: int | None = None   # the wire version of the current session
        self.header_bytes: bytes | None = None
        self.header: StreamHeader | None = None
        self.info: dict = {}
        self.model = None
        self.decoder: Decoder | None = None
        self.pts_offset = 0
        self._last_counter: int | None = None    # version 1: the last packet's counter
        self._next_counter: int | None = None    # version 2: the next packet's, mod 2**16
        self._next_seq: int | None = None        # the bitstream seq the next packet should have
        self._session_info: dict = {}
        self.ended = False
        self.stats = {"messages": 0, "malformed": 0, "lost_packets": 0, "undecodable_packets": 0,
                      "waiting_packets": 0, "stale_packets": 0, "decoded_frames": 0, "packets": 0,
                      "headers": 0, "sessions": 0, "model_errors": 0, "model_pending": 0, "unfit_headers": 0,
                      "internal_errors": 0, "simulated_drops": 0, "packet_bytes": 0, "wire_bytes": 0,
                      "orphan_packets": 0, "guessed_reference_packets": 0, "seq_discontinuities": 0}
        self.last_error: str | None = None
        # Sound (spec/wire.md "Audio"): each AUDIO packet of the current session goes to
        # ``on_audio(ReceivedAudio)``; none is kept here. Counted apart from the video.
        self.on_audio: Callable[[ReceivedAudio], None] | None = None
        self._next_audio_counter: int | None = None
        self.audio_stats = {"audio_messages": 0, "audio_packets": 0, "audio_lost": 0, "audio_bytes": 0,
                            "audio_stale": 0, "audio_orphans": 0}

    def _audio(self, msg: wire.Message, arrival: float) -> list[Received]:
        """An AUDIO message: its packets handed to ``on_audio``, losses counted by the
        audio counter as PACKET's are by theirs; no frame comes of it."""
        audio, stats = msg.audio, self.audio_stats
        n = len(audio.packets)
        stats["audio_messages"] += 1
        if self.session is None or self.version != 2:
            stats["audio_orphans"] += n
            return []
        if self._next_audio_counter is not None:
            step = (audio.counter - self._next_audio_counter) % wire.COUNTER_MOD
            if step >= wire.COUNTER_MOD // 2:
                stats["audio_stale"] += n
                return []
            stats["audio_lost"] += step
        self._next_audio_counter = (audio.counter + n) % wire.COUNTER_MOD
        stats["audio_packets"] += n
        stats["audio_bytes"] += sum(len(p) for p in audio.packets)
        if self.on_audio is not None:
            for i, packet in enumerate(audio.packets):
                self.on_audio(ReceivedAudio(self.session, audio.pts + i * audio.frame_samples, packet,
                                            audio.frame_samples, audio.send_us, arrival))
        return []

    def _new_session(self, session: int, version: int) -> None:
        self.session, self.version = session, version
        self.header_bytes = self.header = self.decoder = None
        self._last_counter = self._next_counter = self._next_seq = None
        self._next_audio_counter = None
        self._session_info = {}
        self.pts_offset = 0
        self.ended = False
        self.stats["sessions"] += 1

    def handle(self, frames: list[bytes], arrival: float, replay: bool = False) -> list[Received]:
        """Decoded frames from one message (often none); never raises but ForeignModelError.

        An exception the checks do not name (a bug, met by input nobody foresaw) drops
        the message too, counted in ``internal_errors`` with its type in ``last_error``.
        ``replay``: a message handled before, handed back (its bytes are not counted again).
        """
        self.stats["messages"] += 1
        try:
            if not replay:
                self.stats["wire_bytes"] += sum(len(f) for f in frames)
            return self._handle(frames, arrival)
        except ForeignModelError:
            raise
        except Exception as exc:  # noqa: BLE001 - drop, never die; counted apart from the named drops
            self.stats["internal_errors"] += 1
            self.last_error = f"internal error: {type(exc).__name__}: {exc}"
            return []

    def _handle(self, frames: list[bytes], arrival: float) -> list[Received]:
        try:
            msg = wire.parse_message(frames, self.wall_ms())
        except wire.WireError as exc:
            self.stats["malformed"] += 1
            self.last_error = str(exc)
            return []
        env = msg.envelope
        if env.kind == wire.PACKET and self.loss is not None and self.loss.drop(env):
            self.stats["simulated_drops"] += 1
            return []
        if env.session is not None and (env.session != self.session or msg.version != self.version):
            self._new_session(env.session, msg.version)
        if msg.audio is not None:
            return self._audio(msg, arrival)
        if env.kind == wire.HEADER:
            return self._header(msg)
        if env.kind == wire.END:
            self.ended = True
            return []
        if msg.version == 1:
            return self._packet_v1(msg, arrival)
        return self._packet_v2(msg, arrival)

    def _header(self, msg: wire.Message) -> list[Received]:
        self.stats["headers"] += 1
        env = msg.envelope
        if msg.version == 2 and env.counter is not None:
            # A broadcast HEADER numbers the next packet: losses up to it are counted, and a
            # receiver that was away for 2**15 packets or more finds its place again.
            if self._next_counter is not None:
                step = (env.counter - self._next_counter) % wire.COUNTER_MOD
                if step < wire.COUNTER_MOD // 2:
                    self.stats["lost_packets"] += step
            self._next_counter = env.counter
            self._next_seq = None         # losses counted here: the next packet sets the seq
        self._session_info.update(msg.info)
        info = dict(self._session_info)
        if msg.stream_header == self.header_bytes:
            self.info = info
            return []
        try:
            header = StreamHeader.from_bytes(msg.stream_header)
        except BitstreamError as exc:
            self.stats["malformed"] += 1
            self.last_error = f"HEADER: {exc}"
            return []
        try:
            model = self.model_for(header, info)
        except ForeignModelError:
            raise                                   # the one fatal case: refuse the stream
        except ModelPendingError as exc:            # on its way: taken at a later HEADER
            self.stats["model_pending"] += 1
            self.last_error = str(exc)
            return []
        except FacecastError as exc:                # e.g. the model service did not answer:
            self.stats["model_errors"] += 1         # try again at the next HEADER
            self.last_error = str(exc)
            return []
        try:
            why = self.fits(header, model) if self.fits is not None else None
            if why is not None:
                raise BitstreamError(why)
            # M1..M4: n_c, segments against the model. Concealing: a long-term packet whose
            # reference was lost decodes from a guess at it (benchmarks/loss_notes.md: at
            # 10 % loss 0.29 dB down against 0.85 dB for refusing it); counted below.
            decoder = Decoder(header, model, conceal=True)
        except BitstreamError as exc:
            self.stats["unfit_headers"] += 1
            self.last_error = f"HEADER: does not fit model {header.model_id}: {exc}"
            return []
        self.decoder = decoder
        self.header, self.header_bytes, self.info, self.model = header, msg.stream_header, info, model
        return []

    def _packet_v1(self, msg: wire.Message, arrival: float) -> list[Received]:
        env = msg.envelope
        self.stats["packets"] += 1
        self.stats["packet_bytes"] += len(msg.packet)
        if self._last_counter is not None:
            step = (env.counter - self._last_counter) & 0xFFFFFFFF
            if step == 0 or step >= 1 << 31:          # a duplicate or one from the past
                self.stats["stale_packets"] += 1
                return []
            self.stats["lost_packets"] += step - 1
            lost = step - 1
        else:
            lost = None
        self._last_counter = env.counter
        self.pts_offset = env.pts_offset
        return self._decode(msg.packets, env.session, env.send_us, arrival, lost)

    def _packet_v2(self, msg: wire.Message, arrival: float) -> list[Received]:
        env = msg.envelope
        n = len(msg.packets)
        if self.session is None or self.version != 2:
            # No version-2 HEADER or END yet: no session to put these packets in.
            self.stats["orphan_packets"] += n
            return []
        self.stats["packets"] += n
        self.stats["packet_bytes"] += sum(len(p) for p in msg.packets)
        lost = None
        if self._next_counter is not None:
            step = (env.counter - self._next_counter) % wire.COUNTER_MOD
            if step >= wire.COUNTER_MOD // 2:         # a duplicate or one from the past
                self.stats["stale_packets"] += n
                return []
            self.stats["lost_packets"] += step
            lost = step
        self._next_counter = (env.counter + n) % wire.COUNTER_MOD
        if env.pts_offset is not None:
            self.pts_offset = env.pts_offset
        return self._decode(msg.packets, self.session, env.send_us, arrival, lost)

    def _check_seq(self, packet: bytes, lost: int | None) -> None:
        """Forget the decoder's reference where the packets' seq jumps (spec/wire.md, "A
        receiver must drop", the seq rule): ``lost`` packets lost before this one by the
        counters, so its seq should be the last one's + 1 + lost (mod 128). A looped stream
        file starts its seq again at each pass; a guess at a lost intra packet made across
        that (its cadence is the other pass's) put frames most of a pass late. A repeated
        intra packet carries its original's seq, behind: up to 16 behind is continuous."""
        seq, intra = packet[0] & 0x7F, bool(packet[0] >> 7)
        if self._next_seq is not None and lost is not None:
            drift = (seq - (self._next_seq + lost)) % 128
            if drift >= 128 - SEQ_REPEAT_SLACK:          # a repeat, or a lost one counted
                if intra:
                    return                              # a repeat: the seq goes on after it
                self._next_seq = (seq + 1) % 128
                return
            if drift != 0 and self.decoder is not None:
                self.stats["seq_discontinuities"] += 1
                self.decoder.reset()
        self._next_seq = (seq + 1) % 128

    def _decode(self, packets, session: int, send_us: int, arrival: float,
                lost: int | None = None) -> list[Received]:
        """The frames of a message's packets, in order; each packet a decoder rejects is
        counted and the next one tried (an intra packet later in the message decodes)."""
        frames = []                     # (frame, guessed)
        for i, packet in enumerate(packets):
            if packet:
                self._check_seq(packet, lost if i == 0 else 0)
            if self.decoder is None:
                self.stats["waiting_packets"] += 1
                continue
            try:
                decoded = self.decoder.decode(packet)
            except BitstreamError as exc:
                self.stats["undecodable_packets"] += 1
                self.last_error = str(exc)
                continue
            guessed = self.decoder.last_concealed
            self.stats["guessed_reference_packets"] += int(guessed)
            frames += [(f, guessed) for f in decoded]
        if not frames:
            return []
        self.stats["decoded_frames"] += len(frames)
        newest = max(f.pts for f, _ in frames)
        period_us = 1e6 / float(self.header.rate)
        offset = self.pts_offset
        return [Received(session, FrameParams(offset + f.pts, f.pose, f.c, tuple(f.segments)), send_us,
                         arrival, send_us - round((newest - f.pts) * period_us), guessed)
                for f, guessed in frames]
