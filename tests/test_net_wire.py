"""Wire messages (spec/wire.md): round trips, every rejection, and fuzzing of every parser.

Nothing here opens a socket: the receiver core takes frames directly.
"""

from __future__ import annotations

import numpy as np
import pytest
from facecast.net import wire
from facecast.net.batch import Batcher, timed_messages
from facecast.net.loopback import encode, moving_params, reference_decode
from facecast.net.models import ModelFetchError, answer_request, verify_model_bytes
from facecast.net.receiver import LossModel, Receiver
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.errors import FacecastError

frames_strategy = st.lists(st.binary(max_size=80), min_size=0, max_size=4)


@pytest.fixture(scope="module")
def model_file_bytes(model, tmp_path_factory):
    from facecast.model.modelio import save_model
    path = tmp_path_factory.mktemp("wire-model") / "m.fcm"
    model_id = save_model(model, path)
    return path.read_bytes(), model_id, path


@pytest.fixture(scope="module")
def loaded(model_file_bytes):
    from facecast.model.modelio import load_model
    return load_model(model_file_bytes[2])


@pytest.fixture(scope="module")
def stream(loaded):
    model = loaded
    pose, c = moving_params(model, 30, seed=5)
    header, packets = encode(model, pose, c, kbps=4.0, intra_seconds=0.2)
    return header, packets, reference_decode(header, packets, model)


def _messages(header, packets, session=11):
    out = []
    for k, p in enumerate(packets):
        if p.intra:
            out.append(wire.build_header_message(wire.Envelope(wire.HEADER, session, k, 5), header.to_bytes(),
                                                 {"model_port": 1234, "kbps": 4.0, "source": "t"}))
        out.append(wire.build_packet_message(wire.Envelope(wire.PACKET, session, k, 5), bytes(p)))
    return out


def test_round_trip_of_every_kind(stream):
    header, packets, _ = stream
    env = wire.Envelope(wire.HEADER, 0xDEADBEEF, 2 ** 32 - 1, 123456789, 77)
    msg = wire.parse_message(wire.build_header_message(env, header.to_bytes(), {"model_port": 9, "x": 1}))
    assert msg.envelope == env and msg.stream_header == header.to_bytes()
    assert msg.info == {"model_port": 9}                       # unknown keys are not sent
    penv = wire.Envelope(wire.PACKET, 1, 2, 3)
    assert wire.parse_message(wire.build_packet_message(penv, bytes(packets[0]))).packet == bytes(packets[0])
    assert wire.parse_message(wire.build_end_message(wire.Envelope(wire.END, 1, 2, 3))).envelope.kind == wire.END
    assert len(env.to_bytes()) == wire.ENVELOPE_BYTES == 32


@pytest.mark.parametrize("frames, field", [
    ([], "frames"),
    ([b"FCNW" + bytes(27)], "envelope: 31 bytes"),
    ([b"XXXX" + bytes(28)], "magic"),
    ([b"FCNW\x02" + bytes(27)], "version"),
    ([b"FCNW\x01\x04" + bytes(26)], "kind"),
    ([b"FCNW\x01\x02\x01" + bytes(25), b"p"], "flags"),
    ([wire.Envelope(wire.PACKET, 0, 0, 0).to_bytes(), b""], "PACKET packet: 0 bytes"),
    ([wire.Envelope(wire.PACKET, 0, 0, 0).to_bytes(), bytes(65536)], "65536 bytes"),
    ([wire.Envelope(wire.PACKET, 0, 0, 0).to_bytes()], "PACKET: 0 frames"),
    ([wire.Envelope(wire.HEADER, 0, 0, 0).to_bytes(), bytes(48), b"\x80"], "stream header: 48"),
    ([wire.Envelope(wire.HEADER, 0, 0, 0).to_bytes(), bytes(49), bytes(1025)], "info: 1025"),
    ([wire.Envelope(wire.HEADER, 0, 0, 0).to_bytes(), bytes(49), b"\x91\x01"], "expected a map"),
    ([wire.Envelope(wire.HEADER, 0, 0, 0).to_bytes(), bytes(49), b"\x81\xaamodel_port\xa1x"], "model_port"),
    ([wire.Envelope(wire.HEADER, 0, 0, 0).to_bytes(), bytes(49), b"\x81\xaamodel_port\xcd\xff\xff"[:-1]],
     "msgpack"),
    ([wire.Envelope(wire.END, 0, 0, 0).to_bytes(), b"x"], "END"),
])
def test_malformed_messages_are_rejected_naming_the_field(frames, field):
    with pytest.raises(wire.WireError, match=field):
        wire.parse_message(frames)


