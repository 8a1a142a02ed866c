"""Output plugins (plugins/outputs.py, player/sinks.py): the contract every registered output keeps, the built-ins,
``facecast play --to NAME[:ARG]``, and a third-party output installed through its entry point.

examples/facecast-npy-output is installed the way tests/test_segments_plugin.py installs
the teeth example: ``pip install --no-deps --target`` a scratch folder (offline first,
no build isolation), seen only by subprocesses through PYTHONPATH, so the environment
the tests run in is left as it was.
"""

from __future__ import annotations

import importlib.metadata
import io
import json
import os
import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from cli_helpers import time_limit, install_example

from facecast.errors import PluginError
from facecast.player.sinks import open_output, outputs
from facecast.plugins.outputs import OutputContext, OutputFrame, parse_output

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "facecast-npy-output"
PLUGINS = list(outputs)


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(120):
        yield


def _frames(n=3, size=(21, 33), fps=25.0, skip=()):
    """n distinct odd-sized frames; output indices skip those in ``skip``, as a late player does."""
    rng = np.random.default_rng(0)
    indices = [k for k in range(n + len(skip)) if k not in skip][:n]
    return [OutputFrame(rng.integers(0, 256, (*size, 3), dtype=np.uint8), k / fps, k, fps,
                        concealed=(k == 1), stream_time=float(k),
                        state=lambda k=k: {"state": "playing", "frames": k + 1})
            for k in indices]


def _arg(plugin, folder: Path) -> str:
    """A valid ARG for ``plugin``: the live view takes a port, every other output a file."""
    return "0" if plugin.name == "view" else str(folder / f"out.{plugin.name}")


def _context(option="--to test", stdout=None, log=None):
    return OutputContext(option=option, log=log or (lambda text: None), stdout=stdout or io.BytesIO())


# ---------------------------------------------------------------- the registry and the contract


def test_the_built_in_outputs_are_registered():
    assert {"mp4", "raw", "view"} <= set(outputs.names())
    with pytest.raises(PluginError, match="unknown output 'nope'; known: .*mp4.*raw.*view"):
        outputs.get("nope")


@pytest.mark.parametrize("text, expected", [("mp4:out.mp4", ("mp4", "out.mp4")), ("raw", ("raw", None)),
                                            ("raw:", ("raw", "")), ("mp4:C:/x.mp4", ("mp4", "C:/x.mp4")),
                                            ("view:8080", ("view", "8080"))])
def test_parse_output_splits_at_the_first_colon(text, expected):
    assert parse_output(text) == expected


@pytest.mark.parametrize("text", ["", ":out.mp4"])
def test_parse_output_needs_a_name(text):
    with pytest.raises(PluginError, match="NAME\\[:ARG\\]"):
        parse_output(text)


@pytest.mark.parametrize("plugin", PLUGINS, ids=[p.name for p in PLUGINS])
class TestOutputContract:

    def test_has_the_protocol_members(self, plugin):
        assert isinstance(plugin.name, str) and plugin.name and ":" not in plugin.name
        assert outputs.get(plugin.name) is plugin
        assert isinstance(plugin.description, str) and plugin.description
        assert callable(plugin.open)

    def test_open_write_close(self, plugin, tmp_path):
        sink = plugin.open(_arg(plugin, tmp_path), _context())
        frames = _frames(4, skip=(2,))
        copies = [f.image.copy() for f in frames]
        try:
            assert callable(sink.write) and callable(sink.close)
            for frame in frames:
                assert sink.write(frame) is None
        finally:
            sink.close()
        for frame, copy in zip(frames, copies):          # a sink never changes what it is given
            np.testing.assert_array_equal(frame.image, copy)

    def test_close_without_a_frame_is_quiet(self, plugin, tmp_path):
        plugin.open(_arg(plugin, tmp_path), _context()).close()

    def test_no_arg_opens_or_is_refused_naming_the_option(self, plugin, tmp_path):
        try:
            sink = plugin.open(None, _context(option=f"--to {plugin.name}"))
        except PluginError as exc:
            assert f"--to {plugin.name}" in str(exc)
        else:
            sink.close()


# ---------------------------------------------------------------- the built-ins


def test_mp4_writes_every_frame_at_the_frames_rate(tmp_path):
    path = tmp_path / "a.mp4"
    sink = open_output("mp4", str(path))
    frames = _frames(5, fps=50.0)
    for frame in frames:
        sink.write(frame)
    sink.close()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        assert float(stream.average_rate) == 50.0
    assert len(decoded) == 5 and decoded[0].shape == (22, 34, 3)      # padded to even sizes


def test_mp4_needs_a_path_naming_the_option():
    with pytest.raises(PluginError, match="--to mp4: needs a file name"):
        open_output("mp4", None)


