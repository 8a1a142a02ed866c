"""The browser's decoder (web/static/*.js) against the spec's vectors and the Python reference.

In headless Chromium, the ES modules served over http from 127.0.0.1 (ES modules need http):

1. every vector of spec/vectors/ (versions 1 and 2, with and without segments, the loss
   scenarios, the concealed frames) decodes bit for bit (float64 bytes compared in hex),
   and so do two streams the vectors lack: pts past 2**53, and concealment past the
   128-packet wrap of seq;
2. every invalid vector is rejected with the spec's error name;
3. 100,000 fuzzed packets (and fuzzed headers and stream files) raise nothing but
   BitstreamError, and a sample decodes exactly as codec/bitstream.py does;
4. wire.js reads what net/wire.py and net/batch.py build, drops every hostile message with
   WireError naming the spec's check, and agrees with net/wire.py on fuzzed messages; the
   info map's msgpack reader agrees with net/wire.parse_info.

Needs Debian's chromium and playwright; skipped when either is missing.
"""

from __future__ import annotations

import copy
import json
import random
import re
import struct
from pathlib import Path

import pytest
from page_server import PageServer
from facecast.codec.bitstream import Decoder, Packet, parse_header, split_stream
from facecast.net import wire
from facecast.net.batch import Batcher, timed_messages

from facecast.errors import BitstreamError

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "spec" / "vectors"
CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
FUZZ_PACKETS = 100_000
FUZZ_SAMPLE = 2_000          # of them replayed through the Python decoder


# ---------------------------------------------------------------- the page


@pytest.fixture(scope="module")
def base_url():
    with PageServer(folders={"vectors": VECTORS}) as server:
        yield server.url.rstrip("/")


# Helpers the tests call in the page: hex in, plain JSON-able records out.
PRELUDE = r"""
async () => {
  const B = await import('/static/bitstream.js');
  const W = await import('/static/wire.js');
  const M = await import('/static/msgpack.js');
  const fromHex = (h) => Uint8Array.from((h.match(/../g) || []).map((x) => parseInt(x, 16)));
  const toHex = (b) => Array.from(b, (x) => x.toString(16).padStart(2, '0')).join('');
  const f64 = (a) => toHex(new Uint8Array(Float64Array.from(a).buffer));
  const frame = (f) => ({pts: String(f.pts), pose: f64(f.pose), c: f64(f.c),
    segments: f.segments.map((s) => (s === null ? null : f64(s))), guessed: f.guessed});
  const failure = (e) => ({ok: false, error: String(e && e.message), type: e && e.name,
    bitstream: e instanceof B.BitstreamError, wire: e instanceof W.WireError});
  const attempt = (fn) => { try { return {ok: true, value: fn()}; } catch (e) { return failure(e); } };
  const model = (m) => ({modelId: m.modelId, combinedVariances: m.combinedVariances,
    segmentVariances: m.segmentVariances || []});
  // Decode `packets` in order with a fresh decoder: one outcome per packet.
  const run = (headerHex, m, packets, conceal) => {
    const dec = new B.Decoder(fromHex(headerHex), model(m), {conceal});
    return packets.map((p) => {
      const r = attempt(() => dec.decode(fromHex(p)).map(frame));
      return r.ok ? {ok: true, frames: r.value, synchronised: dec.synchronised} : r;
    });
  };
  window.fc = {B, W, M, fromHex, toHex, f64, frame, failure, attempt, model, run};
  return true;
}
"""


@pytest.fixture(scope="module")
def page(base_url):
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium, installed by .ci/run)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            page = browser.new_page()
            page.goto(base_url + "/")
            assert page.evaluate(PRELUDE)
            yield page
        finally:
            browser.close()


# ---------------------------------------------------------------- the vectors


def _load(name):
    return json.loads((VECTORS / name).read_text())


MODEL = _load("model.json")
SEGMENT_VARIANCES = _load("expected-segments.json")["segment_variances"]


def _model(segments: bool) -> dict:
    return {"modelId": MODEL["model_id"], "combinedVariances": MODEL["combined_variances"],
            "segmentVariances": SEGMENT_VARIANCES if segments else []}


def _f64(values) -> str:
    values = list(values)
    return struct.pack(f"<{len(values)}d", *values).hex()


def _expected_frame(f) -> dict:
    out = {"pts": str(f["pts"]), "pose": _f64(f["pose"]), "c": _f64(f["c"])}
    if "segments" in f:
        out["segments"] = [None if s is None else _f64(s) for s in f["segments"]]
    return out


def _same_frames(got: list, expected: list) -> bool:
    want = [_expected_frame(f) for f in expected]
    have = [{k: g[k] for k in want[0]} if want else g for g in got]
    return have == want


def _stream(name: str) -> tuple[str, list[str]]:
    data = (VECTORS / name).read_bytes()
    header, packets = split_stream(data)
    return header.to_bytes().hex(), [p.hex() for p in packets]


STREAMS = [("stream.fcs", False), ("stream-segments.fcs", True), ("v2-stream.fcs", False),
           ("v2-stream-segments.fcs", True)]


