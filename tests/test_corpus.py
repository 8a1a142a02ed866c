"""Tests of facecast.corpus.reader on tiny corpora written into tmp_path, and on GRID s1 if present."""

from __future__ import annotations

import inspect
from pathlib import Path

import av
import numpy as np
import pytest

from facecast.corpus.reader import (
    Clip, Corpus, FrameReport, Word, count_frames, iter_labelled_frames, iter_video,
    open_corpus, read_alignment, read_labelled_list, read_landmarks,
)
from facecast.errors import CorpusError

W, H, N = 64, 48, 8

GRID = Path(__file__).resolve().parents[1].parent / "shared/data/grid-s1"


# --------------------------------------------------------------------------- helpers


def write_video(path: Path, frames: int = N, width: int = W, height: int = H,
                codec: str = "ffv1") -> list[np.ndarray]:
    """Write a small lossless video whose frame i is a flat grey of level 20*i mod 256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    images = []
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=25)
        stream.width, stream.height = width, height
        stream.pix_fmt = "bgr0" if codec == "ffv1" else "yuv420p"  # bgr0: lossless RGB
        for i in range(frames):
            img = np.full((height, width, 3), 20 * i % 256, np.uint8)
            images.append(img)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return images


def landmarks(frames: int = N, points: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 1, (frames, points, 2)) * [W, H]
    return xy.astype(np.float32)


def make_clip(root: Path, name: str, video_frames: int = N, lm: np.ndarray | None = None,
              **video_kw) -> np.ndarray:
    write_video(root / "video" / f"{name}.mkv", video_frames, **video_kw)
    lm = landmarks(video_frames) if lm is None else lm
    (root / "landmarks").mkdir(parents=True, exist_ok=True)
    np.save(root / "landmarks" / f"{name}.npy", lm)
    return lm


def write_pts(folder: Path, lm: np.ndarray, pattern: str = "frame_{}.pts") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(lm):
        body = "\n".join(f"{x!r} {y!r}" for x, y in frame.astype(np.float64).tolist())
        (folder / pattern.format(i + 1)).write_text(
            f"version: 1\nn_points: {len(frame)}\n{{\n{body}\n}}\n")


ALIGN = """0 23750 sil
23750 29500 bin
29500 34000 blue
34000 35500 at
35500 41000 f
41000 47250 two
47250 53000 now
53000 74500 sil
"""


def textgrid_long(words: list[tuple[float, float, str]], extra_tier_first: bool = True) -> str:
    def tier(name, items, index):
        lines = [f"    item [{index}]:", '        class = "IntervalTier" ',
                 f'        name = "{name}" ', "        xmin = 0 ",
                 f"        xmax = {items[-1][1]!r} ", f"        intervals: size = {len(items)} "]
        for j, (a, b, t) in enumerate(items, 1):
            lines += [f"        intervals [{j}]:", f"            xmin = {a!r} ",
                      f"            xmax = {b!r} ",
                      '            text = "{}" '.format(t.replace('"', '""'))]
        return lines

    tiers = []
    if extra_tier_first:
        # A phone tier before the words tier: the reader must pick "words" by name.
        tiers.append(("phones", [(0.0, words[-1][1], 'x "quoted"\nsecond line')]))
    tiers.append(("words", words))
    out = ['File type = "ooTextFile"', 'Object class = "TextGrid"', "",
           "xmin = 0 ", f"xmax = {words[-1][1]!r} ", "tiers? <exists> ",
           f"size = {len(tiers)} ", "item []: "]
    for k, (name, items) in enumerate(tiers, 1):
        out += tier(name, items, k)
    return "\n".join(out) + "\n"


def expect_error(match: str, fn, *args, **kw) -> CorpusError:
    with pytest.raises(CorpusError) as info:
        result = fn(*args, **kw)
        if inspect.isgenerator(result):
            list(result)
    assert match in str(info.value), str(info.value)
    return info.value


# --------------------------------------------------------------------------- open_corpus


def test_open_corpus_matches_by_stem(tmp_path):
    for name in ("b", "a", "c"):
        make_clip(tmp_path, name)
    (tmp_path / "align").mkdir()
    (tmp_path / "align" / "a.align").write_text(ALIGN)
    (tmp_path / "align" / "b.TextGrid").write_text(textgrid_long([(0.0, 1.0, "x")]))
    np.save(tmp_path / "landmarks" / "orphan.npy", landmarks())  # no video: ignored

    corpus = open_corpus(tmp_path)
    assert isinstance(corpus, Corpus) and corpus.root == tmp_path
    assert [c.name for c in corpus.clips] == ["a", "b", "c"]
    a, b, c = corpus.clips
    assert a == Clip("a", tmp_path / "video/a.mkv", tmp_path / "landmarks/a.npy",
                     tmp_path / "align/a.align")
    assert b.alignment == tmp_path / "align/b.TextGrid"
    assert c.alignment is None
    assert [c.name for c in open_corpus(str(tmp_path), clips=2).clips] == ["a", "b"]
    assert len(open_corpus(tmp_path, clips=10).clips) == 3


def test_open_corpus_without_align_folder(tmp_path):
    make_clip(tmp_path, "a")
    assert open_corpus(tmp_path).clips[0].alignment is None


def test_missing_corpus_folder(tmp_path):
    expect_error("nowhere", open_corpus, tmp_path / "nowhere")


def test_missing_and_empty_video_folder(tmp_path):
    expect_error("video", open_corpus, tmp_path)
    (tmp_path / "video").mkdir()
    expect_error("video", open_corpus, tmp_path)


def test_video_without_landmarks(tmp_path):
    make_clip(tmp_path, "a")
    write_video(tmp_path / "video" / "lonely.mkv")
    expect_error("lonely", open_corpus, tmp_path)
    # clips=1 keeps only "a", whose landmarks are present.
    assert [c.name for c in open_corpus(tmp_path, clips=1).clips] == ["a"]


@pytest.mark.parametrize("bad", [0, -3, 1.5, "2", True])
def test_bad_clips_argument(tmp_path, bad):
    make_clip(tmp_path, "a")
    expect_error("clips", open_corpus, tmp_path, clips=bad)


# --------------------------------------------------------------------------- landmarks


def test_read_landmarks_npy(tmp_path):
    lm = make_clip(tmp_path, "a")
    got = read_landmarks(open_corpus(tmp_path).clips[0])
    assert got.dtype == np.float32 and got.shape == (N, 5, 2)
    np.testing.assert_array_equal(got, lm)


def test_float64_npy_is_converted(tmp_path):
    make_clip(tmp_path, "a", lm=landmarks().astype(np.float64))
    assert read_landmarks(open_corpus(tmp_path).clips[0]).dtype == np.float32


def test_pts_and_npy_agree(tmp_path):
    lm = landmarks(12, 68)  # 12 frames: frame_10.pts must sort after frame_9.pts
    lm[3] = np.nan
    np.save(tmp_path / "a.npy", lm)
    write_pts(tmp_path / "a", lm)
    from_npy = read_landmarks(tmp_path / "a.npy")
    from_pts = read_landmarks(Clip("a", tmp_path / "a.mkv", tmp_path / "a", None))
    assert from_pts.dtype == np.float32 and from_pts.shape == (12, 68, 2)
    np.testing.assert_array_equal(from_pts, from_npy)


def test_pts_folder_in_corpus(tmp_path):
    write_video(tmp_path / "video" / "a.mkv")
    lm = landmarks()
    write_pts(tmp_path / "landmarks" / "a", lm)
    clip = open_corpus(tmp_path).clips[0]
    assert clip.landmarks == tmp_path / "landmarks" / "a"
    got = [points for _, _, _, points in iter_labelled_frames(open_corpus(tmp_path),
                                                              progress=False)]
    np.testing.assert_allclose(np.array(got), lm, rtol=1e-6)


def test_pts_inconsistent_point_count(tmp_path):
    write_pts(tmp_path / "a", landmarks(3, 5))
    write_pts(tmp_path / "a", landmarks(1, 6), pattern="frame_4.pts")
    expect_error("frame_4.pts", read_landmarks, tmp_path / "a")


def test_pts_malformed(tmp_path):
    folder = tmp_path / "a"
    folder.mkdir()
    (folder / "01.pts").write_text("version: 1\nn_points: 2\n{\n1 2\nthree 4\n}\n")
    err = expect_error("01.pts", read_landmarks, folder)
    assert ":5" in str(err)
    (folder / "01.pts").write_text("version: 1\nn_points: 3\n{\n1 2\n3 4\n}\n")
    expect_error("01.pts", read_landmarks, folder)


@pytest.mark.parametrize("content", [
    b"",
    b"\x93NUMPY garbage",
    b"not numpy at all" * 10,
])
def test_garbage_npy(tmp_path, content):
    (tmp_path / "bad.npy").write_bytes(content)
    expect_error("bad.npy", read_landmarks, tmp_path / "bad.npy")


def test_truncated_npy(tmp_path):
    np.save(tmp_path / "t.npy", landmarks())
    data = (tmp_path / "t.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[: len(data) // 2])
    expect_error("t.npy", read_landmarks, tmp_path / "t.npy")


@pytest.mark.parametrize("array", [
    np.zeros((8, 5), np.float32),
    np.zeros((8, 5, 3), np.float32),
    np.zeros((2, 8, 5, 2), np.float32),
    np.zeros((0, 5, 2), np.float32),
    np.zeros((8, 5, 2), np.int32),
    np.zeros((8, 5, 2), np.complex64),
])
def test_wrong_shape_or_dtype_npy(tmp_path, array):
    np.save(tmp_path / "w.npy", array)
    expect_error("w.npy", read_landmarks, tmp_path / "w.npy")


def test_missing_landmarks_file(tmp_path):
    expect_error("gone.npy", read_landmarks, tmp_path / "gone.npy")


# --------------------------------------------------------------------------- alignment


def test_align_and_textgrid_agree(tmp_path):
    (tmp_path / "a.align").write_text(ALIGN)
    words = read_alignment(tmp_path / "a.align")
    assert words[1] == Word(23750 / 25000, 29500 / 25000, "bin")
    assert [w.word for w in words] == "sil bin blue at f two now sil".split()
    assert words[-1].end == pytest.approx(2.98)
    (tmp_path / "a.TextGrid").write_text(
        textgrid_long([(w.start, w.end, w.word) for w in words]))
    assert read_alignment(tmp_path / "a.TextGrid") == words


def test_textgrid_first_tier_and_empty_intervals(tmp_path):
    text = textgrid_long([(0.0, 0.5, ""), (0.5, 1.0, "hello"), (1.0, 1.5, " ")],
                         extra_tier_first=False).replace('"words"', '"other"')
    (tmp_path / "t.TextGrid").write_text(text)
    assert read_alignment(tmp_path / "t.TextGrid") == [Word(0.5, 1.0, "hello")]


def test_textgrid_short_format_and_utf16(tmp_path):
    short = ('File type = "ooTextFile"\nObject class = "TextGrid"\n\n0\n1.5\n<exists>\n1\n'
             '"IntervalTier"\n"words"\n0\n1.5\n2\n0\n0.5\n"héllo"\n0.5\n1.5\n"x"\n')
    (tmp_path / "s.TextGrid").write_bytes(short.encode("utf-16"))
    assert read_alignment(tmp_path / "s.TextGrid") == [Word(0.0, 0.5, "héllo"),
                                                        Word(0.5, 1.5, "x")]


def test_malformed_textgrid(tmp_path):
    text = textgrid_long([(0.0, 1.0, "a")]).replace("xmax = 1.0 \n        intervals: size = 1",
                                                     "xmax = 1.0 \n        intervals: size = oops")
    (tmp_path / "m.TextGrid").write_text(text)
    expect_error("m.TextGrid", read_alignment, tmp_path / "m.TextGrid")
    (tmp_path / "cut.TextGrid").write_text(textgrid_long([(0.0, 1.0, "a")])[:200])
    expect_error("cut.TextGrid", read_alignment, tmp_path / "cut.TextGrid")


@pytest.mark.parametrize("line", ["10 20", "10 twenty sil", "30 20 sil", "1 2 3 4"])
def test_malformed_align_line(tmp_path, line):
    (tmp_path / "bad.align").write_text(f"0 10 sil\n\n{line}\n40 50 now\n")
    err = expect_error("bad.align", read_alignment, tmp_path / "bad.align")
    assert "bad.align:3" in str(err)


def test_missing_alignment(tmp_path):
    expect_error("none.align", read_alignment, tmp_path / "none.align")


# --------------------------------------------------------------------------- video


def test_iter_video_streams_frames(tmp_path):
    images = write_video(tmp_path / "v.mkv")
    frames = iter_video(tmp_path / "v.mkv")
    assert inspect.isgenerator(frames)
    first = next(frames)
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8
    assert first.shape == (H, W, 3)
    rest = list(frames)
    assert len(rest) == N - 1
    for got, want in zip([first] + rest, images):
        np.testing.assert_array_equal(got, want)


def test_iter_video_yields_frames_before_a_later_decode_error(tmp_path):
    # The second half of the file is noise. A streaming reader hands out the
    # good frames first and only then meets the bad data; a reader that decoded
    # the whole clip up front would fail before yielding anything.
    path = tmp_path / "half.mkv"
    write_video(path, frames=20)
    data = bytearray(path.read_bytes())
    cut = len(data) // 2
    data[cut:] = np.random.default_rng(0).integers(0, 256, len(data) - cut, np.uint8).tobytes()
    path.write_bytes(bytes(data))
    got = []
    with pytest.raises(CorpusError) as info:
        for frame in iter_video(path):
            got.append(frame)
    assert "half.mkv" in str(info.value)
    assert 1 <= len(got) < 20
    assert all(f.dtype == np.uint8 and f.shape == (H, W, 3) for f in got)


def test_iter_video_mpeg4_avi(tmp_path):
    write_video(tmp_path / "v.avi", codec="mpeg4")
    frames = list(iter_video(tmp_path / "v.avi"))
    assert len(frames) == N and frames[0].shape == (H, W, 3)
    assert count_frames(tmp_path / "v.avi") == N


def test_count_frames(tmp_path):
    write_video(tmp_path / "v.mkv", frames=5)  # Matroska records no count: decodes
    assert count_frames(tmp_path / "v.mkv") == 5
    assert count_frames(Clip("v", tmp_path / "v.mkv", tmp_path / "v.npy", None)) == 5


@pytest.mark.parametrize("fn", [iter_video, count_frames])
def test_unreadable_video(tmp_path, fn):
    rng = np.random.default_rng(1)
    (tmp_path / "noise.mpg").write_bytes(rng.integers(0, 256, 4000, np.uint8).tobytes())
    expect_error("noise.mpg", fn, tmp_path / "noise.mpg")
    expect_error("missing.mpg", fn, tmp_path / "missing.mpg")
    (tmp_path / "empty.mkv").write_bytes(b"")
    expect_error("empty.mkv", fn, tmp_path / "empty.mkv")


def test_unreadable_video_in_corpus(tmp_path):
    make_clip(tmp_path, "a")
    (tmp_path / "video" / "a.mkv").write_bytes(b"\x00\x01garbage" * 100)
    expect_error("a.mkv", iter_labelled_frames, open_corpus(tmp_path), progress=False)


# --------------------------------------------------------------------------- labelled frames


def test_labelled_frames_yield_everything(tmp_path):
    lm_a = make_clip(tmp_path, "a")
    lm_b = make_clip(tmp_path, "b", 4, width=32, height=32)  # other sizes are fine
    out = list(iter_labelled_frames(open_corpus(tmp_path), progress=False))
    assert [(c, i) for c, i, _, _ in out] == [("a", i) for i in range(N)] + \
        [("b", i) for i in range(4)]
    name, index, image, points = out[3]
    assert image.dtype == np.uint8 and image.shape == (H, W, 3)
    assert int(image[0, 0, 0]) == 60
    assert points.dtype == np.float64 and points.shape == (5, 2)
    np.testing.assert_array_equal(points, lm_a[3])
    assert out[-1][2].shape == (32, 32, 3)
    np.testing.assert_array_equal(out[-1][3], lm_b[3])


def test_nan_frames_skipped_and_counted(tmp_path):
    lm = landmarks()
    lm[2] = np.nan
    lm[5, 1, 0] = np.nan  # one coordinate is enough to skip the frame
    make_clip(tmp_path, "a", lm=lm)
    make_clip(tmp_path, "b")
    report = FrameReport()
    out = list(iter_labelled_frames(open_corpus(tmp_path), report, progress=False))
    assert [i for c, i, _, _ in out if c == "a"] == [0, 1, 3, 4, 6, 7]
    assert report.frames_used == 2 * N - 2 == len(out)
    assert report.frames_skipped == 2
    assert report.skipped == [("a", 2), ("a", 5)]
    assert report.summary() == "14 frames used, 2 skipped (no landmarks)"
    assert all(np.isfinite(p).all() for _, _, _, p in out)


def test_video_has_more_frames_than_landmarks(tmp_path):
    make_clip(tmp_path, "a", 8, lm=landmarks(6))
    out = []
    with pytest.raises(CorpusError) as info:
        for item in iter_labelled_frames(open_corpus(tmp_path), progress=False):
            out.append(item)
    message = str(info.value)
    assert "a.mkv" in message and "a.npy" in message and "6" in message
    assert len(out) == 6  # raised as soon as the seventh frame was decoded


def test_video_has_fewer_frames_than_landmarks(tmp_path):
    make_clip(tmp_path, "a", 6, lm=landmarks(9))
    err = expect_error("a.mkv", iter_labelled_frames, open_corpus(tmp_path), progress=False)
    assert "a.npy" in str(err) and "6" in str(err) and "9" in str(err)


def test_point_count_differs_between_clips(tmp_path):
    make_clip(tmp_path, "a", lm=landmarks(points=5))
    make_clip(tmp_path, "b", lm=landmarks(points=6))
    expect_error("b.npy", iter_labelled_frames, open_corpus(tmp_path), progress=False)


def test_landmarks_far_outside_image(tmp_path):
    lm = landmarks()
    lm[4, 0] = [10 * W, 10]
    make_clip(tmp_path, "a", lm=lm)
    err = expect_error("a.npy", iter_labelled_frames, open_corpus(tmp_path), progress=False)
    assert "frame 4" in str(err)
    lm[4, 0] = [-0.5 * W, 1.5 * H]  # outside, but within one image size: allowed
    np.save(tmp_path / "landmarks" / "a.npy", lm)
    assert len(list(iter_labelled_frames(open_corpus(tmp_path), progress=False))) == N


def test_frames_selection(tmp_path):
    lm = landmarks()
    lm[1] = np.nan
    make_clip(tmp_path, "a", lm=lm)
    make_clip(tmp_path, "b")
    make_clip(tmp_path, "c")
    # c is never named, so its broken video is never opened.
    (tmp_path / "video" / "c.mkv").write_bytes(b"garbage")
    want = [("b", 5), ("a", 3), ("a", 0), ("b", 5), ("a", 1)]
    report = FrameReport()
    out = list(iter_labelled_frames(open_corpus(tmp_path), report, progress=False,
                                    frames=want))
    assert [(c, i) for c, i, _, _ in out] == [("a", 0), ("a", 3), ("b", 5)]
    assert [int(img[0, 0, 0]) for _, _, img, _ in out] == [0, 60, 100]
    np.testing.assert_array_equal(out[1][3], lm[3])
    assert report.skipped == [("a", 1)] and report.frames_used == 3


def test_frames_selection_stops_decoding_early(tmp_path):
    # The video has more frames than landmarks, but only frame 2 is wanted, so
    # decoding stops there and never meets the surplus.
    make_clip(tmp_path, "a", 8, lm=landmarks(4))
    out = list(iter_labelled_frames(open_corpus(tmp_path), progress=False,
                                    frames=[("a", 2)]))
    assert [(c, i) for c, i, _, _ in out] == [("a", 2)]


def test_frames_selection_errors(tmp_path):
    make_clip(tmp_path, "a", 6)
    corpus = open_corpus(tmp_path)
    expect_error("zzz", iter_labelled_frames, corpus, progress=False, frames=[("zzz", 0)])
    expect_error("a.npy", iter_labelled_frames, corpus, progress=False, frames=[("a", 6)])
    expect_error("frame", iter_labelled_frames, corpus, progress=False, frames=[("a", -1)])


def test_progress_bar_runs(tmp_path, capsys):
    make_clip(tmp_path, "a", 2)
    assert len(list(iter_labelled_frames(open_corpus(tmp_path)))) == 2


# --------------------------------------------------------------------------- labelled list


def test_read_labelled_list(tmp_path):
    path = tmp_path / "list.txt"
    path.write_text("# clip frame\nbbaf3s 15\n\nbgwb6p 52  # trailing comment\n")
    assert read_labelled_list(path) == [("bbaf3s", 15), ("bgwb6p", 52)]


@pytest.mark.parametrize("line", ["bbaf3s", "bbaf3s x", "bbaf3s -1", "a 1 2"])
def test_read_labelled_list_bad_line(tmp_path, line):
    path = tmp_path / "list.txt"
    path.write_text(f"# header\n{line}\n")
    err = expect_error("list.txt", read_labelled_list, path)
    assert "list.txt:2" in str(err)


def test_read_labelled_list_missing(tmp_path):
    expect_error("nope.txt", read_labelled_list, tmp_path / "nope.txt")


# --------------------------------------------------------------------------- GRID s1


@pytest.mark.corpus
@pytest.mark.skipif(not GRID.is_dir(), reason=f"{GRID} not present")
def test_grid_corpus():
    corpus = open_corpus(GRID)
    assert len(corpus.clips) == 200
    assert all(c.video.suffix == ".mpg" and c.alignment is not None for c in corpus.clips)
    # A clip with a missed face shows the skipping; fall back to the first clip.
    clip = corpus.clips[0]
    for c in corpus.clips:
        if np.isnan(read_landmarks(c)).any():
            clip = c
            break
    lm = read_landmarks(clip)
    assert lm.shape == (75, 68, 2) and lm.dtype == np.float32
    missing = int((~np.isfinite(lm).all(axis=(1, 2))).sum())
    report = FrameReport()
    one = Corpus(corpus.root, (clip,))
    out = list(iter_labelled_frames(one, report, progress=False))
    assert len(out) == 75 - missing == report.frames_used
    assert report.frames_skipped == missing
    assert out[0][2].shape == (288, 360, 3)
    words = read_alignment(clip.alignment)
    assert len([w for w in words if w.word not in ("sil", "sp")]) == 6
    pairs = read_labelled_list(GRID / "labelled-50.txt")
    assert len(pairs) == 50
    assert {c for c, _ in pairs} <= {c.name for c in corpus.clips}
