"""Hostile files against a receiver (issue 17): a model file, a stream file or a planted
symlink made by an attacker cannot hang, crash or exhaust ``facecast decode``, the model
cache or a writer.

(a) a model with a valid hash and a huge reference frame, too many pixels or modes, or a
    file beyond the size limit; (b) a model header of millions of empty maps, and a model
    cache without bounds; (c) a stream whose pts jumps by 2**34, whose first pose is scaled
    400x, or that is /dev/zero or a FIFO; (d) a symlink planted at a writer's temporary
    name. Every ``facecast decode`` of a hostile case runs as a child process and must end
    within DECODE_SECONDS with one clean line (or a clean output) under DECODE_PEAK_BYTES.

The tests use only what the code had before these limits (the file readers, writers,
``ModelCache`` and the CLI), so that each fails against the old code (spec/model.md,
"Limits", says what each limit is).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import secrets
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from facecast.errors import BitstreamError, ModelFileError
from facecast.model.modelfile import MAX_MODEL_BYTES, MAX_MODEL_FILE_BYTES, read_model_file, write_model_file

DECODE_SECONDS = 10.0
DECODE_PEAK_BYTES = 1 << 30
# The child's address space: a decoder without limits fails on it (MemoryError) instead of
# taking the machine's memory, which other work shares.
CHILD_ADDRESS_SPACE = 3 << 30


# ---------------------------------------------------------------- helpers


def run_facecast(args, cwd: Path, hard_stop: float = DECODE_SECONDS + 5):
    """``python -m facecast ARGS`` as a child: (exit code, stdout, stderr, seconds, peak RSS
    bytes of that child alone, from wait4). A child still running at ``hard_stop`` is killed."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out_path, err_path = cwd / "child.stdout", cwd / "child.stderr"

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE, CHILD_ADDRESS_SPACE))

    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        start = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "facecast", *map(str, args)], stdout=out,
                                stderr=err, stdin=subprocess.DEVNULL, cwd=cwd, env=env,
                                preexec_fn=limit)
        killer = threading.Timer(hard_stop, proc.kill)
        killer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            killer.cancel()
        seconds = time.monotonic() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
    return (proc.returncode, out_path.read_text(errors="replace"),
            err_path.read_text(errors="replace"), seconds, usage.ru_maxrss * 1024)


def assert_clean_refusal(result, *fragments):
    code, out, err, seconds, peak = result
    assert seconds < DECODE_SECONDS, f"took {seconds:.1f} s: {err[-300:]}"
    assert peak < DECODE_PEAK_BYTES, f"peak {peak / 2**20:.0f} MiB"
    assert code == 2, f"exit {code}: {err[-500:]}"
    assert err.startswith("facecast: error:") and err.count("\n") == 1, err[-500:]
    assert "Traceback" not in err
    for f in fragments:
        assert f in err, err


def assert_clean_output(result, video: Path) -> str:
    """The summary line a decode that ended well prints on stderr (its last line)."""
    code, out, err, seconds, peak = result
    assert seconds < DECODE_SECONDS, f"took {seconds:.1f} s: {err[-300:]}"
    assert peak < DECODE_PEAK_BYTES, f"peak {peak / 2**20:.0f} MiB"
    assert code == 0, f"exit {code}: {err[-500:]}"
    assert "Traceback" not in err
    assert video.stat().st_size > 0
    return err.splitlines()[-1]


def sealed(header: dict, payload: bytes = b"") -> bytes:
    """A model file, by the container's rules (spec/model.md): prefix, the header as
    canonical msgpack, zero padding to 64, the payload, the SHA-256 of all of it. The
    same bytes write_model_file writes (test_sealed_is_the_container_writer checks it),
    made without its per-object canonicalisation, which takes seconds for a million maps."""
    hb = msgpack.packb(header, use_bin_type=True)
    start = 14 + len(hb)
    body = struct.pack("<8sHI", b"FCMODEL\x00", 1, len(hb)) + hb + bytes(-start % 64) + payload
    return body + hashlib.sha256(body).digest()


def arrays_of(path) -> tuple[dict, dict]:
    meta, a, _ = read_model_file(path)
    return dict(meta), {k: np.array(v) for k, v in a.items()}


