"""Fuzz the broadcast on loopback: hostile messages into a live player and into a relay in
front of a second player, then a valid stream through both (issue 17), in both wire
versions (spec/wire.md: receivers read 1 and 2; version 2 aggregates packets).

One process: a PUB socket on 127.0.0.1 (the hostile publisher), a model service (a
ROUTER answering for the real model and for a "junk" one whose hash is right but which is
no model), player A subscribed to the PUB socket (a ``Player`` with rendering on, its
frames going to a counting sink), a ``Relay`` subscribed to it too, and player B behind
the relay (rendering off, its models fetched from the relay). The stream is a real one
(a synthetic talker's model, ``net/loopback.py`` helpers; with ``--segments`` a
multi-segment model, so segment weights travel too): valid HEADER, PACKET and END
messages, and mutations of them, drawn from a seed:

* ``valid``: the stream in order (counters, pts and session as a publisher sends them);
* ``envelope_bits`` / ``envelope_fields``: bit flips, and extreme magic, version, kind,
  flags, session, counter, send time and pts offset;
* ``lengths``: frames cut, extended, added, dropped or emptied;
* ``info``: info maps of random msgpack (deep, long, wrong types, ext) or random bytes;
* ``header_fields``: stream headers with a valid CRC and hostile fields (more or fewer
  components and segments than the model, any rate, step codes, origins, offsets, ids);
* ``header_bytes``: header bytes flipped, then the CRC recomputed (or not);
* ``packet_bytes`` / ``packet_foreign``: packets flipped, cut, spliced, re-sequenced, or
  taken from a stream of other settings;
* ``pts_jump``: a valid packet whose pts offset jumps (2**34, 2**40-1, back to 0);
* ``session``: valid messages in a new or an old session; ``end``: END messages;
* ``models``: HEADERs naming the junk model or an unknown one;
* ``random``: random frames (some starting with a subscription prefix).

Half the streams are version 2 (one frame a message, 1 to 4 packets in it, a HEADER with
a counter before a message with an intra packet, sometimes without its info map). For
them the same kinds mutate version 2's fields instead: the kind byte (kind, flags,
count), the 16-bit counter and send time, the LEB128 pts offset and lengths (overlong,
unterminated, zero, past the end), the info flag, the stream-header length; and
``v2_replay`` re-sends a message from the past.

Every 5,000 messages player A's canvas is dropped (by its sink, in its own thread), so that
it is cropped again around the next face, whatever its pose. Messages are sent in batches,
each waiting until both players and the relay have taken
what the PUB socket delivers (so libzmq's high-water marks drop nothing unseen). After
the fuzz a fresh session of the valid stream must decode in both players. Frames above
the sockets' MAXMSGSIZE are not sent (libzmq drops the peer: tests/test_net.py covers it).

Prints one JSON object: messages sent (per kind), what each player's receiver and the
relay counted, whether both players and the relay are alive and decode the valid stream
afterwards, crashes (threads that died) and exceptions other than counted drops (the
receivers' and relay's ``internal_errors``, and any exception in a thread), RSS before
and after (growth must be under 50 MB) and the seconds taken. Exit status 1 if a target
is missed.

    python benchmarks/bench_wire_fuzz.py [--messages 100000] [--seed 0] [--segments]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import hashlib
import json
import random
import struct
import sys
import tempfile
import threading
import time
import zlib
from collections import Counter
from fractions import Fraction
from pathlib import Path

import msgpack
import numpy as np
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OUT
from facecast.codec.bitstream import SegmentCoding, StreamHeader, uleb128
from facecast.net import wire
from facecast.net.batch import RECEIVER_INFO_KEYS
from facecast.net.loopback import ModelService, encode, moving_params
from facecast.net.models import ModelCache
from facecast.net.relay import Relay
from facecast.player.playback import Player

HOST = "127.0.0.1"
BATCH = 200
MAX_FRAME = 1 << 16              # below the SUB sockets' MAXMSGSIZE (1 << 17)


def rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


# ---------------------------------------------------------------- the model and streams


def make_model(work: Path, segments: bool):
    from facecast.corpus.reader import Corpus, open_corpus
    from facecast.corpus.synthetic import write_synthetic_corpus
    from facecast.model.build import build_model
    from facecast.model.modelio import load_model, save_model

    root = write_synthetic_corpus(work / "corpus", n_clips=4, n_frames=30, progress=False)
    corpus = open_corpus(root)
    model = build_model(Corpus(corpus.root, corpus.clips[:3]), variance=0.95, progress=False,
                        **({"segments": "mam"} if segments else {}))[0]
    path = work / "talker.fcm"
    save_model(model, path)
    return path, load_model(path)


def make_streams(model, segments: bool):
    """(header, packets) of three encodings: all intra; intra every 0.2 s; 4 frames a packet."""
    from facecast.codec.encoder import encode_all, frames_of
    from facecast.codec.ratecontrol import plan_stream

    pose, c = moving_params(model, 100, seed=11)
    streams = []
    for intra, per in ((0.04, 1), (0.2, 1), (0.4, 4)):
        if segments and getattr(model, "segments", ()):
            rng = np.random.default_rng(5)
            weights = [tuple(None if rng.random() < 0.5 else
                             rng.normal(0, np.sqrt(np.asarray(v, float)))
                             for v in model.segment_variances) for _ in range(len(pose))]
            settings = plan_stream(model, 8.0, Fraction(25), intra_seconds=intra, frames_per_packet=per)
            _, packets = encode_all(settings, frames_of(pose, c, segments=weights))
            streams.append((settings.header, packets))
        else:
            streams.append(encode(model, pose, c, kbps=8.0, intra_seconds=intra, frames_per_packet=per))
    return streams


def junk_model() -> tuple[str, bytes]:
    body = b"FCMODEL\x00" + bytes(range(256)) * 4
    digest = hashlib.sha256(body).digest()
    return digest[:16].hex(), body + digest


# ---------------------------------------------------------------- the hostile publisher


class Stream:
    """A valid stream as a publisher sends it: session, counters, pts offsets, send times."""

    def __init__(self, header, packets, session: int, model_port: int, version: int = 1):
        self.header, self.header_bytes = header, header.to_bytes()
        self.packets = [bytes(p) for p in packets]
        self.intra = [p.intra for p in packets]
        self.periods = packets[-1].pts + packets[-1].n_frames
        self.session, self.model_port = session, model_port
        self.version = version
        self.k = 0
        self.counter = 0
        self.sent_v2: list[list[bytes]] = []      # the last version-2 messages (for replays)

    def env(self, kind, **fields) -> wire.Envelope:
        base = {"kind": kind, "session": self.session, "counter": self.counter,
                "send_us": time.time_ns() // 1000, "pts_offset": (self.k // len(self.packets)) * self.periods}
        base.update(fields)
        return wire.Envelope(**base)

    def info(self) -> dict:
        return {"model_port": self.model_port, "kbps": 8.0, "source": "fuzz"}

    def next(self) -> list[list[bytes]]:
        """The next packet, with its HEADER if it is intra (version 2: the next 1 to 4
        packets in one message, never across the end of a pass)."""
        if self.version == 2:
            return self._next_v2()
        i = self.k % len(self.packets)
        out = []
        if self.intra[i]:
            out.append(wire.build_header_message(self.env(wire.HEADER), self.header_bytes, self.info()))
        out.append(wire.build_packet_message(self.env(wire.PACKET), self.packets[i]))
        self.k += 1
        self.counter = (self.counter + 1) & 0xFFFFFFFF
        return out

    def offset(self) -> int:
        return (self.k // len(self.packets)) * self.periods

    def _next_v2(self) -> list[list[bytes]]:
        i = self.k % len(self.packets)
        n = min(1 + self.k % 4, len(self.packets) - i)
        data, intra = self.packets[i:i + n], any(self.intra[i:i + n])
        out = []
        if intra:
            info = self.info() if self.k % 3 else {k: v for k, v in self.info().items() if k in RECEIVER_INFO_KEYS}
            out.append(wire.header_message(self.session, self.header_bytes, info, self.counter))
        out.append(wire.packet_message(self.counter, time.time_ns() // 1_000_000, data,
                                       self.offset() if intra or self.k % 5 == 0 else None))
        self.k += n
        self.counter = (self.counter + n) & 0xFFFFFFFF
        self.sent_v2 = (self.sent_v2 + out)[-32:]
        return out


def flip(rng: random.Random, data: bytes, n: int | None = None) -> bytes:
    b = bytearray(data)
    for _ in range(n or rng.randrange(1, 6)):
        if b:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return bytes(b)


def fix_crc(header: bytes) -> bytes:
    """Recompute a stream header's CRC over its (mutated) body, as a hostile encoder would."""
    try:
        from facecast.codec.bitstream import header_size
        size = header_size(header)
    except Exception:  # noqa: BLE001 - a header whose size cannot be told: keep it as it is
        return header
    if size > len(header):
        return header
    body = header[:size - 4]
    return body + struct.pack("<I", zlib.crc32(body)) + header[size:]


