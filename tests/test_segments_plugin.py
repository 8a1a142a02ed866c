"""The example third-party segment plugin, end to end through its entry point and the stock CLI.

examples/facecast-teeth-segment is installed (no dependencies, no build isolation,
so no network) into a temporary folder that only the subprocesses see through
PYTHONPATH: entry points are found from its dist-info there, and the environment
the tests run in is left as it was.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli_helpers import install_example

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "facecast-teeth-segment"


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    return install_example(EXAMPLE, tmp_path_factory, "facecast_teeth_segment")


def facecast(args, plugin_path, check=True):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(plugin_path)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env.setdefault("OMP_NUM_THREADS", "1")
    done = subprocess.run([sys.executable, "-m", "facecast", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=600)
    if check:
        assert done.returncode == 0, done.stderr
    return done


def test_the_plugin_is_invisible_until_installed(synthetic_root, tmp_path):
    done = subprocess.run([sys.executable, "-m", "facecast", "build", str(synthetic_root), "-o",
                           str(tmp_path / "m.fcm"), "--segments", "teeth", "-q"],
                          capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    if "teeth" in done.stderr and done.returncode == 0:
        pytest.skip("facecast-teeth-segment is installed in this environment")
    assert done.returncode == 2
    assert "facecast: error: unknown segment model 'teeth'" in done.stderr


def test_example_plugin_builds_and_evaluates_through_the_stock_cli(plugin_path, synthetic_root,
                                                                   tmp_path):
    model = tmp_path / "teeth.fcm"
    # the synthetic talker opens its mouth less wide than GRID's: a lower threshold
    built = facecast(["build", synthetic_root, "-o", model, "--clips", 3, "--segments", "teeth",
                      "--segment-param", "open=0.05", "-q"], plugin_path)
    assert "teeth" in built.stderr and "open frames" in built.stderr
    info = json.loads(facecast(["info", model, "--json"], plugin_path).stdout)
    assert info["segments"] == "teeth" and list(info["segment_modes"]) == ["teeth"]
    # the model file is self-contained: reading and rendering it needs no plugin
    assert json.loads(facecast(["info", model, "--json"], Path(tmp_path)).stdout)["segments"] == "teeth"
    result = json.loads(facecast(["eval", "segments", model, synthetic_root, "--kbps", 2, "--json",
                                  "-q"], Path(tmp_path)).stdout)
    assert result["segment_modes"] == info["segment_modes"]
    assert result["mouth_open_frames"] > 0
    unq = result["results"]
    assert unq["mam"]["mouth_psnr_db"] > unq["whole"]["mouth_psnr_db"]
    # encoded and decoded by the stock CLI: the stream carries the segment's weights
    stream = tmp_path / "teeth.fcs"
    encoded = json.loads(facecast(["encode", model, synthetic_root, "--clip", "syn003", "-o", stream,
                                   "--kbps", 2, "--json"], Path(tmp_path)).stdout)
    assert encoded["dropped_frames"] == 0 and encoded["kbps"] <= 2.0
    from facecast.codec.bitstream import read_stream
    assert read_stream(stream)[0].n_segments == 1
    decoded = facecast(["decode", model, stream, "-o", tmp_path / "teeth.mp4"], Path(tmp_path))
    assert "0 packets rejected" in decoded.stderr and (tmp_path / "teeth.mp4").stat().st_size > 0
    # and played: served on loopback, fetched by a player that lacks the model, rendered
    env = dict(os.environ, PYTHONPATH=str(tmp_path), OMP_NUM_THREADS="1")
    server = subprocess.Popen([sys.executable, "-m", "facecast", "serve", str(model), str(stream),
                               "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", "4"],
                              stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    try:
        endpoint = json.loads(server.stderr.readline())["bound"]
        played = facecast(["play", "--connect", endpoint, "--cache", tmp_path / "cache", "--speed", 4,
                           "-o", tmp_path / "played.mp4", "--frames", 12, "--json", "--timeout", 60],
                          Path(tmp_path))
        assert json.loads(played.stdout)["frames"] == 12
        assert (tmp_path / "played.mp4").stat().st_size > 0
    finally:
        server.terminate()
        server.wait(10)
    # the plugin's own parameters are checked by facecast, naming the plugin
    bad = facecast(["build", synthetic_root, "-o", tmp_path / "x.fcm", "--segments", "teeth",
                    "--segment-param", "gape=1", "-q"], plugin_path, check=False)
    assert bad.returncode == 2 and "segment model 'teeth': unknown parameter 'gape'" in bad.stderr
    assert not (tmp_path / "x.fcm").exists()