def test_the_version_1_vectors_decode_bit_for_bit(page):
    expected = _load("expected.json")
    header = (VECTORS / "header.bin").read_bytes()
    packets = [(VECTORS / p["file"]).read_bytes().hex() for p in expected["packets"]]
    # the header's fields as the page reads them
    fields = page.evaluate("(h) => { const x = fc.B.parseStreamHeader(fc.fromHex(h)); return "
                           "{version: x.version, modelId: x.modelId, rate: x.rateNum + '/' + x.rateDen, "
                           "nC: x.nC, cStep: x.cStep, poseStep: x.poseStep, rho: x.rho, size: x.size}; }",
                           header.hex())
    want = expected["header_fields"]
    assert fields == {"version": 1, "modelId": MODEL["model_id"], "rate": want["rate"] + "/1",
                      "nC": want["n_c"], "cStep": want["c_step_code"], "poseStep": want["pose_step_codes"],
                      "rho": want["rho_codes"], "size": len(header)}
    # the packet files with header.bin, and the stream file split by the page
    split = page.evaluate("(h) => { const s = fc.B.splitStream(fc.fromHex(h)); "
                          "return {header: fc.toHex(s.header.bytes), packets: s.packets.map(fc.toHex)}; }",
                          (VECTORS / "stream.fcs").read_bytes().hex())
    assert split == {"header": header.hex(), "packets": packets}
    outcomes = page.evaluate("([h, m, p]) => fc.run(h, m, p, false)", [header.hex(), _model(False), packets])
    for k, (got, p) in enumerate(zip(outcomes, expected["packets"])):
        assert got["ok"], (k, got)
        assert _same_frames(got["frames"], p["frames"]), k
        assert not any(f["guessed"] for f in got["frames"])


@pytest.mark.parametrize("name, segments", [("expected-segments.json", True),
                                            ("v2-expected.json", False),
                                            ("v2-expected-segments.json", True)])
def test_the_segment_and_version_2_vectors_decode_bit_for_bit(page, name, segments):
    expected = _load(name)
    header, packets = _stream(expected["stream_file"])
    if "hex" in expected["packets"][0]:
        assert packets == [p["hex"] for p in expected["packets"]]
    outcomes = page.evaluate("([h, m, p]) => fc.run(h, m, p, false)", [header, _model(segments), packets])
    assert len(outcomes) == len(expected["packets"])
    for k, (got, p) in enumerate(zip(outcomes, expected["packets"])):
        assert got["ok"] and _same_frames(got["frames"], p["frames"]), (k, got)
    # the loss scenarios: each packet that remains gives its frames or the error named
    for scenario in expected.get("scenarios", []):
        lost = set(scenario["lost"])
        kept = [k for k in range(len(packets)) if k not in lost]
        for conceal in (False, True):
            outcomes = page.evaluate("([h, m, p, c]) => fc.run(h, m, p, c)",
                                     [header, _model(segments), [packets[k] for k in kept], conceal])
            concealed = {int(k): v for k, v in scenario.get("concealed (informative)", {}).items()}
            for k, got in zip(kept, outcomes):
                want = scenario["outcome"][str(k)]
                if conceal and k in concealed:
                    assert got["ok"] and _same_frames(got["frames"], concealed[k]), (lost, k, got)
                    assert all(f["guessed"] for f in got["frames"])
                elif want == "frames":
                    assert got["ok"] and _same_frames(got["frames"], expected["packets"][k]["frames"]), (lost, k)
                    assert conceal or not any(f["guessed"] for f in got["frames"])
                elif not conceal:
                    assert not got["ok"] and got["bitstream"] and want in got["error"], (lost, k, got)


def _zero_residual_stream(gap: int, n_packets: int) -> tuple[bytes, list[bytes]]:
    """header.bin, then an intra packet at pts 0 and predicted packets each ``gap`` frame
    periods after the one before, every residual 0: made with the reference's range coder."""
    from facecast.codec import bitstream, entropy

    header = bitstream.StreamHeader.from_bytes((VECTORS / "header.bin").read_bytes())
    tables = bitstream.StreamTables.of(header, MODEL["combined_variances"])
    probs = bitstream.initial_contexts()
    packets = []
    for k in range(n_packets):
        enc = entropy.RangeEncoder()
        if k == 0:
            entropy.encode_exp_golomb_k(enc, 0, bitstream.PTS_K)
            entropy.encode_signed(enc, 0)
        else:
            enc.bit(probs, bitstream.CTX_GAP, 1)
            entropy.encode_exp_golomb(enc, gap - 2)          # gap = 1 + (1 + EG0)
            enc.bit(probs, bitstream.CTX_Q_CHANGE, 0)
        entropy.encode_tree(enc, probs, bitstream.CTX_FRAMES, 0, 4)
        base, rice = tables.coding(bitstream.INTRA if k == 0 else bitstream.PREDICTED)
        for j in range(tables.n_core):
            entropy.encode_residual(enc, probs, base[j], rice[j], 0)
        packets.append(bytes([(0x80 if k == 0 else 0) | k % 128]) + enc.finish())
    return header.to_bytes(), packets


def test_pts_past_2_53_stay_exact(page):
    """The spec's integers are unbounded: 4,100 predicted packets, each 2**41 frame periods
    after the last (the longest gap the code carries), take pts past 2**53, where a
    Number can no longer count by one; the page gives them exactly (as BigInts)."""
    gap = 1 << 41
    header, packets = _zero_residual_stream(gap, 4100)
    got = page.evaluate("""([h, m, p]) => {
        const dec = new fc.B.Decoder(fc.fromHex(h), fc.model(m));
        return p.map((x) => { const [f] = dec.decode(fc.fromHex(x));
                              return [String(f.pts), typeof f.pts, fc.f64(f.pose)]; }); }""",
                        [header.hex(), _model(False), [p.hex() for p in packets]])
    first = Decoder(header, _Model(_model(False))).decode(packets[0])[0]
    assert [int(g[0]) for g in got] == [k * gap for k in range(len(packets))]
    assert all(g[1] == ("number" if k * gap < (1 << 53) else "bigint") for k, g in enumerate(got))
    assert {g[2] for g in got} == {_f64(first.pose)}


