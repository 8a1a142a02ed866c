"""Importing landmarks from iBUG .pts files and OpenFace CSV files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.cli.main import main
from facecast.corpus.reader import read_landmarks
from facecast.errors import FacecastError
from facecast.corpus.landmark_import import LandmarkImportError, import_landmarks, read_openface_csv


def _pts_text(points: np.ndarray) -> str:
    lines = ["version: 1", f"n_points: {len(points)}", "{"]
    lines += [f"{x:.3f} {y:.3f}" for x, y in points]
    return "\n".join(lines + ["}"]) + "\n"


def _openface_csv(frames: list[np.ndarray | None], extra_face: bool = False) -> str:
    header = ["frame", " face_id", " timestamp", " confidence", " success"]
    header += [f" x_{k}" for k in range(68)] + [f" y_{k}" for k in range(68)]
    rows = [",".join(header)]
    for i, pts in enumerate(frames, start=1):
        ok = pts is not None
        pts = pts if ok else np.zeros((68, 2))
        faces = [(0, pts)] + ([(1, pts + 50.0)] if extra_face else [])
        for face, p in reversed(faces):          # the second face first: order must not matter
            cells = [str(i), str(face), f"{(i - 1) / 25:.3f}", "0.98", "1" if ok else "0"]
            cells += [f"{v:.3f}" for v in p[:, 0]] + [f"{v:.3f}" for v in p[:, 1]]
            rows.append(", ".join(cells))
    return "\n".join(rows) + "\n"


@pytest.fixture()
def points():
    rng = np.random.default_rng(0)
    return [rng.uniform(10, 300, (68, 2)) for _ in range(3)]


def test_pts_file_and_folder(tmp_path, points):
    one = tmp_path / "a.pts"
    one.write_text(_pts_text(points[0]))
    got = import_landmarks(one)
    assert got.shape == (1, 68, 2) and got.dtype == np.float32
    assert np.allclose(got[0], points[0], atol=1e-3)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, p in enumerate(points):
        (folder / f"frame_{i + 1}.pts").write_text(_pts_text(p))
    got = import_landmarks(folder, frames=5, offset=-1.0)
    assert got.shape == (5, 68, 2)
    assert np.allclose(got[:3], np.array(points) - 1.0, atol=1e-3)
    assert np.all(np.isnan(got[3:]))


def test_openface_csv_success_and_faces(tmp_path, points):
    path = tmp_path / "of.csv"
    path.write_text(_openface_csv([points[0], None, points[2]], extra_face=True))
    got = read_openface_csv(path)
    assert got.shape == (3, 68, 2)
    assert np.allclose(got[0], points[0], atol=1e-3)     # face 0 kept, not face 1
    assert np.all(np.isnan(got[1]))                      # success 0 -> no face
    assert np.allclose(got[2], points[2], atol=1e-3)


def test_cli_writes_a_corpus_landmark_file(tmp_path, points):
    src = tmp_path / "of.csv"
    src.write_text(_openface_csv(points))
    out = tmp_path / "landmarks" / "clip.npy"
    assert main(["import-landmarks", str(src), "-o", str(out)]) == 0
    assert np.allclose(read_landmarks(out), np.array(points), atol=1e-3)


@pytest.mark.parametrize("text, needle", [
    ("frame,x_0\n1,2\n", "no column"),
    ("", "empty"),
])
def test_bad_csv_names_the_file_and_field(tmp_path, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LandmarkImportError, match=needle) as info:
        import_landmarks(path)
    assert "bad.csv" in str(info.value)


def test_bad_number_names_the_line(tmp_path, points):
    text = _openface_csv(points).splitlines()
    text[2] = text[2].replace("0.98", "zz").replace(", 1,", ", 1,", 1)
    cells = text[2].split(",")
    cells[5] = "oops"
    text[2] = ",".join(cells)
    path = tmp_path / "of.csv"
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(LandmarkImportError, match=r"of\.csv:3"):
        import_landmarks(path)


def test_frame_numbers_out_of_reach(tmp_path, points):
    text = _openface_csv(points[:1]).splitlines()
    path = tmp_path / "of.csv"
    for frame in ("999999999", "inf", "0"):
        path.write_text(text[0] + "\n" + frame + text[1][1:] + "\n")
        with pytest.raises(LandmarkImportError, match="of.csv"):
            import_landmarks(path)


def test_wrong_kind_of_file(tmp_path):
    with pytest.raises(LandmarkImportError, match="expected a .pts"):
        import_landmarks(tmp_path / "x.txt")
    assert main(["import-landmarks", str(tmp_path / "none.pts"), "-o", str(tmp_path / "o.npy")]) == 2


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600))
def test_fuzzed_csv_gives_a_clear_error_or_landmarks(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fuzz") / "f.csv"
    header = ",".join(["frame", "face_id", "success"] + [f"x_{k}" for k in range(68)]
                      + [f"y_{k}" for k in range(68)])
    path.write_bytes(header.encode() + b"\n" + data)
    try:
        got = read_openface_csv(path)
    except FacecastError as exc:
        assert "f.csv" in str(exc)
    else:
        assert got.ndim == 3 and got.shape[1:] == (68, 2)