def random_msgpack(rng: random.Random, depth: int = 0):
    r = rng.random()
    if depth > 4 or r < 0.5:
        return rng.choice([0, -1, 2 ** 63 - 1, -(2 ** 63), 2 ** 64 - 1, 1.5, float("nan"), float("inf"),
                           True, None, "", "x" * rng.choice([10, 256, 257, 1000]),
                           b"\x00" * rng.choice([1, 256, 257]), 65535, 65536, -5,
                           msgpack.ExtType(1, b"") if rng.random() < 0.5 else msgpack.ExtType(2, b"xy")])
    if r < 0.75:
        return [random_msgpack(rng, depth + 1) for _ in range(rng.choice([0, 1, 3, 16, 17]))]
    keys = ["model_port", "model_bytes", "kbps", "intra_frames", "source", "x", 1, b"k"]
    return {rng.choice(keys): random_msgpack(rng, depth + 1) for _ in range(rng.choice([0, 1, 4, 32, 33]))}


def hostile_header(rng: random.Random, header: StreamHeader, model, junk_id: str) -> bytes:
    """A header with a valid CRC and hostile field values."""
    h = header
    field = rng.choice(["n_c", "n_c", "segments", "segments", "rate", "steps", "origin", "classes",
                        "offset", "model_id", "rho"])
    try:
        if field == "n_c":
            n = rng.choice([0, 1, h.n_c - 1, h.n_c + 1, model.t_combined, model.t_combined + 1, 255])
            h = dataclasses.replace(h, rho_codes=tuple(rng.randrange(4) for _ in range(max(n, 0))))
        elif field == "segments":
            count = rng.choice([0, 1, 2, 4, 8])
            h = dataclasses.replace(h, segments=tuple(
                SegmentCoding(rng.randrange(256), tuple(rng.randrange(4) for _ in range(rng.choice([0, 1, 4, 40, 255]))))
                for _ in range(count)))
        elif field == "rate":
            h = dataclasses.replace(h, rate=Fraction(rng.choice([1, 2, 25, 240, 241, 1000, 65535]),
                                                     rng.choice([1, 1, 1, 3, 1001, 65535])))
        elif field == "steps":
            h = dataclasses.replace(h, c_step_code=rng.randrange(256),
                                    pose_step_codes=tuple(rng.choice([0, 255, rng.randrange(256), c])
                                                          for c in h.pose_step_codes))
        elif field == "origin":
            h = dataclasses.replace(h, pose_origin=tuple(rng.choice([-32768, 32767, 0, o]) for o in h.pose_origin))
        elif field == "classes":
            h = dataclasses.replace(h, pose_intra_class=tuple(rng.randrange(8, 24) for _ in range(4)),
                                    pose_pred_class=tuple(rng.randrange(16) for _ in range(4)))
        elif field == "offset":
            h = dataclasses.replace(h, offset_code=rng.randrange(33))
        elif field == "model_id":
            h = dataclasses.replace(h, model_id=rng.choice([junk_id, f"{rng.getrandbits(128):032x}", "0" * 32]))
        else:
            h = dataclasses.replace(h, rho_codes=tuple(rng.randrange(4) for _ in h.rho_codes))
        return h.to_bytes()
    except Exception:  # noqa: BLE001 - the encoder's own checks refused it: send it raw instead
        return fix_crc(flip(rng, header.to_bytes()))


