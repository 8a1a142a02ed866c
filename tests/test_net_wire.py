"""Wire messages (spec/wire.md): round trips, every rejection, and fuzzing of every parser.

Nothing here opens a socket: the receiver core takes frames directly.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.errors import FacecastError
from facecast.net import wire
from facecast.net.loopback import encode, moving_params, reference_decode
from facecast.net.models import answer_request, verify_model_bytes, ModelFetchError
from facecast.net.receiver import LossModel, Receiver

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
    for r in got:                                   # what is decoded is always right
        np.testing.assert_array_equal(r.frame.vector, expected[r.frame.pts])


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
    header, packets, expected = stream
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
