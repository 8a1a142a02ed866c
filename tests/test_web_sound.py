"""The browser receiver's sound (web/static/sound.js) in headless Chromium.

* AUDIO messages parsed by the page agree with net/wire.py's ``parse_audio``: the same
  fields, or an error naming the same field (spec/wire.md "Audio", A1..A5), on valid
  messages and mutated ones;
* a stream with sound: the page decodes its Opus packets (WebCodecs) and schedules each at
  the instant the display clock shows the same stream time, so a frame drawn and its sound
  are within 40 ms (p99); without ``?sound=1`` (no click) nothing plays;
* malformed AUDIO messages are dropped and counted, and the face plays on.
"""

from __future__ import annotations

import asyncio
import random
import time

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the web extra is not installed")
from test_web_page import RATE, HostileServer, Page, chromium, good_stream, run_hostile  # noqa: E402,F401

from facecast.net import wire  # noqa: E402

AUDIO_RATE = 48_000
SAMPLES_PER_FRAME = AUDIO_RATE // RATE        # 1920: two 20 ms packets a video frame


@pytest.fixture(scope="module")
def browser():
    # a page may start its sound unasked (?sound=1), as after a viewer's click
    yield from chromium("--autoplay-policy=no-user-gesture-required")


@pytest.fixture(scope="module")
def tone_packets():
    """20 ms Opus packets (16 kbit/s, mono, 48 kHz) of 12 s of a 440 Hz tone."""
    from facecast.net.audio import OpusEncoder

    t = np.arange(12 * AUDIO_RATE) / AUDIO_RATE
    pcm = (8000 * np.sin(2 * np.pi * 440 * t)).astype(np.int16)
    enc = OpusEncoder(16.0)
    return [data for pts, data in enc.encode(pcm) + enc.encode(None) if pts >= 0]


# ---------------------------------------------------------------- parsing

PARSE_JS = """async ([hexes]) => {
  const { parseAudio } = await import('/static/sound.js');
  const fromHex = (h) => new Uint8Array(h.match(/../g) ? h.match(/../g).map((x) => parseInt(x, 16)) : []);
  const toHex = (b) => Array.from(b, (x) => x.toString(16).padStart(2, '0')).join('');
  return hexes.map((h) => {
    try {
      const a = parseAudio(fromHex(h));
      return { ok: true, counter: a.counter, pts: a.pts, frame: a.frameSamples,
               packets: a.packets.map(toHex) };
    } catch (err) {
      return { ok: false, name: err.name, field: err.message.split(':')[0] };
    }
  });
}"""


def python_parse(data: bytes) -> dict:
    try:
        a = wire.parse_audio(data, 0)
    except wire.WireError as exc:
        return {"ok": False, "name": "WireError", "field": str(exc).split(":")[0]}
    return {"ok": True, "counter": a.counter, "pts": a.pts, "frame": a.frame_samples,
            "packets": [p.hex() for p in a.packets]}


def audio_messages(rng: random.Random, n: int) -> list[bytes]:
    """Valid AUDIO messages and mutations of them (cut, bytes changed, format and lengths)."""
    out = []
    for _ in range(n):
        count = rng.randrange(1, 17)
        packets = [rng.randbytes(rng.choice([1, 2, 40, 127, 128, 300, 1275])) for _ in range(count)]
        frame = rng.choice(sorted(wire.FRAME_CODES.values()))
        pts = rng.choice([0, 1, 960, 2 ** 21, 2 ** 40 - 1, rng.randrange(2 ** 40)])
        good = wire.audio_message(rng.randrange(1 << 16), rng.randrange(1 << 16), pts, packets, frame)[0]
        out.append(good)
        bad = bytearray(good)
        choice = rng.randrange(4)
        if choice == 0:
            bad = bad[:rng.randrange(0, len(bad))]
        elif choice == 1:
            for _ in range(rng.randrange(1, 4)):
                bad[rng.randrange(2, len(bad))] = rng.randrange(256)
        elif choice == 2:                       # the pts made 7 bytes long, or over 2^40 - 1
            bad = bad[:6] + bytes([0xFF] * rng.choice([6, 7])) + bytes([0x00]) + bad[7:]
        else:
            bad += rng.randbytes(rng.randrange(1, 1300))
        out.append(bytes(bad))
    return out