_KINDS = ["valid", "envelope_bits", "envelope_fields", "lengths", "info", "header_fields",
          "header_bytes", "packet_bytes", "packet_foreign", "pts_jump", "session", "end",
          "models", "random", "v2_replay"]
_WEIGHTS = [30, 6, 8, 6, 5, 10, 6, 10, 4, 3, 4, 0.3, 2, 5, 2]


def _hostile_envelope_field(rng: random.Random, envelope: bytes) -> bytes:
    """One envelope field (magic, version, kind, flags, session, counter, send time, pts
    offset) set to an extreme or random value."""
    e = bytearray(envelope)
    which = rng.randrange(8)
    if which == 0:
        e[:4] = rng.choice([b"FCNX", b"fcnw", b"\x00" * 4])
    elif which == 1:
        e[4] = rng.choice([0, 2, 255])
    elif which == 2:
        e[5] = rng.choice([0, 4, 255, 1, 2, 3])
    elif which == 3:
        e[6 + rng.randrange(2)] = rng.randrange(1, 256)
    elif which == 4:
        e[8:12] = struct.pack("<I", rng.getrandbits(32))
    elif which == 5:
        e[12:16] = struct.pack("<I", rng.choice([0, 2 ** 32 - 1, 2 ** 31, rng.getrandbits(32)]))
    elif which == 6:
        e[16:24] = struct.pack("<Q", rng.choice([0, 2 ** 64 - 1, rng.getrandbits(64)]))
    else:
        e[24:32] = struct.pack("<q", rng.choice([-1, -(2 ** 63), 2 ** 40 - 1, 2 ** 40, 2 ** 63 - 1]))
    return bytes(e)


def _mutate_lengths(rng: random.Random, m: list[bytes]) -> None:
    """Cut, extend, add, drop or empty one frame of the message ``m``, in place."""
    op = rng.randrange(5)
    i = rng.randrange(len(m))
    if op == 0:
        m[i] = m[i][:rng.randrange(len(m[i]) + 1)]
    elif op == 1:
        m[i] = m[i] + rng.randbytes(rng.choice([1, 31, 700, 65536 - len(m[i]) - 1]))
    elif op == 2:
        m.append(rng.randbytes(rng.randrange(0, 64)))
    elif op == 3 and len(m) > 1:
        del m[rng.randrange(1, len(m))]
    else:
        m[i] = b""