@settings(max_examples=300, deadline=None)
@given(frames=frames_strategy)
def test_fuzz_parse_message_raises_only_wire_errors(frames):
    try:
        wire.parse_message(frames)
    except wire.WireError:
        pass


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from([wire.HEADER, wire.PACKET, wire.END]), tail=frames_strategy,
       info=st.binary(max_size=40))
def test_fuzz_valid_envelopes_with_random_payloads(kind, tail, info):
    frames = [wire.Envelope(kind, 1, 2, 3).to_bytes()] + tail
    if kind == wire.HEADER and len(tail) >= 1:
        frames = frames[:2] + [info]
    try:
        wire.parse_message(frames)
    except wire.WireError:
        pass


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=64))
def test_fuzz_model_request_and_reply(data):
    for parse in (wire.ModelRequest.from_bytes, wire.ModelReply.from_bytes):
        try:
            parse(data)
        except wire.WireError:
            pass
    reply = answer_request([data], lambda model_id: b"model bytes")
    assert len(reply) == 2 and wire.ModelReply.from_bytes(reply[0]).status in (wire.OK, wire.BAD_REQUEST)


def test_model_request_round_trip_and_chunking():
    data = bytes(range(256)) * 10
    req = wire.ModelRequest("ab" * 16, 100, 50)
    assert wire.ModelRequest.from_bytes(req.to_bytes()) == req
    head, chunk = answer_request([req.to_bytes()], lambda mid: data if mid == "ab" * 16 else None)
    assert wire.ModelReply.from_bytes(head) == wire.ModelReply(wire.OK, len(data), 100)
    assert chunk == data[100:150]
    head, _ = answer_request([wire.ModelRequest("cd" * 16, 0, 10).to_bytes()], lambda mid: None)
    assert wire.ModelReply.from_bytes(head).status == wire.UNKNOWN_MODEL


def test_verify_model_bytes(model_file_bytes):
    data, model_id, _ = model_file_bytes
    verify_model_bytes(data, model_id, "m")
    with pytest.raises(ModelFetchError, match="not " + "0" * 32):
        verify_model_bytes(data, "0" * 32, "m")
    bad = bytearray(data)
    bad[10] ^= 1
    with pytest.raises(ModelFetchError, match="hash mismatch"):
        verify_model_bytes(bytes(bad), model_id, "m")


# ---------------------------------------------------------------- the receiver core


def test_receiver_decodes_a_clean_stream_exactly(loaded, stream):
    header, packets, expected = stream
    rx = Receiver(lambda h, info: loaded)
    got = [r for m in _messages(header, packets) for r in rx.handle(m, 0.0)]
    assert [r.frame.pts for r in got] == sorted(expected)
    for r in got:
        np.testing.assert_array_equal(r.frame.vector, expected[r.frame.pts])
    assert rx.stats["malformed"] == 0 and rx.stats["lost_packets"] == 0


def test_receiver_counts_losses_and_recovers_at_the_next_intra_packet(loaded, stream):
    header, packets, expected = stream
    messages = _messages(header, packets)
    rx = Receiver(lambda h, info: loaded, loss=LossModel(0.3, burst=2, seed=1))
    got = [r for m in messages for r in rx.handle(m, 0.0)]
    assert rx.stats["simulated_drops"] > 0
    assert rx.stats["lost_packets"] <= rx.stats["simulated_drops"]   # a loss at the very end is unseen
    assert rx.stats["lost_packets"] >= rx.stats["simulated_drops"] - 2
    for r in got:                                   # what is decoded exactly is right
        if not r.guessed:
            np.testing.assert_array_equal(r.frame.vector, expected[r.frame.pts])
    # a long-term packet whose reference was lost is decoded from a guess, flagged
    assert rx.stats["guessed_reference_packets"] == sum(r.guessed for r in got) > 0