def retarget(header, model_id: str):
    """The same stream header naming another model."""
    return dataclasses.replace(header, model_id=model_id)


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def work(build, tmp_path_factory):
    """A codec model of the synthetic talker, and streams for it: an honest one and the
    hostile ones (the encoder codes whatever pts and pose it is given)."""
    from facecast.codec.bitstream import write_stream
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_stream
    from facecast.model.compact import save_compact
    from facecast.model.modelio import load_model, save_model
    from facecast.params import FrameParams

    root = tmp_path_factory.mktemp("hostile")
    save_model(build(0.95), root / "full.fcm")
    save_compact(load_model(root / "full.fcm"), root / "codec.fcm")
    model = load_model(root / "codec.fcm")
    settings = plan_stream(model, 50.0, 25)
    pose, t = model.training_poses[0], model.t_combined

    def frames(pts, poses=None):
        return [FrameParams(p, (pose if poses is None else poses[i]).copy(), np.zeros(t))
                for i, p in enumerate(pts)]

    def stream(name, fr):
        _, packets = encode_all(settings, fr)
        write_stream(root / name, settings.header, packets)
        return root / name

    far = [pose.copy() for _ in range(10)]
    far[4][2] += 2800.0
    far[7][2] -= 2800.0
    scaled = [pose.copy() for _ in range(10)]
    scaled[0][:2] *= 400.0
    return {
        "root": root, "model": model, "codec": root / "codec.fcm", "header": settings.header,
        "packets": encode_all(settings, frames(range(10)))[1],
        "ok": stream("ok.fcs", frames(range(10))),
        "gap": stream("gap.fcs", frames(list(range(5)) + [2**34 + i for i in range(5)])),
        "scaled": stream("scaled.fcs", frames(range(10), scaled)),
        "spread": stream("spread.fcs", frames(range(10), far)),
    }


def test_sealed_is_the_container_writer(tmp_path):
    meta = {"x": [{}, {}], "a": 1}
    write_model_file(tmp_path / "w.fcm", meta, {})
    assert sealed({"arrays": [], "meta": {"a": 1, "x": [{}, {}]}}) == (tmp_path / "w.fcm").read_bytes()


def test_the_honest_stream_decodes_within_the_limits(work):
    video = work["root"] / "ok.mp4"
    result = run_facecast(["decode", work["codec"], work["ok"], "-o", video, "--json"], work["root"])
    assert assert_clean_output(result, video).endswith("10 frames at 25 fps, 10 decoded, 0 packets rejected")
    summary = json.loads(result[1])
    assert summary["frames"] == 10 and summary["poses_skipped"] == summary["gaps_reanchored"] == 0


# ---------------------------------------------------------------- (a) huge models


def test_a_model_with_a_huge_reference_frame_is_refused_in_one_line(work):
    """(a) Reference points 300x: a 24,644 x 21,496 px reference image (530 M pixels,
    ~13 GB of texture and distance transform), hash valid. Before: MemoryError."""
    meta, arrays = arrays_of(work["codec"])
    arrays["reference_points"] = arrays["reference_points"] * 300.0
    hostile = work["root"] / "huge-reference.fcm"
    model_id = write_model_file(hostile, meta, arrays)
    from facecast.codec.bitstream import write_stream
    stream = work["root"] / "for-huge.fcs"
    write_stream(stream, retarget(work["header"], model_id), work["packets"])
    assert_clean_refusal(run_facecast(["decode", hostile, stream, "-o", work["root"] / "x.mp4"],
                                      work["root"]),
                         str(hostile), "exceeds this reader's limit", "MAX_REFERENCE_SIDE")


def test_a_model_with_too_many_pixels_is_refused(work, tmp_path):
    """(a) N = 2**20 + 1 model pixels (all at one spot, hash valid). Before: accepted."""
    from facecast.model.modelio import load_model
    meta, arrays = arrays_of(work["codec"])
    n, t = 2**20 + 1, arrays["appearance_basis"].shape[1]
    arrays.update(pixels=np.zeros((n, 2), "<u2"), pixel_triangles=np.zeros(n, "<u2"),
                  appearance_mean=np.full(3 * n, 128, "<f4"), appearance_basis=np.zeros((3 * n, t), "<f2"))
    write_model_file(tmp_path / "pixels.fcm", meta, arrays)
    with pytest.raises(ModelFileError, match="MAX_MODEL_PIXELS"):
        load_model(tmp_path / "pixels.fcm")


