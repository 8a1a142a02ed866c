"""Version 2 of the bitstream: long-term packets that survive lost packets (issue 16, part 4).

A long-term packet predicts from the last intra packet, so a decoder that lost the
packets in between still decodes it, bit for bit as a decoder that lost nothing; one
whose reference was lost must refuse it (or, concealing, guess). The spec's rules are
checked here on random streams and random losses; the test vectors in
tests/test_bitstream.py pin the bytes.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import replace
from fractions import Fraction
from types import SimpleNamespace

import numpy as np
import pytest
from facecast.codec.bitstream import (
    LONG_TERM,
    PREDICTED,
    Decoder,
    LongTermCoding,
    SegmentCoding,
    StreamHeader,
    parse_header,
    split_stream,
    stream_bytes,
)
from facecast.codec.encoder import Encoder, EncoderSettings, encode_all
from facecast.codec.quantise import STEP_TABLE
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecast.errors import BitstreamError
from facecast.params import FrameParams
from test_bitstream import random_walk

SLOW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ids = st.text("0123456789abcdef", min_size=32, max_size=32)


@st.composite
def v2_headers(draw, n_c=None, spacing=None, segments=()):
    n = draw(st.integers(0, 12)) if n_c is None else n_c
    codes = st.lists(st.integers(0, 3), min_size=n, max_size=n)
    return StreamHeader(
        model_id=draw(ids), rate=Fraction(draw(st.integers(1, 60000)), draw(st.integers(1, 1001))),
        c_step_code=draw(st.integers(60, 200)),
        pose_step_codes=tuple(draw(st.lists(st.integers(60, 160), min_size=4, max_size=4))),
        pose_origin=tuple(draw(st.lists(st.integers(-32768, 32767), min_size=4, max_size=4))),
        pose_intra_class=tuple(draw(st.lists(st.integers(8, 23), min_size=4, max_size=4))),
        pose_pred_class=tuple(draw(st.lists(st.integers(0, 15), min_size=4, max_size=4))),
        offset_code=draw(st.integers(0, 32)), rho_codes=tuple(draw(codes)), segments=segments,
        long_term=LongTermCoding(
            ref_spacing=draw(st.integers(2, 128)) if spacing is None else spacing,
            pose_classes=tuple(draw(st.lists(st.integers(0, 24), min_size=4, max_size=4))),
            rho_codes=tuple(draw(codes)),
            segment_rho_codes=tuple(tuple(draw(st.lists(st.integers(0, 3), min_size=s.n, max_size=s.n)))
                                    for s in segments)))


def plain_header(spacing: int = 6, n_c: int = 4, ltr=(3, 2, 0, 0)) -> StreamHeader:
    return StreamHeader("cd" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                        (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1, 1)[:n_c],
                        long_term=LongTermCoding(spacing, (12, 12, 10, 10), tuple(ltr[:n_c])))


def key_for(header: StreamHeader, variances) -> SimpleNamespace:
    return SimpleNamespace(model_id=header.model_id, combined_variances=np.asarray(variances))


def encoded(header: StreamHeader, seed: int = 1, n: int = 60, gaps: bool = False, **kw):
    """(settings, encoder, packets, decoder key) of a random walk under ``header``."""
    t = header.n_c + 2
    s = EncoderSettings(header=header, variances=np.geomspace(4e5, 5e3, t), **kw)
    encoder, packets = encode_all(s, random_walk(seed, n, t, gaps))
    return s, encoder, packets, key_for(header, s.variances)


def decode_each(decoder: Decoder, packets, lost=()) -> tuple[dict, dict]:
    """({packet index: its frames} of the packets decoded, {packet index: error text})."""
    got, errors = {}, {}
    for k, p in enumerate(packets):
        if k in lost:
            continue
        try:
            got[k] = decoder.decode(p.data)
        except BitstreamError as exc:
            errors[k] = str(exc)
    return got, errors


def vec(f: FrameParams) -> np.ndarray:
    return np.concatenate([f.pose, f.c])


# ---------------------------------------------------------------- the header


@given(v2_headers())
def test_version_2_header_round_trip(header):
    data = header.to_bytes()
    assert data[4] == 2 and len(data) == header.size
    assert StreamHeader.from_bytes(data) == header
    assert parse_header(data + b"tail") == (header, len(data))
    v1 = replace(header, long_term=None).to_bytes()   # without long-term prediction: version 1
    assert v1[4] == 1 and v1[:4] == data[:4] and v1[5:-4] == data[5:len(v1) - 4]


def test_version_2_header_with_segments_round_trip():
    segs = (SegmentCoding(120, (3, 2, 1)), SegmentCoding(110, ()), SegmentCoding(100, (0, 1, 2, 3, 1)))
    header = replace(plain_header(), segments=segs, long_term=replace(
        plain_header().long_term, segment_rho_codes=((1, 0, 3), (), (2, 2, 0, 1, 3))))
    data = header.to_bytes()
    assert StreamHeader.from_bytes(data) == header
    # Version 1's 49 + 1 + segment table (3 + 2 + 4), then the long-term part: 5 + 1 + (1 + 0 + 2).
    assert header.size == len(data) == (49 + 1 + 3 + 2 + 4) + (5 + 1 + 1 + 0 + 2)


def with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("where, value, name", [
    (0, 1, "ref_spacing"), (0, 129, "ref_spacing"), (0, 0, "ref_spacing"),
    (3, 25, "pose_ltr_class"), (5, 0xC0, "ltr_rho")])
def test_a_version_2_header_out_of_range_is_refused_naming_the_field(where, value, name):
    header = plain_header(n_c=3, ltr=(1, 2, 3))          # 3 codes: the last byte's top 2 bits unused
    body = bytearray(header.to_bytes()[:-4])
    extension = header.size - 4 - (5 + 1)
    body[extension + where] = value if where != 5 else body[extension + where] | value
    with pytest.raises(BitstreamError, match=name):
        StreamHeader.from_bytes(with_crc(bytes(body)))


def test_a_segments_long_term_rho_with_unused_bits_set_is_refused():
    header = replace(plain_header(), segments=(SegmentCoding(120, (3,)),),
                     long_term=replace(plain_header().long_term, segment_rho_codes=((2,),)))
    body = bytearray(header.to_bytes()[:-4])
    body[-1] |= 0x04
    with pytest.raises(BitstreamError, match=r"segment\[0\]\.ltr_rho"):
        StreamHeader.from_bytes(with_crc(bytes(body)))


def test_a_version_2_header_cut_to_the_size_of_version_1_is_truncated():
    data = plain_header().to_bytes()
    v1_size = replace(plain_header(), long_term=None).size
    with pytest.raises(BitstreamError, match="header: truncated"):
        StreamHeader.from_bytes(data[:v1_size])
    with pytest.raises(BitstreamError, match="version"):
        StreamHeader.from_bytes(data[:4] + b"\x03" + data[5:])


# ---------------------------------------------------------------- round trips


@given(v2_headers(), st.integers(0, 10_000),
       st.integers(1, 5), st.integers(1, 20), st.booleans(),
       st.dictionaries(st.integers(0, 60), st.integers(0, 6), max_size=4),
       st.sampled_from([0.0, 1.5]), st.integers(1, 3), st.integers(0, 3))
@SLOW
def test_version_2_round_trip(header, seed, per_packet, intra_every, gaps, q_schedule, rdo,
                              recovery, repeat):
    lt = replace(header.long_term, ref_spacing=max(2, -(-intra_every // per_packet)))
    header = replace(header, long_term=lt)
    repeat = repeat if repeat <= lt.ref_spacing - 2 else 0
    t = header.n_c + 3
    frames = random_walk(seed, 40, t, gaps)
    s = EncoderSettings(header=header, variances=np.geomspace(4e5, 5e3, t), frames_per_packet=per_packet,
                        intra_interval=intra_every, rdo=rdo, recovery_interval=recovery,
                        repeat_intra=repeat)
    encoder, packets = encode_all(s, frames, q_schedule)
    decoder = Decoder(stream_bytes(header, packets)[:header.size], key_for(header, s.variances))
    decoded = [f for p in packets for f in decoder.decode(p.data)]    # a repeat's frames come twice
    firsts = {}
    for f in decoded:
        firsts.setdefault(f.pts, f)
        assert np.array_equal(vec(f), encoder.reconstructions[f.pts][:4 + header.n_c])   # decoder == encoder
    assert sorted(firsts) == [f.pts for f in frames]
    steps = STEP_TABLE[[*header.pose_step_codes] + [header.c_step_code] * header.n_c]
    for f in frames:
        want = np.concatenate([f.pose, f.c[:header.n_c]])
        assert np.all(np.abs(vec(firsts[f.pts]) - want) <= steps * 1.5 * 2 ** (6 / 8) + 1e-9)
    assert sum(p.repeat for p in packets) == encoder.stats.get("repeats", 0)
    if lt.ref_spacing > recovery and per_packet < intra_every and len(packets) > lt.ref_spacing:
        assert encoder.stats.get("long_term", 0) > 0


def test_a_stream_without_long_term_prediction_is_version_1_and_a_v1_decoder_reads_it():
    header = replace(plain_header(), long_term=None)
    _, _, packets, key = encoded(header, frames_per_packet=1, intra_interval=6)
    data = stream_bytes(header, packets)
    assert data[4] == 1
    decoder = Decoder(header, key)
    got = [f for p in split_stream(data)[1] for f in decoder.decode(p)]
    assert len(got) == 60 and not any(p.intra for p in packets[1:6])


# ---------------------------------------------------------------- loss


def spec_outcome(packets, spacing: int, lost: set[int]) -> dict[int, str]:
    """What spec/bitstream.md says of each packet that arrives (recovery_interval 1, so every
    non-intra packet is long-term unless noted): 'ok' or the error name it must be refused with."""
    out, reference = {}, None        # reference: index of the intra packet the decoder holds
    for k, p in enumerate(packets):
        if k in lost:
            continue
        if p.intra:
            out[k], reference = "ok", k
            continue
        distance = (p.seq - packets[reference].seq) % 128 if reference is not None else None
        out[k] = "ok" if distance is not None and 1 <= distance < spacing else "reference"
    return out


@given(st.integers(0, 1000), st.integers(1, 3), st.integers(3, 9),
       st.sets(st.integers(1, 59), max_size=25), st.booleans())
@SLOW
def test_dropped_packets_decode_exactly_as_if_never_lost(seed, per_packet, spacing, lost, gaps):
    """Every packet that arrives and whose reference did decodes to the frames a decoder
    that lost nothing gives, bit for bit; one whose reference was lost is refused with
    'reference', never decoded from another frame."""
    header = plain_header(spacing)
    _, _, packets, key = encoded(header, seed, 80, gaps, frames_per_packet=per_packet,
                                 intra_interval=spacing * per_packet)
    lost = {k for k in lost if k < len(packets)}
    full, _ = decode_each(Decoder(header, key), packets)
    got, errors = decode_each(Decoder(header, key), packets, lost)
    for k, frames in got.items():
        assert [vec(f).tolist() for f in frames] == [vec(f).tolist() for f in full[k]]
    kinds = spec_outcome(packets, spacing, lost)
    for k, want in kinds.items():
        if want == "ok":
            assert k in got, (k, errors.get(k))
        else:
            assert want in errors[k]


def test_a_lost_packet_costs_its_own_frames_and_a_lost_intra_packet_its_interval():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 4, 36, frames_per_packet=1, intra_interval=6)
    assert [p.intra for p in packets[:7]] == [True] + [False] * 5 + [True]
    full = {f.pts for frames in decode_each(Decoder(header, key), packets)[0].values() for f in frames}
    got, errors = decode_each(Decoder(header, key), packets, {2, 13})
    shown = {f.pts for frames in got.values() for f in frames}
    # Packet 2 (long-term) costs frame 2 only; packet 13 is not intra either: frame 13 only.
    assert full - shown == {2, 13}
    got, errors = decode_each(Decoder(header, key), packets, {12})      # an intra packet
    shown = {f.pts for frames in got.values() for f in frames}
    assert full - shown == set(range(12, 18))
    assert all("reference" in errors[k] for k in range(13, 18))


def test_a_repeat_of_a_lost_intra_packet_restores_the_reference():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 5, 36, frames_per_packet=1, intra_interval=6, repeat_intra=2)
    kinds = ["R" if p.repeat else "I" if p.intra else "L" for p in packets]
    assert kinds[:8] == ["I", "L", "L", "R", "L", "L", "L", "I"]
    got, errors = decode_each(Decoder(header, key), packets, {0})
    shown = {f.pts for frames in got.values() for f in frames}
    # Without packet 0 the packets before the repeat are refused; the repeat brings frame 0
    # back (late) and every long-term packet after it decodes.
    assert sorted(errors) == [1, 2] and {0, 3, 4, 5} <= shown
    full = {f.pts: vec(f) for fs in decode_each(Decoder(header, key), packets)[0].values() for f in fs}
    assert all(np.array_equal(vec(f), full[f.pts]) for frames in got.values() for f in frames)


def test_predicted_packets_in_a_version_2_stream_still_need_the_packet_before():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 6, 36, frames_per_packet=1, intra_interval=6,
                                 recovery_interval=2)
    decoder = Decoder(header, key)
    got, errors = decode_each(decoder, packets, {1})
    # Packet 2 is long-term (every 2nd after the intra), 1 and 3 predicted: losing 1 costs
    # 1 only (2 decodes from the reference, 3 from 2); losing 3 would cost 3 alone as well.
    assert 2 in got and 3 in got and not errors.get(2)
    got, errors = decode_each(Decoder(header, key), packets, {2})
    assert "seq" in errors[3] and 4 in got


def test_a_late_joiner_waits_for_an_intra_packet():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 7, 30, frames_per_packet=1, intra_interval=6)
    late = Decoder(header, key)
    with pytest.raises(BitstreamError, match="reference"):
        late.decode(packets[3].data)
    assert late.decode(packets[6].data) and late.decode(packets[9].data)
    late.reset()                      # e.g. the transport counted 128 lost packets
    with pytest.raises(BitstreamError, match="reference"):
        late.decode(packets[10].data)


def test_a_bad_packet_leaves_the_reference_alone():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 8, 30, frames_per_packet=1, intra_interval=6)
    decoder = Decoder(header, key)
    decoder.decode(packets[0].data)
    with pytest.raises(BitstreamError):
        decoder.decode(packets[1].data + b"\x00\x01")          # rejected (P9)
    assert decoder.decode(packets[2].data)                    # the reference is still there


def test_an_irregular_long_term_packet_before_its_reference_is_refused():
    from facecast.codec import entropy
    from facecast.codec.bitstream import P_LONG_TERM, P_REGULAR
    header = plain_header(6)
    _, _, packets, key = encoded(header, 9, 12, frames_per_packet=1, intra_interval=6)
    decoder = Decoder(header, key)
    decoder.decode(packets[0].data)
    enc = entropy.RangeEncoder()
    enc.out.append(packets[1].data[0])
    enc.fixed(0, P_LONG_TERM)
    enc.fixed(1, P_REGULAR)
    entropy.encode_signed(enc, -1)          # pts = the reference's own
    data = enc.finish()
    with pytest.raises(BitstreamError, match="pts"):
        decoder.decode(data)


# ---------------------------------------------------------------- concealment


def test_concealment_decodes_after_a_lost_intra_packet_from_a_guess():
    """With conceal=True the packets whose reference was lost decode from the last exact
    frame: every c component with long-term coefficient 0 (no prediction) comes out exact,
    the predicted ones close, and the next intra packet ends it."""
    header = plain_header(6, ltr=(3, 1, 0, 0))
    _, _, packets, key = encoded(header, 10, 36, frames_per_packet=1, intra_interval=6)
    full = {k: vec(fs[0]) for k, fs in decode_each(Decoder(header, key), packets)[0].items()}
    strict = decode_each(Decoder(header, key), packets, {12})[0]
    concealing = Decoder(header, key, conceal=True)
    flags = {}
    got = {}
    for k, p in enumerate(packets):
        if k == 12:
            continue
        got[k] = vec(concealing.decode(p.data)[0])
        flags[k] = concealing.last_concealed
    assert [k for k in range(13, 18) if k in strict] == []
    assert [flags[k] for k in (11, 13, 14, 15, 16, 17, 18, 19)] == [False] + [True] * 5 + [False] * 2
    assert concealing.concealed_frames == 5
    for k in range(13, 18):
        assert np.array_equal(got[k][6:], full[k][6:])          # c[2], c[3]: ltr_rho 0, exact
        assert not np.array_equal(got[k][:4], full[k][:4])      # the pose was predicted...
        assert np.all(np.abs(got[k][:4] - full[k][:4]) < 10)    # ...from a frame one step off
    assert all(np.array_equal(got[k], full[k]) for k in range(18, 36))


def test_concealment_needs_something_to_guess_from():
    header = plain_header(6)
    _, _, packets, key = encoded(header, 11, 12, frames_per_packet=1, intra_interval=6)
    with pytest.raises(BitstreamError, match="reference"):
        Decoder(header, key, conceal=True).decode(packets[2].data)    # nothing decoded yet


# ---------------------------------------------------------------- the encoder's rules


@given(st.integers(0, 1000), st.integers(1, 4), st.integers(2, 12), st.integers(0, 2),
       st.floats(0.3, 3.0))
@SLOW
def test_the_encoder_keeps_the_spec_rules_even_when_the_limiter_bites(seed, per_packet, spacing,
                                                                       repeat, kbps):
    """Intra packets at least K apart, long-term packets 1..K-1 after their reference, the
    repeat before the next intra and never just before a predicted packet; under a rate
    budget tight enough to postpone intra packets, hold and drop."""
    header = plain_header(spacing)
    repeat = repeat if repeat <= spacing - 2 else 0
    t = header.n_c
    s = EncoderSettings(header=header, variances=np.geomspace(4e5, 5e3, t), frames_per_packet=per_packet,
                        intra_interval=spacing * per_packet, budget_bytes=int(kbps * 125) + 60,
                        repeat_intra=repeat)
    encoder = Encoder(s)
    packets = [p for f in random_walk(seed, 90, t, True) for p in encoder.encode(f)] + encoder.encode(None)
    last_intra, since, previous = None, 0, None
    for p in packets:
        if p.repeat:
            assert last_intra is not None and p.data == last_intra.data and since + 1 < spacing
            previous = p
            continue
        if p.intra:
            assert last_intra is None or since + 1 >= spacing        # K packets apart
            last_intra, since = p, 0
        else:
            since += 1
            kind = _kind(p, header)
            if kind == LONG_TERM:
                assert 1 <= since < spacing
            if previous is not None and previous.repeat:
                assert kind != PREDICTED
        previous = p
    decoder = Decoder(header, key_for(header, s.variances))
    for p in packets:
        for f in decoder.decode(p.data):
            assert np.array_equal(vec(f), encoder.reconstructions[f.pts])


def _kind(packet, header) -> int:
    from facecast.codec.bitstream import P_LONG_TERM
    from facecast.codec.entropy import RangeDecoder
    return LONG_TERM if RangeDecoder(packet.data, 1, len(packet.data)).fixed(P_LONG_TERM) == 0 \
        else PREDICTED


# ---------------------------------------------------------------- hostile input


@given(st.data())
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fuzz_version_2_packets_raise_only_bitstream_errors(data):
    header = plain_header(5)
    _, _, packets, key = encoded(header, 12, 20, frames_per_packet=2, intra_interval=10, repeat_intra=1)
    stream = [p.data for p in packets]
    k = data.draw(st.integers(0, len(stream) - 1))
    blob = bytearray(stream[k])
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i] = data.draw(st.integers(0, 255))
    stream[k] = bytes(blob)
    for conceal in (False, True):
        decoder = Decoder(header, key, conceal=conceal)
        for p in stream:
            try:
                for f in decoder.decode(p):
                    assert np.all(np.isfinite(vec(f))) and np.all(np.abs(vec(f)) < 2 ** 40)
            except BitstreamError:
                pass


def test_a_looped_stream_whose_first_intra_packet_is_lost_is_not_guessed_across_the_loop():
    """`serve --loop` sends a stream file again with a higher pts offset, and the file's seq
    starts again at 0. When the pass's first (intra) packet is lost, a guess from the last
    pass's reference (its cadence, its pts) put the next frames most of a pass late: the
    receiver must see the seq jump and wait for the next intra packet instead."""
    from facecast.net import wire
    from facecast.net.receiver import Receiver

    header = plain_header(6)
    _, _, packets, key = encoded(header, 4, 20, frames_per_packet=1, intra_interval=6)
    receiver = Receiver(lambda h, info: key)
    receiver.handle(wire.header_message(7, header.to_bytes(), {"max_delay_ms": 0}, 0), 0.0)
    shown, counter = [], 0
    for offset in (0, 20, 40):
        for p in packets:
            message = wire.packet_message(counter, 0, [p.data], offset if p.intra else None)
            if not (offset == 20 and p.pts == 0):             # pass 2's first intra packet lost
                shown += [(counter, r.frame.pts) for r in receiver.handle(message, 0.0)]
            counter += 1
    assert receiver.stats["lost_packets"] == 1
    assert receiver.stats["seq_discontinuities"] >= 1
    assert all(pts == sent for sent, pts in shown), [(s, p) for s, p in shown if s != p][:5]
    assert {sent for sent, _ in shown} >= set(range(26, 60))   # from pass 2's next intra on