def test_receiver_restart_of_the_publisher_is_a_new_session(loaded, stream):
    header, packets, expected = stream
    rx = Receiver(lambda h, info: loaded)
    first = [r for m in _messages(header, packets[:12], session=1) for r in rx.handle(m, 0.0)]
    second = [r for m in _messages(header, packets, session=2) for r in rx.handle(m, 0.0)]
    assert rx.stats["sessions"] == 2 and rx.stats["lost_packets"] == 0
    assert len(second) == len(expected) and second[0].session == 2 and first[0].session == 1


@settings(max_examples=60, deadline=None)
@given(junk=st.lists(frames_strategy, max_size=6), where=st.integers(0, 40), flip=st.integers(0, 10 ** 6))
def test_fuzz_receiver_never_raises_and_still_decodes(loaded, stream, junk, where, flip):
    """Random messages and corrupted packets among the real ones: counted, never fatal."""
    header, packets, _ = stream
    messages = _messages(header, packets)
    k = where % len(messages)
    target = list(messages[k])
    if len(target) == 2 and len(target[1]) > 0:            # flip one bit of a packet
        b = bytearray(target[1])
        b[flip % len(b)] ^= 1 << (flip % 8)
        target[1] = bytes(b)
    messages = messages[:k] + list(junk) + [target] + messages[k + 1:]
    rx = Receiver(lambda h, info: loaded)
    try:
        for m in messages:
            for r in rx.handle(m, 0.0):
                # A flipped bit may decode to other valid values (the bitstream has no checksum;
                # TCP delivers whole messages), but never to something unusable.
                assert np.all(np.isfinite(r.frame.vector)) and r.frame.pts >= 0
    except FacecastError as exc:                   # only a refused model may stop a receiver
        assert type(exc).__name__ == "ForeignModelError", exc
    assert rx.stats["messages"] == len(messages)


# ---------------------------------------------------------------- version 2 (spec/wire.md)


def _v2_messages(header, packets, max_delay_ms=0, session=11, start_counter=0, loops=1, periods=None,
                 info=None):
    """The messages a version-2 publisher sends for ``packets`` (looped ``loops`` times, the pts
    offset raised by ``periods`` a pass), paced at 25 fps on a virtual clock."""
    batcher = Batcher(session, max_delay_ms)
    batcher.counter = start_counter
    periods = periods or packets[-1].pts + packets[-1].n_frames
    items = [((k * len(packets) + i) * 0.04, p, k * periods) for k in range(loops) for i, p in enumerate(packets)]
    return [m for _, m in timed_messages(batcher, header.to_bytes(), info or {"model_port": 1234}, items,
                                         wall_ms_at=lambda t: 10_000 + round(t * 1000))]


def _rx(loaded, **kwargs):
    return Receiver(lambda h, info: loaded, wall_ms=lambda: 10_000, **kwargs)


def test_v2_round_trip_of_every_kind(stream):
    header, packets, _ = stream
    hb = header.to_bytes()
    for info, counter in ((None, None), ({"model_port": 9, "max_delay_ms": 120, "x": 1}, 65535 + 7)):
        msg = wire.parse_message(wire.header_message(0xDEADBEEF, hb, info, counter))
        assert msg.version == 2 and msg.envelope.kind == wire.HEADER and msg.envelope.session == 0xDEADBEEF
        assert msg.stream_header == hb and msg.has_info == (info is not None)
        assert msg.envelope.counter == (None if counter is None else 6)          # sent mod 2**16
        assert msg.info == ({} if info is None else {"model_port": 9, "max_delay_ms": 120})
    data = [bytes(p) for p in packets[:16]]
    for n, offset in ((1, None), (3, 0), (16, (1 << 40) - 1)):
        m = wire.packet_message(70_000, 1_700_000_000_123, data[:n], offset)
        assert len(m) == 1 and m[0][:1] == wire.TOPIC2
        msg = wire.parse_message(m, now_ms=1_700_000_000_200)
        assert msg.packets == tuple(data[:n]) and msg.packet == data[0]
        assert msg.envelope.counter == 70_000 % 65536 and msg.envelope.count == n
        assert msg.envelope.send_us == 1_700_000_000_123_000 and msg.envelope.pts_offset == offset
    end = wire.parse_message(wire.end_message(5))
    assert end.envelope.kind == wire.END and end.envelope.session == 5 and len(wire.end_message(5)[0]) == 6


