"""The facecast bitstream, version 1: stream header, packets, stream file, reference decoder.

This module is the reference implementation of spec/bitstream.md and is written
to be read beside it. A stream is one ``StreamHeader`` and a sequence of
packets; a packet holds 1 to 16 consecutive frames of parameters (pose, the
first ``n_c`` combined weights c, and the weights of each open segment of a
multi-segment model), the first of them intra-coded if the packet is an intra packet. The decoder, like PyAV's, turns one packet into a list of frames::

    decoder = Decoder(header, model)          # refuses a header for another model
    for packet in packets:
        for frame in decoder.decode(packet):  # FrameParams(pts, pose, c, segments)
            ...

Every malformed input raises ``BitstreamError`` whose message names the field; the
decoder never reads or allocates on the strength of a length it has not checked.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from facecast.codec import entropy
from facecast.codec.entropy import BINS_PER_CLASS, RangeDecoder
from facecast.codec.quantise import (MAX_OFFSET_CODE, N_CLASSES, OFFSET_UNIT, RHO, STEP_CODES,
                                     STEP_TABLE, class_of_variance, predicted_class,
                                     reconstruct, rice_bits)
from facecast.errors import BitstreamError
from facecast.params import N_POSE, FrameParams

MAGIC = b"FCST"
VERSION = 1
MAX_FRAMES_PER_PACKET = 16
MAX_PACKET_BYTES = 65535
VALUE_LIMIT = 2.0 ** 40          # |any decoded parameter| must stay below this
PTS_MAX_PREFIX = 40              # Exp-Golomb prefixes of pts and gaps: values below 2**41
PTS_K = 4                        # intra pts: order-4 Exp-Golomb (9 bits to pts 79, 29 at one hour)
Q_MAX_PREFIX = 9
MAX_SEGMENTS = 8                 # segment-weight groups a stream may carry

_FIXED = struct.Struct("<4sB16sHHBBB4B4h4BB")   # the header before the rho table: 45 bytes
# Pose classes share a byte per component: the intra class (8..23) less 8 in the
# high nibble, the predicted class (0..15) in the low one.
POSE_INTRA_CLASS_MIN, POSE_CLASS_SPAN = 8, 16
HEADER_MIN_BYTES = _FIXED.size + 4
# The longest header there can be: 255 c components, and 8 segments of 255.
HEADER_MAX_BYTES = HEADER_MIN_BYTES + 64 + MAX_SEGMENTS * (2 + 64)

# Context layout (spec, "Contexts"): residual contexts of intra frames, then of
# predicted frames (BINS_PER_CLASS per class), then three packet-level groups.
CTX_INTRA = 0
CTX_PRED = N_CLASSES * BINS_PER_CLASS
CTX_GAP = 2 * N_CLASSES * BINS_PER_CLASS
CTX_Q_CHANGE = CTX_GAP + 1
CTX_FRAMES = CTX_Q_CHANGE + 1             # a 4-bit tree: 15 contexts
CTX_SEGMENT_OPEN = CTX_FRAMES + 15        # one per segment: is it open in this frame?
N_CONTEXTS = CTX_SEGMENT_OPEN + MAX_SEGMENTS
_INITIAL_CONTEXTS = (entropy.class_contexts() + entropy.class_contexts()
                     + [entropy.PROB_HALF] * (N_CONTEXTS - CTX_GAP))


def initial_contexts() -> list[int]:
    """Every context at its starting probability: the state an intra packet resets to."""
    return list(_INITIAL_CONTEXTS)


@dataclass(frozen=True)
class Packet:
    """One packet's bytes and what its first byte and payload say about it."""

    data: bytes
    seq: int
    pts: int          # of its first frame
    intra: bool
    n_frames: int
    send_pts: int | None = None   # when the encoder sends it (pts units); default its last frame's

    @property
    def send_time(self) -> int:
        """The pts at which the packet leaves the encoder: never before its last frame."""
        return self.pts + self.n_frames - 1 if self.send_pts is None else self.send_pts

    def __bytes__(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


@dataclass(frozen=True)
class SegmentCoding:
    """How one segment's weights are coded: its step code and a predictor per component."""

    step_code: int
    rho_codes: tuple[int, ...]       # one per coded weight of the segment: n of them

    @property
    def n(self) -> int:
        return len(self.rho_codes)


def _rho_bytes(codes) -> bytes:
    out = bytearray(-(-len(codes) // 4))
    for i, code in enumerate(codes):
        out[i // 4] |= code << (2 * (i % 4))
    return bytes(out)


def _rho_codes(data: bytes, n: int, field: str) -> tuple[int, ...]:
    codes = tuple((data[i // 4] >> (2 * (i % 4))) & 3 for i in range(n))
    if n % 4 and data[-1] >> (2 * (n % 4)):
        raise BitstreamError(f"{field}: unused bits of the last rho byte are not zero")
    return codes


@dataclass(frozen=True)
class StreamHeader:
    """The stream header: what a decoder must know before the first packet (spec table)."""

    model_id: str                                   # 32 hex digits
    rate: Fraction                                  # frames per second; pts counts 1 / rate
    c_step_code: int
    pose_step_codes: tuple[int, int, int, int]
    pose_origin: tuple[int, int, int, int]          # intra pose prediction, in pose steps
    pose_intra_class: tuple[int, int, int, int]
    pose_pred_class: tuple[int, int, int, int]
    offset_code: int
    rho_codes: tuple[int, ...]                      # one per coded c component: n_c of them
    segments: tuple[SegmentCoding, ...] = ()        # one per segment of the model, in order

    @property
    def n_c(self) -> int:
        return len(self.rho_codes)

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def size(self) -> int:
        return HEADER_MIN_BYTES + -(-self.n_c // 4) + sum(2 + -(-s.n // 4) for s in self.segments)

    def to_bytes(self) -> bytes:
        check_header_fields(self)
        body = _FIXED.pack(MAGIC, VERSION, bytes.fromhex(self.model_id), self.rate.numerator,
                           self.rate.denominator, self.n_c, self.n_segments, self.c_step_code,
                           *self.pose_step_codes, *self.pose_origin,
                           *((i - POSE_INTRA_CLASS_MIN) << 4 | p
                             for i, p in zip(self.pose_intra_class, self.pose_pred_class)),
                           self.offset_code) + _rho_bytes(self.rho_codes)
        for s in self.segments:
            body += bytes((s.n, s.step_code)) + _rho_bytes(s.rho_codes)
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def from_bytes(cls, data: bytes) -> "StreamHeader":
        """Parse exactly one header; anything left over is an error."""
        header, used = parse_header(data)
        if used != len(data):
            raise BitstreamError(f"header: {len(data) - used} bytes after the header's CRC")
        return header


def header_size(prefix: bytes) -> int:
    """The whole header's size from as much of its start as is given (magic, version,
    n_segments and each segment's size checked); BitstreamError if the prefix is too
    short to tell."""
    if len(prefix) < _FIXED.size:
        raise BitstreamError(f"header: truncated ({len(prefix)} bytes, at least {HEADER_MIN_BYTES})")
    if prefix[:4] != MAGIC:
        raise BitstreamError(f"magic: {bytes(prefix[:4])!r} is not {MAGIC!r}: not a facecast stream")
    if prefix[4] != VERSION:
        raise BitstreamError(f"version: {prefix[4]}, this decoder reads version {VERSION}")
    n_segments = prefix[26]
    if n_segments > MAX_SEGMENTS:
        raise BitstreamError(f"n_segments: {n_segments}, at most {MAX_SEGMENTS}")
    pos = _FIXED.size + -(-prefix[25] // 4)
    for s in range(n_segments):
        if len(prefix) <= pos:
            raise BitstreamError(f"header: truncated in segment {s} ({len(prefix)} bytes)")
        pos += 2 + -(-prefix[pos] // 4)
    return pos + 4


def parse_header(data: bytes) -> tuple[StreamHeader, int]:
    """(header, bytes used) from the start of ``data``."""
    data = bytes(data[:HEADER_MAX_BYTES])              # the longest header there can be
    size = header_size(data)
    if len(data) < size:
        raise BitstreamError(f"header: truncated ({len(data)} bytes, this one needs {size})")
    body, (crc,) = data[:size - 4], struct.unpack("<I", data[size - 4:size])
    if zlib.crc32(body) != crc:
        raise BitstreamError("crc: the header's CRC-32 does not match its bytes (corrupt)")
    f = _FIXED.unpack(body[:_FIXED.size])
    num, den, n_c = f[3], f[4], f[5]
    pos = _FIXED.size + -(-n_c // 4)
    rho = _rho_codes(body[_FIXED.size:pos], n_c, "rho")
    segments = []
    for s in range(f[6]):
        n, step = body[pos], body[pos + 1]
        end = pos + 2 + -(-n // 4)
        segments.append(SegmentCoding(step, _rho_codes(body[pos + 2:end], n, f"segment[{s}].rho")))
        pos = end
    if num == 0 or den == 0:
        raise BitstreamError(f"rate: {num}/{den} frames per second; both must be at least 1")
    header = StreamHeader(model_id=f[2].hex(), rate=Fraction(num, den), c_step_code=f[7],
                          pose_step_codes=tuple(f[8:12]), pose_origin=tuple(f[12:16]),
                          pose_intra_class=tuple(POSE_INTRA_CLASS_MIN + (b >> 4) for b in f[16:20]),
                          pose_pred_class=tuple(b & 15 for b in f[16:20]),
                          offset_code=f[20], rho_codes=rho, segments=tuple(segments))
    check_header_fields(header)
    return header, size


def _check_ints(name: str, values, lo: int, hi: int) -> None:
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
            raise BitstreamError(f"{name}[{i}]: {v!r} is outside {lo}..{hi}")


def check_header_fields(h: StreamHeader) -> None:
    """Every field of ``h`` in its range (spec table); BitstreamError naming the first that is not."""
    if not (isinstance(h.model_id, str) and len(h.model_id) == 32
            and all(ch in "0123456789abcdef" for ch in h.model_id)):
        raise BitstreamError(f"model_id: {h.model_id!r} is not 32 lowercase hex digits")
    rate = h.rate
    if not isinstance(rate, Fraction) or not (1 <= rate.numerator <= 65535
                                              and 1 <= rate.denominator <= 65535):
        raise BitstreamError(f"rate: {rate!r} must be a fraction num/den with both in 1..65535")
    if not 0 <= h.n_segments <= MAX_SEGMENTS:
        raise BitstreamError(f"n_segments: {h.n_segments}, at most {MAX_SEGMENTS}")
    if not 0 <= h.n_c <= 255:
        raise BitstreamError(f"n_c: {h.n_c} components; at most 255")
    _check_ints("c_step_code", [h.c_step_code], 0, STEP_CODES - 1)
    for name in ("pose_step_codes", "pose_origin", "pose_intra_class", "pose_pred_class"):
        if len(getattr(h, name)) != N_POSE:
            raise BitstreamError(f"{name}: needs {N_POSE} entries")
    _check_ints("pose_step_codes", h.pose_step_codes, 0, STEP_CODES - 1)
    _check_ints("pose_origin", h.pose_origin, -32768, 32767)
    _check_ints("pose_intra_class", h.pose_intra_class, POSE_INTRA_CLASS_MIN,
                POSE_INTRA_CLASS_MIN + POSE_CLASS_SPAN - 1)
    _check_ints("pose_pred_class", h.pose_pred_class, 0, POSE_CLASS_SPAN - 1)
    _check_ints("offset_code", [h.offset_code], 0, MAX_OFFSET_CODE)
    _check_ints("rho_codes", h.rho_codes, 0, len(RHO) - 1)
    for s, seg in enumerate(h.segments):
        if not isinstance(seg, SegmentCoding):
            raise BitstreamError(f"segments[{s}]: must be a SegmentCoding")
        if not 0 <= seg.n <= 255:
            raise BitstreamError(f"segment[{s}].n: {seg.n} weights; 0..255")
        _check_ints(f"segment[{s}].step_code", [seg.step_code], 0, STEP_CODES - 1)
        _check_ints(f"segment[{s}].rho", seg.rho_codes, 0, len(RHO) - 1)


# ---------------------------------------------------------------- per-stream tables


@dataclass(frozen=True, eq=False)
class StreamTables:
    """What the header and the model's variances fix for the whole stream, per component.

    Components are ordered pose (4), c (n_c), then each segment's weights, as in
    every packet; ``segment_slices`` says where each segment's run lies.
    """

    header: StreamHeader
    step_codes: np.ndarray       # (n,) int: base step codes
    rho: np.ndarray              # (n,) float64 predictor coefficients
    intra_origin: np.ndarray     # (n,) float64: the prediction of an intra frame
    intra_base: tuple[int, ...]  # context index of each component's class, intra frames
    pred_base: tuple[int, ...]   # ... predicted frames
    intra_rice: tuple[int, ...]
    pred_rice: tuple[int, ...]
    offset: float
    segment_slices: tuple[tuple[int, int], ...] = ()

    @property
    def n_core(self) -> int:
        """Pose and c: the components every frame carries."""
        return N_POSE + self.header.n_c

    @classmethod
    def of(cls, header: StreamHeader, variances: np.ndarray,
           segment_variances=()) -> "StreamTables":
        n_c = header.n_c
        variances = np.asarray(variances, dtype=np.float64)
        if n_c > len(variances):
            raise BitstreamError(f"n_c: the stream codes {n_c} components, the model has {len(variances)}")
        if header.n_segments > len(segment_variances):
            raise BitstreamError(f"n_segments: the stream codes {header.n_segments} segments, "
                                 f"the model has {len(segment_variances)}")
        c_step = float(STEP_TABLE[header.c_step_code])
        c_intra = [class_of_variance(float(v), c_step) for v in variances[:n_c]]
        intra = list(header.pose_intra_class) + c_intra
        pred = list(header.pose_pred_class) + [predicted_class(z, r) for z, r in
                                               zip(c_intra, header.rho_codes)]
        codes = list(header.pose_step_codes) + [header.c_step_code] * n_c
        rho = [1.0] * N_POSE + [RHO[r] for r in header.rho_codes]
        slices, start = [], N_POSE + n_c
        for s, seg in enumerate(header.segments):
            seg_var = np.asarray(segment_variances[s], dtype=np.float64).ravel()
            if seg.n > len(seg_var):
                raise BitstreamError(f"segment[{s}].n: the stream codes {seg.n} weights, "
                                     f"the model's segment has {len(seg_var)}")
            step = float(STEP_TABLE[seg.step_code])
            seg_intra = [class_of_variance(float(v), step) for v in seg_var[:seg.n]]
            intra += seg_intra
            pred += [predicted_class(z, r) for z, r in zip(seg_intra, seg.rho_codes)]
            codes += [seg.step_code] * seg.n
            rho += [RHO[r] for r in seg.rho_codes]
            slices.append((start, start + seg.n))
            start += seg.n
        codes = np.array(codes, dtype=np.int64)
        origin = np.zeros(len(codes))
        origin[:N_POSE] = np.array(header.pose_origin, dtype=np.float64) * STEP_TABLE[codes[:N_POSE]]
        return cls(header=header, step_codes=codes, rho=np.array(rho), intra_origin=origin,
                   intra_base=tuple(CTX_INTRA + BINS_PER_CLASS * z for z in intra),
                   pred_base=tuple(CTX_PRED + BINS_PER_CLASS * z for z in pred),
                   intra_rice=tuple(rice_bits(z) for z in intra),
                   pred_rice=tuple(rice_bits(z) for z in pred),
                   offset=header.offset_code / OFFSET_UNIT, segment_slices=tuple(slices))

    def predicted_mask(self, first_intra: bool, was_open, now_open) -> np.ndarray:
        """Which components of a frame are predicted from the previous frame.

        Pose and c are, except in an intra packet's first frame; a segment's
        weights are only if the segment is open now and was open in the frame
        before (else its first open frame starts from zero, coded as intra)."""
        mask = np.full(len(self.step_codes), not first_intra)
        for (lo, hi), was, now in zip(self.segment_slices, was_open, now_open):
            mask[lo:hi] = (not first_intra) and was and now
        return mask

    def coded_mask(self, now_open) -> np.ndarray:
        """Which components a frame carries: pose, c, and the weights of open segments."""
        mask = np.ones(len(self.step_codes), bool)
        for (lo, hi), now in zip(self.segment_slices, now_open):
            mask[lo:hi] = now
        return mask

    def steps(self, q: int) -> np.ndarray:
        """Every component's step in a packet with quantiser offset ``q``."""
        codes = self.step_codes + q
        if codes.min() < 0 or codes.max() >= STEP_CODES:
            raise BitstreamError(f"q: offset {q} takes a step code outside 0..{STEP_CODES - 1}")
        return STEP_TABLE[codes]


def component_names(n_c: int, segment_sizes=()) -> list[str]:
    return (["pose.a", "pose.b", "pose.tx", "pose.ty"] + [f"c[{i}]" for i in range(n_c)]
            + [f"segment[{s}][{i}]" for s, n in enumerate(segment_sizes) for i in range(n)])


def segment_variances_of(model) -> tuple:
    """The per-segment weight variances of a model (empty for a whole-face model)."""
    return tuple(getattr(model, "segment_variances", None) or ())


# ---------------------------------------------------------------- the reference decoder


@dataclass
class _State:
    """What a predicted packet decodes from: the state its predecessor left."""

    contexts: list[int]
    previous: np.ndarray       # the last frame's reconstruction, pose, c, segments (0 if closed)
    last_pts: int
    q: int
    next_seq: int
    was_open: tuple[bool, ...] = ()   # each segment's flag in the last frame


class Decoder:
    """Packets in, frames out, for one stream of one model.

    ``model`` is anything with ``model_id`` and ``combined_variances`` (a Model), and
    ``segment_variances`` (one array per segment) if the stream carries segments.
    After a rejected or lost packet the decoder discards predicted packets until
    the next intra packet, each with a BitstreamError saying so.
    """

    def __init__(self, header: StreamHeader | bytes, model) -> None:
        if not isinstance(header, StreamHeader):
            header = StreamHeader.from_bytes(header)
        if header.model_id != model.model_id:
            raise BitstreamError(f"model_id: the stream is for model {header.model_id}, "
                                 f"this decoder holds model {model.model_id}")
        self.header = header
        self.tables = StreamTables.of(header, model.combined_variances, segment_variances_of(model))
        self.names = component_names(header.n_c, [s.n for s in header.segments])
        self._state: _State | None = None

    @property
    def synchronised(self) -> bool:
        """True once an intra packet has been decoded and no packet since was lost or bad."""
        return self._state is not None

    def decode(self, packet: bytes | Packet | None) -> list[FrameParams]:
        """The frames of one packet. ``None`` (PyAV's flush) returns no frames."""
        if packet is None:
            return []
        data = bytes(packet)
        state, self._state = self._state, None       # any error below leaves it unsynchronised
        frames, self._state = self._decode(data, state)
        return frames

    def _decode(self, data: bytes, state: _State | None) -> tuple[list[FrameParams], _State]:
        if not data:
            raise BitstreamError("packet: empty")
        if len(data) > MAX_PACKET_BYTES:
            raise BitstreamError(f"packet: {len(data)} bytes, at most {MAX_PACKET_BYTES}")
        intra, seq = bool(data[0] >> 7), data[0] & 0x7F
        if not intra:
            if state is None:
                raise BitstreamError(f"intra: packet {seq} is predicted and the decoder has no "
                                     "state to predict from; waiting for an intra packet")
            if seq != state.next_seq:
                lost = (seq - state.next_seq) % 128
                raise BitstreamError(f"seq: expected {state.next_seq}, got {seq} ({lost} packets "
                                     "lost or out of order); waiting for an intra packet")
        t = self.tables
        dec = RangeDecoder(data, 1, len(data))
        if intra:
            probs = initial_contexts()
            pts = entropy.decode_exp_golomb_k(dec, PTS_K, PTS_MAX_PREFIX, "pts")
            q = entropy.decode_signed(dec, Q_MAX_PREFIX, "q")
            previous = t.intra_origin
            was_open = (False,) * len(t.segment_slices)
        else:
            probs = state.contexts                    # the state is consumed, not shared
            gap = 0
            if dec.bit(probs, CTX_GAP):
                gap = 1 + entropy.decode_exp_golomb(dec, PTS_MAX_PREFIX, "gap")
            pts = state.last_pts + 1 + gap
            q = state.q
            if dec.bit(probs, CTX_Q_CHANGE):
                q += entropy.decode_signed(dec, Q_MAX_PREFIX, "q")
            previous = state.previous
            was_open = state.was_open
        n_frames = entropy.decode_tree(dec, probs, CTX_FRAMES, 4) + 1
        steps = t.steps(q)
        names = self.names
        frames = []
        for f in range(n_frames):
            first_intra = intra and f == 0
            v = np.zeros(len(names), dtype=np.int64)
            core = t.n_core
            base = t.intra_base if first_intra else t.pred_base
            rice = t.intra_rice if first_intra else t.pred_rice
            for j in range(core):
                v[j] = entropy.decode_residual(dec, probs, base[j], rice[j], names[j])
            now_open = []
            for s, (lo, hi) in enumerate(t.segment_slices):
                # A segment the stream does not carry (n = 0) has no flag: never open.
                is_open = hi > lo and bool(dec.bit(probs, CTX_SEGMENT_OPEN + s))
                now_open.append(is_open)
                if is_open:
                    predicted_run = not first_intra and was_open[s]
                    base = t.pred_base if predicted_run else t.intra_base
                    rice = t.pred_rice if predicted_run else t.intra_rice
                    for j in range(lo, hi):
                        v[j] = entropy.decode_residual(dec, probs, base[j], rice[j], names[j])
            mask = t.predicted_mask(first_intra, was_open, now_open)
            predicted = np.where(mask, t.rho * previous, t.intra_origin)
            previous = reconstruct(predicted, v, steps, t.offset) * t.coded_mask(now_open)
            if not np.all(np.abs(previous) < VALUE_LIMIT):
                j = int(np.argmax(~(np.abs(previous) < VALUE_LIMIT)))
                raise BitstreamError(f"{names[j]}: frame {pts + f} decodes to "
                                     f"{previous[j]!r}, outside +-2**40")
            was_open = tuple(now_open)
            segments = tuple(previous[lo:hi].copy() if o else None
                             for (lo, hi), o in zip(t.segment_slices, now_open))
            frames.append(FrameParams(pts + f, previous[:N_POSE].copy(),
                                      previous[N_POSE:core].copy(), segments))
        dec.finish(1)
        return frames, _State(probs, previous, pts + n_frames - 1, q, (seq + 1) % 128, was_open)


# ---------------------------------------------------------------- the stream file


def _uvarint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def stream_bytes(header: StreamHeader, packets) -> bytes:
    """A stream file's bytes: the header, then each packet after its LEB128 length."""
    out = bytearray(header.to_bytes())
    for p in packets:
        data = bytes(p)
        if not 1 <= len(data) <= MAX_PACKET_BYTES:
            raise BitstreamError(f"packet: {len(data)} bytes; a stream file holds 1..{MAX_PACKET_BYTES}")
        out += _uvarint(len(data)) + data
    return bytes(out)


def write_stream(path: str | os.PathLike, header: StreamHeader, packets) -> int:
    """Write a stream file (atomically: an exclusive temporary file beside it, renamed, so
    a planted symlink is never followed); returns its size in bytes."""
    from facecast.files import write_bytes

    path = Path(path)
    data = stream_bytes(header, packets)
    try:
        write_bytes(path, data)
    except OSError as exc:
        raise BitstreamError(f"{path}: cannot write stream: {exc.strerror or exc}") from None
    return len(data)


def split_stream(data: bytes, where: str = "stream") -> tuple[StreamHeader, list[bytes]]:
    """(header, packets) of a stream file's bytes; errors name ``where``."""
    try:
        header, pos = parse_header(data)
    except BitstreamError as exc:
        raise BitstreamError(f"{where}: {exc}") from None
    packets = []
    n = len(data)
    while pos < n:
        length, shift, start = 0, 0, pos
        while True:
            if pos >= n:
                raise BitstreamError(f"{where}: packet {len(packets)}: length truncated at byte {start}")
            byte = data[pos]
            pos += 1
            length |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
            if shift >= 21:
                raise BitstreamError(f"{where}: packet {len(packets)}: length field longer than 3 bytes")
        if not 1 <= length <= MAX_PACKET_BYTES:
            raise BitstreamError(f"{where}: packet {len(packets)}: length {length}, "
                                 f"must be 1..{MAX_PACKET_BYTES}")
        if pos + length > n:
            raise BitstreamError(f"{where}: packet {len(packets)}: {length} bytes promised, "
                                 f"{n - pos} left in the file (truncated)")
        packets.append(bytes(data[pos:pos + length]))
        pos += length
    return header, packets


# The largest stream file read_stream reads (spec/model.md, "Limits"): an hour at
# 2 kbit/s is 0.9 MB. A larger file, or one that is not a regular file (a FIFO,
# /dev/zero, a directory), is refused before it is read.
MAX_STREAM_FILE_BYTES = 64 << 20


def read_stream(path: str | os.PathLike, max_bytes: int | None = None) -> tuple[StreamHeader, list[bytes]]:
    """(header, packets) of a stream file: a regular file of at most ``max_bytes``
    (default MAX_STREAM_FILE_BYTES)."""
    from facecast.files import read_regular

    path = Path(path)
    try:
        data = read_regular(path, MAX_STREAM_FILE_BYTES if max_bytes is None else max_bytes,
                            "MAX_STREAM_FILE_BYTES")
    except OSError as exc:
        raise BitstreamError(f"{path}: cannot read stream: {exc.strerror or exc}") from None
    return split_stream(data, str(path))


__all__ = ["MAGIC", "VERSION", "N_POSE", "MAX_FRAMES_PER_PACKET", "MAX_PACKET_BYTES",
           "MAX_SEGMENTS", "FrameParams", "Packet", "SegmentCoding", "StreamHeader", "StreamTables",
           "Decoder", "segment_variances_of",
           "parse_header", "header_size", "initial_contexts", "stream_bytes", "write_stream",
           "split_stream", "read_stream", "component_names", "MAX_STREAM_FILE_BYTES"]