def _envelope_messages(rng: random.Random, kind: str, s: Stream) -> list[list[bytes]]:
    """The next messages of the stream (or an END), their envelopes or frames mutated."""
    msgs = s.next() if rng.random() < 0.9 else [wire.build_end_message(s.env(wire.END))]
    out = []
    for m in msgs:
        m = list(m)
        if kind == "envelope_bits":
            m[0] = flip(rng, m[0])
        elif kind == "envelope_fields":
            m[0] = _hostile_envelope_field(rng, m[0])
        else:
            _mutate_lengths(rng, m)
        out.append(m)
    return out


def _info_message(rng: random.Random, s: Stream) -> list[list[bytes]]:
    """A HEADER whose info map is random msgpack, random bytes or hostile known fields."""
    blob = msgpack.packb(random_msgpack(rng), use_bin_type=True) if rng.random() < 0.7 \
        else rng.randbytes(rng.randrange(0, 1100))
    if rng.random() < 0.3:
        blob = msgpack.packb({"model_port": rng.choice([0, 1, 65535, 65536, -1, s.model_port]),
                              "model_bytes": rng.choice([-1, 0, 2 ** 40]),
                              "kbps": rng.choice([float("nan"), 1e308, -1.0, 8])}, use_bin_type=True)
    return [[s.env(wire.HEADER).to_bytes(), s.header_bytes, blob[:1100]]]


def _header_field_messages(rng: random.Random, s: Stream, model, junk_id: str) -> list[list[bytes]]:
    hb = hostile_header(rng, s.header, model, junk_id)
    out = [wire.build_header_message(s.env(wire.HEADER), hb, s.info())]
    if rng.random() < 0.7:                      # and the packets that follow it
        out += [m for m in s.next() if m[0][5] == wire.PACKET]
    return out


def _header_byte_messages(rng: random.Random, s: Stream) -> list[list[bytes]]:
    hb = flip(rng, s.header_bytes, rng.randrange(1, 4))
    if rng.random() < 0.7:
        hb = fix_crc(hb)
    return [[s.env(wire.HEADER).to_bytes(), hb, msgpack.packb(s.info())]]


def _packet_byte_messages(rng: random.Random, s: Stream) -> list[list[bytes]]:
    """The next packet flipped, cut, extended, spliced with another or re-sequenced."""
    i = s.k % len(s.packets)
    data = s.packets[i]
    op = rng.randrange(5)
    if op == 0:
        data = flip(rng, data)
    elif op == 1:
        data = data[:rng.randrange(1, len(data) + 1)]
    elif op == 2:
        data = data + rng.randbytes(rng.randrange(1, 200))
    elif op == 3:
        data = rng.choice(s.packets)[:rng.randrange(1, 8)] + data[rng.randrange(len(data)):]
    else:
        data = bytes([rng.randrange(256)]) + data[1:]
    msgs = s.next()
    msgs[-1] = wire.build_packet_message(wire.parse_envelope(msgs[-1][0]), data or b"\x00")
    return msgs


def _foreign_packet_messages(rng: random.Random, streams: list[Stream], s: Stream) -> list[list[bytes]]:
    other = rng.choice(streams)
    msgs = s.next()
    msgs[-1] = wire.build_packet_message(wire.parse_envelope(msgs[-1][0]), rng.choice(other.packets))
    return msgs


