"""Bad input to the enrolment commands, run as a user runs them (``python -m facecast`` in a
fresh process): ``facecast landmarks``, ``facecast enrol`` and ``facecast label``.

Each case must end with exactly one line on stderr, ``facecast: error: ...``, naming the
file at fault, exit status 2, nothing on stdout, and nothing half-written: no model, no
corpus file, no temporary file, and a labels folder given exactly as it was. The inputs:

* a video with no face (a blank wall: gray frames encoded with PyAV);
* a corrupt video: an MPEG-1 program stream and an MP4 truncated to half their bytes,
  and a file of random bytes named ``.mp4``;
* a folder with no video in it;
* labels naming missing frames: a ``labelled.txt`` line whose ``.pts`` is missing, and a
  frame index past the video's end.

The videos are the synthetic talker's (any machine); ``landmarks`` and ``enrol --auto``
need the ``landmarks`` extra (dlib) and are skipped without it. Two cases failed before
their fixes (an MPEG-1 file cut short read as a shorter clip: corpus/reader.py now decodes
with FFmpeg's err_detect=explode; a faceless video made an all-NaN corpus: enrol/detect.py
now leaves such a clip out and refuses a run with no face at all).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import av
import numpy as np
import pytest
from facecast.corpus.synthetic import render_face, synthetic_clip
from facecast.enrol.labels import write_labels
from facecast.player.mp4 import write_mp4

SIZE = (160, 128)
N_FRAMES = 30
TIMEOUT = 300            # seconds a run may take before it counts as hanging


def _has_dlib() -> bool:
    try:
        import dlib  # noqa: F401
        from facecast.enrol.detect import predictor_path
        predictor_path()
    except Exception:  # noqa: BLE001 - any failure means the extra is not usable here
        return False
    return True


NEEDS_DLIB = pytest.mark.skipif(not _has_dlib(), reason="needs the landmarks extra (dlib)")


# --------------------------------------------------------------------------- inputs


def face_frames(n: int = N_FRAMES) -> tuple[list[np.ndarray], np.ndarray]:
    clip = synthetic_clip(0, n, SIZE)
    return [render_face(p, SIZE) for p in clip.landmarks], clip.landmarks.astype(np.float32)


def write_mpeg1(path: Path, frames) -> None:
    """An MPEG-1 program stream (GRID's format)."""
    with av.open(str(path), "w", format="mpeg") as out:
        stream = out.add_stream("mpeg1video", rate=25)
        stream.width, stream.height = SIZE
        stream.pix_fmt = "yuv420p"
        stream.bit_rate = 400_000
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def truncate(source: Path, target: Path) -> Path:
    data = source.read_bytes()
    target.write_bytes(data[:len(data) // 2])
    return target


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict:
    """Every bad input once, and a good face video with its exact landmarks."""
    root = tmp_path_factory.mktemp("bad-inputs")
    frames, truth = face_frames()
    good = root / "good" / "face.mp4"
    good.parent.mkdir()
    write_mp4(good, frames)
    write_mp4(root / "blank.mp4", [np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)] * 12)
    write_mpeg1(root / "whole.mpg", frames)
    truncate(root / "whole.mpg", root / "cut.mpg")
    truncate(good, root / "cut.mp4")
    (root / "random.mp4").write_bytes(np.random.default_rng(0).bytes(50_000))
    (root / "novideo").mkdir()
    (root / "novideo" / "notes.txt").write_text("a folder without a video\n")
    return {"root": root, "good": good, "truth": truth}


def labels_with(tmp_path: Path, inputs: dict, case: str) -> tuple[Path, str]:
    """A labels folder for the good video that names a frame it does not have; and what the
    error line must say."""
    truth = inputs["truth"]
    folder = tmp_path / "labels"
    write_labels(folder, {("face", i): truth[i] for i in range(0, 24, 3)})
    if case == "pts missing":
        (folder / "pts" / "face" / "9.pts").unlink()
        return folder, "9.pts"
    # a frame past the end, with its .pts file in place: only the index is wrong
    (folder / "pts" / "face" / f"{N_FRAMES}.pts").write_text(
        (folder / "pts" / "face" / "0.pts").read_text())
    with open(folder / "labelled.txt", "a") as f:
        f.write(f"face {N_FRAMES}\n")
    return folder, f"{N_FRAMES}"


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def files_under(folder: Path) -> list[str]:
    """Every file (or link) under ``folder``; empty folders do not count."""
    if not folder.exists():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() or p.is_symlink())


# --------------------------------------------------------------------------- running


def facecast(*argv, cwd: Path) -> tuple[int, str, str]:
    """``python -m facecast ARGV`` in a fresh process: (exit status, stdout, stderr).

    A labelling page that starts serving instead of refusing its input is stopped at once
    and fails the test (it would otherwise serve until the timeout)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "facecast", *map(str, argv)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    timer = threading.Timer(TIMEOUT, proc.kill)
    timer.start()
    try:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("labelling page on "):
                proc.kill()
                proc.wait()
                pytest.fail(f"facecast {' '.join(map(str, argv))} served the page instead of "
                            f"refusing its input: {''.join(lines)!r}")
        stdout = proc.stdout.read()
        code = proc.wait()
    finally:
        timer.cancel()
        proc.stdout.close()
        proc.stderr.close()
    if code < 0:
        pytest.fail(f"facecast {' '.join(map(str, argv))} did not end in {TIMEOUT} s")
    return code, stdout, "".join(lines)


def command(name: str, source: Path, out: Path, labels: Path | None = None) -> list:
    if name == "landmarks":
        return ["landmarks", source, "-o", out / "corpus", "-q"]
    if name == "enrol":
        how = ["--labels", labels] if labels is not None else ["--auto"]
        return ["enrol", source, "-o", out / "talker.fcm", *how, "-q"]
    return ["label", source, "--port", "0", "-o", labels if labels is not None else out / "labels",
            "-q"]


def assert_one_error_line(code: int, stdout: str, stderr: str, names: str) -> None:
    assert code == 2, (code, stderr)
    assert stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("facecast: error: ") and names in lines[0], lines[0]


def assert_nothing_written(name: str, out: Path) -> None:
    """No output file of the command ``name`` in ``out``, and no temporary file anywhere."""
    if name == "landmarks":
        assert files_under(out / "corpus") == []
    elif name == "enrol":
        for model in ("talker.fcm", "talker.fcm.aam.npz", "talker.mam.fcm", "talker.fcm.codec.fcm"):
            assert not (out / model).exists(), model
        # the work folder may keep its frame counts (a whole file, for the next run), no more
        assert set(files_under(out / "talker.work")) <= {"recordings.json"}, \
            files_under(out / "talker.work")
    else:
        assert files_under(out / "labels") == []
    assert not [p for p in out.rglob("*") if p.name.endswith(".part")]


# --------------------------------------------------------------------------- the cases

VIDEO_CASES = [
    # (command, input, the name the line must hold)
    pytest.param("landmarks", "blank.mp4", "blank.mp4", marks=NEEDS_DLIB,
                 id="landmarks-no-face"),
    pytest.param("enrol", "blank.mp4", "blank.mp4", marks=NEEDS_DLIB, id="enrol-no-face"),
    pytest.param("landmarks", "cut.mpg", "cut.mpg", marks=NEEDS_DLIB,
                 id="landmarks-truncated-mpeg"),
    pytest.param("enrol", "cut.mpg", "cut.mpg", marks=NEEDS_DLIB,
                 id="enrol-truncated-mpeg"),
    pytest.param("label", "cut.mpg", "cut.mpg", id="label-truncated-mpeg"),
    pytest.param("landmarks", "cut.mp4", "cut.mp4", marks=NEEDS_DLIB, id="landmarks-truncated-mp4"),
    pytest.param("enrol", "cut.mp4", "cut.mp4", marks=NEEDS_DLIB, id="enrol-truncated-mp4"),
    pytest.param("label", "cut.mp4", "cut.mp4", id="label-truncated-mp4"),
    pytest.param("landmarks", "random.mp4", "random.mp4", marks=NEEDS_DLIB, id="landmarks-random"),
    pytest.param("enrol", "random.mp4", "random.mp4", marks=NEEDS_DLIB, id="enrol-random"),
    pytest.param("label", "random.mp4", "random.mp4", id="label-random"),
    pytest.param("landmarks", "novideo", "novideo", marks=NEEDS_DLIB, id="landmarks-no-video"),
    pytest.param("enrol", "novideo", "novideo", marks=NEEDS_DLIB, id="enrol-no-video"),
    pytest.param("label", "novideo", "novideo", id="label-no-video"),
]


@pytest.mark.parametrize("name, source, names", VIDEO_CASES)
def test_a_bad_video_is_one_line_naming_it_and_nothing_is_written(name, source, names, inputs,
                                                                  tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, stderr = facecast(*command(name, inputs["root"] / source, out), cwd=tmp_path)
    assert_one_error_line(code, stdout, stderr, names)
    assert_nothing_written(name, out)


@pytest.mark.parametrize("name", ["enrol", "label"])
@pytest.mark.parametrize("case", ["pts missing", "frame past the end"])
def test_labels_naming_missing_frames_are_one_line_and_the_labels_stay_as_they_were(
        name, case, inputs, tmp_path):
    labels, names = labels_with(tmp_path, inputs, case)
    before = snapshot(labels)
    out = tmp_path / "out"
    out.mkdir()
    code, stdout, stderr = facecast(*command(name, inputs["good"], out, labels), cwd=tmp_path)
    assert_one_error_line(code, stdout, stderr, names)
    assert "labelled.txt" in stderr or "labels" in stderr, stderr
    if name == "enrol":
        assert_nothing_written(name, out)
    # the labeller's files untouched, no session begun over them (the page's cached frame
    # pictures, frames/, are whole files and may stay)
    after = {k: v for k, v in snapshot(labels).items() if not k.startswith("frames/")}
    assert after == before
    assert not (labels / "session.json").exists()


@NEEDS_DLIB
def test_a_bad_video_after_a_good_one_loses_nothing_already_written(inputs, tmp_path):
    out = tmp_path / "corpus"
    code, _, stderr = facecast("landmarks", inputs["good"], "-o", out, "-q", cwd=tmp_path)
    assert code == 0, stderr
    done = snapshot(out)
    assert "landmarks/face.npy" in done
    code, stdout, stderr = facecast("landmarks", inputs["good"], inputs["root"] / "random.mp4",
                                    "-o", out, "-q", cwd=tmp_path)
    assert_one_error_line(code, stdout, stderr, "random.mp4")
    assert snapshot(out) == done