def test_raw_to_standard_output_and_to_a_file(tmp_path):
    frames = _frames(3)
    expected = b"".join(f.image.tobytes() for f in frames)
    stdout = io.BytesIO()
    sink = outputs.get("raw").open(None, _context(stdout=stdout))
    assert sink.uses_stdout
    for frame in frames:
        sink.write(frame)
    sink.close()
    assert stdout.getvalue() == expected
    path = tmp_path / "frames.rgb"
    sink = open_output("raw", str(path))
    assert not sink.uses_stdout
    for frame in frames:
        sink.write(frame)
    sink.close()
    assert path.read_bytes() == expected and sink.stream.closed


def test_raw_to_a_folder_that_is_not_there_names_the_option(tmp_path):
    with pytest.raises(PluginError, match="--to raw:.*nowhere.*cannot open"):
        open_output("raw", str(tmp_path / "nowhere" / "x.rgb"))


def test_view_serves_the_frame_and_the_state_then_closes(tmp_path):
    lines = []
    sink = outputs.get("view").open("0", _context(log=lines.append))
    try:
        url = sink.view.url
        assert lines == [f"live view at {url}"]
        frame = _frames(1, size=(32, 48))[0]
        sink.write(frame)
        with urllib.request.urlopen(url + "state.json", timeout=10) as r:
            assert json.loads(r.read()) == frame.state()
        with urllib.request.urlopen(url + "frame.jpg", timeout=10) as r:
            jpeg = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
        assert jpeg.shape == (32, 48, 3)
    finally:
        sink.close()
    with socket.socket() as s:                            # the server is gone
        assert s.connect_ex(("127.0.0.1", sink.view.port)) != 0


@pytest.mark.parametrize("arg", ["http", "70000", "-1"])
def test_view_refuses_a_bad_port_naming_the_option(arg):
    with pytest.raises(PluginError, match=f"--to view:{arg}: expected a TCP port"):
        open_output("view", arg)


def test_view_on_a_busy_port_names_the_option():
    from facecast.player.liveview import LiveViewError
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(LiveViewError, match=f"--to view:{port}: cannot listen"):
            open_output("view", str(port))


# ---------------------------------------------------------------- the player hands frames with times


class Recorder:
    def __init__(self):
        self.frames = []

    def write(self, frame):
        self.frames.append(frame)

    def close(self):
        pass


def test_the_player_hands_each_frame_with_its_display_time(model, tmp_path):
    from facecast.model.modelio import load_model, save_model
    from facecast.net.loopback import encode, moving_params, running, source_of
    from facecast.net.publisher import Publisher
    from facecast.player.playback import Player

    path = tmp_path / "talker.fcm"
    save_model(model, path)
    loaded = load_model(path)
    header, packets = encode(loaded, *moving_params(loaded, 50, seed=5), kbps=4.0, intra_seconds=0.2)
    pub = Publisher(path, "tcp://127.0.0.1:*")
    recorder = Recorder()
    player = Player(pub.endpoint, cache_dir=tmp_path / "cache", out_fps=50.0, speed=4.0, jitter_frames=12,
                    skip_late=None, sinks=[recorder], size=(96, 80), log=lambda text: None)
    with running(pub, source_of(header, packets), loop=True, speed=4.0):
        result = player.run(frames=20, timeout_s=30)
    assert result["frames"] == 20 and len(recorder.frames) == 20
    got = recorder.frames
    assert [f.index for f in got] == list(range(20))
    np.testing.assert_allclose([f.time_s for f in got], np.arange(20) / 50.0)
    assert all(f.fps == 50.0 and f.image.shape == (80, 96, 3) and f.image.dtype == np.uint8 for f in got)
    np.testing.assert_allclose(np.diff([f.stream_time for f in got]), 0.5)   # 25 fps stream at 50 fps
    assert [k for k, s, c in player.samples] == [f.index for f in got]
    assert got[-1].state()["frames"] == 20 and got[-1].state()["fps"] == 50.0


# ---------------------------------------------------------------- facecast play --to