# The worked examples of spec/wire.md ("A worked example"), byte for byte.
SPEC_PACKET = "f2 a2 34 12 7b 68 ac 02 05 03 80 01 02 03 04 01 aa bb 02 cc"
SPEC_END = "f2 c0 ef be ad de"
SPEC_INFO = "82 ac 6d 61 78 5f 64 65 6c 61 79 5f 6d 73 78 aa 6d 6f 64 65 6c 5f 70 6f 72 74 cd 15 b4"


def test_v2_worked_examples_are_the_spec_s():
    from pathlib import Path
    spec = " ".join((Path(__file__).resolve().parents[1] / "spec" / "wire.md").read_text().split())
    packets = [bytes.fromhex("8001020304"), bytes.fromhex("01aabb"), bytes.fromhex("02cc")]
    built = wire.packet_message(0x1234, 1_700_000_000_123, packets, 300)[0]
    assert built.hex(" ") == SPEC_PACKET and SPEC_PACKET in spec
    msg = wire.parse_message([built], now_ms=1_700_000_000_150)
    assert msg.packets == tuple(packets) and msg.envelope.pts_offset == 300
    assert msg.envelope.send_us == 1_700_000_000_123_000
    assert wire.end_message(0xDEADBEEF)[0].hex(" ") == SPEC_END and SPEC_END in spec
    header = bytes(range(52))                      # any 52 bytes: the wire does not parse them
    head = wire.header_message(0xDEADBEEF, header, {"model_port": 5556, "max_delay_ms": 120}, 0x1237)[0]
    assert head[:9].hex(" ") == "f2 70 ef be ad de 37 12 34" and "f2 70 ef be ad de 37 12 34" in spec
    assert head[9:61] == header and head[61:].hex(" ") == SPEC_INFO and SPEC_INFO in spec


def _v2(data: bytes) -> list[bytes]:
    return [bytes([0xF2]) + data]


@pytest.mark.parametrize("frames, field", [
    ([b"\xf2\x80\x00\x00\x00\x00\x01", b"x"], "message: 2 frames"),
    (_v2(b""), "envelope: 1 bytes"),
    (_v2(b"\x00" + bytes(8)), "envelope kind: 0"),
    (_v2(b"\x90" + bytes(4) + b"\x01"), "PACKET bit 4"),
    (_v2(b"\x80" + bytes(3)), "PACKET: 5 bytes"),
    (_v2(b"\x80" + bytes(4)), "last packet is 0 bytes"),
    (_v2(b"\x81" + bytes(4) + b"\x00\x01\x02"), "PACKET length: 0"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\x7f\x01"), "PACKET length: 2097151"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\xff\x01"), "PACKET length: longer than 3"),
    (_v2(b"\x82" + bytes(4) + b"\x01\x01\x01\x02"), "last packet is 0 bytes"),
    (_v2(b"\x81" + bytes(4) + b"\x05\x01"), "last packet is -4 bytes"),
    (_v2(b"\x80" + bytes(4) + bytes(65536)), "last packet is 65536 bytes"),
    (_v2(b"\x80" + bytes(4) + bytes(65590)), "message: 65596 bytes, at most 65592"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\x03" + bytes(65536)), "65536 bytes of packets, at most 65535"),
    (_v2(b"\xa0" + bytes(4) + b"\x80\x80\x80\x80\x80\x80\x01" + b"p"), "pts_offset: longer than 6"),
    (_v2(b"\xa0" + bytes(4) + b"\x80\x80\x80\x80\x80\x20" + b"p"), "pts_offset: 1099511627776"),
    (_v2(b"\xa0" + bytes(4) + b"\x80"), "pts_offset: the message ends"),
    (_v2(b"\x48" + bytes(4) + b"\x31" + bytes(49)), "HEADER bits 3..0"),
    (_v2(b"\x40" + bytes(3)), "too short for its session"),
    (_v2(b"\x60" + bytes(4) + b"\x01"), "too short for its counter"),
    (_v2(b"\x40" + bytes(4) + b"\x30" + bytes(48)), "stream header: 48 bytes"),
    (_v2(b"\x40" + bytes(4) + b"\xff\x7f" + bytes(60)), "stream header: 16383 bytes"),
    (_v2(b"\x40" + bytes(4) + b"\x31" + bytes(48)), "the message holds 48"),
    (_v2(b"\x40" + bytes(4) + b"\x31" + bytes(49) + b"\x80"), "after the stream header and no info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49)), "info: flagged but empty"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + bytes(1025)), "info: 1025"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x91\x01"), "expected a map"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xacmax_delay_ms\xcd\x03\xe9"), "max_delay_ms: 1001"),
    (_v2(b"\xc1" + bytes(4)), "END has none"),
    (_v2(b"\xc0" + bytes(5)), "END: 7 bytes"),
])
def test_v2_malformed_messages_are_rejected_naming_the_field(frames, field):
    with pytest.raises(wire.WireError, match=field):
        wire.parse_message(frames)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=120), extra=st.lists(st.binary(max_size=8), max_size=2))