def test_a_model_with_too_many_modes_is_refused(work, tmp_path):
    """(a) t = 3,000 combined modes over ten pixels (a 72 MB identity, cheap to ask for).
    Before: accepted."""
    from facecast.model.modelio import load_model
    meta, arrays = arrays_of(work["codec"])
    n, t, ts = 10, 3000, arrays["shape_modes"].shape[1]
    arrays.update(pixels=arrays["pixels"][:n], pixel_triangles=arrays["pixel_triangles"][:n],
                  appearance_mean=arrays["appearance_mean"][:3 * n],
                  appearance_basis=np.zeros((3 * n, t), "<f2"), shape_combined=np.zeros((ts, t)),
                  combined_variances=np.ones(t))
    write_model_file(tmp_path / "modes.fcm", meta, arrays)
    with pytest.raises(ModelFileError, match="MAX_CODEC_COMPONENTS"):
        load_model(tmp_path / "modes.fcm")


def test_a_model_file_beyond_the_size_limit_is_refused_before_it_is_read(tmp_path):
    """(a) A 200 MB file (sparse) with a model file's prefix. Before: read whole, then a
    hash mismatch."""
    p = tmp_path / "big.fcm"
    with open(p, "wb") as f:
        f.write(struct.pack("<8sHI", b"FCMODEL\x00", 1, 1) + b"\x80")
        f.truncate(200 * 2**20)
    start = time.perf_counter()
    with pytest.raises(ModelFileError, match="MAX_MODEL_BYTES") as ei:
        read_model_file(p, max_bytes=MAX_MODEL_BYTES)         # as a receiver reads
    assert time.perf_counter() - start < 0.5 and str(p) in str(ei.value)
    with open(p, "r+b") as f:                                  # a file named by the user
        f.truncate(MAX_MODEL_FILE_BYTES + 1)
    start = time.perf_counter()
    with pytest.raises(ModelFileError, match="MAX_MODEL_FILE_BYTES") as ei:
        read_model_file(p)
    assert time.perf_counter() - start < 0.5 and str(p) in str(ei.value)


# ---------------------------------------------------------------- (b) the header and the cache


def test_a_header_of_millions_of_empty_maps_is_refused_at_once(work):
    """(b) meta {"x": [{}] * 1,500,000}: a valid, canonical, sealed container of 1.5 MB.
    Before: decoded (1.5 M dicts), walked, re-packed, then refused for its missing
    arrays, in ~10 s and ~300 MB (2 M maps: 14.7 s, 400 MB)."""
    hostile = work["root"] / "maps.fcm"
    hostile.write_bytes(sealed({"arrays": [], "meta": {"x": [{}] * 1_500_000}}))
    assert_clean_refusal(run_facecast(["decode", hostile, work["ok"], "-o", work["root"] / "x.mp4"],
                                      work["root"]),
                         str(hostile), "exceeds this reader's limit", "MAX_HEADER_BYTES")


def test_a_header_of_more_objects_than_the_limit_is_refused_without_decoding(tmp_path):
    """(b) 900,000 empty maps in a 0.9 MB header (under the byte limit). Before: read."""
    p = tmp_path / "maps.fcm"
    p.write_bytes(sealed({"arrays": [], "meta": {"x": [{}] * 900_000}}))
    start = time.perf_counter()
    with pytest.raises(ModelFileError, match="MAX_HEADER_ITEMS"):
        read_model_file(p)
    assert time.perf_counter() - start < 1.0


def _variant(work, folder: Path, i: int) -> tuple[str, bytes]:
    """Another valid codec model (meta differs), as (id, bytes)."""
    meta, arrays = arrays_of(work["codec"])
    meta["variant"] = i
    model_id = write_model_file(folder / f"v{i}.fcm", meta, arrays)
    return model_id, (folder / f"v{i}.fcm").read_bytes()


