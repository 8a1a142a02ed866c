"""Segment weights in the bitstream: the spec's segment vectors, round trips with
segments opening and closing, and what a decoder must reject."""

from __future__ import annotations

import dataclasses
import json
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecast.codec.bitstream import (MAX_SEGMENTS, Decoder, LongTermCoding, SegmentCoding, StreamHeader,
                                      split_stream, stream_bytes)
from facecast.params import FrameParams
from facecast.codec.encoder import EncoderSettings, encode_all
from facecast.codec.quantise import STEP_TABLE
from facecast.errors import BitstreamError
from test_bitstream import decode_all, mutate  # the same fuzzing as the plain stream's

VECTORS = Path(__file__).resolve().parents[1] / "spec" / "vectors"


def segment_vector_key():
    info = json.loads((VECTORS / "model.json").read_text())
    seg = json.loads((VECTORS / "expected-segments.json").read_text())
    return SimpleNamespace(model_id=info["model_id"], combined_variances=np.array(info["combined_variances"]),
                           segment_variances=[np.array(v) for v in seg["segment_variances"]]), seg


def test_segment_vectors_decode_exactly():
    key, expected = segment_vector_key()
    header, packets = split_stream((VECTORS / expected["stream_file"]).read_bytes())
    assert header.n_segments == 2 and [s.n for s in header.segments] == [3, 2]
    decoder = Decoder(header, key)
    opened = closed = 0
    for want, data in zip(expected["packets"], packets, strict=True):
        got = decoder.decode(data)
        assert [f.pts for f in got] == [f["pts"] for f in want["frames"]]
        for f, w in zip(got, want["frames"]):
            assert f.pose.tolist() == w["pose"] and f.c.tolist() == w["c"]
            for seg, wseg in zip(f.segments, w["segments"], strict=True):
                if wseg is None:
                    assert seg is None
                    closed += 1
                else:
                    assert seg.tolist() == wseg          # bit for bit
                    opened += 1
    assert opened and closed


def test_a_segment_stream_needs_a_model_with_those_segments():
    key, expected = segment_vector_key()
    header, _ = split_stream((VECTORS / expected["stream_file"]).read_bytes())
    with pytest.raises(BitstreamError, match="n_segments"):
        Decoder(header, SimpleNamespace(model_id=key.model_id, combined_variances=key.combined_variances))
    small = SimpleNamespace(model_id=key.model_id, combined_variances=key.combined_variances,
                            segment_variances=[np.ones(2), np.ones(2)])
    with pytest.raises(BitstreamError, match=r"segment\[0\].n"):
        Decoder(header, small)


def test_header_segment_fields_are_checked():
    base = StreamHeader("ab" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                        (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1))
    with pytest.raises(BitstreamError, match="n_segments"):
        dataclasses.replace(base, segments=(SegmentCoding(100, (1,)),) * (MAX_SEGMENTS + 1)).to_bytes()
    with pytest.raises(BitstreamError, match=r"segment\[0\].n"):
        dataclasses.replace(base, segments=(SegmentCoding(100, (1,) * 256),)).to_bytes()
    with pytest.raises(BitstreamError, match=r"segment\[1\].rho"):
        dataclasses.replace(base, segments=(SegmentCoding(100, (1,)), SegmentCoding(100, (4,)))).to_bytes()
    good = dataclasses.replace(base, segments=(SegmentCoding(100, (1, 2, 3, 0, 1)),))
    data = good.to_bytes()
    assert StreamHeader.from_bytes(data) == good and len(data) == good.size
    # A truncated segment table is named, and never read past.
    for cut in range(45, len(data)):
        with pytest.raises(BitstreamError):
            StreamHeader.from_bytes(data[:cut])


segment_layouts = st.lists(st.tuples(st.integers(0, 6), st.integers(90, 170)), min_size=1, max_size=3)


@given(segment_layouts, st.integers(0, 10_000), st.integers(1, 16), st.integers(1, 20),
       st.floats(0.0, 1.0), st.sampled_from([0.0, 1.5]))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_round_trip_with_segments_opening_and_closing(layout, seed, per_packet, intra_every, p_open, rdo):
    rng = np.random.default_rng(seed)
    n, t = 40, 3
    segments = tuple(SegmentCoding(step, tuple(int(r) for r in rng.integers(0, 4, size)))
                     for size, step in layout)
    header = StreamHeader("ef" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                          (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1), segments)
    seg_var = tuple(np.geomspace(100.0, 1.0, s.n + 1) for s in segments)   # one more than coded
    settings_ = EncoderSettings(header=header, variances=np.geomspace(4e5, 5e3, t), segment_variances=seg_var,
                                frames_per_packet=per_packet, intra_interval=intra_every, rdo=rdo)
    pose = np.array([350.0, 8.0, 160.0, 185.0]) + np.cumsum(rng.normal(0, 1, (n, 4)), axis=0)
    c = np.cumsum(rng.normal(0, 60, (n, t)), axis=0)
    frames = []
    for i in range(n):
        weights = tuple(np.cumsum(rng.normal(0, 3, len(v))) if rng.random() < p_open else None
                        for v in seg_var)
        frames.append(FrameParams(i, pose[i], c[i], weights))
    encoder, packets = encode_all(settings_, frames)
    key = SimpleNamespace(model_id=header.model_id, combined_variances=settings_.variances,
                          segment_variances=seg_var)
    decoder = Decoder(stream_bytes(header, packets)[:header.size], key)
    decoded = [f for p in packets for f in decoder.decode(p.data)]
    assert [f.pts for f in decoded] == list(range(n))
    for f, got in zip(frames, decoded):
        flat = np.concatenate([got.pose, got.c] + [np.zeros(s.n) if w is None else w
                                                    for w, s in zip(got.segments, segments)])
        assert np.array_equal(flat, encoder.reconstructions[f.pts])      # decoder == encoder
        for w_in, w_out, s in zip(f.segments, got.segments, segments):
            assert (w_in is None or s.n == 0) == (w_out is None)        # flags survive; n = 0: never open
            if w_in is not None:
                step = STEP_TABLE[s.step_code]
                assert np.all(np.abs(w_out - w_in[:s.n]) <= step * 1.5 + 1e-9)