def test_fuzz_v2_parse_raises_only_wire_errors(data, extra):
    try:
        msg = wire.parse_message([b"\xf2" + data] + extra, now_ms=0)
    except wire.WireError:
        return
    if msg.envelope.kind == wire.PACKET:          # what parses respects the limits
        assert 1 <= len(msg.packets) <= wire.MAX_PACKETS_PER_MESSAGE
        assert all(1 <= len(p) <= wire.MAX_PACKET_BYTES for p in msg.packets)


@settings(max_examples=300, deadline=None)
@given(now=st.integers(0, 1 << 45), delta=st.integers(-(1 << 15) + 1, (1 << 15) - 1))
def test_unwrap_ms_finds_the_send_time_within_half_the_wrap(now, delta):
    assert wire.unwrap_ms((now + delta) % 65536, now) == now + delta


def test_v2_receiver_decodes_a_clean_stream_exactly_at_every_delay(loaded, stream):
    header, packets, expected = stream
    for max_delay_ms in (0, 40, 120, 250, 1000):
        messages = _v2_messages(header, packets, max_delay_ms)
        rx = _rx(loaded)
        got = [r for m in messages for r in rx.handle(m, 0.0)]
        assert [r.frame.pts for r in got] == sorted(expected), max_delay_ms
        for r in got:
            np.testing.assert_array_equal(r.frame.vector, expected[r.frame.pts])
        assert rx.stats["malformed"] == rx.stats["lost_packets"] == rx.stats["stale_packets"] == 0
        assert rx.stats["packets"] == len(packets) and rx.stats["wire_bytes"] == sum(len(m[0]) for m in messages)
        if max_delay_ms >= 120:                     # several packets a message
            assert len(messages) < len(packets) / 3


def test_v2_a_lost_message_counts_every_packet_it_held(loaded, stream):
    header, packets, expected = stream
    messages = _v2_messages(header, packets, 120)
    packet_messages = [k for k, m in enumerate(messages) if wire.parse_message(m).envelope.kind == wire.PACKET]
    dropped = packet_messages[2:-1:3]              # not the last: a loss at the very end is unseen
    rx = _rx(loaded)
    got = [r for k, m in enumerate(messages) if k not in dropped for r in rx.handle(m, 0.0)]
    lost = sum(wire.parse_message(messages[k]).envelope.count for k in dropped)
    assert lost > len(dropped) and rx.stats["lost_packets"] == lost
    for r in got:                                  # what is decoded exactly is right
        if not r.guessed:
            np.testing.assert_array_equal(r.frame.vector, expected[r.frame.pts])


def test_v2_counters_wrap_at_2_16_and_stale_messages_are_dropped(loaded, stream):
    header, packets, expected = stream
    messages = _v2_messages(header, packets, 40, start_counter=65536 - 7)
    rx = _rx(loaded)
    got = [r for m in messages for r in rx.handle(m, 0.0)]
    assert len(got) == len(expected) and rx.stats["lost_packets"] == 0
    replay = [m for m in messages if wire.parse_message(m).envelope.kind == wire.PACKET][3]
    assert rx.handle(replay, 0.0) == [] and rx.stats["stale_packets"] == wire.parse_message(replay).envelope.count
    # A broadcast HEADER numbers the next packet: a receiver away for 2**15 packets finds its place.
    far = 40_000                                   # 2**15 and more ahead of the next counter
    rx.handle(wire.header_message(11, header.to_bytes(), None, far), 0.0)
    intra = next(bytes(p) for p in packets if p.intra)
    assert rx.handle(wire.packet_message(far, 10_000, [intra], 0), 0.0) != []
    assert rx.stats["lost_packets"] == 0           # how many were missed is not known: none counted