def test_concealment_past_128_packets_follows_the_guessed_references(page):
    """A version-2 stream of 160 long-term packets (K = 4) whose intra packets are all lost
    but the first: concealing, each guess becomes the reference, so the pts stay right
    after seq (mod 128) wraps; the page decodes every packet as the reference does."""
    import numpy as np
    from facecast.codec.encoder import EncoderSettings, encode_all

    from facecast.params import FrameParams

    header = split_stream((VECTORS / "v2-stream.fcs").read_bytes())[0]
    base = [f for p in _load("expected.json")["packets"] for f in p["frames"]]
    frames = [FrameParams(k, np.array(base[k % len(base)]["pose"]), np.array(base[k % len(base)]["c"]), ())
              for k in range(480)]
    settings = EncoderSettings(header=header, variances=np.array(MODEL["combined_variances"]),
                               intra_interval=4 * 2, frames_per_packet=2, recovery_interval=1)
    _, packets = encode_all(settings, frames)
    kept = [p for k, p in enumerate(packets) if k == 0 or not p.intra]
    assert len(kept) > 128 + 8
    got = page.evaluate("([h, m, p]) => fc.run(h, m, p, true)",
                        [header.to_bytes().hex(), _model(False), [p.data.hex() for p in kept]])
    reference = Decoder(header, _Model(_model(False)), conceal=True)
    want = [_python_outcome(reference, p.data) for p in kept]
    assert [g["ok"] for g in got] == [w["ok"] for w in want]
    assert [g["frames"] for g in got if g["ok"]] == [w["frames"] for w in want if w["ok"]]
    # past the wrap, the frames are guessed but at their own pts
    late = [(g, p) for g, p in list(zip(got, kept))[-20:] if g["ok"]]
    assert len(late) > 10 and all(f["guessed"] for g, _ in late for f in g["frames"])
    assert [[int(f["pts"]) for f in g["frames"]] for g, _ in late] == \
        [list(range(p.pts, p.pts + p.n_frames)) for _, p in late]


# ---------------------------------------------------------------- the invalid vectors

INVALID_JS = r"""
([c, m, defaultHeader, firsts]) => {
  const bytes = fc.fromHex(c.hex);
  return fc.attempt(() => {
    if (c.what === 'header') {
      new fc.B.Decoder(fc.B.parseStreamHeader(bytes), fc.model(m));
    } else if (c.what === 'stream') {
      const s = fc.B.splitStream(bytes);
      const dec = new fc.B.Decoder(s.header, fc.model(m));
      s.packets.forEach((p) => dec.decode(p));
    } else {
      const dec = new fc.B.Decoder(fc.fromHex(c.header_hex || defaultHeader), fc.model(m));
      firsts.forEach((p) => dec.decode(fc.fromHex(p)));
      dec.decode(bytes);
    }
    return 'accepted';
  });
}
"""


@pytest.mark.parametrize("name, stream", [("invalid.json", None), ("v2-invalid.json", "v2-stream.fcs")])
def test_every_invalid_vector_is_rejected_with_the_spec_s_error_name(page, name, stream):
    if stream is None:
        header = (VECTORS / "header.bin").read_bytes().hex()
        packets = [(VECTORS / p["file"]).read_bytes().hex() for p in _load("expected.json")["packets"]]
    else:
        header, packets = _stream(stream)
    cases = _load(name)
    assert cases
    for case in cases:
        firsts = [packets[k] for k in case["decode_first"]]
        got = page.evaluate(INVALID_JS, [case, _model(False), header, firsts])
        names = case["error_names"]
        names = [names] if isinstance(names, str) else names
        assert not got["ok"], case["name"]
        assert got["bitstream"], (case["name"], got)
        assert any(n in got["error"] for n in names), (case["name"], got["error"], names)


# ---------------------------------------------------------------- fuzzing against the reference

