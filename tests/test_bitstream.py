"""The bitstream: the spec's test vectors, round trips, loss and late joining, and fuzzing."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecast.codec.bitstream import (MAX_PACKET_BYTES, Decoder, StreamHeader, parse_header, split_stream, stream_bytes)
from facecast.params import FrameParams
from facecast.codec.encoder import Encoder, EncoderSettings, encode_all
from facecast.codec.quantise import STEP_TABLE
from facecast.errors import BitstreamError, FacecastError
from cli_helpers import run_cli

VECTORS = Path(__file__).resolve().parents[1] / "spec" / "vectors"
FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def vector_model():
    info = json.loads((VECTORS / "model.json").read_text())
    return SimpleNamespace(model_id=info["model_id"],
                           combined_variances=np.array(info["combined_variances"]))


def vector_packets():
    expected = json.loads((VECTORS / "expected.json").read_text())
    return expected, [(VECTORS / p["file"]).read_bytes() for p in expected["packets"]]


# ---------------------------------------------------------------- the spec's vectors


def test_vectors_decode_to_the_expected_parameters_exactly():
    expected, packets = vector_packets()
    decoder = Decoder((VECTORS / "header.bin").read_bytes(), vector_model())
    for want, data in zip(expected["packets"], packets):
        assert data[0] >> 7 == want["intra"] and data[0] & 0x7F == want["seq"]
        got = decoder.decode(data)
        assert [f.pts for f in got] == [f["pts"] for f in want["frames"]]
        for f, w in zip(got, want["frames"]):
            assert f.pose.tolist() == w["pose"] and f.c.tolist() == w["c"]   # bit for bit


# Decodes both vector streams and prints every frame; floats by repr, which round-trips.
_DECODE_VECTORS = """
import json, sys
from pathlib import Path
from types import SimpleNamespace
import numpy as np
from facecast.codec.bitstream import Decoder, split_stream
v = Path(sys.argv[1])
info = json.loads((v / "model.json").read_text())
seg = json.loads((v / "expected-segments.json").read_text())
key = SimpleNamespace(model_id=info["model_id"], combined_variances=np.array(info["combined_variances"]),
                      segment_variances=[np.array(s) for s in seg["segment_variances"]])
out = []
for name in ("stream.fcs", seg["stream_file"], "v2-stream.fcs", "v2-stream-segments.fcs"):
    header, packets = split_stream((v / name).read_bytes())
    decoder = Decoder(header, key)
    for data in packets:
        for f in decoder.decode(data):
            out.append([f.pts, f.pose.tolist(), f.c.tolist(),
                        [None if s is None else s.tolist() for s in f.segments]])
print(json.dumps(out))
"""


def test_vectors_decode_the_same_whatever_blas_does():
    """The decoder's output is promised bit for bit, so it must not touch BLAS: the
    vectors decode alike with 1 and 2 BLAS threads and with OpenBLAS made to pick
    another processor's kernels (as on another machine), and match expected.json."""
    import os
    import subprocess
    import sys

    runs = {}
    for threads in ("1", "2"):
        for core in ("", "Sandybridge"):
            env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads,
                       MKL_NUM_THREADS=threads)
            env.pop("OPENBLAS_CORETYPE", None)
            if core:
                env["OPENBLAS_CORETYPE"] = core
            done = subprocess.run([sys.executable, "-c", _DECODE_VECTORS, str(VECTORS)], env=env,
                                  capture_output=True, text=True, timeout=120)
            assert done.returncode == 0, done.stderr
            runs[threads, core] = json.loads(done.stdout)
    first = runs["1", ""]
    assert all(r == first for r in runs.values())
    expected, _ = vector_packets()
    plain = [f for p in expected["packets"] for f in p["frames"]]
    assert len(first) > len(plain)                     # the segment stream's frames follow
    assert [[f["pts"], f["pose"], f["c"]] for f in plain] == [r[:3] for r in first[:len(plain)]]
    v2 = [f for name in V2_EXPECTED for p in json.loads((VECTORS / name).read_text())["packets"]
          for f in p["frames"]]
    assert [[f["pts"], f["pose"], f["c"]] for f in v2] == [r[:3] for r in first[len(first) - len(v2):]]


def test_vector_header_fields():
    expected, _ = vector_packets()
    header = StreamHeader.from_bytes((VECTORS / "header.bin").read_bytes())
    fields = expected["header_fields"]
    assert str(header.rate) == fields["rate"] and header.n_c == fields["n_c"]
    assert header.c_step_code == fields["c_step_code"]
    assert list(header.pose_step_codes) == fields["pose_step_codes"]
    assert list(header.rho_codes) == fields["rho_codes"]
    assert header.model_id == vector_model().model_id