def test_the_model_cache_evicts_the_least_recently_used_beyond_its_budgets(work, tmp_path):
    """(b) Before: every model kept, on disk and in memory, without limit."""
    from facecast.net.models import ModelCache
    models = [_variant(work, tmp_path, i) for i in range(4)]
    size = len(models[0][1])
    cache = ModelCache(tmp_path / "cache", disk_bytes=int(2.5 * size), memory_bytes=int(1.5 * size))
    for model_id, data in models[:3]:
        cache.store(model_id, data)
        time.sleep(0.02)
    ids = [m[0] for m in models]
    assert [cache.has(i) for i in ids[:3]] == [False, True, True]       # the oldest went
    assert cache.memory_used <= 1.5 * size
    assert cache.read(ids[1]) == models[1][1]                            # used: now the newest
    time.sleep(0.02)
    cache.store(*models[3])
    assert [cache.has(i) for i in ids] == [False, True, False, True]
    assert sum(f.stat().st_size for f in (tmp_path / "cache").glob("*.fcm")) <= 2.5 * size


def test_a_model_that_fails_its_checks_is_deleted_and_not_fetched_again(work, tmp_path):
    """(b) A model whose hash holds but whose content is refused (a huge reference frame):
    not cached, remembered, and a second fetch does not reach the network. Before: cached."""
    import zmq

    from facecast.net.models import ModelCache, ModelFetchError, fetch_model
    meta, arrays = arrays_of(work["codec"])
    arrays["reference_points"] = arrays["reference_points"] * 300.0
    model_id = write_model_file(tmp_path / "bad.fcm", meta, arrays)
    cache = ModelCache(tmp_path / "cache")
    with pytest.raises(ModelFetchError, match="MAX_REFERENCE_SIDE"):
        cache.store(model_id, (tmp_path / "bad.fcm").read_bytes())
    assert not cache.has(model_id) and not list((tmp_path / "cache").iterdir())
    start = time.monotonic()
    with pytest.raises(ModelFetchError, match="refused"):
        fetch_model(zmq.Context.instance(), "tcp://127.0.0.1:9", model_id, cache, timeout_s=2, tries=2)
    assert time.monotonic() - start < 0.5


def test_a_model_larger_than_the_limit_is_refused_at_the_first_reply(tmp_path):
    """(b) A model service announcing 300 MB. Before: all 1,200 chunks fetched into memory."""
    import zmq

    from facecast.net import wire
    from facecast.net.models import ModelCache, ModelFetchError, fetch_model
    ctx = zmq.Context.instance()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    endpoint = f"tcp://127.0.0.1:{router.bind_to_random_port('tcp://127.0.0.1')}"
    total, served, stop = 300 * 2**20, [0], threading.Event()

    def serve():
        while not stop.is_set():
            if router.poll(50):
                frames = router.recv_multipart()
                req = wire.ModelRequest.from_bytes(frames[2])
                served[0] += 1
                length = min(req.length, total - req.offset)
                router.send_multipart(frames[:2] + [wire.ModelReply(wire.OK, total, req.offset).to_bytes(),
                                                    bytes(length)])

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with pytest.raises(ModelFetchError, match="MAX_MODEL_BYTES"):
            fetch_model(ctx, endpoint, "0" * 32, ModelCache(tmp_path / "cache"), timeout_s=2)
    finally:
        stop.set()
        thread.join(2)
        router.close(0)
    assert served[0] == 1


# ---------------------------------------------------------------- (c) hostile streams


def test_a_pts_jump_of_2_to_the_34_re_anchors_instead_of_holding_for_ever(work):
    """(c) Before: held the last frame 2**34 times (it never ended)."""
    video = work["root"] / "gap.mp4"
    line = assert_clean_output(run_facecast(["decode", work["codec"], work["gap"], "-o", video],
                                            work["root"]), video)
    assert "10 frames at 25 fps" in line and "1 gaps reanchored" in line
    assert f"{2**34 - 5} frames not held" in line


def test_a_first_pose_scaled_400x_is_skipped_not_given_a_huge_canvas(work):
    """(c) Before: a 60,000 px canvas (MemoryError, or ~10 GB)."""
    video = work["root"] / "scaled.mp4"
    line = assert_clean_output(run_facecast(["decode", work["codec"], work["scaled"], "-o", video],
                                            work["root"]), video)
    assert "10 frames at 25 fps" in line and "1 poses skipped" in line
    import av
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        assert max(stream.width, stream.height) < 1000


