"""The facecast bitstream, versions 1 and 2: stream header, packets, stream file, reference decoder.

This module is the reference implementation of spec/bitstream.md and is written
to be read beside it. A stream is one ``StreamHeader`` and a sequence of
packets; a packet holds 1 to 16 consecutive frames of parameters (pose, the
first ``n_c`` combined weights c, and the weights of each open segment of a
multi-segment model). Its first frame is coded on its own (an intra packet),
from the frame before it (a predicted packet), or, in a version-2 stream, from
the last frame of the last intra packet (a long-term packet), which a decoder
still holds after losing the packets in between. The decoder, like PyAV's,
turns one packet into a list of frames::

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
from dataclasses import dataclass, replace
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
VERSION = 2                      # the newest version written and read; version 1 is read too
VERSIONS = (1, 2)
MAX_FRAMES_PER_PACKET = 16
MAX_PACKET_BYTES = 65535
VALUE_LIMIT = 2.0 ** 40          # |any decoded parameter| must stay below this
PTS_MAX_PREFIX = 40              # Exp-Golomb prefixes of pts and gaps: values below 2**41
PTS_K = 4                        # intra pts: order-4 Exp-Golomb (9 bits to pts 79, 29 at one hour)
Q_MAX_PREFIX = 9
MAX_SEGMENTS = 8                 # segment-weight groups a stream may carry
# K of a version-2 header, in packets: at most 128, so that seq (mod 128) tells a
# long-term packet's distance from its reference.
MIN_REF_SPACING, MAX_REF_SPACING = 2, 128
# The two fixed-probability decisions of a version-2 predicted packet (spec, "Packet"):
# P(long-term) and P(the long-term packet is regular), in units of 2**-16. Fixed,
# not adaptive: a decoder reads them before it knows whether it holds any state.
P_LONG_TERM = 64512              # 63/64: nearly every predicted packet is long-term
P_REGULAR = 64512                # 63/64: its frame count, pts and q are the expected ones

_FIXED = struct.Struct("<4sB16sHHBBB4B4h4BB")   # the header before the rho table: 45 bytes
# Pose classes share a byte per component: the intra class (8..23) less 8 in the
# high nibble, the predicted class (0..15) in the low one.
POSE_INTRA_CLASS_MIN, POSE_CLASS_SPAN = 8, 16
HEADER_MIN_BYTES = _FIXED.size + 4
# The version-2 extension: ref_spacing, four pose classes, then the long-term rho tables.
_LONG_TERM_FIXED = 5
# The longest header there can be: 255 c components, and 8 segments of 255, version 2.
HEADER_MAX_BYTES = HEADER_MIN_BYTES + 64 + MAX_SEGMENTS * (2 + 64) + _LONG_TERM_FIXED + 64 \
    + MAX_SEGMENTS * 64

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
    repeat: bool = False          # an intra packet sent again, unchanged (version 2: a loss's insurance)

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
class LongTermCoding:
    """Version 2: how long-term packets predict from the last intra packet's last frame.

    ``ref_spacing`` is K (spec, "Long-term prediction"): intra packets are at least K
    packets apart, and a long-term packet comes fewer than K packets after its
    reference, so a decoder tells from ``seq`` alone whether it holds that reference.
    """

    ref_spacing: int
    pose_classes: tuple[int, int, int, int]         # each pose residual's class in long-term mode
    rho_codes: tuple[int, ...]                      # one per coded c component: n_c of them
    segment_rho_codes: tuple[tuple[int, ...], ...] = ()   # one tuple per segment, n_s each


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
    long_term: LongTermCoding | None = None         # version 2; None: a version-1 stream

    @property
    def version(self) -> int:
        """1 without long-term prediction (any decoder of either version reads it), else 2."""
        return 1 if self.long_term is None else 2

    @property
    def n_c(self) -> int:
        return len(self.rho_codes)

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    @property
    def size(self) -> int:
        size = HEADER_MIN_BYTES + -(-self.n_c // 4) + sum(2 + -(-s.n // 4) for s in self.segments)
        if self.long_term is not None:
            size += _LONG_TERM_FIXED + -(-self.n_c // 4) + sum(-(-s.n // 4) for s in self.segments)
        return size

    def to_bytes(self) -> bytes:
        check_header_fields(self)
        body = _FIXED.pack(MAGIC, self.version, bytes.fromhex(self.model_id), self.rate.numerator,
                           self.rate.denominator, self.n_c, self.n_segments, self.c_step_code,
                           *self.pose_step_codes, *self.pose_origin,
                           *((i - POSE_INTRA_CLASS_MIN) << 4 | p
                             for i, p in zip(self.pose_intra_class, self.pose_pred_class)),
                           self.offset_code) + _rho_bytes(self.rho_codes)
        for s in self.segments:
            body += bytes((s.n, s.step_code)) + _rho_bytes(s.rho_codes)
        lt = self.long_term
        if lt is not None:
            body += bytes((lt.ref_spacing, *lt.pose_classes)) + _rho_bytes(lt.rho_codes)
            for codes in lt.segment_rho_codes:
                body += _rho_bytes(codes)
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
    if prefix[4] not in VERSIONS:
        raise BitstreamError(f"version: {prefix[4]}, this decoder reads versions 1 and {VERSION}")
    n_segments = prefix[26]
    if n_segments > MAX_SEGMENTS:
        raise BitstreamError(f"n_segments: {n_segments}, at most {MAX_SEGMENTS}")
    n_c = prefix[25]
    pos = _FIXED.size + -(-n_c // 4)
    extension = _LONG_TERM_FIXED + -(-n_c // 4)
    for s in range(n_segments):
        if len(prefix) <= pos:
            raise BitstreamError(f"header: truncated in segment {s} ({len(prefix)} bytes)")
        extension += -(-prefix[pos] // 4)
        pos += 2 + -(-prefix[pos] // 4)
    return pos + (extension if prefix[4] == 2 else 0) + 4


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
    if f[1] == 2:
        header = replace(header, long_term=_parse_long_term(body, pos, n_c, segments))
    return header, size


def _parse_long_term(body: bytes, pos: int, n_c: int, segments) -> LongTermCoding:
    """The version-2 extension of a header body that starts at ``pos`` (checks H12..H15)."""
    spacing, classes = body[pos], tuple(body[pos + 1:pos + 5])
    if not MIN_REF_SPACING <= spacing <= MAX_REF_SPACING:
        raise BitstreamError(f"ref_spacing: {spacing}, must be {MIN_REF_SPACING}..{MAX_REF_SPACING}")
    for j, z in enumerate(classes):
        if z >= N_CLASSES:
            raise BitstreamError(f"pose_ltr_class[{j}]: {z}, classes are 0..{N_CLASSES - 1}")
    pos += _LONG_TERM_FIXED
    end = pos + -(-n_c // 4)
    rho = _rho_codes(body[pos:end], n_c, "ltr_rho")
    seg_rho = []
    for s, seg in enumerate(segments):
        pos, end = end, end + -(-seg.n // 4)
        seg_rho.append(_rho_codes(body[pos:end], seg.n, f"segment[{s}].ltr_rho"))
    return LongTermCoding(spacing, classes, rho, tuple(seg_rho))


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
    lt = h.long_term
    if lt is None:
        return
    if not isinstance(lt, LongTermCoding):
        raise BitstreamError("long_term: must be a LongTermCoding or None")
    _check_ints("ref_spacing", [lt.ref_spacing], MIN_REF_SPACING, MAX_REF_SPACING)
    if len(lt.pose_classes) != N_POSE:
        raise BitstreamError(f"pose_ltr_class: needs {N_POSE} entries")
    _check_ints("pose_ltr_class", lt.pose_classes, 0, N_CLASSES - 1)
    if len(lt.rho_codes) != h.n_c:
        raise BitstreamError(f"ltr_rho: {len(lt.rho_codes)} codes for {h.n_c} c components")
    _check_ints("ltr_rho", lt.rho_codes, 0, len(RHO) - 1)
    if len(lt.segment_rho_codes) != h.n_segments:
        raise BitstreamError(f"segment ltr_rho: {len(lt.segment_rho_codes)} tables for "
                             f"{h.n_segments} segments")
    for s, (seg, codes) in enumerate(zip(h.segments, lt.segment_rho_codes)):
        if len(codes) != seg.n:
            raise BitstreamError(f"segment[{s}].ltr_rho: {len(codes)} codes for {seg.n} weights")
        _check_ints(f"segment[{s}].ltr_rho", codes, 0, len(RHO) - 1)


# ---------------------------------------------------------------- per-stream tables

# The mode of a coded residual (spec, "Terms"): what its prediction is.
INTRA, PREDICTED, LONG_TERM = 0, 1, 2


@dataclass(frozen=True, eq=False)
class StreamTables:
    """What the header and the model's variances fix for the whole stream, per component.

    Components are ordered pose (4), c (n_c), then each segment's weights, as in
    every packet; ``segment_slices`` says where each segment's run lies. The
    long-term columns (version 2) repeat the predicted ones in a version-1 stream,
    which never uses them.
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
    ltr_rho: np.ndarray | None = None        # (n,) long-term predictor coefficients
    ltr_base: tuple[int, ...] = ()           # context index of each long-term class
    ltr_rice: tuple[int, ...] = ()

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
        lt = header.long_term
        c_step = float(STEP_TABLE[header.c_step_code])
        c_intra = [class_of_variance(float(v), c_step) for v in variances[:n_c]]
        intra = list(header.pose_intra_class) + c_intra
        pred = list(header.pose_pred_class) + [predicted_class(z, r) for z, r in
                                               zip(c_intra, header.rho_codes)]
        codes = list(header.pose_step_codes) + [header.c_step_code] * n_c
        rho = [1.0] * N_POSE + [RHO[r] for r in header.rho_codes]
        if lt is not None:
            ltr = list(lt.pose_classes) + [predicted_class(z, r) for z, r in zip(c_intra, lt.rho_codes)]
            ltr_rho = [1.0] * N_POSE + [RHO[r] for r in lt.rho_codes]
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
            if lt is not None:
                ltr += [predicted_class(z, r) for z, r in zip(seg_intra, lt.segment_rho_codes[s])]
                ltr_rho += [RHO[r] for r in lt.segment_rho_codes[s]]
            slices.append((start, start + seg.n))
            start += seg.n
        if lt is None:
            ltr, ltr_rho = pred, rho
        codes = np.array(codes, dtype=np.int64)
        origin = np.zeros(len(codes))
        origin[:N_POSE] = np.array(header.pose_origin, dtype=np.float64) * STEP_TABLE[codes[:N_POSE]]
        return cls(header=header, step_codes=codes, rho=np.array(rho), intra_origin=origin,
                   intra_base=tuple(CTX_INTRA + BINS_PER_CLASS * z for z in intra),
                   pred_base=tuple(CTX_PRED + BINS_PER_CLASS * z for z in pred),
                   intra_rice=tuple(rice_bits(z) for z in intra),
                   pred_rice=tuple(rice_bits(z) for z in pred),
                   offset=header.offset_code / OFFSET_UNIT, segment_slices=tuple(slices),
                   ltr_rho=np.array(ltr_rho),
                   # Long-term residuals share the predicted-mode contexts, by class.
                   ltr_base=tuple(CTX_PRED + BINS_PER_CLASS * z for z in ltr),
                   ltr_rice=tuple(rice_bits(z) for z in ltr))

    def coding(self, mode: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(context base, raw bits) of every component's residual in ``mode``."""
        if mode == INTRA:
            return self.intra_base, self.intra_rice
        if mode == PREDICTED:
            return self.pred_base, self.pred_rice
        return self.ltr_base, self.ltr_rice

    def modes(self, frame_mode: int, was_open, now_open) -> np.ndarray:
        """Each component's mode in a frame whose pose and c are in ``frame_mode``.

        A segment's weights take the frame's mode if the segment is open now and was
        open in the frame predicted from (the frame before, or the reference); else
        (a segment that has just opened, or an intra frame) they are intra."""
        modes = np.full(len(self.step_codes), frame_mode, dtype=np.int8)
        for (lo, hi), was, now in zip(self.segment_slices, was_open, now_open):
            modes[lo:hi] = frame_mode if (was and now) else INTRA
        return modes

    def predict(self, modes: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Each component's prediction: rho x previous, ltr_rho x reference, or the origin.

        ``previous`` is the frame predicted from: the one before, or the reference."""
        return np.where(modes == PREDICTED, self.rho * previous,
                        np.where(modes == LONG_TERM, self.ltr_rho * previous, self.intra_origin))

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


def expected_pts(reference_last_pts: int, reference_frames: int, distance: int) -> int:
    """Where a regular long-term packet ``distance`` packets after its reference starts:
    as if every packet since held as many frames as the reference packet."""
    return reference_last_pts + 1 + (distance - 1) * reference_frames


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
    concealed: bool = False           # decoded from a guessed reference (Decoder conceal=True)


@dataclass(frozen=True, eq=False)
class Reference:
    """The long-term reference (version 2): the last frame of the last intra packet decoded."""

    values: np.ndarray         # its reconstruction, pose, c, segments (0 if closed)
    last_pts: int
    n_frames: int              # of its packet
    q: int
    seq: int
    was_open: tuple[bool, ...] = ()
    concealed: bool = False    # a guess standing in for a lost intra packet (conceal=True)


class Decoder:
    """Packets in, frames out, for one stream of one model.

    ``model`` is anything with ``model_id`` and ``combined_variances`` (a Model), and
    ``segment_variances`` (one array per segment) if the stream carries segments.
    After a rejected or lost packet the decoder discards predicted packets until
    the next intra packet, each with a BitstreamError saying so; long-term packets
    (version 2) still decode if the decoder holds their reference, the last intra
    packet, which it tells from ``seq``.

    A transport that knows 128 or more packets in a row were lost (so that ``seq``,
    counting mod 128, cannot tell) calls ``reset()``.

    ``conceal=True`` (not normative; spec, "Concealment"): a long-term packet whose
    reference was lost is decoded from a guess at it instead of being rejected: the
    last frame decoded exactly, placed where the lost intra packet would have been if
    intra packets came every ``ref_spacing`` packets. Only the components predicted
    from the reference (pose and the slowest c) are then wrong, by how far they moved
    since that frame. ``last_concealed`` says whether the last ``decode`` did so, and
    ``concealed_frames`` counts the frames.
    """

    def __init__(self, header: StreamHeader | bytes, model, conceal: bool = False) -> None:
        if not isinstance(header, StreamHeader):
            header = StreamHeader.from_bytes(header)
        if header.model_id != model.model_id:
            raise BitstreamError(f"model_id: the stream is for model {header.model_id}, "
                                 f"this decoder holds model {model.model_id}")
        self.header = header
        self.tables = StreamTables.of(header, model.combined_variances, segment_variances_of(model))
        self.names = component_names(header.n_c, [s.n for s in header.segments])
        self._state: _State | None = None
        self.reference: Reference | None = None
        self.conceal = conceal
        self._last_exact: tuple[np.ndarray, tuple[bool, ...]] | None = None   # for the guess
        self.last_concealed = False
        self.concealed_frames = 0

    @property
    def synchronised(self) -> bool:
        """True once an intra packet has been decoded and no packet since was lost or bad."""
        return self._state is not None

    def reset(self) -> None:
        """Forget every packet decoded: the next packet must be intra."""
        self._state = None
        self.reference = None
        self._last_exact = None

    def decode(self, packet: bytes | Packet | None) -> list[FrameParams]:
        """The frames of one packet. ``None`` (PyAV's flush) returns no frames."""
        if packet is None:
            return []
        data = bytes(packet)
        state, self._state = self._state, None       # any error below leaves it unsynchronised
        self.last_concealed = False
        frames, self._state, reference = self._decode(data, state)
        if reference is not None:          # an intra packet's, or a guess standing in for one
            self.reference = reference
        if self._state.concealed:
            self.last_concealed = True
            self.concealed_frames += len(frames)
        elif frames:
            self._last_exact = (self._state.previous, self._state.was_open)
        return frames

    def _check_chain(self, state: _State | None, seq: int) -> None:
        """Checks P3 and P4: a predicted packet continues the packet just before it."""
        if state is None:
            raise BitstreamError(f"intra: packet {seq} is predicted and the decoder has no "
                                 "state to predict from; waiting for an intra packet")
        if seq != state.next_seq:
            lost = (seq - state.next_seq) % 128
            raise BitstreamError(f"seq: expected {state.next_seq}, got {seq} ({lost} packets "
                                 "lost or out of order); waiting for an intra packet")

    def _reference_for(self, seq: int) -> tuple[Reference, int]:
        """(reference, distance in packets) of a long-term packet: check L1 (or, concealing,
        a guess at the reference L1 would find lost)."""
        ref = self.reference
        spacing = self.header.long_term.ref_spacing
        if ref is not None and 1 <= (seq - ref.seq) % 128 < spacing:
            return ref, (seq - ref.seq) % 128
        guess = self._guessed_reference(seq) if self.conceal else None
        if guess is not None:
            return guess, (seq - guess.seq) % 128
        if ref is None:
            raise BitstreamError(f"reference: long-term packet {seq}, and no intra packet has "
                                 "been decoded to predict from; waiting for an intra packet")
        distance = (seq - ref.seq) % 128
        raise BitstreamError(f"reference: long-term packet {seq} is {distance} packets after "
                             f"the last intra packet decoded ({ref.seq}), so its own reference "
                             f"(fewer than {spacing} before it) was lost; waiting for an intra packet")

    def _guessed_reference(self, seq: int) -> Reference | None:
        """A stand-in for the lost reference of long-term packet ``seq`` (conceal=True):
        the last frame decoded exactly, where a regular cadence puts the lost intra."""
        ref, spacing = self.reference, self.header.long_term.ref_spacing
        if ref is None or self._last_exact is None:
            return None
        behind = (seq - ref.seq) % 128 % spacing       # packets after the lost intra
        if behind == 0:
            return None                    # this packet would have been intra: no cadence
        jumped = (seq - ref.seq) % 128 - behind        # packets from the known to the lost intra
        values, was_open = self._last_exact
        return Reference(values, ref.last_pts + jumped * ref.n_frames, ref.n_frames, ref.q,
                         (seq - behind) % 128, was_open, concealed=True)

    def _decode(self, data: bytes, state: _State | None
                ) -> tuple[list[FrameParams], _State, Reference | None]:
        if not data:
            raise BitstreamError("packet: empty")
        if len(data) > MAX_PACKET_BYTES:
            raise BitstreamError(f"packet: {len(data)} bytes, at most {MAX_PACKET_BYTES}")
        intra, seq = bool(data[0] >> 7), data[0] & 0x7F
        version_2 = self.header.long_term is not None
        if not intra and not version_2:
            self._check_chain(state, seq)
        t = self.tables
        dec = RangeDecoder(data, 1, len(data))
        long_term = concealed = False
        guess = None
        if intra:
            probs = initial_contexts()
            pts = entropy.decode_exp_golomb_k(dec, PTS_K, PTS_MAX_PREFIX, "pts")
            q = entropy.decode_signed(dec, Q_MAX_PREFIX, "q")
            previous = t.intra_origin
            was_open = (False,) * len(t.segment_slices)
        elif version_2 and dec.fixed(P_LONG_TERM) == 0:
            long_term = True
            ref, distance = self._reference_for(seq)
            concealed = ref.concealed
            guess = ref if ref is not self.reference else None      # kept if the packet decodes
            probs = initial_contexts()
            # A regular packet keeps its reference's q: an encoder coarsens an interval by
            # coarsening its intra packet, at no cost in the packets after it.
            pts, q = expected_pts(ref.last_pts, ref.n_frames, distance), ref.q
            regular = dec.fixed(P_REGULAR) == 0
            if not regular:
                pts += entropy.decode_signed(dec, PTS_MAX_PREFIX, "pts")
                if pts <= ref.last_pts:
                    raise BitstreamError(f"pts: long-term packet {seq} starts at pts {pts}, not "
                                         f"after its reference's last frame ({ref.last_pts})")
                q += entropy.decode_signed(dec, Q_MAX_PREFIX, "q")
            previous, was_open = ref.values, ref.was_open
        else:
            if version_2:
                self._check_chain(state, seq)
            probs = state.contexts                    # the state is consumed, not shared
            concealed = state.concealed
            gap = 0
            if dec.bit(probs, CTX_GAP):
                gap = 1 + entropy.decode_exp_golomb(dec, PTS_MAX_PREFIX, "gap")
            pts = state.last_pts + 1 + gap
            q = state.q
            if dec.bit(probs, CTX_Q_CHANGE):
                q += entropy.decode_signed(dec, Q_MAX_PREFIX, "q")
            previous = state.previous
            was_open = state.was_open
        if long_term and regular:
            n_frames = ref.n_frames
        else:
            n_frames = entropy.decode_tree(dec, probs, CTX_FRAMES, 4) + 1
        steps = t.steps(q)
        names = self.names
        frames = []
        first_mode = INTRA if intra else LONG_TERM if long_term else PREDICTED
        for f in range(n_frames):
            mode = first_mode if f == 0 else PREDICTED
            v = np.zeros(len(names), dtype=np.int64)
            core = t.n_core
            base, rice = t.coding(mode)
            for j in range(core):
                v[j] = entropy.decode_residual(dec, probs, base[j], rice[j], names[j])
            now_open = []
            for s, (lo, hi) in enumerate(t.segment_slices):
                # A segment the stream does not carry (n = 0) has no flag: never open.
                is_open = hi > lo and bool(dec.bit(probs, CTX_SEGMENT_OPEN + s))
                now_open.append(is_open)
                if is_open:
                    # the segment's mode (ChannelTables.modes): the frame's if it was open
                    # in the frame predicted from, else intra
                    base, rice = t.coding(mode if was_open[s] else INTRA)
                    for j in range(lo, hi):
                        v[j] = entropy.decode_residual(dec, probs, base[j], rice[j], names[j])
            predicted = t.predict(t.modes(mode, was_open, now_open), previous)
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
        last_pts = pts + n_frames - 1
        reference = Reference(previous, last_pts, n_frames, q, seq, was_open) if intra else guess
        return frames, _State(probs, previous, last_pts, q, (seq + 1) % 128, was_open,
                              concealed), reference


# ---------------------------------------------------------------- the stream file


def uleb128(n: int) -> bytes:
    """Unsigned LEB128, shortest form: 7 bits a byte, least significant group first, bit 7
    set on every byte but the last (the stream file's lengths; spec/wire.md's too)."""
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
        out += uleb128(len(data)) + data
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


__all__ = ["MAGIC", "VERSION", "VERSIONS", "N_POSE", "MAX_FRAMES_PER_PACKET", "MAX_PACKET_BYTES",
           "MAX_SEGMENTS", "FrameParams", "Packet", "SegmentCoding", "LongTermCoding", "StreamHeader",
           "StreamTables", "Decoder", "Reference", "segment_variances_of", "expected_pts",
           "parse_header", "header_size", "initial_contexts", "stream_bytes", "write_stream",
           "split_stream", "read_stream", "component_names", "MAX_STREAM_FILE_BYTES"]