def test_v2_packets_before_any_session_are_orphans(loaded, stream):
    header, packets, _ = stream
    messages = _v2_messages(header, packets, 0)
    rx = _rx(loaded)
    first = next(k for k, m in enumerate(messages) if wire.parse_message(m).envelope.kind == wire.HEADER)
    for m in messages[first + 1:first + 4]:        # no HEADER yet
        assert rx.handle(m, 0.0) == []
    assert rx.stats["orphan_packets"] == 3 and rx.session is None


def test_v2_pts_offset_holds_for_the_messages_after_the_one_that_gave_it(loaded, stream):
    """A looped stream: only messages with an intra packet carry the offset, yet every frame
    of every pass gets its pass's offset."""
    header, packets, expected = stream
    periods = packets[-1].pts + packets[-1].n_frames
    messages = _v2_messages(header, packets, 120, loops=3)
    with_offset = [m for m in messages if wire.parse_message(m).envelope.kind == wire.PACKET
                   and wire.parse_message(m).envelope.pts_offset is not None]
    assert 0 < len(with_offset) < len(messages) - 1
    rx = _rx(loaded)
    got = [r for m in messages for r in rx.handle(m, 0.0)]
    assert [r.frame.pts for r in got] == [k * periods + p for k in range(3) for p in sorted(expected)]


def test_v2_info_is_the_session_s_and_frames_know_when_they_were_ready(loaded, stream):
    header, packets, _ = stream
    seen = []
    rx = Receiver(lambda h, info: seen.append(dict(info)) or loaded, wall_ms=lambda: 10_000)
    rx.handle(wire.header_message(3, header.to_bytes(), {"model_port": 77, "kbps": 4.0}), 0.0)
    assert seen == [{"model_port": 77, "kbps": 4.0}]
    rx.handle(wire.header_message(3, header.to_bytes(), None, 0), 0.0)     # no info: the session's holds
    assert rx.info == {"model_port": 77, "kbps": 4.0}
    data = [bytes(p) for p in packets[:4]]
    got = rx.handle(wire.packet_message(0, 10_000, data, 0), 0.0)
    assert len(got) == 4 and all(r.send_us == 10_000_000 for r in got)
    assert [r.ready_us for r in got] == [10_000_000 - 40_000 * (3 - k) for k in range(4)]


def test_v1_and_v2_sessions_follow_one_another(loaded, stream):
    header, packets, expected = stream
    rx = _rx(loaded)
    first = [r for m in _messages(header, packets, session=1) for r in rx.handle(m, 0.0)]
    second = [r for m in _v2_messages(header, packets, 120, session=1) for r in rx.handle(m, 0.0)]
    assert len(first) == len(second) == len(expected)
    assert rx.stats["sessions"] == 2 and rx.stats["lost_packets"] == 0


@settings(max_examples=60, deadline=None)
@given(junk=st.lists(st.binary(max_size=40), max_size=6), where=st.integers(0, 40), flip=st.integers(0, 10 ** 6))
def test_fuzz_v2_receiver_never_raises_and_still_decodes(loaded, stream, junk, where, flip):
    header, packets, _ = stream
    messages = _v2_messages(header, packets, 120)
    k = where % len(messages)
    b = bytearray(messages[k][0])
    b[flip % len(b)] ^= 1 << (flip % 8)
    messages = messages[:k] + [[b"\xf2" + j] for j in junk] + [[bytes(b)]] + messages[k + 1:]
    rx = _rx(loaded)
    for m in messages:
        for r in rx.handle(m, 0.0):
            assert np.all(np.isfinite(r.frame.vector)) and r.frame.pts >= 0
    assert rx.stats["messages"] == len(messages) and rx.stats["internal_errors"] == 0