@pytest.fixture(scope="module")
def served(model, tmp_path_factory):
    """``facecast serve`` of a 50-frame stream on loopback, looping at 4x: (endpoint, folder)."""
    from facecast.codec.bitstream import write_stream
    from facecast.model.modelio import load_model, save_model
    from facecast.net.loopback import encode, moving_params

    folder = tmp_path_factory.mktemp("outputs-cli")
    model_path = folder / "talker.fcm"
    save_model(model, model_path)
    loaded = load_model(model_path)
    header, packets = encode(loaded, *moving_params(loaded, 50, seed=3), kbps=4.0, intra_seconds=0.2)
    stream_path = folder / "talker.fcs"
    write_stream(stream_path, header, packets)
    proc = subprocess.Popen([sys.executable, "-m", "facecast", "serve", str(model_path), str(stream_path),
                             "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", "4"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        endpoint = json.loads(proc.stderr.readline())["bound"]
        # keep reading its stderr so the server never blocks on a full pipe
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        yield endpoint, folder
    finally:
        proc.terminate()
        proc.wait(10)


def _play(args, folder) -> int:
    """``facecast play ...`` in this process."""
    from facecast.cli.main import main
    return main(["play", "--cache", str(folder / "cache"), "--speed", "4", *map(str, args)])


def test_play_to_several_outputs_by_name(served, tmp_path, capsys):
    endpoint, folder = served
    mp4, raw = tmp_path / "a.mp4", tmp_path / "b.rgb"
    assert _play(["--connect", endpoint, "--to", f"mp4:{mp4}", "--to", f"raw:{raw}", "--frames", 10,
                  "--json"], folder) == 0
    result = json.loads(capsys.readouterr().out)          # raw into a file leaves stdout to the JSON
    assert result["frames"] == 10 and "output" not in result
    w, h = result["size"]
    with av.open(str(mp4)) as container:
        assert sum(1 for _ in container.decode(video=0)) == 10
    assert raw.stat().st_size == 10 * w * h * 3


def test_play_to_raw_on_stdout_moves_the_json_to_stderr(served, capfdbinary):
    endpoint, folder = served
    assert _play(["--connect", endpoint, "--to", "raw", "--frames", 6, "--json"], folder) == 0
    captured = capfdbinary.readouterr()
    summary = json.loads(captured.err.decode().strip().splitlines()[-1])
    w, h = summary["size"]
    assert summary["frames"] == 6 and len(captured.out) == 6 * w * h * 3


@pytest.mark.parametrize("args, message", [
    (["--to", "nope:x"], "unknown output 'nope'; known: "),
    (["--to", "mp4"], "--to mp4: needs a file name, mp4:PATH"),
    (["--to", ":x"], "--to ':x': expected NAME[:ARG]"),
    (["--to", "view:http"], "--to view:http: expected a TCP port"),
    (["-o", "{tmp}/ok.mp4", "--to", "nope"], "unknown output 'nope'"),
    (["-o", "-", "--to", "raw"], "-o - and --to raw: only one output can write to standard output"),
])
def test_play_refuses_a_bad_output_before_connecting(args, message, tmp_path, capsys):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    # nothing listens on the endpoint: the refusal comes before any connection is tried
    code = _play(["--connect", "tcp://127.0.0.1:9", "--timeout", "5", *args], tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("facecast: error: ") and message in err[-1]
    assert not (tmp_path / "ok.mp4").exists()


# ---------------------------------------------------------------- a third-party output, installed


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """examples/facecast-npy-output installed into a scratch folder (a PYTHONPATH entry)."""
    return install_example(EXAMPLE, tmp_path_factory, "facecast_npy_output")


def _env(plugin_path=None) -> dict:
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if plugin_path is not None:
        paths.insert(0, str(plugin_path))
    return dict(os.environ, PYTHONPATH=os.pathsep.join(paths), OMP_NUM_THREADS="1")


def test_the_npy_output_is_unknown_until_installed(tmp_path):
    done = subprocess.run([sys.executable, "-m", "facecast", "play", "--connect", "tcp://127.0.0.1:9",
                           "--to", f"npy:{tmp_path / 'x.npz'}", "--timeout", "5"],
                          capture_output=True, text=True, timeout=120, env=_env())
    if "npy" in outputs.names():
        pytest.skip("facecast-npy-output is installed in this environment")
    assert done.returncode == 2
    assert "facecast: error: unknown output 'npy'; known: mp4, raw, view" in done.stderr


def test_stock_play_into_the_installed_npy_output(plugin_path, served, tmp_path):
    endpoint, folder = served
    out = tmp_path / "frames.npz"
    done = subprocess.run([sys.executable, "-m", "facecast", "play", "--connect", endpoint,
                           "--cache", str(folder / "cache"), "--speed", "4", "--fps", "50",
                           "--to", f"npy:{out}", "--frames", "12", "--json", "--timeout", "60"],
                          capture_output=True, text=True, timeout=120, env=_env(plugin_path))
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["frames"] == 12 and summary["fps"] == 50.0
    with np.load(out) as saved:
        frames, times, index = saved["frames"], saved["time_s"], saved["index"]
        assert float(saved["fps"]) == 50.0
    w, h = summary["size"]
    assert frames.shape == (12, h, w, 3) and frames.dtype == np.uint8
    # each frame at its display time: index / fps, in order; a frame the player skipped
    # (it fell behind on a loaded machine) leaves a gap, and the summary counts it
    assert np.all(np.diff(index) >= 1) and index[0] == 0
    assert index[-1] == 11 + summary["skipped_frames"]
    np.testing.assert_allclose(times, index / 50.0)
    assert max(np.abs(frames[i + 1].astype(int) - frames[i]).max() for i in range(11)) > 10   # it moves
    assert not (tmp_path / "frames.npz.part").exists()
    # the environment the tests run in is as it was: the plugin is only in the scratch folder
    assert "npy" not in [ep.name for ep in importlib.metadata.entry_points(group="facecast.outputs")]


def test_the_contract_runs_over_the_installed_output_too(plugin_path):
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(Path(__file__)), "-k", "TestOutputContract", "-rA"],
                          capture_output=True, text=True, timeout=300, env=_env(plugin_path), cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    for name in ("mp4", "raw", "view", "npy"):
        assert f"PASSED tests/test_outputs.py::TestOutputContract::test_open_write_close[{name}]" in done.stdout