FUZZ_JS = r"""
([streams, n, sampleEvery, seed]) => {
  // mulberry32: a small seeded generator (the same cases on every run)
  let s = seed >>> 0;
  const rand = () => { s = (s + 0x6D2B79F5) >>> 0; let t = s; t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61); return ((t ^ (t >>> 14)) >>> 0) / 4294967296; };
  const int = (k) => Math.floor(rand() * k);
  const data = streams.map((st) => ({packets: st.packets.map(fc.fromHex),
    prefixes: [false, true].map((conceal) => {
      const dec = new fc.B.Decoder(fc.fromHex(st.header), fc.model(st.model), {conceal});
      const out = [dec.clone()];
      for (const p of st.packets) { dec.decode(fc.fromHex(p)); out.push(dec.clone()); }
      return out;
    })}));
  const all = data.flatMap((d) => d.packets);
  const mutate = (p) => {
    const op = int(8);
    let b = p.slice();
    if (op <= 1) {                                  // flip 1..4 bits
      for (let i = 1 + int(4); i > 0; i--) b[int(b.length)] ^= 1 << int(8);
    } else if (op === 2) {                          // truncate (perhaps to nothing)
      b = b.slice(0, int(b.length));
    } else if (op === 3) {                          // splice two packets
      const q = all[int(all.length)];
      const cut = int(b.length + 1);
      b = new Uint8Array([...b.slice(0, cut), ...q.slice(int(q.length + 1))]);
    } else if (op === 4) {                          // random bytes
      b = new Uint8Array(1 + int(int(3) === 0 ? 300 : 24)).map(() => int(256));
    } else if (op === 5) {                          // change byte 0 (I, seq)
      b[0] = int(256);
    } else if (op === 6) {                          // insert or delete a byte
      const at = int(b.length + 1);
      b = int(2) ? new Uint8Array([...b.slice(0, at), int(256), ...b.slice(at)])
        : new Uint8Array([...b.slice(0, at), ...b.slice(at + 1)]);
    } else {                                        // set a run of bytes to 0x00 or 0xff
      const at = int(b.length);
      b.fill(int(2) ? 0 : 255, at, at + 1 + int(8));
    }
    if (int(5000) === 0) b = new Uint8Array(65536 + int(2)).fill(0x80);
    return b;
  };
  const outcome = (dec, p) => {
    try {
      const frames = dec.decode(p).map(fc.frame);
      return {ok: true, frames};
    } catch (e) {
      if (!(e instanceof fc.B.BitstreamError)) throw e;
      return {ok: false, error: e.message};
    }
  };
  const foreign = [];
  const sample = [];
  let accepted = 0;
  const t0 = performance.now();
  for (let i = 0; i < n; i++) {
    const si = int(data.length);
    const d = data[si];
    const conceal = int(2);
    const k = int(d.packets.length);
    const base = int(3) ? d.packets[k] : d.packets[int(d.packets.length)];
    const bad = mutate(base);
    const dec = d.prefixes[conceal][k].clone();
    const follow = d.packets[(k + 1) % d.packets.length];   // how the decoder goes on after it
    try {
      if (i % sampleEvery === 0) {
        const rec = {stream: si, conceal: conceal === 1, k, bad: fc.toHex(bad), follow: fc.toHex(follow),
                     outcomes: [outcome(dec, bad), outcome(dec, follow)]};
        if (rec.outcomes[0].ok) accepted += 1;
        sample.push(rec);
      } else {
        let ok = true;
        try { dec.decode(bad); } catch (e) { if (!(e instanceof fc.B.BitstreamError)) throw e; ok = false; }
        try { dec.decode(follow); } catch (e) { if (!(e instanceof fc.B.BitstreamError)) throw e; }
        if (ok) accepted += 1;
      }
    } catch (e) {
      foreign.push({i, error: String(e), stack: String(e.stack), bad: fc.toHex(bad).slice(0, 400)});
    }
  }
  return JSON.stringify({foreign, sample, accepted, ms: performance.now() - t0});
}
"""


def _fuzz_streams():
    out = []
    for name, segments in STREAMS:
        header, packets = _stream(name)
        out.append({"header": header, "packets": packets, "model": _model(segments)})
    return out


class _Model:
    def __init__(self, m):
        self.model_id = m["modelId"]
        self.combined_variances = m["combinedVariances"]
        self.segment_variances = tuple(m["segmentVariances"])


def _python_outcome(decoder, data: bytes) -> dict:
    try:
        frames = decoder.decode(data)
    except BitstreamError as exc:
        return {"ok": False, "error": str(exc)}
    out = []
    for f in frames:
        out.append({"pts": str(f.pts), "pose": _f64(f.pose), "c": _f64(f.c),
                    "segments": [None if s is None else _f64(s) for s in f.segments],
                    "guessed": decoder.last_concealed})
    return {"ok": True, "frames": out}


def _error_name(message: str) -> str:
    """The error name a message starts with (the reference adds an index to some:
    ``offset_code[0]``, which contains the spec's name ``offset_code``)."""
    return re.sub(r"\[0\]$", "", message.split(":", 1)[0])


