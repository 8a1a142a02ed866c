"""The player: its display clock and jitter buffer, and ``facecast serve`` / ``facecast play`` end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import av
import numpy as np
import pytest

from cli_helpers import time_limit

from facecast.codec.bitstream import write_stream
from facecast.model.modelio import save_model
from facecast.net.loopback import encode, moving_params
from facecast.params import FrameParams
from facecast.player.timeline import Timeline
from facecast.plugins.interpolation import interpolators


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(40):
        yield


def _line(pts):
    return np.array([pts, 2.0 * pts, 1.0])


def _frame(pts):
    return FrameParams.of_vector(pts, _line(pts))


def _timeline(interp="linear", **kwargs):
    return Timeline(interpolators.get(interp), 25.0, **kwargs)


def test_display_clock_follows_pts_not_arrival_times():
    tl = _timeline(jitter_frames=3)
    arrivals = [0.0, 0.1, 0.1, 0.12, 0.3, 0.3]          # bursty arrivals of frames 0..5
    for pts, a in enumerate(arrivals):
        tl.add(1, _frame(pts), 0, a)
    dues = [tl.due_time(k) for k in range(6)]
    np.testing.assert_allclose(dues, 0.12 + np.arange(6) / 25.0)      # anchor + 3 frames of delay
    out = [tl.pop() for _ in range(6)]
    assert [s.stream_time for s in out] == list(range(6))
    assert not any(s.concealed for s in out)


@pytest.mark.parametrize("fps", [50.0, 60.0])
def test_frame_rate_conversion_interpolates_between_frames(fps):
    tl = _timeline("linear", out_fps=fps)
    for pts in range(20):
        tl.add(1, _frame(pts), 0, 0.0)
    out = [tl.pop() for _ in range(int(fps * 0.6))]
    for s in out:
        np.testing.assert_allclose(s.frame.vector, _line(s.stream_time), atol=1e-9)
        assert not s.concealed
    assert out[1].stream_time == pytest.approx(25.0 / fps)
    assert out[-1].due - out[0].due == pytest.approx((len(out) - 1) / fps)


def test_a_gap_is_filled_from_both_sides_once_the_next_frame_is_there():
    tl = _timeline("cubic")
    for pts in [0, 1, 2, 3, 6, 7, 8]:                    # 4 and 5 lost
        tl.add(1, _frame(pts), 0, 0.0)
    out = {round(s.stream_time): s for s in (tl.pop() for _ in range(9))}
    assert out[4].concealed and out[5].concealed and not out[6].concealed
    np.testing.assert_allclose(out[4].frame.vector, _line(4), atol=1e-9)   # a cubic spline keeps a line
    np.testing.assert_allclose(out[5].frame.vector, _line(5), atol=1e-9)


def test_a_dry_buffer_extrapolates_a_little_then_holds():
    tl = _timeline("linear", max_extrapolate=2.0)
    for pts in range(4):
        tl.add(1, _frame(pts), 0, 0.0)
    out = [tl.pop() for _ in range(10)]
    assert all(s.concealed for s in out[4:])
    np.testing.assert_allclose(out[4].frame.vector, _line(4))               # a line continues ...
    np.testing.assert_allclose(out[9].frame.vector, _line(5))               # ... for 2 frames, then holds


def test_a_new_session_reanchors_without_a_jump_in_output_frames():
    tl = _timeline()
    for pts in range(5):
        tl.add(1, _frame(pts), 0, 0.0)
    first = [tl.pop() for _ in range(7)]
    tl.add(2, _frame(100), 0, 5.0)                   # the publisher restarted at pts 100
    tl.add(2, _frame(101), 0, 5.04)
    s = tl.pop()
    assert s.index == first[-1].index + 1 and s.stream_time == 100
    assert tl.due_time() == pytest.approx(5.0 + 3 / 25 + 1 / 25)


def test_a_clock_moved_too_early_by_a_wrong_pts_comes_back_after_two_seconds_of_late_frames():
    """One frame whose pts is 55 frames ahead arrives 'early' and moves the display clock
    2.2 s earlier; every right frame after it is then late. After LATE_RESET_SECONDS of
    nothing but late frames the timeline re-anchors, and frames are shown again."""
    from facecast.player.timeline import LATE_RESET_SECONDS

    tl = _timeline(jitter_frames=3)
    shown = []
    for pts in range(300):
        arrival = pts / 25.0
        tl.add(1, _frame(pts), 0, arrival)
        if pts == 50:
            tl.add(1, _frame(pts + 55), 0, arrival)            # the wrong one
        while tl.due_time() is not None and tl.due_time() <= arrival + 1e-9:
            shown.append((arrival, tl.pop()))
    assert tl.reanchored_late == 1
    tail = [s for a, s in shown if a > 52 / 25.0 + LATE_RESET_SECONDS + 0.5]
    assert tail and not any(s.concealed for s in tail)
    np.testing.assert_allclose(tail[-1].frame.vector, _line(tail[-1].stream_time), atol=1e-9)


# ---------------------------------------------------------------- the commands


@pytest.fixture(scope="module")
def served(model, tmp_path_factory):
    from facecast.model.modelio import load_model
    folder = tmp_path_factory.mktemp("player-cli")
    model_path = folder / "talker.fcm"
    save_model(model, model_path)
    loaded = load_model(model_path)
    pose, c = moving_params(loaded, 50, seed=3)
    header, packets = encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)
    stream_path = folder / "talker.fcs"
    write_stream(stream_path, header, packets)
    proc = subprocess.Popen([sys.executable, "-m", "facecast", "serve", str(model_path), str(stream_path),
                             "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", "4"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        line = proc.stderr.readline()
        endpoint = json.loads(line)["bound"]
        yield endpoint, model_path, folder
    finally:
        proc.terminate()
        proc.wait(10)


def _main(args, folder) -> int:
    """``facecast play ...`` in this process (no interpreter start-up)."""
    from facecast.cli.main import main
    return main(["play", "--cache", str(folder / "cache"), "--speed", "4", *args])


def test_play_writes_an_mp4_and_reports_json(served, capsys):
    endpoint, model_path, folder = served
    out = folder / "live.mp4"
    assert _main(["--connect", endpoint, "-o", str(out), "--frames", "30", "--json", "--interp", "cubic",
                  "--jitter", "8"], folder) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("frames", "first_frame_s", "lost_packets", "concealed_frames", "latency_ms_p50",
                "latency_ms_p99"):
        assert key in result
    assert result["frames"] == 30 and result["interp"] == "cubic" and result["lost_packets"] == 0
    with av.open(str(out)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 30
    # The face moves: consecutive frames differ, somewhere.
    assert max(np.abs(frames[i + 1].astype(int) - frames[i]).max() for i in range(29)) > 10


def test_play_raw_frames_on_stdout_at_double_rate(served, capfdbinary):
    endpoint, model_path, folder = served
    assert _main(["--connect", endpoint, "-o", "-", "--frames", "12", "--fps", "50", "--json"], folder) == 0
    captured = capfdbinary.readouterr()
    summary = json.loads(captured.err.decode().strip().splitlines()[-1])
    w, h = summary["size"]
    assert summary["fps"] == 50.0 and len(captured.out) == 12 * w * h * 3


def test_play_refuses_a_foreign_model_with_one_line(served, build, tmp_path, capsys):
    endpoint, model_path, folder = served
    other = tmp_path / "other.fcm"
    save_model(build(0.9, 0.9), other)
    assert _main(["--connect", endpoint, "--frames", "5", "--model", str(other), "--timeout", "10"],
                 folder) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("facecast: error:") and "refusing" in err


def test_play_unknown_interpolator_is_a_clear_error(served, capsys):
    endpoint, model_path, folder = served
    assert _main(["--connect", endpoint, "--frames", "5", "--interp", "sinc"], folder) == 2
    assert "unknown interpolator 'sinc'" in capsys.readouterr().err