@pytest.mark.parametrize("which", ["dev-zero", "fifo"])
def test_a_stream_that_is_not_a_regular_file_is_one_line(work, tmp_path, which):
    """(c) Before: /dev/zero read until memory ran out; a FIFO's open waited for ever."""
    if which == "fifo":
        path = tmp_path / "stream.fifo"
        os.mkfifo(path)
    else:
        path = Path("/dev/zero")
    result = run_facecast(["decode", work["codec"], path, "-o", tmp_path / "x.mp4"], tmp_path)
    assert_clean_refusal(result, str(path), "regular file")


def test_a_model_that_is_a_fifo_is_one_line(work, tmp_path):
    """(c) Before: the open waited for a writer for ever."""
    path = tmp_path / "model.fifo"
    os.mkfifo(path)
    result = run_facecast(["decode", path, work["ok"], "-o", tmp_path / "x.mp4"], tmp_path)
    assert_clean_refusal(result, str(path), "regular file")


def test_readers_refuse_what_is_not_a_regular_file_and_a_stream_beyond_the_limit(work, tmp_path):
    """Held before for a directory; a stream file over the limit was read whole."""
    from facecast.codec.bitstream import read_stream
    with pytest.raises(BitstreamError, match="regular file"):
        read_stream(tmp_path)
    with pytest.raises(ModelFileError, match="regular file"):
        read_model_file(tmp_path)
    big = tmp_path / "big.fcs"
    with open(big, "wb") as f:
        f.write(work["ok"].read_bytes())
        f.truncate(100 * 2**20)
    with pytest.raises(BitstreamError, match="MAX_STREAM_FILE_BYTES"):
        read_stream(big)


def test_faces_spread_wider_than_the_canvas_limit_get_a_clamped_canvas(work):
    """New: faces 5,600 px apart; the canvas stops at MAX_CANVAS_SIDE, around the median face."""
    video = work["root"] / "spread.mp4"
    result = run_facecast(["decode", work["codec"], work["spread"], "-o", video, "--json"], work["root"])
    assert "canvas clamped to 4096 px" in assert_clean_output(result, video)
    summary = json.loads(result[1])
    assert summary["frames"] == 10 and summary["canvas_clamped"] is True
    assert summary["limits"]["MAX_CANVAS_SIDE"] == 4096
    import av
    with av.open(str(video)) as container:
        assert container.streams.video[0].width == 4096