def test_fuzzed_packets_raise_only_bitstream_errors_and_decode_as_the_reference(page):
    streams = _fuzz_streams()
    result = json.loads(page.evaluate(FUZZ_JS, [streams, FUZZ_PACKETS, FUZZ_PACKETS // FUZZ_SAMPLE, 20261220]))
    assert result["foreign"] == [], result["foreign"][:3]
    assert len(result["sample"]) == FUZZ_SAMPLE
    # mutations must reach the decoder's depths, not die at the first byte
    assert 0.01 * FUZZ_PACKETS < result["accepted"] < 0.9 * FUZZ_PACKETS
    # the reference decoder, in the same state, on the same bytes
    prefixes = []
    for st in streams:
        per_conceal = []
        for conceal in (False, True):
            dec = Decoder(bytes.fromhex(st["header"]), _Model(st["model"]), conceal=conceal)
            states = [copy.deepcopy(dec)]
            for p in st["packets"]:
                dec.decode(bytes.fromhex(p))
                states.append(copy.deepcopy(dec))
            per_conceal.append(states)
        prefixes.append(per_conceal)
    kinds = {"accepted": 0, "rejected": 0}
    for rec in result["sample"]:
        dec = copy.deepcopy(prefixes[rec["stream"]][rec["conceal"]][rec["k"]])
        want = [_python_outcome(dec, bytes.fromhex(rec["bad"])), _python_outcome(dec, bytes.fromhex(rec["follow"]))]
        for got, ref in zip(rec["outcomes"], want):
            assert got["ok"] == ref["ok"], (rec, ref)
            if ref["ok"]:
                assert got["frames"] == ref["frames"], rec
            else:
                assert _error_name(got["error"]) == _error_name(ref["error"]), (got["error"], ref["error"])
        kinds["accepted" if want[0]["ok"] else "rejected"] += 1
    assert kinds["accepted"] > 20 and kinds["rejected"] > 20, kinds


HEADER_FUZZ_JS = r"""
([inputs, m, n, seed, asStream]) => {
  let s = seed >>> 0;
  const rand = () => { s = (s + 0x6D2B79F5) >>> 0; let t = s; t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61); return ((t ^ (t >>> 14)) >>> 0) / 4294967296; };
  const int = (k) => Math.floor(rand() * k);
  const bases = inputs.map(fc.fromHex);
  const out = [];
  const foreign = [];
  for (let i = 0; i < n; i++) {
    let b = bases[int(bases.length)].slice();
    const op = int(4);
    if (op === 0) { for (let j = 1 + int(3); j > 0; j--) b[int(b.length)] ^= 1 << int(8); }
    else if (op === 1) b = b.slice(0, int(b.length + 1));
    else if (op === 2) { b[int(Math.min(b.length, 60))] = int(256); }
    else { const at = int(b.length + 1); b = new Uint8Array([...b.slice(0, at), ...new Uint8Array(1 + int(4)).map(() => int(256)), ...b.slice(at)]); }
    if (!asStream && int(2) && b.length >= 8) {    // a CRC that matches, to reach the checks after H7
      new DataView(b.buffer).setUint32(b.length - 4, fc.B.crc32(b, 0, b.length - 4), true);
    }
    try {
      let r;
      if (asStream) {
        const x = fc.B.splitStream(b);
        r = {ok: true, header: fc.toHex(x.header.bytes), packets: x.packets.map(fc.toHex)};
      } else {
        const x = fc.B.parseStreamHeader(b);
        new fc.B.Decoder(x, fc.model(m));
        r = {ok: true, size: x.size, version: x.version, nC: x.nC, nSegments: x.nSegments};
      }
      out.push({bytes: fc.toHex(b), ...r});
    } catch (e) {
      if (!(e instanceof fc.B.BitstreamError)) { foreign.push({error: String(e), stack: String(e.stack), bytes: fc.toHex(b)}); continue; }
      out.push({bytes: fc.toHex(b), ok: false, error: e.message});
    }
  }
  return JSON.stringify({out, foreign});
}
"""


@pytest.mark.parametrize("as_stream", [False, True], ids=["header", "stream file"])
def test_fuzzed_headers_and_stream_files_are_read_as_the_reference_reads_them(page, as_stream):
    if as_stream:
        inputs = [(VECTORS / name).read_bytes().hex() for name, _ in STREAMS]
    else:
        inputs = [_stream(name)[0] for name, _ in STREAMS]
    result = json.loads(page.evaluate(HEADER_FUZZ_JS, [inputs, _model(True), 3000, 7, as_stream]))
    assert result["foreign"] == [], result["foreign"][:3]
    model = _Model(_model(True))
    accepted = 0
    for rec in result["out"]:
        data = bytes.fromhex(rec["bytes"])
        try:
            if as_stream:
                header, packets = split_stream(data)
                want = {"ok": True, "header": header.to_bytes().hex(), "packets": [p.hex() for p in packets]}
            else:
                header, size = parse_header(data)
                if size != len(data):
                    raise BitstreamError("header: bytes after the header's CRC")
                Decoder(header, model)
                want = {"ok": True, "size": size, "version": header.version, "nC": header.n_c,
                        "nSegments": header.n_segments}
        except BitstreamError as exc:
            want = {"ok": False, "error": str(exc)}
        got = {k: v for k, v in rec.items() if k != "bytes"}
        if want["ok"]:
            accepted += 1
            assert got == want, rec["bytes"]
        else:
            assert not got["ok"], (rec["bytes"], want)
            # a stream file's errors are prefixed "stream: " (the reference's: "stream: ")
            assert _error_name(got["error"].removeprefix("stream: ")) == \
                _error_name(want["error"].removeprefix("stream: ")), (got["error"], want["error"])
    assert 20 < accepted < len(result["out"]) - 20


# ---------------------------------------------------------------- the wire

WIRE_JS = r"""
([messages, nowMs]) => messages.map((h) => {
  try {
    const m = fc.W.parseMessage(fc.fromHex(h), {nowMs});
    const out = {ok: true, kind: m.kind};
    if (m.kind === 'header') Object.assign(out, {session: m.session, counter: m.counter,
      streamHeader: fc.toHex(m.streamHeader), info: m.info});
    if (m.kind === 'packet') Object.assign(out, {counter: m.counter, sendMs: m.sendMs,
      ptsOffset: m.ptsOffset, packets: m.packets.map(fc.toHex)});
    if (m.kind === 'end') out.session = m.session;
    if (m.kind === 'audio') out.bytes = fc.toHex(m.bytes);
    return out;
  } catch (e) {
    return fc.failure(e);
  }
})
"""
NOW_MS = 1_700_000_000_150


def _python_message(data: bytes) -> dict:
    try:
        msg = wire.parse_message([data], now_ms=NOW_MS)
    except wire.WireError as exc:
        return {"ok": False, "error": str(exc)}
    env = msg.envelope
    if env.kind == wire.HEADER:
        return {"ok": True, "kind": "header", "session": env.session, "counter": env.counter,
                "streamHeader": bytes(msg.stream_header).hex(),
                "info": {k: v for k, v in msg.info.items() if not k.startswith("audio_")}
                if msg.has_info else None}
    if env.kind == wire.PACKET:
        return {"ok": True, "kind": "packet", "counter": env.counter, "sendMs": env.send_us // 1000,
                "ptsOffset": env.pts_offset, "packets": [bytes(p).hex() for p in msg.packets]}
    if env.kind == wire.END:
        return {"ok": True, "kind": "end", "session": env.session}
    return {"ok": True, "kind": "audio", "bytes": data.hex()}


def _valid_messages() -> list[bytes]:
    header, packets = _stream("v2-stream.fcs")
    hb = bytes.fromhex(header)
    data = [bytes.fromhex(p) for p in packets]
    out = [wire.header_message(0xDEADBEEF, hb)[0],
           wire.header_message(7, hb, {"model_port": 5556, "max_delay_ms": 120, "kbps": 2.5,
                                       "source": "grid s1", "intra_frames": 13, "model_bytes": 1 << 40,
                                       "unknown": [1, 2]}, 65535 + 9)[0],
           wire.end_message(0xFFFFFFFF)[0],
           wire.packet_message(0x1234, 1_700_000_000_123, data[:3], 300)[0],
           wire.packet_message(70_000, 1_700_000_000_000, data[:1])[0],
           wire.packet_message(1, 1_700_000_000_100, (data * 2)[:16], (1 << 40) - 1)[0]]
    # a paced stream through the publisher's aggregation (120 ms), HEADERs and END included
    items = []
    for k, p in enumerate(data):
        items.append((0.04 * k, Packet(p, k % 128, k, bool(p[0] & 0x80), 1), 3000 * (k // 8)))
    batcher = Batcher(session=99, max_delay_ms=120)
    out += [m[0] for _, m in timed_messages(batcher, hb, {"model_port": 0}, items,
                                            wall_ms_at=lambda t: NOW_MS + round(t * 1000), end=True)]
    out.append(batcher.welcome)
    return out


def test_wire_messages_built_by_net_wire_and_batch_read_the_same(page):
    messages = _valid_messages()
    assert any(m[1] >> 6 == 2 and m[1] & 0x0F for m in messages)      # some carry several packets
    got = page.evaluate(WIRE_JS, [[m.hex() for m in messages], NOW_MS])
    for m, g in zip(messages, got):
        assert g == _python_message(m), m.hex()
    # the spec's worked example, byte for byte
    example = bytes.fromhex("f2 a2 34 12 7b 68 ac 02 05 03 80 01 02 03 04 01 aa bb 02 cc")
    [g] = page.evaluate(WIRE_JS, [[example.hex()], NOW_MS])
    assert g == {"ok": True, "kind": "packet", "counter": 0x1234, "sendMs": 1_700_000_000_123,
                 "ptsOffset": 300, "packets": ["8001020304", "01aabb", "02cc"]}


def _v2(data: bytes) -> bytes:
    return bytes([0xF2]) + data


# (message, the spec's error name it must start with): tests/test_net_wire.py's hostile
# version-2 messages, and the checks they exercise (spec/wire.md V2..V14)
HOSTILE = [
    (_v2(b""), "envelope"),
    (b"", "envelope"),
    (_v2(b"\x00" + bytes(8)), "envelope kind"),
    (_v2(b"\x02" + bytes(8)), "envelope kind"),
    (_v2(b"\x3f" + bytes(8)), "envelope kind"),
    (_v2(b"\x90" + bytes(4) + b"\x01"), "envelope flags"),
    (_v2(b"\x80" + bytes(3)), "PACKET"),
    (_v2(b"\x80" + bytes(4)), "PACKET packet"),
    (_v2(b"\x81" + bytes(4) + b"\x00\x01\x02"), "PACKET length"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\x7f\x01"), "PACKET length"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\xff\x01"), "PACKET length"),
    (_v2(b"\x81" + bytes(4) + b"\x80"), "PACKET length"),
    (_v2(b"\x82" + bytes(4) + b"\x01\x01\x01\x02"), "PACKET packet"),
    (_v2(b"\x81" + bytes(4) + b"\x05\x01"), "PACKET packet"),
    (_v2(b"\x80" + bytes(4) + bytes(65536)), "PACKET packet"),
    (_v2(b"\x80" + bytes(4) + bytes(65590)), "message"),
    (_v2(b"\x81" + bytes(4) + b"\xff\xff\x03" + bytes(65536)), "PACKET"),
    (_v2(b"\xa0" + bytes(4) + b"\x80\x80\x80\x80\x80\x80\x01" + b"p"), "envelope pts_offset"),
    (_v2(b"\xa0" + bytes(4) + b"\x80\x80\x80\x80\x80\x20" + b"p"), "envelope pts_offset"),
    (_v2(b"\xa0" + bytes(4) + b"\x80"), "envelope pts_offset"),
    (_v2(b"\x48" + bytes(4) + b"\x31" + bytes(49)), "envelope flags"),
    (_v2(b"\x40" + bytes(3)), "HEADER"),
    (_v2(b"\x60" + bytes(4) + b"\x01"), "HEADER"),
    (_v2(b"\x40" + bytes(4) + b"\x30" + bytes(48)), "HEADER stream header"),
    (_v2(b"\x40" + bytes(4) + b"\xff\x7f" + bytes(60)), "HEADER stream header"),
    (_v2(b"\x40" + bytes(4) + b"\xff\xff\xff\x01" + bytes(60)), "HEADER stream header"),
    (_v2(b"\x40" + bytes(4) + b"\x31" + bytes(48)), "HEADER stream header"),
    (_v2(b"\x40" + bytes(4) + b"\x31" + bytes(49) + b"\x80"), "HEADER"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49)), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + bytes(1025)), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x91\x01"), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xacmax_delay_ms\xcd\x03\xe9"), "info max_delay_ms"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xaamodel_port\xce\x00\x01\x00\x00"), "info model_port"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xaamodel_port\xcb" + bytes(8)), "info model_port"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xaamodel_port\xc3"), "info model_port"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xabmodel_bytes\xff"), "info model_bytes"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xa4kbps\xa1x"), "info kbps"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xa6source\x01"), "info source"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\x01\x01"), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xa1a\xd4\x01\x00"), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xa1a\xda\x01\x01" + bytes(257)), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x81\xa1a\xdc\x00\x11" + bytes(17)), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\xa2\xed\xa0"), "info"),
    (_v2(b"\x50" + bytes(4) + b"\x31" + bytes(49) + b"\x80\x00"), "info"),
    (_v2(b"\xc1" + bytes(4)), "envelope flags"),
    (_v2(b"\xc0" + bytes(5)), "END"),
    (_v2(b"\xc0" + bytes(3)), "END"),
    (b"FCNW" + bytes([1, 2, 0, 0]) + bytes(24), "envelope version"),
    (b"\x00" * 8, "envelope magic"),
]