def _pts_jump_messages(rng: random.Random, s: Stream) -> list[list[bytes]]:
    """A HEADER and a valid packet whose pts offset jumps (clamped to the 40-bit field)."""
    jump = rng.choice([1 << 34, (1 << 40) - 1, 0, 251, -251, 1 << 20])
    i = s.k % len(s.packets)
    base = (s.k // len(s.packets)) * s.periods
    env = s.env(wire.PACKET, pts_offset=min(max(base + jump, 0), (1 << 40) - 1))
    s.counter = (s.counter + 1) & 0xFFFFFFFF
    return [wire.build_header_message(s.env(wire.HEADER, pts_offset=env.pts_offset),
                                      s.header_bytes, s.info()),
            wire.build_packet_message(env, s.packets[i])]


def _session_messages(rng: random.Random, streams: list[Stream]) -> list[list[bytes]]:
    """Valid messages of some stream sent in a new or an old session (its own left as it was)."""
    other = rng.choice(streams)
    old = other.session
    other.session = rng.choice([rng.getrandbits(32), old, 0, 2 ** 32 - 1])
    out = other.next()
    other.session = old
    return out


# ---------------------------------------------------------------- version 2's mutations




def _hostile_v2_field(rng: random.Random, frame: bytes) -> bytes:
    """One field of a version-2 message set to an extreme or random value: the magic, the
    kind byte (kind, flags, count), counter, send time, session, a LEB128 number."""
    e = bytearray(frame)
    which = rng.randrange(7)
    if which == 0:
        e[0] = rng.choice([0xF3, 0x46, 0x00, 0xFF])
    elif which == 1 and len(e) > 1:
        e[1] = rng.randrange(256)
    elif which == 2 and len(e) > 1:
        e[1] = (e[1] & 0xF0) | rng.randrange(16)           # a count that the lengths do not match
    elif which == 3 and len(e) >= 4:
        e[2:4] = struct.pack("<H", rng.choice([0, 65535, 32768, rng.getrandbits(16)]))
    elif which == 4 and len(e) >= 6:
        e[2:6] = struct.pack("<I", rng.getrandbits(32))      # send time, or a HEADER's session
    elif len(e) > 6:                                        # a LEB128 number after the fixed part
        at = rng.randrange(6, min(len(e), 12))
        junk = rng.choice([b"\x80" * rng.choice([3, 6, 7, 20]), b"\x00", b"\xff\xff\x7f", b"\xff\xff\x03",
                           uleb128(rng.choice([0, 1 << 40, (1 << 40) - 1, 65535, 65536, 2 ** 63]))])
        e[at:at + rng.randrange(0, 3)] = junk
    else:
        e += rng.randbytes(rng.randrange(1, 8))
    return bytes(e)


def _v2_packet_messages(rng: random.Random, s: Stream, foreign: list[Stream] | None = None) -> list[list[bytes]]:
    """The next message of a version-2 stream with hostile packets in valid framing."""
    msgs = s.next()
    last = wire.parse_message(msgs[-1], now_ms=0)
    packets = list(last.packets)
    i = rng.randrange(len(packets))
    if foreign:
        packets[i] = rng.choice(rng.choice(foreign).packets)
    else:
        data = packets[i]
        op = rng.randrange(4)
        if op == 0:
            data = flip(rng, data)
        elif op == 1:
            data = data[:rng.randrange(1, len(data) + 1)]
        elif op == 2:
            data = data + rng.randbytes(rng.randrange(1, 200))
        else:
            data = rng.choice(s.packets)[:rng.randrange(1, 8)] + data[rng.randrange(len(data)):]
        packets[i] = data or b"\x00"
    msgs[-1] = wire.packet_message(last.envelope.counter, time.time_ns() // 1_000_000, packets,
                                   last.envelope.pts_offset)
    return msgs


def _v2_variant(rng: random.Random, kind: str, s: Stream, streams: list[Stream], model, junk_id: str):
    """A fuzz step of ``kind`` for a version-2 stream."""
    if kind in ("envelope_bits", "envelope_fields", "lengths"):
        msgs = s.next() if rng.random() < 0.9 else [wire.end_message(s.session)]
        out = []
        for m in msgs:
            m = list(m)
            if kind == "envelope_bits":
                head = flip(rng, m[0][:10])
                m[0] = head + m[0][10:]
            elif kind == "envelope_fields":
                m[0] = _hostile_v2_field(rng, m[0])
            else:
                _mutate_lengths(rng, m)
            out.append(m)
        return out
    if kind == "info":
        blob = msgpack.packb(random_msgpack(rng), use_bin_type=True) if rng.random() < 0.7 \
            else rng.randbytes(rng.randrange(0, 1100))
        if rng.random() < 0.3:
            blob = msgpack.packb({"model_port": rng.choice([0, 65536, -1, s.model_port]),
                                  "max_delay_ms": rng.choice([-1, 0, 1000, 1001, 2 ** 40, 1.5, "x"])},
                                 use_bin_type=True)
        head = wire.header_message(s.session, s.header_bytes, {}, s.counter)[0]
        return [[bytes([head[0], head[1] | 0x10]) + head[2:-1] + blob[:1100]]]   # the info flag, a hostile map
    if kind == "header_fields":
        out = [wire.header_message(s.session, hostile_header(rng, s.header, model, junk_id), s.info(), s.counter)]
        return out + (s.next()[-1:] if rng.random() < 0.7 else [])
    if kind == "header_bytes":
        hb = flip(rng, s.header_bytes, rng.randrange(1, 4))
        return [wire.header_message(s.session, fix_crc(hb) if rng.random() < 0.7 else hb, s.info(), s.counter)]
    if kind == "packet_bytes":
        return _v2_packet_messages(rng, s)
    if kind == "packet_foreign":
        return _v2_packet_messages(rng, s, foreign=streams)
    if kind == "pts_jump":
        jump = rng.choice([1 << 34, (1 << 40) - 1, 0, 251, -251, 1 << 20])
        offset = min(max(s.offset() + jump, 0), (1 << 40) - 1)
        msg = wire.packet_message(s.counter, time.time_ns() // 1_000_000, [s.packets[s.k % len(s.packets)]], offset)
        s.counter = (s.counter + 1) & 0xFFFFFFFF
        return [msg]
    if kind == "end":
        end = [wire.end_message(s.session)]
        s.session = rng.getrandbits(32)
        return end
    if kind == "models":
        model_id = rng.choice([junk_id, f"{rng.getrandbits(128):032x}"])
        hb = dataclasses.replace(s.header, model_id=model_id).to_bytes()
        return [wire.header_message(s.session, hb, s.info() if rng.random() < 0.5 else None)]
    # v2_replay: a message of this stream's past, sent again
    return [list(rng.choice(s.sent_v2))] if s.sent_v2 else s.next()


_V2_KINDS = {"envelope_bits", "envelope_fields", "lengths", "info", "header_fields", "header_bytes",
             "packet_bytes", "packet_foreign", "pts_jump", "end", "models", "v2_replay"}


def generate(rng: random.Random, streams: list[Stream], current: Stream, model, junk_id: str):
    """(kind, [messages]) of one fuzz step."""
    kind = rng.choices(_KINDS, _WEIGHTS)[0]
    s = current
    if s.version == 2 and kind in _V2_KINDS:
        return kind, _v2_variant(rng, kind, s, streams, model, junk_id)
    if kind == "v2_replay":
        kind = "valid"
    if kind == "valid":
        return kind, s.next()
    if kind in ("envelope_bits", "envelope_fields", "lengths"):
        return kind, _envelope_messages(rng, kind, s)
    if kind == "info":
        return kind, _info_message(rng, s)
    if kind == "header_fields":
        return kind, _header_field_messages(rng, s, model, junk_id)
    if kind == "header_bytes":
        return kind, _header_byte_messages(rng, s)
    if kind == "packet_bytes":
        return kind, _packet_byte_messages(rng, s)
    if kind == "packet_foreign":
        return kind, _foreign_packet_messages(rng, streams, s)
    if kind == "pts_jump":
        return kind, _pts_jump_messages(rng, s)
    if kind == "session":
        return kind, _session_messages(rng, streams)
    if kind == "end":
        # The stream ends (a player's run ends with it); the publisher restarts in a new session.
        end = [wire.build_end_message(s.env(wire.END))]
        s.session = rng.getrandbits(32)
        return kind, end
    if kind == "models":
        model_id = rng.choice([junk_id, f"{rng.getrandbits(128):032x}"])
        hb = dataclasses.replace(s.header, model_id=model_id).to_bytes()
        return kind, [wire.build_header_message(s.env(wire.HEADER), hb, s.info())]
    n = rng.randrange(1, 4)                         # random frames
    frames = [rng.choice([b"FCNW", b"FCNW", b"\xf2", b"\xf2", b""]) + rng.randbytes(rng.choice([0, 4, 28, 60, 300]))
              for _ in range(n)]
    return "random", [frames]


# ---------------------------------------------------------------- the targets


class Sink:
    """Counts frames and checks each is a sane image; on request (``recrop``) drops the
    player's canvas, from the player's own thread, so that it is cropped again around the
    next face drawn, hostile or not."""

    def __init__(self):
        self.frames = 0
        self.bad = 0
        self.player = None
        self.recrop = threading.Event()
        self.recropped = 0
        self.largest = 0

    def write(self, frame) -> None:
        image = frame.image
        self.frames += 1
        self.largest = max(self.largest, image.shape[0] * image.shape[1])
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            self.bad += 1
        if self.recrop.is_set() and self.player is not None:
            self.recrop.clear()
            self.player._background = None
            self.recropped += 1

    def close(self) -> None:
        pass


class Runner:
    """``target.run(...)`` in a thread, again whenever it returns (a player ends at an END)."""

    def __init__(self, name, run):
        self.name, self.run = name, run
        self.stop = threading.Event()
        self.errors: list[str] = []
        self.runs = 0
        self.thread = threading.Thread(target=self._loop, daemon=True, name=f"fuzz-{name}")
        self.thread.start()

    def _loop(self):
        while not self.stop.is_set():
            self.runs += 1
            try:
                self.run(self.stop)
            except BaseException as exc:  # noqa: BLE001 - a crash: counted, reported, the target restarted
                self.errors.append(f"{type(exc).__name__}: {exc}")
                if len(self.errors) > 20:
                    return

    def close(self):
        self.stop.set()
        self.thread.join(10)
        return not self.thread.is_alive()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--segments", action="store_true", help="a multi-segment (mam) model")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for wire-fuzz.json")
    args = ap.parse_args()
    thread_errors: list[str] = []
    threading.excepthook = lambda a: thread_errors.append(f"{a.thread.name}: {a.exc_type.__name__}: {a.exc_value}")
    with tempfile.TemporaryDirectory(prefix="facecast-wire-fuzz-") as tmp:
        return run(Path(tmp), args, thread_errors)


def run(work: Path, args, thread_errors) -> int:
    t_start = time.monotonic()
    model_path, model = make_model(work, args.segments)
    junk_id, junk = junk_model()
    service = ModelService({model.model_id: model_path.read_bytes(), junk_id: junk})
    pub, endpoint = _publisher()
    rng = random.Random(args.seed)
    streams = [Stream(h, p, rng.getrandbits(32), service.port, version)
               for version in (1, 2) for h, p in make_streams(model, args.segments)]
    sink, player_a, relay, player_b, runners = _start_targets(work, model, model_path, service, endpoint)

    _warm_up(pub, streams[0], player_a, player_b)
    base_a, base_relay = _delivered_a(player_a), _delivered_relay(relay)
    gc.collect()
    rss_before = rss_kb()

    fuzz_start = time.monotonic()
    kinds, stalls, sent, stall_sample, topic_sent = _fuzz(
        args, rng, pub, streams, model, junk_id, sink, player_a, relay, runners, base_a, base_relay)
    fuzz_seconds = time.monotonic() - fuzz_start

    # After: a fresh session of the valid stream must decode in both players, in each version.
    valid_after = {}
    for version in (2, 1):
        good = Stream(streams[0].header, [p for p in make_streams(model, args.segments)[0][1]],
                      rng.getrandbits(32), service.port, version)
        for name, ok in _valid_after(pub, good, sink, player_a, relay, player_b).items():
            valid_after[f"{name}_v{version}"] = ok
    alive = {r.name: r.thread.is_alive() for r in runners}
    gc.collect()
    rss_after = rss_kb()
    stats_a, stats_b = player_a.summary(), player_b.summary()
    closed = {r.name: r.close() for r in runners}
    relay.close()
    pub.close(0)
    service.close()

    crashes = sum(len(r.errors) for r in runners) + len(thread_errors)
    internal = stats_a["internal_errors"] + stats_b["internal_errors"] + relay.stats["internal_errors"]
    result = {
        "messages_sent": sent, "seed": args.seed, "segments": bool(args.segments),
        "model": {"id": model.model_id, "t_combined": model.t_combined,
                  "segments": len(getattr(model, "segments", ()))},
        "kinds": dict(sorted(kinds.items())),
        "delivered_to_subscribers": topic_sent, "stalled_batches": stalls, "stall_sample": stall_sample,
        "player_a": {**{k: stats_a.get(k) for k in _PLAYER_KEYS}, "sink_frames": sink.frames,
                     "bad_images": sink.bad, "canvas_recropped": sink.recropped,
                     "largest_image_pixels": sink.largest,
                     "runs": runners[0].runs, "last_error": player_a.receiver.last_error},
        "relay": dict(relay.stats),
        "player_b": {**{k: stats_b.get(k) for k in _PLAYER_KEYS}, "runs": runners[2].runs},
        "alive_at_end": alive, "stopped_cleanly": closed,
        "valid_after": valid_after,
        "crashes": crashes, "crash_sample": ([e for r in runners for e in r.errors] + thread_errors)[:5],
        "exceptions_other_than_counted_drops": internal,
        "rss_kb": {"before": rss_before, "after": rss_after, "growth": rss_after - rss_before},
        "model_requests": service.requests,
        "fuzz_seconds": round(fuzz_seconds, 1), "seconds": round(time.monotonic() - t_start, 1),
    }
    result["target_met"] = bool(crashes == 0 and internal == 0 and all(alive.values())
                                and all(result["valid_after"].values()) and sink.bad == 0
                                and rss_after - rss_before < 50 * 1024 and sent >= args.messages)
    _report(result, args.out)
    return 0 if result["target_met"] else 1


_PLAYER_KEYS = ["messages", "malformed", "headers", "unfit_headers", "model_errors", "model_pending",
                "packets", "stale_packets", "waiting_packets", "orphan_packets", "undecodable_packets",
                "decoded_frames", "wire_bytes",
                "lost_packets", "sessions", "internal_errors", "reanchored_gaps", "clamped_canvas",
                "absurd_poses", "bad_models", "bad_model_headers", "model_fetch_errors", "skipped_frames",
                "frames"]


def _publisher():
    """The hostile PUB socket on loopback, its send high-water mark high enough that a
    batch is never dropped on the publisher's side: (socket, endpoint)."""
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.setsockopt(zmq.SNDHWM, 100_000)
    pub.bind(f"tcp://{HOST}:*")
    return pub, pub.getsockopt_string(zmq.LAST_ENDPOINT)


def _start_targets(work: Path, model, model_path: Path, service: ModelService, endpoint: str):
    """Player A (rendering, model pre-cached), the relay and player B behind it, each run
    in a restarting ``Runner``: (sink, player_a, relay, player_b, runners)."""
    cache_a = work / "cache-a"
    ModelCache(cache_a).store(model.model_id, model_path.read_bytes())
    sink = Sink()
    quiet = lambda text: None
    player_a = Player(endpoint, cache_dir=cache_a, model_endpoint=service.endpoint, sinks=[sink],
                      render=True, log=quiet)
    sink.player = player_a
    relay = Relay(endpoint, f"tcp://{HOST}:*", cache_dir=work / "cache-relay",
                  upstream_model_endpoint=service.endpoint)
    player_b = Player(relay.endpoint, cache_dir=work / "cache-b", render=False, log=quiet)

    def play(player):
        def again(stop):
            player.receiver.ended = False           # it played an END out: play on, as a new `play` would
            player.run(stop=stop)
        return again

    runners = [Runner("player_a", play(player_a)), Runner("relay", lambda stop: relay.run(stop)),
               Runner("player_b", play(player_b))]
    return sink, player_a, relay, player_b, runners


def _delivered_a(player_a) -> int:
    return player_a.receiver.stats["messages"]


def _delivered_relay(relay) -> int:
    st = relay.stats
    return st["forwarded"] + st["malformed"] + st["internal_errors"]


def _settle(player_a, relay, expect_a, expect_relay, timeout=1.5) -> bool:
    """Wait until player A and the relay have taken what the PUB socket delivered."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if _delivered_a(player_a) >= expect_a and _delivered_relay(relay) >= expect_relay:
            return True
        time.sleep(0.002)
    return False


def _warm_up(pub, s: Stream, player_a, player_b) -> None:
    """The valid stream until both players show frames (at most 20 s)."""
    warm_end = time.monotonic() + 20
    while time.monotonic() < warm_end and (player_a.rendered < 5 or player_b.receiver.stats["decoded_frames"] < 5):
        for m in s.next():
            pub.send_multipart(m)
        time.sleep(0.02)


def _fuzz(args, rng, pub, streams, model, junk_id, sink, player_a, relay, runners, base_a, base_relay):
    """Send ``args.messages`` hostile messages in batches, each waited for by player A and
    the relay: (kinds, stalled batches, sent, stall sample, messages with the topic prefix)."""
    kinds, stalls, sent, stall_sample = Counter(), 0, 0, []
    topic_sent = 0
    current = streams[0]
    while sent < args.messages:
        if rng.random() < 0.2:                  # another stream (of either version) every ~1,000 messages
            current = rng.choice(streams)
        if sent // 5000 != (sent + BATCH) // 5000:
            sink.recrop.set()
        for _ in range(BATCH):
            kind, msgs = generate(rng, streams, current, model, junk_id)
            for m in msgs:
                if not m or any(len(f) > MAX_FRAME for f in m):
                    continue
                pub.send_multipart(m)
                sent += 1
                kinds[kind] += 1
                if any(m[0].startswith(topic) for topic in wire.TOPICS):
                    topic_sent += 1
            if sent >= args.messages:
                break
        if not _settle(player_a, relay, base_a + topic_sent, base_relay + topic_sent):
            stalls += 1
            if len(stall_sample) < 5:
                stall_sample.append({"at": sent, "player_a_short": base_a + topic_sent - _delivered_a(player_a),
                                     "relay_short": base_relay + topic_sent - _delivered_relay(relay),
                                     "player_a_resubscribed": player_a.resubscribed,
                                     "relay_resubscribed": relay.stats["resubscribed"],
                                     "player_a_runs": runners[0].runs})
            base_a = _delivered_a(player_a) - topic_sent            # what was lost is not waited for again
            base_relay = _delivered_relay(relay) - topic_sent
    return kinds, stalls, sent, stall_sample, topic_sent


def _valid_after(pub, good: Stream, sink: Sink, player_a, relay, player_b) -> dict:
    """Send the fresh valid stream (at most 20 s) until both players decode it and A shows it."""
    a0, b0 = player_a.receiver.stats["decoded_frames"], player_b.receiver.stats["decoded_frames"]
    shown0 = sink.frames
    end = time.monotonic() + 20
    while time.monotonic() < end:
        for m in good.next():
            pub.send_multipart(m)
        time.sleep(0.02)
        if (player_a.receiver.stats["decoded_frames"] - a0 >= 25 and player_b.receiver.stats["decoded_frames"] - b0 >= 25
                and sink.frames - shown0 >= 10):
            break
    a_ok = player_a.receiver.stats["decoded_frames"] - a0 >= 25 and sink.frames - shown0 >= 10
    b_ok = player_b.receiver.stats["decoded_frames"] - b0 >= 25
    relay_ok = relay.stats["forwarded"] > 0 and b_ok
    return {"player_a": a_ok, "relay": relay_ok, "player_b": b_ok}


def _report(result: dict, out: Path) -> None:
    """Print the result; write it to ``out`` too, if that folder can be written."""
    text = json.dumps(result)
    print(text)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "wire-fuzz.json").write_text(text + "\n")
    except OSError:
        pass


if __name__ == "__main__":
    sys.exit(main())