def test_decode_stops_at_the_output_frame_limit(work, tmp_path, monkeypatch, capsys):
    """New: MAX_OUTPUT_FRAMES bounds what decode writes, held frames included."""
    from facecast.cli import codec as cli_codec
    from facecast.cli.main import main
    monkeypatch.setattr(cli_codec, "MAX_OUTPUT_FRAMES", 4)
    assert main(["decode", str(work["codec"]), str(work["ok"]), "-o", str(tmp_path / "x.mp4"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 4 and summary["frames_beyond_limit"] == 6


# ---------------------------------------------------------------- (d) planted symlinks


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    return victim


def _writers(work):
    from facecast.codec.bitstream import write_stream
    from facecast.perceptual.media import write_strip
    from facecast.player.mp4 import write_mp4
    from facecast.speech.cache import write_cache
    from facecast.speech.textgrid import Interval, write_textgrid
    from facecast.speech.video import write_video
    frames = np.full((2, 16, 16, 3), 90, np.uint8)
    return {
        "write_stream": ("s.fcs", lambda p: write_stream(p, work["header"], work["packets"])),
        "write_textgrid": ("a.TextGrid", lambda p: write_textgrid(p, {"phones": [Interval(0.0, 0.5, "a")]}, 1.0)),
        "write_cache": ("c.npz", lambda p: write_cache(p, {"x": np.arange(3)})),
        "write_strip": ("s.jpg", lambda p: write_strip(p, frames)),
        "write_video": ("v.mp4", lambda p: write_video(p, list(frames), fps=25.0)),
        "write_mp4": ("m.mp4", lambda p: write_mp4(p, list(frames), fps=25.0)),
    }


@pytest.mark.parametrize("writer", ["write_stream", "write_textgrid", "write_cache", "write_strip",
                                    "write_video", "write_mp4"])
def test_a_symlink_planted_at_the_part_name_is_not_followed(work, tmp_path, writer):
    """(d) Before: NAME.part was opened by name, so a symlink there had its target overwritten."""
    name, write = _writers(work)[writer]
    victim = _victim(tmp_path)
    target = tmp_path / name
    (tmp_path / (name + ".part")).symlink_to(victim)
    write(target)
    assert victim.read_bytes() == b"precious\n"
    assert target.is_file() and not target.is_symlink() and target.stat().st_size > 0
    assert (tmp_path / (name + ".part")).is_symlink()      # left as it was, not written through


def test_a_symlink_planted_at_the_model_caches_temporary_name_is_not_followed(work, tmp_path, monkeypatch):
    """(d) The cache's temporary name has a random part; an attacker who guesses it (here:
    the random source returns a planted value once) must still not have it followed.
    Before: written through the symlink."""
    from facecast.net.models import ModelCache
    data = work["codec"].read_bytes()
    model_id = work["model"].model_id
    victim = _victim(tmp_path)
    cache = ModelCache(tmp_path / "cache")
    cache.folder.mkdir()
    real, calls = secrets.token_hex, []

    def guessed(n=None):
        calls.append(n)
        return "ab" * n if len(calls) == 1 else real(n)

    monkeypatch.setattr(secrets, "token_hex", guessed)
    for n in (4, 8):                       # every name the cache has used for its temporary file
        for name in (f".{model_id}.{'ab' * n}.part", f".{model_id}.fcm.{'ab' * n}.part"):
            (cache.folder / name).symlink_to(victim)
    path = cache.store(model_id, data)
    assert victim.read_bytes() == b"precious\n"
    assert path.read_bytes() == data and not path.is_symlink()


def test_a_symlink_at_the_target_itself_is_replaced_not_followed(work, tmp_path):
    """Held before too (os.replace renames over the link)."""
    from facecast.codec.bitstream import write_stream
    victim = _victim(tmp_path)
    target = tmp_path / "s.fcs"
    target.symlink_to(victim)
    write_stream(target, work["header"], work["packets"])
    assert victim.read_bytes() == b"precious\n" and not target.is_symlink()


def test_the_helper_leaves_nothing_behind_and_keeps_the_old_file_on_failure(tmp_path):
    from facecast.files import atomic_write, write_bytes
    target = tmp_path / "t.bin"
    write_bytes(target, b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write(b"new")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old" and sorted(os.listdir(tmp_path)) == ["t.bin"]
    write_bytes(target, b"new", mode=0o600)
    assert target.read_bytes() == b"new" and target.stat().st_mode & 0o777 == 0o600


# ---------------------------------------------------------------- parameter files name their model


def _encode(args, capsys):
    from cli_helpers import run_cli
    return run_cli(["encode", *args], capsys)


def test_a_parameter_file_records_its_model_and_another_model_refuses_it(model_file, tmp_path, capsys):
    """Before: a file of 22 components with a 49-component model ended in an IndexError
    traceback, and one of the right size for another model was encoded as garbage."""
    from facecast.model.modelio import load_model
    from facecast.params import Sequence, load_params, write_params

    model = load_model(model_file)
    t = model.t_combined
    pose = np.tile([1.0, 0.0, 40.0, 40.0], (5, 1))
    right = tmp_path / "right.npz"
    write_params(right, Sequence(pose, np.zeros((5, t))), model_id=model.model_id)
    assert load_params(right).model_id == model.model_id
    code, _, err = _encode([model_file, right, "-o", tmp_path / "ok.fcs", "--kbps", "4"], capsys)
    assert code == 0, err
    other = tmp_path / "other.npz"
    write_params(other, Sequence(pose, np.zeros((5, t))), model_id="0" * 32)
    code, out, err = _encode([model_file, other, "-o", tmp_path / "x.fcs", "--kbps", "4"], capsys)
    assert code == 2 and "0" * 32 in err and model.model_id in err and "Traceback" not in err
    assert not (tmp_path / "x.fcs").exists()
    short = tmp_path / "short.npz"
    write_params(short, Sequence(pose, np.zeros((5, max(1, t - 3)))))      # says no model
    code, out, err = _encode([model_file, short, "-o", tmp_path / "y.fcs", "--kbps", "4"], capsys)
    assert code == 2 and f"the model has {t}" in err and "Traceback" not in err
    assert err.count("\n") == 1 and not (tmp_path / "y.fcs").exists()


def test_a_malformed_model_id_in_a_parameter_file_is_refused(tmp_path):
    from facecast.params import ParamFileError, load_params
    path = tmp_path / "bad.npz"
    np.savez(path, pose=np.zeros((2, 4)), c=np.zeros((2, 3)), fps=np.array([25, 1]),
             model_id=np.array("not an id"))
    with pytest.raises(ParamFileError, match="model_id"):
        load_params(path)


# --------------------------------------------------------------------------- (e) what a model records

def _copy_corpus(src: Path, dst: Path, clips) -> Path:
    import shutil
    for kind, suffix in (("video", ".mkv"), ("landmarks", ".npy")):
        (dst / kind).mkdir(parents=True)
        for c in clips:
            shutil.copy(src / kind / f"{c.name}{suffix}", dst / kind / f"{c.name}{suffix}")
    return dst


def test_a_model_names_its_data_by_content_never_by_path(train_corpus, tmp_path):
    """The same corpus in two folders builds one model id, and no folder path is in the file
    (before: meta "corpus" held the path as given to build, so the ids differed)."""
    from facecast.corpus.reader import clip_hash, open_corpus
    from facecast.model.build import build_model
    from facecast.model.modelio import save_model

    ids, files = [], []
    for where in ("a-builder's-folder", "elsewhere/deeper"):
        root = _copy_corpus(train_corpus.root, tmp_path / where, train_corpus.clips)
        model, _ = build_model(open_corpus(root), variance=0.9, progress=False)
        path = tmp_path / f"{len(ids)}.fcm"
        ids.append(save_model(model, path))
        files.append(path.read_bytes())
        assert model.meta["clip_hashes"] == [clip_hash(c) for c in open_corpus(root).clips]
    assert ids[0] == ids[1]
    for data in files:
        assert str(tmp_path).encode() not in data and b"builder" not in data


def test_a_corpus_with_the_same_clip_names_but_other_data_is_not_used_for_fitting(
        model, train_corpus, tmp_path):
    """The tracker's fitting appearance is built only from the model's own training clips,
    checked by their hashes; a corpus whose landmarks differ is refused, by clip name."""
    from facecast.corpus.reader import open_corpus
    from facecast.model.modelio import load_model, save_model
    from facecast.track.appearance import appearance_path, fitting_appearance

    root = _copy_corpus(train_corpus.root, tmp_path / "other", train_corpus.clips)
    victim = train_corpus.clips[0].name
    marks = np.load(root / "landmarks" / f"{victim}.npy")
    np.save(root / "landmarks" / f"{victim}.npy", marks + 0.5)
    path = tmp_path / "m.fcm"
    save_model(model, path)
    loaded = load_model(path)
    _, source = fitting_appearance(loaded, path, open_corpus(root))
    assert "own appearance" in source and victim in source
    assert not appearance_path(path).exists()
    _, source = fitting_appearance(loaded, path, train_corpus)
    assert "training frames" in source


def test_build_keeps_the_fitting_appearance_beside_the_model(train_corpus, tmp_path):
    """``facecast build`` writes MODEL.aam.npz, so ``facecast track MODEL VIDEO`` needs no corpus."""
    from facecast.model.modelio import load_model
    from facecast.track.appearance import appearance_path, fitting_appearance

    out = tmp_path / "m.fcm"
    root = _copy_corpus(train_corpus.root, tmp_path / "c", train_corpus.clips)
    run = subprocess.run([sys.executable, "-m", "facecast", "build", str(root), "-o", str(out),
                          "--variance", "0.9", "--quiet"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert appearance_path(out).is_file()
    _, source = fitting_appearance(load_model(out), out, None)
    assert source == str(appearance_path(out))