def test_hostile_wire_messages_give_wire_error_naming_the_check(page):
    got = page.evaluate(WIRE_JS, [[m.hex() for m, _ in HOSTILE], NOW_MS])
    for (message, name), g in zip(HOSTILE, got):
        assert not g["ok"] and g["wire"], (message[:12].hex(), g)
        assert g["error"].startswith(name + ":"), (message[:12].hex(), name, g["error"])
        if message[:1] == b"\xf2":       # net/wire.py drops it too (it reads version 1 as well)
            assert not _python_message(message)["ok"], message[:12].hex()
    assert "version 1" in got[-2]["error"]
    # the AUDIO kind byte (0x01) is handed on unparsed
    [audio] = page.evaluate(WIRE_JS, [["f201" + "00" * 10], NOW_MS])
    assert audio == {"ok": True, "kind": "audio", "bytes": "f201" + "00" * 10}


WIRE_FUZZ_JS = r"""
([bases, n, seed, nowMs]) => {
  let s = seed >>> 0;
  const rand = () => { s = (s + 0x6D2B79F5) >>> 0; let t = s; t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61); return ((t ^ (t >>> 14)) >>> 0) / 4294967296; };
  const int = (k) => Math.floor(rand() * k);
  const msgs = bases.map(fc.fromHex);
  const out = [];
  const foreign = [];
  for (let i = 0; i < n; i++) {
    let b = msgs[int(msgs.length)].slice();
    const op = int(5);
    if (op === 0) { for (let j = 1 + int(3); j > 0; j--) b[int(Math.min(b.length, int(2) ? 12 : b.length))] ^= 1 << int(8); }
    else if (op === 1) b = b.slice(0, int(b.length + 1));
    else if (op === 2) b[1] = int(256);
    else if (op === 3) { const at = int(b.length + 1); b = new Uint8Array([...b.slice(0, at), ...new Uint8Array(1 + int(6)).map(() => int(256)), ...b.slice(at)]); }
    else { const at = 1 + int(b.length); b[at] = [0, 0x7f, 0x80, 0xff, 0xc0, 0xc1, 0xd4, 0xc7, 0x91, 0x81][int(10)]; }
    if (b.length > 0) b[0] = int(20) ? 0xF2 : b[0];
    try {
      const m = fc.W.parseMessage(b, {nowMs});
      out.push({bytes: fc.toHex(b), ok: true, kind: m.kind, info: m.info ?? null,
                packets: m.packets ? m.packets.map(fc.toHex) : null, counter: m.counter ?? null,
                ptsOffset: m.ptsOffset ?? null, session: m.session ?? null});
    } catch (e) {
      if (!(e instanceof fc.W.WireError)) { foreign.push({error: String(e), stack: String(e.stack), bytes: fc.toHex(b)}); continue; }
      out.push({bytes: fc.toHex(b), ok: false, error: e.message});
    }
  }
  // BigInt (an info int beyond 2^53) as "big:N"
  return JSON.stringify({out, foreign}, (k, x) => (typeof x === 'bigint' ? 'big:' + x : x));
}
"""