def test_closed_segments_cost_one_flag_and_open_ones_cost_their_weights():
    segments = (SegmentCoding(110, (3,) * 6),)
    header = StreamHeader("01" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                          (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1), segments)
    base = dict(header=header, variances=np.geomspace(4e5, 5e3, 3),
                segment_variances=(np.full(6, 400.0),), frames_per_packet=5, intra_interval=10)
    rng = np.random.default_rng(3)
    pose = np.array([350.0, 8.0, 160.0, 185.0]) + np.zeros((50, 4))
    c = np.cumsum(rng.normal(0, 30, (50, 3)), axis=0)
    w = np.cumsum(rng.normal(0, 10, (50, 6)), axis=0)
    closed = [FrameParams(i, pose[i], c[i], (None,)) for i in range(50)]
    opened = [FrameParams(i, pose[i], c[i], (w[i],)) for i in range(50)]
    plain_header = dataclasses.replace(header, segments=())
    plain = [FrameParams(i, pose[i], c[i]) for i in range(50)]
    size = lambda s, fr: sum(len(p) for p in encode_all(s, fr)[1])      # noqa: E731
    n_closed = size(EncoderSettings(**base), closed)
    n_plain = size(EncoderSettings(**{**base, "header": plain_header, "segment_variances": ()}), plain)
    n_open = size(EncoderSettings(**base), opened)
    assert n_plain <= n_closed <= n_plain + 8        # an adaptive flag: a few bits in 50 frames
    assert n_open > n_closed + 50


@given(st.data())
@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fuzz_mutated_segment_streams(data):
    """Mutated segment headers, packets and stream files: decoded, or the codec's own error."""
    key, expected = segment_vector_key()
    blob = (VECTORS / expected["stream_file"]).read_bytes()
    header, packets = split_stream(blob)
    if data.draw(st.booleans()):
        k = data.draw(st.integers(0, len(packets) - 1))
        packets = list(packets)
        packets[k] = mutate(packets[k], data.draw)
        decode_all(Decoder(header, key), packets)
    else:
        try:
            header, packets = split_stream(mutate(blob, data.draw))
            decoder = Decoder(header, key)
        except BitstreamError:
            return
        decode_all(decoder, packets)


@given(segment_layouts, st.integers(0, 10_000), st.integers(1, 4), st.integers(2, 6),
       st.floats(0.0, 1.0), st.sets(st.integers(1, 40), max_size=12))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_long_term_segments_round_trip_and_survive_loss(layout, seed, per_packet, spacing, p_open, lost):
    """Version 2 with segments: a segment open in the reference and in a long-term frame is
    predicted from the reference (else intra); every packet that arrives and whose reference
    did decodes exactly as without the loss, flags included."""
    rng = np.random.default_rng(seed)
    n, t = 40, 3
    segments = tuple(SegmentCoding(step, tuple(int(r) for r in rng.integers(0, 4, size)))
                     for size, step in layout)
    header = StreamHeader("ef" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                          (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1), segments,
                          LongTermCoding(spacing, (12, 11, 10, 9), (3, 1, 0),
                                         tuple(tuple(int(r) for r in rng.integers(0, 4, s.n))
                                               for s in segments)))
    seg_var = tuple(np.geomspace(100.0, 1.0, s.n + 1) for s in segments)
    settings_ = EncoderSettings(header=header, variances=np.geomspace(4e5, 5e3, t), segment_variances=seg_var,
                                frames_per_packet=per_packet, intra_interval=spacing * per_packet)
    pose = np.array([350.0, 8.0, 160.0, 185.0]) + np.cumsum(rng.normal(0, 1, (n, 4)), axis=0)
    c = np.cumsum(rng.normal(0, 60, (n, t)), axis=0)
    frames = [FrameParams(i, pose[i], c[i], tuple(np.cumsum(rng.normal(0, 3, len(v)))
                                                  if rng.random() < p_open else None for v in seg_var))
              for i in range(n)]
    encoder, packets = encode_all(settings_, frames)
    key = SimpleNamespace(model_id=header.model_id, combined_variances=settings_.variances,
                          segment_variances=seg_var)

    def flat(f):
        return np.concatenate([f.pose, f.c] + [np.zeros(s.n) if w is None else w
                                               for w, s in zip(f.segments, segments)])
    full = Decoder(header, key)
    decoded = {k: full.decode(p.data) for k, p in enumerate(packets)}
    assert [f.pts for fs in decoded.values() for f in fs] == list(range(n))
    for fs in decoded.values():
        for f in fs:
            assert np.array_equal(flat(f), encoder.reconstructions[f.pts])     # decoder == encoder
    lossy, reference = Decoder(header, key), None
    for k, p in enumerate(packets):
        if k in lost:
            continue
        if p.intra:
            reference = k
        ok = p.intra or (reference is not None and 1 <= (p.seq - packets[reference].seq) % 128 < spacing)
        if ok:
            got = lossy.decode(p.data)
            assert [flat(f).tolist() for f in got] == [flat(f).tolist() for f in decoded[k]]
            assert [[w is None for w in f.segments] for f in got] == \
                [[w is None for w in f.segments] for f in decoded[k]]
        else:
            with pytest.raises(BitstreamError, match="reference"):
                lossy.decode(p.data)
