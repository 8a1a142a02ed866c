"""The receiver's core: broadcast messages in, decoded frames out, every bad message counted.

``Receiver`` holds no socket (the player and the tests feed it frames), so the
same code runs on a live SUB socket, in benchmarks and under fuzzing. Per message:

1. size and envelope checks (facecast/net/wire.py); a malformed message is counted
   in ``stats["malformed"]`` and dropped;
2. a new ``session`` (a publisher restart) resets the decoder and the loss count;
3. a HEADER whose stream header differs from the current one is parsed, its model
   resolved through ``model_for(header, info)`` (which may fetch it, or refuse the
   stream by raising ``ForeignModelError``: the one error that is fatal; any other
   ``FacecastError`` drops the HEADER, counted in ``model_errors``, and
   ``ModelPendingError`` (the model is on its way) in ``model_pending``), and a
   Decoder made. A header that does not fit the model (more components or segments,
   or longer segments, than the model has: checks M1..M4 of spec/bitstream.md) or
   that ``fits(header, model)`` refuses (the player: a frame rate it cannot show) is
   dropped and counted in ``unfit_headers``; the decoder the receiver had, if any,
   goes on, and the next HEADER that fits is taken;
4. a PACKET's counter is checked against the last one (gaps are ``lost_packets``)
   and the packet decoded; one the decoder rejects (its predecessor was lost, or
   its bytes are bad) is counted in ``undecodable_packets``.

``handle`` raises nothing but ``ForeignModelError`` (spec/wire.md: drop, never die).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from facecast.codec.bitstream import Decoder, StreamHeader
from facecast.errors import BitstreamError, FacecastError
from facecast.net import wire
from facecast.params import FrameParams

__all__ = ["Receiver", "Received", "ForeignModelError", "ModelPendingError", "LossModel"]


class ForeignModelError(FacecastError, LookupError):
    """The stream names a model other than the one this receiver holds: the stream is refused."""


class ModelPendingError(FacecastError, LookupError):
    """The model a HEADER names is being fetched or loaded: that HEADER is dropped for now."""


@dataclass(frozen=True, eq=False)
class Received:
    """One decoded frame, its pts moved onto the session's timeline, and when it came."""

    session: int
    frame: FrameParams    # the decoder's frame; pts counts the stream header's time base
    send_us: int          # publisher clock when its packet left
    arrival: float        # receiver's clock (the caller's) when its packet arrived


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


class Receiver:
    """Messages of one broadcast in, ``Received`` frames out (see the module docstring)."""

    def __init__(self, model_for: Callable[[StreamHeader, dict], object],
                 loss: LossModel | None = None,
                 fits: Callable[[StreamHeader, object], str | None] | None = None):
        self.model_for = model_for
        self.loss = loss
        self.fits = fits              # (header, model) -> None, or why this receiver cannot play it
        self.session: int | None = None
        self.header_bytes: bytes | None = None
        self.header: StreamHeader | None = None
        self.info: dict = {}
        self.model = None
        self.decoder: Decoder | None = None
        self.pts_offset = 0
        self._last_counter: int | None = None
        self.ended = False
        self.stats = {"messages": 0, "malformed": 0, "lost_packets": 0, "undecodable_packets": 0,
                      "waiting_packets": 0, "stale_packets": 0, "decoded_frames": 0, "packets": 0,
                      "headers": 0, "sessions": 0, "model_errors": 0, "model_pending": 0, "unfit_headers": 0,
                      "internal_errors": 0, "simulated_drops": 0, "packet_bytes": 0}
        self.last_error: str | None = None

    def _new_session(self, session: int) -> None:
        self.session = session
        self.header_bytes = self.header = self.decoder = None
        self._last_counter = None
        self.ended = False
        self.stats["sessions"] += 1

    def handle(self, frames: list[bytes], arrival: float) -> list[Received]:
        """Decoded frames from one message (often none); never raises but ForeignModelError.

        An exception the checks do not name (a bug, met by input nobody foresaw) drops
        the message too, counted in ``internal_errors`` with its type in ``last_error``.
        """
        self.stats["messages"] += 1
        try:
            return self._handle(frames, arrival)
        except ForeignModelError:
            raise
        except Exception as exc:  # noqa: BLE001 - drop, never die; counted apart from the named drops
            self.stats["internal_errors"] += 1
            self.last_error = f"internal error: {type(exc).__name__}: {exc}"
            return []

    def _handle(self, frames: list[bytes], arrival: float) -> list[Received]:
        try:
            msg = wire.parse_message(frames)
        except wire.WireError as exc:
            self.stats["malformed"] += 1
            self.last_error = str(exc)
            return []
        env = msg.envelope
        if env.kind == wire.PACKET and self.loss is not None and self.loss.drop(env):
            self.stats["simulated_drops"] += 1
            return []
        if env.session != self.session:
            self._new_session(env.session)
        if env.kind == wire.HEADER:
            return self._header(msg)
        if env.kind == wire.END:
            self.ended = True
            return []
        return self._packet(msg, arrival)

    def _header(self, msg: wire.Message) -> list[Received]:
        self.stats["headers"] += 1
        if msg.stream_header == self.header_bytes:
            self.info.update(msg.info)
            return []
        try:
            header = StreamHeader.from_bytes(msg.stream_header)
        except BitstreamError as exc:
            self.stats["malformed"] += 1
            self.last_error = f"HEADER: {exc}"
            return []
        try:
            model = self.model_for(header, msg.info)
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
            decoder = Decoder(header, model)        # M1..M4: n_c, segments against the model
        except BitstreamError as exc:
            self.stats["unfit_headers"] += 1
            self.last_error = f"HEADER: does not fit model {header.model_id}: {exc}"
            return []
        self.decoder = decoder
        self.header, self.header_bytes, self.info, self.model = header, msg.stream_header, dict(msg.info), model
        return []

    def _packet(self, msg: wire.Message, arrival: float) -> list[Received]:
        env = msg.envelope
        self.stats["packets"] += 1
        self.stats["packet_bytes"] += len(msg.packet)
        if self._last_counter is not None:
            step = (env.counter - self._last_counter) & 0xFFFFFFFF
            if step == 0 or step >= 1 << 31:          # a duplicate or one from the past
                self.stats["stale_packets"] += 1
                return []
            self.stats["lost_packets"] += step - 1
        self._last_counter = env.counter
        if self.decoder is None:
            self.stats["waiting_packets"] += 1
            return []
        try:
            frames = self.decoder.decode(msg.packet)
        except BitstreamError as exc:
            self.stats["undecodable_packets"] += 1
            self.last_error = str(exc)
            return []
        self.pts_offset = env.pts_offset
        self.stats["decoded_frames"] += len(frames)
        return [Received(env.session, FrameParams(env.pts_offset + f.pts, f.pose, f.c, tuple(f.segments)),
                         env.send_us, arrival) for f in frames]