def _tag_big(info):
    """Info ints beyond 2**53 as the page's JSON carries its BigInts."""
    if info is None:
        return None
    return {k: f"big:{v}" if isinstance(v, int) and abs(v) > (1 << 53) - 1 else v for k, v in info.items()}


def test_fuzzed_wire_messages_give_only_wire_errors_and_match_net_wire(page):
    bases = [m.hex() for m in _valid_messages() if len(m) < 2000]
    result = json.loads(page.evaluate(WIRE_FUZZ_JS, [bases, 20_000, 11, NOW_MS]))
    assert result["foreign"] == [], result["foreign"][:3]
    accepted = 0
    for rec in result["out"]:
        data = bytes.fromhex(rec["bytes"])
        if len(data) > 1 and data[1] == wire.AUDIO_KIND_BYTE:
            continue                      # parsed by net/audio.py, handed on unparsed by wire.js
        want = _python_message(data)
        if data[:4] == b"FCNW" or data[:1] != b"\xf2":
            assert not rec["ok"]
            continue
        assert rec["ok"] == want["ok"], (rec, want)
        if want["ok"]:
            accepted += 1
            assert rec["kind"] == want["kind"]
            for key in ("info", "packets", "counter", "ptsOffset", "session"):
                if key in want:
                    have, expected = rec[key], _tag_big(want[key]) if key == "info" else want[key]
                    if key == "info" and have and "kbps" in have:   # a whole Number arrives as an int
                        have["kbps"] = float(have["kbps"])
                    assert have == expected, (key, rec["bytes"], have, expected)
        else:
            assert _error_name(rec["error"]).split(" ")[0] == _error_name(want["error"]).split(" ")[0], \
                (rec["error"], want["error"])
    assert accepted > 1000


