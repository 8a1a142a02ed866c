"""What a receiver joining a broadcast downloads: the codec model of a full model (issue 16,
parts 7 and 8).

``serve`` of a full model file serves its codec model (``facecast compact``), made once and
kept beside it as ``MODEL.codec.fcm``, and its streams name the codec model; ``--full-model``
serves the file itself. The model service binds where the broadcast binds. All on
127.0.0.1 (the wildcard bind is checked by its endpoint string, then reached on loopback).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest
from cli_helpers import run_cli, time_limit

from facecast.codec.bitstream import write_stream
from facecast.model.compact import compact_arrays, save_compact
from facecast.model.modelfile import write_model_file
from facecast.model.modelio import load_model, save_model
from facecast.net.loopback import encode, moving_params, running, source_of
from facecast.net.models import ModelCache, codec_model_path, fetch_model, model_service_bind, served_model
from facecast.net.publisher import Publisher
from facecast.player.playback import Player

SPEED = 4.0
FOUR_MB = 4_000_000


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(60):
        yield


@pytest.fixture()
def full(model, tmp_path):
    """A full model file of its own (its cache beside it starts empty) and the model read back."""
    path = tmp_path / "talker.fcm"
    save_model(model, path)
    return path, load_model(path)


@pytest.fixture()
def stream(full):
    """(header, packets) made with the full model: 50 frames, an intra packet every 5."""
    _, loaded = full
    pose, c = moving_params(loaded, 50, seed=3)
    return encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)


def _play(endpoint, cache) -> Player:
    player = Player(endpoint, cache_dir=cache, log=lambda text: None, speed=SPEED, render=False,
                    skip_late=None, jitter_frames=12)
    return player


# ---------------------------------------------------------------- the codec model served


def test_a_full_model_is_served_as_its_codec_model_named_in_the_stream(full, stream, tmp_path):
    path, loaded = full
    served = served_model(loaded, path)
    assert served.stands_for == loaded.model_id and served.model_id != loaded.model_id
    assert served.path == codec_model_path(path) and served.path.is_file()
    pub = Publisher(served, "tcp://127.0.0.1:*")
    with running(pub, source_of(*stream), loop=True, speed=SPEED):
        result = _play(pub.endpoint, tmp_path / "cache").run(frames=5, timeout_s=20)
    assert result["frames"] == 5 and result["model_fetched"]
    assert result["model_id"] == served.model_id          # the HEADER names the codec model
    fetched = ModelCache(tmp_path / "cache").path(served.model_id)
    assert fetched.read_bytes() == served.data and fetched.stat().st_size < FOUR_MB
    assert fetched.stat().st_size < path.stat().st_size
    assert not ModelCache(tmp_path / "cache").has(loaded.model_id)      # the full model never sent
    codec = load_model(fetched)
    assert codec.meta["format"] == "facecast-codec-model"
    assert codec.meta["source_model_id"] == loaded.model_id


def test_full_model_serves_the_file_itself(full, stream, tmp_path):
    path, loaded = full
    served = served_model(loaded, path, full=True)
    assert served.model_id == loaded.model_id and served.stands_for is None
    assert served.data == path.read_bytes() and not codec_model_path(path).exists()


def test_the_codec_model_is_kept_and_read_again_on_the_next_serve(full):
    path, loaded = full
    first = served_model(loaded, path)
    assert "made and kept" in first.how
    stamp = os.stat(first.path).st_mtime_ns
    second = served_model(loaded, path)
    assert "read from" in second.how and second.model_id == first.model_id
    assert os.stat(second.path).st_mtime_ns == stamp                 # not written again


def test_a_stale_or_damaged_codec_model_is_made_again(full, build):
    path, loaded = full
    kept = codec_model_path(path)
    # Stale: the codec model of another model under this model's name.
    other = build(0.8)
    stale_id = save_compact(other, kept)
    served = served_model(loaded, path)
    assert "made and kept" in served.how and served.model_id != stale_id
    assert load_model(kept).meta["source_model_id"] == loaded.model_id
    # Stale, alike in every array: made from a model of the same size that is not this one.
    meta, arrays = compact_arrays(loaded)
    meta["source_model_id"] = "0" * 32
    write_model_file(kept, meta, arrays)
    assert "made and kept" in served_model(loaded, path).how
    assert kept.read_bytes() == served.data
    # Made from fewer components than the model has (compact --components).
    save_compact(loaded, kept, components=1)
    assert "made and kept" in served_model(loaded, path).how
    assert kept.read_bytes() == served.data
    # Damaged: one byte flipped (the hash fails).
    data = bytearray(kept.read_bytes())
    data[len(data) // 2] ^= 0x01
    kept.write_bytes(bytes(data))
    again = served_model(loaded, path)
    assert "made and kept" in again.how and again.model_id == served.model_id
    assert kept.read_bytes() == served.data


def test_a_codec_model_that_cannot_be_kept_is_served_all_the_same(full):
    """(A folder in the way of MODEL.codec.fcm stands for a read-only folder, which root,
    running the tests in CI, could write into.)"""
    path, loaded = full
    codec_model_path(path).mkdir()
    served = served_model(loaded, path)
    assert "not written" in served.how and served.stands_for == loaded.model_id
    assert codec_model_path(path).is_dir() and len(served.data) < path.stat().st_size
    assert load_model_bytes_id(served.data) == served.model_id


def load_model_bytes_id(data: bytes) -> str:
    import hashlib
    digest = hashlib.sha256(data[:-32]).digest()
    assert digest == data[-32:]
    return digest[:16].hex()


def test_a_codec_model_given_is_served_as_it_is(full, tmp_path):
    _, loaded = full
    codec = tmp_path / "codec.fcm"
    codec_id = save_compact(loaded, codec)
    served = served_model(load_model(codec), codec)
    assert served.model_id == codec_id and served.stands_for is None
    assert not codec_model_path(codec).exists()


# ---------------------------------------------------------------- the command


def _serve(args, env_extra=None) -> tuple[subprocess.Popen, dict]:
    """``facecast serve`` in a process of its own; (process, its start line)."""
    proc = subprocess.Popen([sys.executable, "-m", "facecast", "serve", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if not line.startswith("{"):
        proc.kill()
        raise AssertionError(f"serve did not start: {line}{proc.stderr.read()}")
    return proc, json.loads(line)


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_serve_command_streams_for_and_serves_the_codec_model(full, stream, tmp_path):
    path, loaded = full
    fcs = tmp_path / "talk.fcs"
    write_stream(fcs, *stream)
    proc, start = _serve([path, fcs, "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", SPEED])
    try:
        assert start["model_id"] != loaded.model_id and start["model_bytes"] < FOUR_MB
        assert "codec model" in start["model_served"]
        result = _play(start["bound"], tmp_path / "cache").run(frames=5, timeout_s=20)
    finally:
        _stop(proc)
    assert result["frames"] == 5 and result["model_id"] == start["model_id"]
    fetched = ModelCache(tmp_path / "cache").path(start["model_id"])
    assert fetched.stat().st_size == start["model_bytes"] < path.stat().st_size
    assert codec_model_path(path).read_bytes() == fetched.read_bytes()


def test_serve_command_takes_a_stream_made_with_the_codec_model(full, tmp_path):
    """``facecast encode CODEC_MODEL`` made the stream: serve MODEL sends it as it is."""
    path, loaded = full
    codec = served_model(loaded, path)
    codec_model = codec.load()
    pose, c = moving_params(codec_model, 50, seed=4)
    fcs = tmp_path / "codec-talk.fcs"
    write_stream(fcs, *encode(codec_model, pose, c, kbps=4.0, intra_seconds=0.2))
    proc, start = _serve([path, fcs, "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", SPEED])
    try:
        result = _play(start["bound"], tmp_path / "cache").run(frames=3, timeout_s=20)
    finally:
        _stop(proc)
    assert start["model_id"] == codec.model_id == result["model_id"] and result["frames"] == 3


def test_serve_command_full_model_flag(full, stream, tmp_path):
    path, loaded = full
    fcs = tmp_path / "talk.fcs"
    write_stream(fcs, *stream)
    proc, start = _serve([path, fcs, "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", SPEED,
                          "--full-model"])
    _stop(proc)
    assert start["model_id"] == loaded.model_id and start["model_bytes"] == path.stat().st_size


# ---------------------------------------------------------------- facecast info


def test_info_reads_a_codec_model(full, tmp_path, capsys):
    path, loaded = full
    codec = tmp_path / "codec.fcm"
    code, _, err = run_cli(["compact", path, "-o", codec], capsys)
    assert code == 0, err
    code, out, err = run_cli(["info", codec, "--json"], capsys)
    assert code == 0 and err == ""
    info = json.loads(out)
    assert info["format"] == "codec model" and info["source_model_id"] == loaded.model_id
    assert info["t_combined"] == loaded.t_combined and info["n_pixels"] == loaded.reference.n_pixels
    code, out, err = run_cli(["info", path, "--json"], capsys)
    assert code == 0 and json.loads(out)["format"] == "model"


# ---------------------------------------------------------------- where the service binds


@pytest.mark.parametrize("bound, expected", [
    ("tcp://0.0.0.0:5555", "tcp://*:*"),
    ("tcp://[::]:5555", "tcp://*:*"),
    ("tcp://127.0.0.1:5555", "tcp://127.0.0.1:*"),
    ("tcp://192.0.2.7:5555", "tcp://192.0.2.7:*"),
    ("tcp://[::1]:5555", "tcp://[::1]:*"),
    ("ipc:///tmp/facecast.sock", None),
])
def test_the_model_service_binds_beside_the_broadcast(bound, expected):
    assert model_service_bind(bound) == expected


def test_a_wildcard_broadcast_serves_its_model_on_every_interface(full, tmp_path):
    """``tcp://*:P``: the model service is bound on 0.0.0.0 too, not on loopback only (it is
    then reached here on 127.0.0.1, the only network used)."""
    import zmq

    path, loaded = full
    pub = Publisher(path, "tcp://*:*")
    try:
        assert pub.endpoint.startswith("tcp://0.0.0.0:")
        assert pub.model_endpoint.startswith("tcp://0.0.0.0:") and pub.model_port > 0
        done = []

        def serve():
            while not done:
                pub.serve_models(0.05)
        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        try:
            got = fetch_model(zmq.Context.instance(), f"tcp://127.0.0.1:{pub.model_port}",
                              loaded.model_id, ModelCache(tmp_path / "cache"), timeout_s=5)
        finally:
            done.append(True)
            thread.join(5)
        assert got.read_bytes() == path.read_bytes()
    finally:
        pub.close()


def test_an_explicit_model_bind_is_used(full):
    path, _ = full
    pub = Publisher(path, "tcp://*:*", model_bind="tcp://127.0.0.1:*")
    try:
        assert pub.model_endpoint.startswith("tcp://127.0.0.1:")
    finally:
        pub.close()


def test_a_wildcard_relay_serves_models_on_every_interface(tmp_path):
    from facecast.net.relay import Relay

    relay = Relay("tcp://127.0.0.1:9", "tcp://*:*", tmp_path / "cache")
    try:
        assert relay.endpoint.startswith("tcp://0.0.0.0:")
        assert relay.model_endpoint.startswith("tcp://0.0.0.0:")
    finally:
        relay.close()


def test_a_model_bind_that_cannot_bind_is_one_error_naming_it(full, stream, tmp_path, capsys):
    path, _ = full
    fcs = tmp_path / "talk.fcs"
    write_stream(fcs, *stream)
    import socket
    taken = socket.socket()                  # a port in use: a well-formed endpoint that cannot bind
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    busy = f"tcp://127.0.0.1:{taken.getsockname()[1]}"
    try:
        code, _, err = run_cli(["serve", path, fcs, "--bind", "tcp://127.0.0.1:*", "--model-bind", busy],
                               capsys)
    finally:
        taken.close()
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1
    assert lines[0].startswith(f"facecast: error: --model-bind {busy}: cannot bind")
    # One that is not an endpoint at all is argparse's: usage and one line naming the option.
    code, _, err = run_cli(["serve", path, fcs, "--bind", "tcp://127.0.0.1:*", "--model-bind", "bogus"],
                           capsys)
    assert code == 2 and "argument --model-bind" in err and "bogus" in err and "Traceback" not in err
