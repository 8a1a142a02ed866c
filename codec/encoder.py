"""The encoder: frames of parameters in, packets out, in the manner of PyAV.

    encoder = Encoder(settings)               # settings: ratecontrol.plan_stream(...)
    header = encoder.header                   # send or write this first
    for frame in frames:                      # FrameParams(pts, pose, c[, segments])
        for packet in encoder.encode(frame):  # zero or more packets per frame
            ...
    for packet in encoder.encode(None):       # flush
        ...

Frames are buffered into packets of up to ``frames_per_packet`` consecutive
frames; a packet ends early at an intra frame (every ``intra_interval`` frames),
at a gap in pts, or at the flush. The encoder never changes its input.

Long-term prediction (a version-2 header, ``header.long_term``): an intra packet
comes every ``ref_spacing`` packets, and every packet between codes its first
frame from the intra packet's last frame (a long-term packet), so a packet lost
costs its own frames only; ``recovery_interval`` n > 1 makes only every n-th of
them long-term and the others predicted from the packet before (cheaper; a loss
then costs the frames up to the next long-term packet).

Rate: if ``settings.budget_bytes`` is set, no sliding second ever holds more
stream-file bytes than that. Packets count at their send time (``Packet.send_time``:
the pts of their last frame, or, for a stream's short last packet, one packet
period after the packet before, as a paced sender would send it); the header
counts at ``header_time``, as far ahead of the first frame as the target rate
takes to carry it (a header sent at the first frame would otherwise crowd out
the first second's packets: 53 of 62 bytes at 0.5 kbit/s). A packet that would break the budget is re-encoded
with coarser steps; an intra frame that still does not fit is postponed (the
packet is coded predicted and the next one is intra); then the packet is sent
as "hold the last frame" (all residuals zero); only if even that does not fit
is it dropped (its frames are lost; the next packet codes the pts gap).
A ``q_schedule`` (ratecontrol.fit_windows) can coarsen chosen packets in advance,
which is how a two-pass encoder spreads that cost instead. In a long-term stream a
packet's scheduled offset adds to its reference's q (which a regular long-term packet
keeps at no cost), so coarsening an intra packet coarsens its whole interval.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facecast.codec import entropy
from facecast.codec.bitstream import (CTX_FRAMES, CTX_GAP, CTX_Q_CHANGE, CTX_SEGMENT_OPEN, INTRA, LONG_TERM,
                                      MAX_FRAMES_PER_PACKET, N_POSE, P_LONG_TERM, P_REGULAR, PREDICTED,
                                      PTS_K, VALUE_LIMIT, Packet, Reference, StreamHeader,
                                      StreamTables, component_names, expected_pts, initial_contexts)
from facecast.params import FrameParams
from facecast.codec.quantise import STEP_CODES, reconstruct
from facecast.errors import BitstreamError

INDEX_LIMIT = 1 << 20        # the encoder clips quantised residuals to this magnitude
# Coarser retries of a packet that would break the rate budget, in eighth-octaves
# of step (1 = a step 9 % larger, 8 = twice as large), before holding and then dropping.
RETRY_Q_STEPS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


@dataclass(frozen=True, eq=False)
class EncoderSettings:
    """Everything an encoder needs: the normative header plus its own choices."""

    header: StreamHeader
    variances: np.ndarray              # the model's combined variances (classes derive from them)
    segment_variances: tuple = ()      # the model's per-segment weight variances, if it has segments
    intra_interval: int = 13           # frames from one intra frame to the next (0.52 s at 25 fps)
    frames_per_packet: int = 5
    rounding: float = 0.35             # index = floor(|r| + offset + rounding): < 0.5 is a dead zone
    # Rate-distortion optimised quantisation: if > 0, each index is chosen among the
    # nearest and the next one towards zero by 12 (r - reconstruction)**2 + rdo * bits,
    # r in steps. Under water-filling every component's step makes 12 r**2 the
    # distortion in units of the water level, so one multiplier serves them all.
    rdo: float = 0.0
    budget_bytes: int | None = None    # stream-file bytes allowed in any sliding second
    meta: dict = field(default_factory=dict)   # the plan that chose these (informative)
    # With long-term prediction: of the packets after an intra packet, every n-th is
    # long-term and the others predicted (1: all long-term, the most robust).
    recovery_interval: int = 1
    # With long-term prediction: send each intra packet again, unchanged, after the n-th
    # packet that follows it (0: never), so that losing one copy costs little; n must be
    # below ref_spacing - 1, so that the repeat comes before the next intra packet.
    repeat_intra: int = 0

    def __post_init__(self):
        if not 1 <= self.frames_per_packet <= MAX_FRAMES_PER_PACKET:
            raise BitstreamError(f"frames_per_packet: {self.frames_per_packet}, "
                                 f"must be 1..{MAX_FRAMES_PER_PACKET}")
        if self.intra_interval < 1:
            raise BitstreamError(f"intra_interval: {self.intra_interval}, must be at least 1 frame")
        if not 0.0 <= self.rounding <= 1.0:
            raise BitstreamError(f"rounding: {self.rounding}, must be in [0, 1]")
        if not self.rdo >= 0.0:
            raise BitstreamError(f"rdo: {self.rdo}, must be >= 0")
        if isinstance(self.recovery_interval, bool) or not isinstance(self.recovery_interval, int) \
                or self.recovery_interval < 1:
            raise BitstreamError(f"recovery_interval: {self.recovery_interval!r}, must be a whole "
                                 "number >= 1")
        lt = self.header.long_term
        if isinstance(self.repeat_intra, bool) or not isinstance(self.repeat_intra, int) \
                or self.repeat_intra < 0:
            raise BitstreamError(f"repeat_intra: {self.repeat_intra!r}, must be a whole number >= 0")
        if self.repeat_intra and (lt is None or self.repeat_intra > lt.ref_spacing - 2):
            most = "a version-1 stream has none" if lt is None else f"at most {lt.ref_spacing - 2}"
            raise BitstreamError(f"repeat_intra: {self.repeat_intra} packets; {most} (the repeat "
                                 "must come before the next intra packet)")


@dataclass
class _CoderState:
    contexts: list[int]
    previous: np.ndarray
    last_pts: int
    q: int
    was_open: tuple[bool, ...] = ()


def stream_file_bytes(packet_bytes: int) -> int:
    """What a packet of this size takes in a stream file: its LEB128 length and itself."""
    return packet_bytes + (1 if packet_bytes < 128 else 2 if packet_bytes < 16384 else 3)


class Encoder:
    """Frames in, packets out, for one stream (see the module docstring)."""

    def __init__(self, settings: EncoderSettings, q_schedule: dict[int, int] | None = None) -> None:
        self.settings = settings
        # An encoder's own choice per packet: a coarser step (q offset, eighth-octaves)
        # for the packet starting at a given pts, e.g. from ratecontrol.fit_windows.
        self.q_schedule = dict(q_schedule or {})
        self.header = settings.header
        self.tables = StreamTables.of(settings.header, settings.variances, settings.segment_variances)
        self.n_c = settings.header.n_c
        self.names = component_names(self.n_c, [s.n for s in settings.header.segments])
        self.rate = float(settings.header.rate)
        self._state: _CoderState | None = None       # None: the next packet must be intra
        self._buffer: list[tuple[int, np.ndarray, tuple[bool, ...]]] = []
        self._buffer_intra = False
        self._last_intra_pts: int | None = None       # of the last intra packet sent
        self._since_intra = 0                           # packets sent since it
        self._reference: Reference | None = None        # its last frame, as a decoder holds it
        self._last_intra_packet: Packet | None = None   # what repeat_intra sends again
        self._last_kind = INTRA
        self._last_input_pts: int | None = None
        self._last_send_pts: int | None = None
        self._seq = 0
        self._sent: list[tuple[float, int]] = []        # (send time s, stream-file bytes)
        self.header_bytes = len(settings.header.to_bytes())
        # When the header is sent, in seconds: ahead of the first frame by the time the
        # target rate takes to carry it, as a sender on a channel of that rate must.
        self.header_time: float | None = None
        if settings.budget_bytes is not None and settings.budget_bytes < self.header_bytes:
            raise BitstreamError(f"budget_bytes: {settings.budget_bytes} bytes a second cannot carry "
                                 f"the {self.header_bytes}-byte stream header; raise the rate")
        self.reconstructions: dict[int, np.ndarray] = {}   # pts -> what a decoder will output
        self.stats = {"packets": 0, "frames": 0, "bytes": 0, "retries": 0, "holds": 0, "intra_postponed": 0,
                      "dropped_frames": 0}

    # ------------------------------------------------------------ the PyAV-style interface

    def encode(self, frame: FrameParams | None) -> list[Packet]:
        """Take one frame (or ``None`` to flush); return the packets that are complete."""
        if frame is None:
            return self._flush(final=True)
        pts, values, opens = self._check_frame(frame)
        out = []
        # A packet holds consecutive frames and one intra frame; with long-term prediction
        # intra packets come every ref_spacing packets, so none is cut short for one.
        if self._buffer and (pts != self._buffer[-1][0] + 1
                             or (not self._buffer_intra and self.header.long_term is None
                                 and self._intra_due(pts))):
            out += self._flush()
        if not self._buffer:
            # No state (the start, or a dropped intra packet): this packet must be intra.
            self._buffer_intra = self._state is None or self._intra_due(pts)
        self._buffer.append((pts, values, opens))
        if len(self._buffer) == self.settings.frames_per_packet:
            out += self._flush()
        return out

    def _intra_due(self, pts: int) -> bool:
        """Whether the packet starting at ``pts`` should be intra."""
        if self._last_intra_pts is None:
            return True
        if self.header.long_term is not None:      # counted in packets (spec: ref_spacing)
            return self._since_intra + 1 >= self.header.long_term.ref_spacing
        return pts - self._last_intra_pts >= self.settings.intra_interval

    def _predicted_kind(self) -> int:
        """How the next packet predicts if it is not intra: LONG_TERM where the spec allows
        it (fewer than ref_spacing packets after the reference) and the settings ask."""
        lt = self.header.long_term
        distance = self._since_intra + 1
        if lt is None or self._reference is None or distance >= lt.ref_spacing:
            return PREDICTED
        return LONG_TERM if distance % self.settings.recovery_interval == 0 else PREDICTED

    def _check_frame(self, frame: FrameParams) -> tuple[int, np.ndarray, tuple[bool, ...]]:
        pts = frame.pts
        if isinstance(pts, bool) or not isinstance(pts, (int, np.integer)) or pts < 0:
            raise BitstreamError(f"frame.pts: {pts!r} must be a whole number >= 0")
        pts = int(pts)
        if self._last_input_pts is not None and pts <= self._last_input_pts:
            raise BitstreamError(f"frame.pts: {pts} after {self._last_input_pts}; pts must increase")
        pose = np.array(frame.pose, dtype=np.float64).ravel()
        c = np.array(frame.c, dtype=np.float64).ravel()
        if pose.shape != (N_POSE,):
            raise BitstreamError(f"frame.pose: expected {N_POSE} values, got {pose.size}")
        values = np.zeros(len(self.names))
        values[:N_POSE] = pose
        values[N_POSE:N_POSE + min(len(c), self.n_c)] = c[:self.n_c]
        segments = tuple(getattr(frame, "segments", ()) or ())
        slices = self.tables.segment_slices
        if len(segments) > len(slices):
            raise BitstreamError(f"frame {pts}: {len(segments)} segments given, the stream carries "
                                 f"{len(slices)}")
        opens = []
        for s, (lo, hi) in enumerate(slices):
            w = segments[s] if s < len(segments) else None
            opens.append(w is not None and hi > lo)          # n = 0: the stream does not carry it
            if w is not None:
                w = np.asarray(w, dtype=np.float64).ravel()
                values[lo:lo + min(len(w), hi - lo)] = w[:hi - lo]   # beyond the coded n: dropped
        if not np.all(np.abs(values) < VALUE_LIMIT / 2):
            raise BitstreamError(f"frame {pts}: parameters must be finite and below 2**39")
        self._last_input_pts = pts
        return pts, values, tuple(opens)

    # ------------------------------------------------------------ packets

    def _flush(self, final: bool = False) -> list[Packet]:
        if not self._buffer:
            return []
        frames, intra = self._buffer, self._buffer_intra
        self._buffer = []
        send_pts = frames[-1][0]
        if final and self._last_send_pts is not None:
            # The stream's last packet is short; sending it at the usual cadence
            # rather than early keeps it out of the second its predecessors fill.
            send_pts = max(send_pts, self._last_send_pts + self.settings.frames_per_packet)
        packet = self._emit(frames, intra, send_pts)
        if packet is None:
            return []
        if packet.intra:
            self._last_intra_packet = packet
        # The repeat goes out just before the packet after the repeat_intra-th one, and only
        # if that packet is not predicted: decoding the repeat resets a decoder's state,
        # which a predicted packet would need.
        repeat = self.settings.repeat_intra
        if repeat and not packet.intra and self._since_intra == repeat + 1 \
                and self._last_kind != PREDICTED:
            again = self._repeat(packet.send_pts)
            return [packet] if again is None else [again, packet]
        return [packet]

    def _repeat(self, send_pts: int) -> Packet | None:
        """The last intra packet again (repeat_intra), sent with the packet before it, if the
        rate budget has room; else nothing (counted in stats["repeats_skipped"])."""
        original = self._last_intra_packet
        size = stream_file_bytes(len(original.data))
        send_time = send_pts / self.rate
        if self.settings.budget_bytes is not None and \
                size > self.settings.budget_bytes - self._window_used(send_time):
            self.stats["repeats_skipped"] = self.stats.get("repeats_skipped", 0) + 1
            return None
        self._sent.append((send_time, size))
        self.stats["repeats"] = self.stats.get("repeats", 0) + 1
        self.stats["bytes"] += len(original.data)
        return Packet(data=original.data, seq=original.seq, pts=original.pts, intra=True,
                      n_frames=original.n_frames, send_pts=send_pts, repeat=True)

    def _window_used(self, send_time: float) -> int:
        """Stream-file bytes already sent in the second ending at ``send_time``."""
        used = sum(b for s, b in self._sent if s > send_time - 1.0 + 1e-9)
        return used

    def _emit(self, frames: list[tuple[int, np.ndarray]], intra: bool, send_pts: int) -> Packet | None:
        s = self.settings
        send_time = send_pts / self.rate
        if self.header_time is None:
            lead = self.header_bytes / s.budget_bytes if s.budget_bytes else 0.0
            self.header_time = frames[0][0] / self.rate - lead
            self._sent.append((self.header_time, self.header_bytes))
        allowed = None
        if s.budget_bytes is not None:
            allowed = s.budget_bytes - self._window_used(send_time)
        # Coarser steps first; an intra frame that cannot fit is postponed (the
        # packet is coded predicted, and the next one is intra); then hold (predicted
        # from the packet before, all residuals zero); then drop.
        q_max = STEP_CODES - 1 - int(self.tables.step_codes.max())   # the coarsest q there is
        scheduled = self.q_schedule.get(frames[0][0], 0)
        q0 = min(scheduled, q_max)
        plain = sorted({min(q0 + dq, q_max) for dq in (0, *RETRY_Q_STEPS)})
        other = self._predicted_kind()
        # A long-term packet's q counts from its reference's, which it keeps for free.
        q_other = min(scheduled + self._reference.q, q_max) if other == LONG_TERM else q0
        other_q = sorted({min(q_other + dq, q_max) for dq in (0, *RETRY_Q_STEPS)})
        if intra and self._state is not None:
            attempts = ([(INTRA, dq, False) for dq in plain] + [(other, dq, False) for dq in other_q]
                        + [(PREDICTED, q0, True), (PREDICTED, plain[-1], True)])
        elif intra:
            attempts = [(INTRA, dq, False) for dq in plain] + [(INTRA, q0, True), (INTRA, plain[-1], True)]
        else:
            attempts = ([(other, dq, False) for dq in other_q]
                        + [(PREDICTED, q0, True), (PREDICTED, plain[-1], True)])
        for n, (kind, dq, hold) in enumerate(attempts):
            data, state, recon = self._encode_packet(frames, kind, dq, hold)
            if allowed is None or stream_file_bytes(len(data)) <= allowed:
                self.stats["retries"] += int(n > 0 and not hold)
                self.stats["holds"] += int(hold)
                self.stats["intra_postponed"] += int(intra and kind != INTRA)
                break
        else:
            self.stats["dropped_frames"] += len(frames)
            return None
        intra = kind == INTRA
        if intra:
            self._last_intra_pts = frames[0][0]
            self._since_intra = 0
            self._reference = Reference(state.previous, state.last_pts, len(frames), state.q,
                                        self._seq, state.was_open)
        else:
            self._since_intra += 1
        self.stats["long_term"] = self.stats.get("long_term", 0) + int(kind == LONG_TERM)
        self._last_kind = kind
        self._state = state
        for (pts, _, _), r in zip(frames, recon):
            self.reconstructions[pts] = r
        self._sent.append((send_time, stream_file_bytes(len(data))))
        self._sent = [(t, b) for t, b in self._sent if t > send_time - 1.0 - 1e-9]
        packet = Packet(data=data, seq=self._seq, pts=frames[0][0], intra=intra, n_frames=len(frames),
                        send_pts=send_pts)
        self._last_send_pts = send_pts
        self._seq = (self._seq + 1) % 128
        self.stats["packets"] += 1
        self.stats["frames"] += len(frames)
        self.stats["bytes"] += len(data)
        return packet

    def _code_residuals(self, enc, probs, components, base, rice, r, v, offset, hold) -> None:
        """Code the residuals of ``components``, choosing each by rate and distortion if
        the settings ask (at once, since its contexts adapt in turn); ``v`` is updated."""
        mu = self.settings.rdo
        for j in components:
            vj = int(v[j])
            if mu > 0 and not hold:
                vj = _rdo_choose(probs, base[j], rice[j], float(r[j]), vj, offset, mu)
                v[j] = vj
            entropy.encode_residual(enc, probs, base[j], rice[j], vj)

    def _encode_packet(self, frames, kind: int, dq: int, hold: bool):
        """(bytes, state after, reconstructions) of ``frames`` coded as a packet of ``kind``
        (INTRA, PREDICTED or LONG_TERM); the encoder's state is untouched."""
        t, s = self.tables, self.settings
        state = self._state
        enc = entropy.RangeEncoder()
        enc.out.append((0x80 if kind == INTRA else 0) | self._seq)
        first_pts = frames[0][0]
        q = dq
        code_frames = True
        if kind == INTRA:
            probs = initial_contexts()
            entropy.encode_exp_golomb_k(enc, first_pts, PTS_K)
            entropy.encode_signed(enc, q)
            previous = t.intra_origin
            was_open = (False,) * len(t.segment_slices)
        elif kind == LONG_TERM:
            ref = self._reference
            enc.fixed(0, P_LONG_TERM)
            probs = initial_contexts()
            expected = expected_pts(ref.last_pts, ref.n_frames, self._since_intra + 1)
            regular = len(frames) == ref.n_frames and first_pts == expected and q == ref.q
            enc.fixed(0 if regular else 1, P_REGULAR)
            if not regular:
                entropy.encode_signed(enc, first_pts - expected)
                entropy.encode_signed(enc, q - ref.q)
            code_frames = not regular
            previous, was_open = ref.values, ref.was_open
        else:
            if self.header.long_term is not None:
                enc.fixed(1, P_LONG_TERM)
            probs = list(state.contexts)
            gap = first_pts - state.last_pts - 1
            enc.bit(probs, CTX_GAP, int(gap > 0))
            if gap > 0:
                entropy.encode_exp_golomb(enc, gap - 1)
            enc.bit(probs, CTX_Q_CHANGE, int(q != state.q))
            if q != state.q:
                entropy.encode_signed(enc, q - state.q)
            previous = state.previous
            was_open = state.was_open
        if code_frames:
            entropy.encode_tree(enc, probs, CTX_FRAMES, len(frames) - 1, 4)
        steps = t.steps(q)
        offset = t.offset
        core = range(t.n_core)
        recon = []
        for f, (_, x, now_open) in enumerate(frames):
            mode = kind if f == 0 else PREDICTED
            held = hold and mode == PREDICTED
            if held:
                now_open = was_open            # hold the last frame: segments stay as they were
            modes = t.modes(mode, was_open, now_open)
            predicted = t.predict(modes, previous)
            r = (x - predicted) / steps
            if held:
                v = np.zeros(len(x), dtype=np.int64)
            else:
                rounding = 0.5 if s.rdo > 0 else s.rounding
                v = (np.sign(r) * np.floor(np.abs(r) + offset + rounding)).astype(np.int64)
                np.clip(v, -INDEX_LIMIT, INDEX_LIMIT, out=v)
            v *= t.coded_mask(now_open)
            base, rice = t.coding(mode)
            self._code_residuals(enc, probs, core, base, rice, r, v, offset, held)
            for seg, (lo, hi) in enumerate(t.segment_slices):
                if hi == lo:
                    continue                   # not carried: no flag (spec, "Packet")
                enc.bit(probs, CTX_SEGMENT_OPEN + seg, int(now_open[seg]))
                if now_open[seg]:
                    base, rice = t.coding(int(modes[lo]))
                    self._code_residuals(enc, probs, range(lo, hi), base, rice, r, v, offset, held)
            previous = reconstruct(predicted, v, steps, offset) * t.coded_mask(now_open)
            recon.append(previous)
            was_open = tuple(now_open)
        data = enc.finish()
        return data, _CoderState(probs, previous, frames[-1][0], q, was_open), recon