def test_the_info_map_reader_agrees_with_net_wire_parse_info(page):
    rng = random.Random(3)
    import msgpack
    blobs = [msgpack.packb(x, use_bin_type=True) for x in (
        {"model_port": 1, "kbps": 2}, {"kbps": 1.5, "source": "é", "x": {"y": [1, 2.5, None, True]}},
        {"model_bytes": (1 << 64) - 1}, {"model_bytes": -1}, {"intra_frames": -(1 << 63)},
        {b"bin": 1, "model_port": None}, [1], 3, "s", None, {"__proto__": 1, "constructor": 2},
        {"model_port": 65536}, {"model_port": -1}, {"max_delay_ms": 1001}, {"max_delay_ms": True},
        {"a" * 256: "b" * 256}, {"a": [[[[[]]]]]}, {str(i): i for i in range(32)},
        {str(i): i for i in range(33)}, {"a": list(range(16))}, {"a": list(range(17))})]
    blobs += [b"\x81\xa1a\xc7\x00\x05", b"\x81\xa1a\xc7\x00\xff", b"\x91" * 1000 + b"\x80",
              b"\x81\xa1a\xca\x7f\xc0\x00\x00", b"\x81\xa4kbps\xca\x3f\xc0\x00\x00", b"\x80\x00", b"\xc1"]
    for _ in range(3000):
        b = bytearray(rng.choice(blobs[:21]))
        for _ in range(rng.randint(1, 3)):
            op = rng.randrange(3)
            if op == 0 and b:
                b[rng.randrange(len(b))] = rng.randrange(256)
            elif op == 1:
                b = b[:rng.randrange(len(b) + 1)]
            else:
                at = rng.randrange(len(b) + 1)
                b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 3)))
        blobs.append(bytes(b))
    got = page.evaluate("""(blobs) => blobs.map((h) => {
        try { return {ok: true, info: fc.W.parseInfo(fc.fromHex(h))}; }
        catch (e) { return {ok: false, wire: e instanceof fc.W.WireError, error: String(e.message)}; } })""",
                        [b.hex() for b in blobs])
    for blob, g in zip(blobs, got):
        try:
            want = {"ok": True, "info": {k: v for k, v in wire.parse_info(blob).items()
                                         if not k.startswith("audio_")}}
        except wire.WireError as exc:
            want = {"ok": False, "error": str(exc)}
        if not want["ok"]:
            assert not g["ok"] and g["wire"] and g["error"].startswith("info"), (blob.hex(), g, want)
            continue
        if "kbps" in g.get("info", {}):          # a whole Number comes back as a Python int
            g["info"]["kbps"] = float(g["info"]["kbps"])
        assert g == want, (blob.hex(), g, want)


def test_decode_msgpack_keeps_its_bounds(page):
    cases = page.evaluate(r"""() => {
      const d = (h, o) => { try { const v = fc.M.decodeMsgpack(fc.fromHex(h), o);
        return JSON.stringify(v, (k, x) => typeof x === 'bigint' ? 'big:' + x : x instanceof Uint8Array ? 'bin:' + fc.toHex(x) : x); }
        catch (e) { return (e instanceof fc.M.MsgpackError ? 'E ' : 'X ') + e.message; } };
      const o = {maxDepth: 2, maxItems: 3, maxStrBytes: 4};
      return {
        depth2: d('9191c0', o), depth3: d('919191c0', o), items3: d('93010203', o), items4: d('9401020304', o),
        str4: d('a461626364', o), str5: d('a56162636465', o), bin5: d('c40501020304 05'.replace(' ', ''), o),
        pairs: d('84a161c0a162c0a163c0a164c0', {...o, maxPairs: 4}),
        ext: d('d40100', o), big: d('cfffffffffffffffff', o), neg: d('d3ffffffffffffffff', o),
        safe: d('cf001fffffffffffff', o), f32: d('ca3fc00000', o), utf8: d('a2eda0', o),
        trailing: d('c0c0', o), empty: d('', o), proto: d('81a95f5f70726f746f5f5f01', {...o, maxStrBytes: 9}),
        keyInt: d('810101', o), arrayLie: d('dd7fffffff', o), strLie: d('dbffffffff', {...o, maxStrBytes: 1 << 30}),
      }; }""")
    assert cases["depth2"] == "[[null]]" and cases["depth3"].startswith("E ")
    assert cases["items3"] == "[1,2,3]" and cases["items4"].startswith("E ")
    assert cases["str4"] == '"abcd"' and cases["str5"].startswith("E ") and cases["bin5"].startswith("E ")
    assert cases["pairs"] == '{"a":null,"b":null,"c":null,"d":null}'
    assert cases["ext"].startswith("E ") and cases["utf8"].startswith("E ")
    assert cases["big"] == '"big:18446744073709551615"' and cases["neg"] == "-1"
    assert cases["safe"] == str((1 << 53) - 1) and cases["f32"] == "1.5"
    assert cases["trailing"].startswith("E ") and cases["empty"].startswith("E ")
    assert cases["proto"] == '{"__proto__":1}' and cases["keyInt"].startswith("E ")
    assert cases["arrayLie"].startswith("E ") and cases["strLie"].startswith("E ")