def test_vector_stream_file_holds_the_same_packets():
    _, packets = vector_packets()
    header, from_file = split_stream((VECTORS / "stream.fcs").read_bytes())
    assert header.to_bytes() == (VECTORS / "header.bin").read_bytes()
    assert from_file == packets


@pytest.mark.parametrize("case", json.loads((VECTORS / "invalid.json").read_text()),
                         ids=lambda c: c["name"])
def test_invalid_vectors_are_rejected_naming_the_field(case):
    _, packets = vector_packets()
    data = bytes.fromhex(case["hex"])
    with pytest.raises(BitstreamError, match=case["error_names"].replace("*", r"\*")):
        if case["what"] == "header":
            Decoder(StreamHeader.from_bytes(data), vector_model())
        elif case["what"] == "stream":
            split_stream(data)
        else:
            header = bytes.fromhex(case.get("header_hex", "")) or (VECTORS / "header.bin").read_bytes()
            decoder = Decoder(header, vector_model())
            for k in case["decode_first"]:
                decoder.decode(packets[k])
            decoder.decode(data)


# ---------------------------------------------------------------- version 2's vectors

V2_EXPECTED = ("v2-expected.json", "v2-expected-segments.json")


def v2_key():
    seg = json.loads((VECTORS / "expected-segments.json").read_text())
    return SimpleNamespace(model_id=vector_model().model_id,
                           combined_variances=vector_model().combined_variances,
                           segment_variances=[np.array(v) for v in seg["segment_variances"]])


def as_dicts(frames) -> list[dict]:
    out = []
    for f in frames:
        d = {"pts": f.pts, "pose": f.pose.tolist(), "c": f.c.tolist()}
        if f.segments:
            d["segments"] = [None if w is None else w.tolist() for w in f.segments]
        out.append(d)
    return out


@pytest.mark.parametrize("name", V2_EXPECTED)
def test_version_2_vectors_decode_to_the_expected_parameters_exactly(name):
    expected = json.loads((VECTORS / name).read_text())
    header, packets = split_stream((VECTORS / expected["stream_file"]).read_bytes())
    assert header.version == 2 and header.long_term.ref_spacing == 4
    decoder = Decoder(header, v2_key())
    kinds = set()
    for want, data in zip(expected["packets"], packets, strict=True):
        assert data.hex() == want["hex"]
        assert as_dicts(decoder.decode(data)) == want["frames"]           # bit for bit
        kinds.add(want["kind"])
    assert kinds == {"intra", "predicted", "long-term", "repeat"}


@pytest.mark.parametrize("name", V2_EXPECTED)
def test_version_2_vectors_under_loss_give_the_lossless_frames_or_the_named_refusal(name):
    expected = json.loads((VECTORS / name).read_text())
    header, packets = split_stream((VECTORS / expected["stream_file"]).read_bytes())
    for scenario in expected["scenarios"]:
        strict, concealing = Decoder(header, v2_key()), Decoder(header, v2_key(), conceal=True)
        for k, data in enumerate(packets):
            if k in scenario["lost"]:
                continue
            want = scenario["outcome"][str(k)]
            if want == "frames":
                assert as_dicts(strict.decode(data)) == expected["packets"][k]["frames"]
            else:
                with pytest.raises(BitstreamError, match=want):
                    strict.decode(data)
            try:                                     # informative: the reference concealment
                got = as_dicts(concealing.decode(data))
            except BitstreamError:
                got = None
            if str(k) in scenario["concealed (informative)"]:
                assert concealing.last_concealed and got == scenario["concealed (informative)"][str(k)]
            elif want == "frames":
                assert got == expected["packets"][k]["frames"]


@pytest.mark.parametrize("case", json.loads((VECTORS / "v2-invalid.json").read_text()),
                         ids=lambda c: c["name"])
def test_version_2_invalid_vectors_are_rejected_naming_the_field(case):
    header, packets = split_stream((VECTORS / "v2-stream.fcs").read_bytes())
    data = bytes.fromhex(case["hex"])
    with pytest.raises(BitstreamError, match=case["error_names"]):
        if case["what"] == "header":
            Decoder(StreamHeader.from_bytes(data), v2_key())
        else:
            decoder = Decoder(header, v2_key())
            for k in case["decode_first"]:
                decoder.decode(packets[k])
            decoder.decode(data)


def test_error_hierarchy():
    assert issubclass(BitstreamError, FacecastError) and issubclass(BitstreamError, ValueError)


# ---------------------------------------------------------------- round trips