def _rdo_choose(probs, base, k, r: float, v: int, offset: float, mu: float) -> int:
    """The index among v and its neighbour towards zero with the smaller D + mu * bits."""
    if v == 0:
        return 0
    towards = v - 1 if v > 0 else v + 1
    best, best_cost = v, None
    for cand in (v, towards):
        recon = 0.0 if cand == 0 else cand - (offset if cand > 0 else -offset)
        cost = 12.0 * (r - recon) ** 2 + mu * entropy.residual_bits(probs, base, k, cand)
        if best_cost is None or cost < best_cost:
            best, best_cost = cand, cost
    return best


def encode_all(settings: EncoderSettings, frames,
               q_schedule: dict[int, int] | None = None) -> tuple[Encoder, list[Packet]]:
    """Encode a whole sequence of FrameParams, flushed; (encoder, packets)."""
    encoder = Encoder(settings, q_schedule)
    packets = []
    for frame in frames:
        packets += encoder.encode(frame)
    packets += encoder.encode(None)
    return encoder, packets


def frames_of(pose: np.ndarray, c: np.ndarray, first_pts: int = 0,
              segments=None) -> list[FrameParams]:
    """FrameParams for arrays pose (n, 4) and c (n, t), pts counting from ``first_pts``;
    ``segments``, if given, holds per frame a tuple of per-segment weights or None."""
    return [FrameParams(first_pts + i, pose[i], c[i], () if segments is None else tuple(segments[i]))
            for i in range(len(pose))]


__all__ = ["Encoder", "EncoderSettings", "encode_all", "frames_of", "stream_file_bytes"]