def test_the_page_parses_audio_messages_as_net_wire_does(browser):
    server = HostileServer({}, lambda ws: asyncio.sleep(0))
    page = Page(browser, server.url)
    try:
        messages = audio_messages(random.Random(11), 600)
        messages += [b"\xf2\x01" + bytes(6), b"\xf2\x01" + bytes(5) + b"\x80", bytes([0xF2, 0x01, 0, 0, 0, 0, 0, 0x60, 1])]
        got = page.page.evaluate(PARSE_JS, [[m.hex() for m in messages]])
        want = [python_parse(m) for m in messages]
        assert sum(w["ok"] for w in want) >= 600 and sum(not w["ok"] for w in want) >= 200
        for m, g, w in zip(messages, got, want):
            assert g == w, (m.hex()[:80], g, w)
    finally:
        page.close()
        server.close()


# ---------------------------------------------------------------- playing

def sound_script(stream, tone, *, session=7, frames=400, broken=False):
    """The face stream in real time with its sound: per video frame its two 20 ms packets,
    one AUDIO message each, pts on the same timeline; ``broken``: malformed AUDIO too."""
    _, _, header, packets = stream

    async def script(ws):
        clock = asyncio.get_running_loop().time
        start = clock()
        await ws.send(wire.header_message(session, header, {"max_delay_ms": 0, "audio_codec": "opus",
                                                             "audio_rate": AUDIO_RATE, "audio_channels": 1,
                                                             "audio_kbps": 16.0})[0])
        for k in range(frames):
            now_ms = time.time_ns() // 1_000_000
            offset = (k // len(packets)) * len(packets)
            await ws.send(wire.packet_message(k, now_ms, [packets[k % len(packets)]], offset)[0])
            for j in (0, 1):
                i = 2 * k + j
                await ws.send(wire.audio_message(i, now_ms, i * 960, [tone[i % len(tone)]])[0])
            if broken and k % 5 == 0:
                good = wire.audio_message(0, now_ms, 2 * k * 960, [tone[0]])[0]
                await ws.send(good[:7])                                   # cut inside the pts
                await ws.send(good[:8] + b"\x70" + good[9:])              # frame code 7
            await asyncio.sleep(max(0.0, start + (k + 1) / RATE - clock()))
        await ws.send(wire.end_message(session)[0])

    return script


def test_the_page_plays_the_sound_in_time_with_the_face(browser, request, tone_packets):
    stream = request.getfixturevalue("good_stream")        # test_web_page's fixture
    ident, data, _, _ = stream
    server = HostileServer({ident: data}, sound_script(stream, tone_packets))
    quiet = Page(browser, server.url)                       # no click, no ?sound=1: silence
    page = Page(browser, server.url + "?sound=1")
    try:
        # the sound that came before the model and the first face is late, and dropped;
        # from then on the packets are played in their time (a loaded machine's decoder
        # can be late for a few: 2 % of them with two busy processes beside, 6 % at load 6)
        first = page.wait(lambda s: s.get("audio_played", 0) >= 20, 40, "the sound playing")
        page.page.evaluate("() => window.facecastPage.resetMeasurements()")
        s = page.wait(lambda s: s["audio_played"] >= first["audio_played"] + 150, 40,
                      "150 more sound packets played")
        assert s["sound"] == "on" and s["audio_decode_errors"] == 0 and s["page_errors"] == 0, s
        assert s["audio_decoded"] >= s["audio_played"]
        assert s["audio_late"] - first["audio_late"] <= 0.1 * (s["audio_played"] - first["audio_played"]), s
        # a frame drawn against the instant its sound was scheduled for
        assert s["av_sync_ms_p99"] is not None and s["av_sync_ms_p99"] < 40, s
        q = quiet.stats()
        assert q["audio_messages"] > 100 and q["sound"] == "off" and q["audio_played"] == 0, q
        assert not page.errors and not quiet.errors
    finally:
        page.close()
        quiet.close()
        server.close()


def test_malformed_audio_is_dropped_and_the_page_plays_on(browser, request, tone_packets):
    stream = request.getfixturevalue("good_stream")
    ident, data, _, _ = stream
    s, _ = run_hostile(browser, {ident: data}, sound_script(stream, tone_packets, broken=True),
                       lambda s: s["malformed"] >= 20 and s["frames"] > 40, "broken AUDIO dropped, frames on")
    assert s["state"] == "playing" and "AUDIO" in s["last_error"], s