ids = st.text("0123456789abcdef", min_size=32, max_size=32)


@st.composite
def headers(draw, n_c=None):
    n = draw(st.integers(0, 24)) if n_c is None else n_c
    return StreamHeader(
        model_id=draw(ids),
        rate=Fraction(draw(st.integers(1, 60000)), draw(st.integers(1, 1001))),
        c_step_code=draw(st.integers(60, 200)),
        pose_step_codes=tuple(draw(st.lists(st.integers(60, 160), min_size=4, max_size=4))),
        pose_origin=tuple(draw(st.lists(st.integers(-32768, 32767), min_size=4, max_size=4))),
        pose_intra_class=tuple(draw(st.lists(st.integers(8, 23), min_size=4, max_size=4))),
        pose_pred_class=tuple(draw(st.lists(st.integers(0, 15), min_size=4, max_size=4))),
        offset_code=draw(st.integers(0, 32)),
        rho_codes=tuple(draw(st.lists(st.integers(0, 3), min_size=n, max_size=n))))


@given(headers())
def test_header_round_trip(header):
    data = header.to_bytes()
    assert len(data) == header.size
    assert StreamHeader.from_bytes(data) == header
    assert parse_header(data + b"tail") == (header, len(data))


def random_walk(seed: int, n: int, t: int, gaps: bool = False) -> list[FrameParams]:
    """Frames of a random walk in pose and c (pts with gaps if ``gaps``); test_loss_robust uses it too."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, [1.5, 1.5, 0.3, 0.3], (n, 4))
    pose = np.array([350.0, 8.0, 160.0, 185.0]) + np.cumsum(steps, axis=0)
    c = np.cumsum(rng.normal(0, 60, (n, t)), axis=0) * 0.3 + rng.normal(0, 150, (n, t))
    pts = np.cumsum(1 + (rng.random(n) < 0.1) * rng.integers(1, 4, n)) if gaps else np.arange(n)
    return [FrameParams(int(p), pose[i], c[i]) for i, p in enumerate(pts)]


def simple_settings(header: StreamHeader, t: int, **kw) -> EncoderSettings:
    variances = np.geomspace(4e5, 5e3, t)
    return EncoderSettings(header=header, variances=variances, **kw)


@given(headers(), st.integers(0, 10_000), st.integers(1, 16), st.integers(1, 20), st.booleans(),
       st.dictionaries(st.integers(0, 60), st.integers(0, 6), max_size=4),
       st.sampled_from([0.0, 1.5]))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_encode_decode_round_trip(header, seed, per_packet, intra_every, gaps, q_schedule, rdo):
    t = header.n_c + 3                              # frames carry more c than the stream codes
    frames = random_walk(seed, 40, t, gaps)
    s = simple_settings(header, t, frames_per_packet=per_packet, intra_interval=intra_every, rdo=rdo)
    originals = [(f.pose.copy(), f.c.copy()) for f in frames]
    encoder, packets = encode_all(s, frames, q_schedule)
    for f, (pose, c) in zip(frames, originals):     # encode never changes its input
        assert np.array_equal(f.pose, pose) and np.array_equal(f.c, c)
    decoder = Decoder(stream_bytes(header, packets)[:header.size], SimpleNamespace(
        model_id=header.model_id, combined_variances=s.variances))
    decoded = [f for p in packets for f in decoder.decode(p.data)]
    assert [f.pts for f in decoded] == [f.pts for f in frames]
    assert all(p.n_frames <= per_packet for p in packets) and packets[0].intra
    steps = STEP_TABLE[[*header.pose_step_codes] + [header.c_step_code] * header.n_c]
    for f, got in zip(frames, decoded):
        x = np.concatenate([got.pose, got.c])
        assert np.array_equal(x, encoder.reconstructions[f.pts])       # decoder == encoder
        want = np.concatenate([f.pose, f.c[:header.n_c]])
        # One step and the offset at most (RDO may round towards zero); steps grow with q.
        assert np.all(np.abs(x - want) <= steps * 1.5 * 2 ** (6 / 8) + 1e-9)


def test_pyav_style_interface():
    header = StreamHeader("ab" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                          (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1))
    encoder = Encoder(simple_settings(header, 3, frames_per_packet=4, intra_interval=8))
    frames = random_walk(1, 10, 3, False)
    out = [encoder.encode(f) for f in frames]
    assert [len(o) for o in out] == [0, 0, 0, 1, 0, 0, 0, 1, 0, 0]
    last = encoder.encode(None)
    assert len(last) == 1 and last[0].n_frames == 2 and encoder.encode(None) == []
    decoder = Decoder(header.to_bytes(), SimpleNamespace(model_id=header.model_id,
                                                         combined_variances=np.ones(3)))
    assert decoder.decode(None) == []
    with pytest.raises(BitstreamError, match="frame.pts"):
        encoder.encode(frames[0])                   # pts must increase


def test_loss_costs_frames_up_to_the_next_intra_packet_and_late_joining_works():
    header = StreamHeader("cd" * 16, Fraction(25), 150, (120, 120, 100, 100), (0, 0, 0, 0),
                          (16, 16, 16, 16), (8, 8, 8, 8), 4, (3, 2, 1, 1))
    s = simple_settings(header, 4, frames_per_packet=3, intra_interval=9)
    frames = random_walk(2, 60, 4, False)
    encoder, packets = encode_all(s, frames)
    key = SimpleNamespace(model_id=header.model_id, combined_variances=s.variances)
    ref = Decoder(header, key)
    full = {f.pts: f for p in packets for f in ref.decode(p.data)}
    lossy = Decoder(header, key)
    lost = next(k for k, p in enumerate(packets) if not p.intra)
    got = {}
    for k, p in enumerate(packets):
        if k == lost:
            continue
        try:
            got.update({f.pts: f for f in lossy.decode(p.data)})
        except BitstreamError as exc:
            assert "seq" in str(exc) or "intra" in str(exc)
    resync = next(k for k, p in enumerate(packets) if k > lost and p.intra)
    # The lost packet's frames and every one after it up to the next intra packet.
    assert set(full) - set(got) == set(range(packets[lost].pts, packets[resync].pts))
    for pts, f in got.items():
        assert np.array_equal(f.c, full[pts].c)
    late = Decoder(header, key)                     # joins at a later intra packet
    with pytest.raises(BitstreamError, match="intra"):
        late.decode(packets[resync + 1].data if not packets[resync + 1].intra else packets[1].data)
    for p in packets[resync:]:
        for f in late.decode(p.data):
            assert np.array_equal(f.pose, full[f.pts].pose)


def test_a_decoder_refuses_another_models_stream():
    header = StreamHeader.from_bytes((VECTORS / "header.bin").read_bytes())
    with pytest.raises(BitstreamError, match="model_id"):
        Decoder(header, SimpleNamespace(model_id="00" * 16, combined_variances=np.ones(40)))
    with pytest.raises(BitstreamError, match="n_c"):
        Decoder(header, SimpleNamespace(model_id=header.model_id, combined_variances=np.ones(2)))


def test_a_huge_length_in_a_stream_file_is_refused_before_reading():
    header = (VECTORS / "header.bin").read_bytes()
    with pytest.raises(BitstreamError, match="promised"):
        split_stream(header + b"\xff\xff\x03" + b"x" * 10)          # 65535 promised, 10 there
    with pytest.raises(BitstreamError, match="length"):
        split_stream(header + b"\x80\x80\x04")                        # 65536
    assert MAX_PACKET_BYTES == 65535


# ---------------------------------------------------------------- fuzzing (bench_fuzz.py runs 100,000+)


def mutate(data: bytes, draw) -> bytes:
    data = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "extend"]))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "set" and data:
            data[i] = draw(st.integers(0, 255))
        elif kind == "insert":
            data.insert(i, draw(st.integers(0, 255)))
        elif kind == "delete" and data:
            del data[i]
        elif kind == "truncate":
            del data[i:]
        elif kind == "extend":
            data += draw(st.binary(max_size=8))
    return bytes(data)


def decode_all(decoder, packets):
    for p in packets:
        try:
            for f in decoder.decode(p):
                assert np.all(np.isfinite(f.pose)) and np.all(np.abs(f.c) < 2 ** 40)
        except BitstreamError:
            pass


@given(st.lists(st.binary(max_size=80), max_size=6))
@FUZZ
def test_fuzz_random_packets(packets):
    decode_all(Decoder((VECTORS / "header.bin").read_bytes(), vector_model()), packets)


@given(st.data())
@FUZZ
def test_fuzz_mutated_packets(data):
    _, packets = vector_packets()
    k = data.draw(st.integers(0, len(packets) - 1))
    stream = list(packets)
    stream[k] = mutate(packets[k], data.draw)
    decode_all(Decoder((VECTORS / "header.bin").read_bytes(), vector_model()), stream)


@given(st.data())
@FUZZ
def test_fuzz_headers_and_stream_files(data):
    for source in ((VECTORS / "header.bin").read_bytes(), (VECTORS / "stream.fcs").read_bytes()):
        blob = mutate(source, data.draw) if data.draw(st.booleans()) else data.draw(st.binary(max_size=90))
        try:
            header, packets = split_stream(blob)
        except BitstreamError:
            continue
        try:
            decoder = Decoder(header, vector_model())
        except BitstreamError:
            continue
        decode_all(decoder, packets)


# ---------------------------------------------------------------- the commands


run = run_cli    # facecast ARGV in process: (exit code, stdout, stderr)


@pytest.fixture(scope="module")
def trained_model(build, tmp_path_factory):
    """A model of the first three synthetic clips, saved (streams name it by its id)."""
    from facecast.model.modelio import save_model
    path = tmp_path_factory.mktemp("codec-cli") / "talker.fcm"
    save_model(build(0.95), path)
    return path


def test_encode_decode_commands(trained_model, synthetic_root, tmp_path, capsys):
    import av
    stream, params, video = tmp_path / "s.fcs", tmp_path / "p.npz", tmp_path / "v.mp4"
    code, out, err = run(["encode", trained_model, synthetic_root, "--clip", "syn003", "-o", stream,
                          "--kbps", "2", "--save-params", params, "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["frames"] == 30 and summary["kbps"] <= 2.0
    assert summary["bytes"] == stream.stat().st_size
    again = tmp_path / "again.fcs"                      # the parameter file encodes identically
    assert run(["encode", trained_model, params, "-o", again, "--kbps", "2"], capsys)[0] == 0
    assert again.read_bytes() == stream.read_bytes()
    code, out, err = run(["decode", trained_model, stream, "-o", video], capsys)
    assert code == 0, err
    with av.open(str(video)) as container:
        assert sum(1 for _ in container.decode(video=0)) == 30


def test_commands_refuse_bad_input_in_one_line(trained_model, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, pose=np.zeros((3, 5)), c=np.zeros((3, 2)), fps=25.0)
    code, _, err = run(["encode", trained_model, bad, "-o", tmp_path / "x.fcs", "--kbps", "2"], capsys)
    assert code == 2 and err.startswith("facecast: error:") and "bad.npz" in err and "pose" in err
    junk = tmp_path / "junk.fcs"
    junk.write_bytes(b"FCSX" + bytes(60))
    code, _, err = run(["decode", trained_model, junk, "-o", tmp_path / "x.mp4"], capsys)
    assert code == 2 and "magic" in err and err.count("\n") == 1


def test_eval_codec_command(trained_model, synthetic_root, capsys):
    code, out, err = run(["eval", "codec", trained_model, synthetic_root, "--kbps", "2", "--json"], capsys)
    assert code == 0, err
    r = json.loads(out)
    assert r["clips"] == 1 and r["frames"] == 30 and 0 < r["kbps"] <= 2.0
    assert r["max_kbps_any_second"] <= 2.0 and r["dropped_frames"] == 0
    # Quantisation costs little (and shrinking the weakest components can even help).
    assert abs(r["psnr_db"] - r["psnr_unquantised_db"]) < 1.0
    assert r["rd_bound_kbps"] > 0


def test_the_codec_model_is_small_and_renders_the_same(trained_model, tmp_path):
    from facecast.model.compact import save_compact
    from facecast.model.modelio import load_model
    from facecast.model.combined import render
    full = load_model(trained_model)
    path = tmp_path / "codec.fcm"
    model_id = save_compact(full, path)
    compact = load_model(path)
    assert compact.model_id == model_id != full.model_id
    assert compact.meta["source_model_id"] == full.model_id
    assert path.stat().st_size < 0.5 * trained_model.stat().st_size
    background = np.full((128, 160, 3), 90, np.uint8)
    pose = np.array([300.0, 5.0, 80.0, 64.0])
    c = np.sqrt(full.combined_variances) * 0.8
    diff = render(full, pose, c, background).astype(int) - render(compact, pose, c, background).astype(int)
    assert np.abs(diff).max() <= 2 and np.abs(diff).mean() < 0.05
    assert np.array_equal(compact.combined_variances, full.combined_variances)


def test_compact_command_writes_a_codec_model_that_encodes(trained_model, tmp_path, capsys):
    from facecast.model.modelio import load_model
    out = tmp_path / "codec.fcm"
    code, _, err = run(["compact", trained_model, "-o", out, "--components", 3], capsys)
    assert code == 0, err
    assert "codec model" in err and load_model(out).t_combined == 3
    code, _, err = run(["compact", tmp_path / "missing.fcm", "-o", tmp_path / "x.fcm"], capsys)
    assert code == 2 and "missing.fcm" in err and not (tmp_path / "x.fcm").exists()
