"""The background plate (model/plate.py, spec/model.md "Background plate"): a codec model
carries a still of the talker, and receivers draw the face into it, blended by alpha."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from facecast.corpus.reader import iter_labelled_frames, open_corpus
from facecast.errors import CorpusError, ModelError, ModelFileError
from facecast.model.combined import texture_fill
from facecast.model.compact import compact_arrays, save_compact, served_plate_corpus
from facecast.model.modelfile import read_model_file, write_model_file
from facecast.model.modelio import load_model
from facecast.model.plate import (MAX_PLATE_PNG_BYTES, MAX_PLATE_SIDE, PlateFileError, blend,
                                  choose_frame, composite, face_alpha, feather_alpha, make_plate,
                                  plate_of)
from facecast.model.procrustes import align_similarity, apply_pose
from facecast.params import FrameParams
from facecast.player.renderers import ModelRenderer


@pytest.fixture(scope="module")
def plated(model, synthetic_corpus, tmp_path_factory):
    """(path, loaded codec model with a plate, the plate made directly)."""
    path = tmp_path_factory.mktemp("plate") / "talker.codec.fcm"
    save_compact(model, path, plate_corpus=synthetic_corpus)
    return path, load_model(path), make_plate(model, synthetic_corpus)


@pytest.fixture(scope="module")
def bare(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("bare") / "talker.codec.fcm"
    save_compact(model, path)
    return load_model(path)


def frames_of(model, n=6, seed=3):
    """(pose, c) of ``n`` training frames, c jittered: faces the plate's frame is not."""
    rng = np.random.default_rng(seed)
    out = []
    for k in rng.choice(len(model.training_poses), n, replace=False):
        c = rng.normal(0, 1, model.t_combined) * np.sqrt(model.combined_variances)
        out.append((model.training_poses[k].astype(np.float64), c))
    return out


# ---------------------------------------------------------------- the file


def test_a_codec_model_round_trips_its_plate(plated, model, synthetic_corpus):
    path, loaded, made = plated
    plate = plate_of(loaded)
    assert plate is not None
    meta, arrays, _ = read_model_file(path)
    assert meta["plate"] == {"width": 160, "height": 128, "clip": made.clip, "frame": made.frame}
    assert arrays["plate_png"].dtype == np.uint8 and arrays["plate_alpha"].dtype == np.uint8
    np.testing.assert_array_equal(arrays["plate_alpha"], made.alpha)
    np.testing.assert_array_equal(plate.alpha, made.alpha)
    np.testing.assert_array_equal(plate.image, made.image)        # PNG is lossless
    assert (plate.clip, plate.frame) == (made.clip, made.frame)
    # The image is the corpus's video frame, in the stream's image coordinates.
    frame = next(im for name, i, im, _ in iter_labelled_frames(synthetic_corpus, progress=False,
                                                               frames=[(made.clip, made.frame)]))
    np.testing.assert_array_equal(plate.image, frame)
    # Written again with the plate read back: the same file (a deterministic writer).
    again = path.with_name("again.fcm")
    m2, a2 = compact_arrays(model, plate=plate)
    write_model_file(again, m2, a2)
    assert again.read_bytes() == path.read_bytes()


def test_a_plate_is_never_inherited(plated, tmp_path):
    _, loaded, _ = plated
    meta, arrays = compact_arrays(loaded)
    assert "plate" not in meta and "plate_png" not in arrays and "plate_alpha" not in arrays
    path = tmp_path / "again.fcm"
    write_model_file(path, meta, arrays)
    assert plate_of(load_model(path)) is None


def test_the_plate_model_stays_small(plated, bare):
    path, loaded, _ = plated
    assert path.stat().st_size < 4 * 2**20
    assert loaded.model_id != bare.model_id


def test_alpha_is_opaque_inside_and_zero_at_the_edge(model):
    ref = model.reference
    alpha = feather_alpha(ref, 4.0)
    assert alpha.shape == (ref.n_pixels,) and alpha.dtype == np.uint8
    mask = np.zeros(ref.size, np.uint8)
    mask[ref.pixels[:, 1], ref.pixels[:, 0]] = 1
    # The edge: model pixels beside (4-connected) a pixel outside the set.
    inner = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderValue=0)
    edge = inner[ref.pixels[:, 1], ref.pixels[:, 0]] == 0
    assert edge.sum() > 50 and np.all(alpha[edge] == 0)      # 0 on the edge of the pixel set
    deep = cv2.erode(mask, np.ones((13, 13), np.uint8), borderValue=0)[ref.pixels[:, 1], ref.pixels[:, 0]] > 0
    assert deep.any() and np.all(alpha[deep] == 255)          # opaque 6 px in
    assert np.all(feather_alpha(ref, 0) == 255)
    with pytest.raises(ModelError, match="feather"):
        feather_alpha(ref, -1)


# ---------------------------------------------------------------- the frame chosen


def test_the_plate_is_the_training_frame_nearest_the_mean_shape(model, train_corpus, synthetic_corpus):
    # Known answers, by another road: every training frame's pose found afresh (aligning its
    # landmarks to the model's Procrustes mean, not through the stored training poses).
    names, shapes, poses = [], [], []
    for name, index, _, lm in iter_labelled_frames(train_corpus, progress=False):
        names.append((name, index))
        shapes.append(lm)
        poses.append(align_similarity(model.alignment_target, lm))     # model frame -> image
    shapes, poses = np.array(shapes), np.array(poses)
    # "image": the mean shape at the mean pose, in the image.
    target = apply_pose(poses.mean(axis=0), model.mean_shape)
    in_image = ((shapes - target) ** 2).sum(axis=(1, 2))
    # "model": each frame taken into the model frame, against the mean shape.
    in_model = np.array([((apply_pose(align_similarity(lm, model.alignment_target), lm)
                           - model.mean_shape) ** 2).sum() for lm in shapes])
    for where, d in (("image", in_image), ("model", in_model)):
        best = names[int(np.argmin(d))]
        assert choose_frame(model, synthetic_corpus, where) == best, where
        assert best != names[0]                             # the answer is not the first frame
        assert np.sort(d)[1] > d.min() * 1.01               # and it is a clear winner
    assert choose_frame(model, synthetic_corpus) == names[int(np.argmin(in_image))]
    with pytest.raises(ValueError, match="where"):
        choose_frame(model, synthetic_corpus, "middle")


def test_a_corpus_other_than_the_models_is_refused(model, synthetic_corpus, tmp_path):
    import shutil
    root = tmp_path / "other"
    shutil.copytree(synthetic_corpus.root, root)
    lm = root / "landmarks" / "syn000.npy"
    marks = np.load(lm)
    np.save(lm, marks + 1.0)
    other = open_corpus(root)
    with pytest.raises(CorpusError, match="syn000"):
        choose_frame(model, other)
    assert served_plate_corpus(model, root) is None
    assert served_plate_corpus(model, synthetic_corpus.root) is not None
    assert served_plate_corpus(model, lm) is None                # not a corpus folder


# ---------------------------------------------------------------- compositing


def _cubic_weights(f: np.ndarray) -> np.ndarray:
    """Keys' cubic (a = -0.75, OpenCV's INTER_CUBIC) at offsets -1, 0, 1, 2 from floor."""
    a = -0.75
    w0 = ((a * (f + 1) - 5 * a) * (f + 1) + 8 * a) * (f + 1) - 4 * a
    w1 = ((a + 2) * f - (a + 3)) * f * f + 1
    w2 = ((a + 2) * (1 - f) - (a + 3)) * (1 - f) * (1 - f) + 1
    return np.stack([w0, w1, w2, 1 - w0 - w1 - w2], axis=-1)


def reference_alpha(model, alpha: np.ndarray, pose, c, size) -> np.ndarray:
    """Alpha (h, w) float in [0, 255] by a plain numpy warp: each image pixel inside a posed
    triangle goes to the reference by its barycentric coordinates, is held to its reference
    triangle's box, and reads the alpha texture (model pixels, their ring from the nearest)
    by bicubic interpolation, 0 beyond the texture."""
    from facecast.model.warp import rasterise
    ref = model.reference
    h, w = ref.size
    tex = np.zeros(h * w)
    mask_dst, ring_dst, ring_src = texture_fill(ref)
    tex[mask_dst] = alpha
    tex[ring_dst] = alpha[ring_src]
    tex = tex.reshape(h, w)
    lm = model.renderer.landmarks(pose, c)
    H, W = size
    index = rasterise(lm, ref.triangles, (H, W))
    ys, xs = np.nonzero(index >= 0)
    tri = ref.triangles[index[ys, xs]]
    p = np.stack([xs, ys], axis=1).astype(np.float64)
    A, B, C = (lm[tri[:, k]] for k in range(3))
    den = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])
    l1 = ((p[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (p[:, 1] - A[:, 1])) / den
    l2 = ((B[:, 0] - A[:, 0]) * (p[:, 1] - A[:, 1]) - (p[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])) / den
    corners = ref.points[tri]                                         # (n, 3, 2)
    q = (1 - l1 - l2)[:, None] * corners[:, 0] + l1[:, None] * corners[:, 1] + l2[:, None] * corners[:, 2]
    q = np.clip(q, corners.min(axis=1) - 1, corners.max(axis=1) + 1)
    x0, y0 = np.floor(q[:, 0]).astype(int), np.floor(q[:, 1]).astype(int)
    wx, wy = _cubic_weights(q[:, 0] - x0), _cubic_weights(q[:, 1] - y0)
    padded = np.pad(tex, 4)
    val = np.zeros(len(q))
    for j in range(4):
        for i in range(4):
            yy, xx = np.clip(y0 + j - 1 + 4, 0, h + 7), np.clip(x0 + i - 1 + 4, 0, w + 7)
            val += wy[:, j] * wx[:, i] * padded[yy, xx]
    out = np.zeros((H, W))
    out[ys, xs] = np.clip(val, 0, 255)
    return out


def test_compositing_equals_a_numpy_reference(plated):
    _, loaded, _ = plated
    plate = plate_of(loaded)
    checked = 0
    for pose, c in frames_of(loaded):
        out = composite(loaded, plate, pose, c, plate.image)
        face = loaded.renderer.render(pose, c, plate.image)           # the colour warp itself
        a = reference_alpha(loaded, plate.alpha.astype(np.float64), pose, c, plate.image.shape[:2]) / 255
        want = plate.image * (1 - a[..., None]) + face * a[..., None]
        diff = np.abs(out.astype(np.float64) - want)
        # cv2's remap interpolates uint8 at 1/32 pixel in fixed point; the reference is exact.
        assert diff.max() <= 3, diff.max()
        assert diff.mean() < 0.05
        partial = (a > 0.02) & (a < 0.98)
        assert partial.sum() > 100                     # the feather is there, in the frame
        checked += int(partial.sum())
        # Outside the face the output is the plate, byte for byte.
        np.testing.assert_array_equal(out[a == 0], plate.image[a == 0])
    assert checked > 0


def test_blend_is_exact_at_the_ends():
    rng = np.random.default_rng(0)
    bg, face = (rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for _ in range(2))
    a = np.zeros((8, 8), np.uint8)
    np.testing.assert_array_equal(blend(bg, face, a), bg)
    np.testing.assert_array_equal(blend(bg, face, a + 255), face)
    half = blend(bg, face, a + 128).astype(int)
    np.testing.assert_allclose(half, np.round((bg * 127.0 + face * 128.0) / 255), atol=0.51)


def test_without_a_plate_frames_are_byte_identical_to_before(bare, plated):
    # Before the plate, the model renderer was exactly model.renderer.render.
    assert plate_of(bare) is None
    renderer = ModelRenderer()
    bg = np.full((128, 160, 3), 128, np.uint8)
    for pose, c in frames_of(bare):
        got = renderer.render(bare, FrameParams(0, pose, c, ()), bg)
        np.testing.assert_array_equal(got, bare.renderer.render(pose, c, bg))
    # The plate model's frames do differ: its edge is blended.
    _, loaded, _ = plated
    plate = plate_of(loaded)
    pose, c = frames_of(loaded, 1)[0]
    got = renderer.render(loaded, FrameParams(0, pose, c, ()), plate.image)
    assert (got != loaded.renderer.render(pose, c, plate.image)).any()
    np.testing.assert_array_equal(got, composite(loaded, plate, pose, c, plate.image))


def test_alpha_goes_through_the_warp(plated):
    # An alpha of 255 everywhere gives exactly today's hard-edged face; so the alpha image
    # is the same mask and map as the colour's.
    _, loaded, _ = plated
    plate = plate_of(loaded)
    from facecast.model.plate import Plate
    opaque = Plate(plate.image, np.full_like(plate.alpha, 255), plate.clip, plate.frame)
    for pose, c in frames_of(loaded, 3):
        np.testing.assert_array_equal(composite(loaded, opaque, pose, c, plate.image),
                                      loaded.renderer.render(pose, c, plate.image))
        a = face_alpha(loaded, plate, pose, c, plate.image.shape[:2])
        assert a.max() == 255 and (a == 0).mean() > 0.5


# ---------------------------------------------------------------- hostile plates


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _tiny_png(w: int, h: int, depth=8, colour=2, interlace=0) -> bytes:
    """A PNG header claiming (w, h): only its IHDR is sound (a reader must stop there)."""
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, interlace)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(b"\0" * 16)) \
        + _png_chunk(b"IEND", b"")


def _u1(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.uint8).copy()


@pytest.mark.parametrize("case, match", [
    ("not a png", "'plate_png' is not a PNG"),
    ("truncated png", "'plate_png' does not decode"),
    ("grey png", "8-bit RGB"),
    ("16-bit png", "8-bit RGB"),
    ("interlaced", "interlace 1"),
    ("too wide", "'plate_png' is 4096 x 16 pixels, which exceeds this reader's limit"),
    ("too many bytes", "'plate_png' is 2,097,153 bytes, which exceeds this reader's limit"),
    ("no pixels", "'plate_png' is 0 x 128 pixels: it has none"),
    ("png of another size", "meta 'plate' says"),
    ("alpha too short", "'plate_alpha' must be <u1 of shape"),
    ("alpha float", "'plate_alpha' must be <u1"),
    ("png 2-d", "'plate_png' must be <u1 with 1 dimension"),
    ("no alpha", "missing plate_alpha"),
    ("no meta", "missing meta 'plate'"),
    ("meta frame negative", "meta 'plate' must be"),
    ("meta width a string", "meta 'plate' must be"),
])
def test_hostile_plate_arrays_are_refused_naming_them(plated, tmp_path, case, match):
    path, loaded, _ = plated
    meta, arrays, _ = read_model_file(path)
    meta, arrays = dict(meta), dict(arrays)
    meta["plate"] = dict(meta["plate"])
    png = arrays["plate_png"].tobytes()
    n = loaded.reference.n_pixels
    image = np.zeros((128, 160), np.uint8)
    change = {
        "not a png": lambda: arrays.update(plate_png=_u1(b"GIF89a" + bytes(100))),
        "truncated png": lambda: arrays.update(plate_png=_u1(png[:len(png) // 2])),
        "grey png": lambda: arrays.update(plate_png=_u1(cv2.imencode(".png", image)[1].tobytes())),
        "16-bit png": lambda: arrays.update(plate_png=_u1(cv2.imencode(
            ".png", np.zeros((128, 160, 3), np.uint16))[1].tobytes())),
        "interlaced": lambda: arrays.update(plate_png=_u1(_tiny_png(160, 128, interlace=1))),
        "too wide": lambda: arrays.update(plate_png=_u1(_tiny_png(4096, 16))),
        "no pixels": lambda: arrays.update(plate_png=_u1(_tiny_png(0, 128))),
        "too many bytes": lambda: arrays.update(plate_png=_u1(png + bytes(MAX_PLATE_PNG_BYTES + 1 - len(png)))),
        "png of another size": lambda: meta["plate"].update(width=161),
        "alpha too short": lambda: arrays.update(plate_alpha=arrays["plate_alpha"][:n - 1].copy()),
        "alpha float": lambda: arrays.update(plate_alpha=np.zeros(n, "<f4")),
        "png 2-d": lambda: arrays.update(plate_png=arrays["plate_png"].reshape(1, -1).copy()),
        "no alpha": lambda: arrays.pop("plate_alpha"),
        "no meta": lambda: meta.pop("plate"),
        "meta frame negative": lambda: meta["plate"].update(frame=-1),
        "meta width a string": lambda: meta["plate"].update(width="160"),
    }
    change[case]()
    bad = tmp_path / "bad.fcm"
    write_model_file(bad, meta, arrays)
    with pytest.raises(PlateFileError, match=match) as info:
        load_model(bad)
    assert str(bad) in str(info.value)
    assert isinstance(info.value, ModelFileError) and isinstance(info.value, ModelError)
    assert MAX_PLATE_SIDE == 2048


# ---------------------------------------------------------------- the player


def test_the_player_draws_into_the_plate(plated, tmp_path):
    from facecast.net.loopback import encode, moving_params, running, source_of
    from facecast.net.publisher import Publisher
    from facecast.player.playback import Player

    path, loaded, _ = plated
    plate = plate_of(loaded)
    header, packets = encode(loaded, *moving_params(loaded, 40, seed=5), kbps=4.0, intra_seconds=0.2)
    pub = Publisher(path, "tcp://127.0.0.1:*")
    from test_outputs import Recorder         # an output that keeps every frame handed to it

    recorder = Recorder()
    # No --model: the player fetches the plate model from the model service and loads it.
    player = Player(pub.endpoint, cache_dir=tmp_path / "cache", speed=4.0, jitter_frames=12,
                    skip_late=None, sinks=[recorder], size=(96, 80), log=lambda text: None)
    player.keep_frames = True
    with running(pub, source_of(header, packets), loop=True, speed=4.0):
        result = player.run(frames=8, timeout_s=30)
    assert result["frames"] == 8 and len(recorder.frames) == 8
    model = player.receiver.model
    assert plate_of(model) is not None
    for out, shown in zip(recorder.frames, player.shown):
        image = out.image
        assert image.shape == plate.image.shape                   # the plate's size, not --size
        c = np.concatenate([shown.c, np.zeros(model.t_combined - len(shown.c))])
        a = face_alpha(model, plate_of(model), shown.pose, c, image.shape[:2])
        off = a == 0
        np.testing.assert_array_equal(image[off], plate.image[off])
        assert (image[~off] != plate.image[~off]).any()           # and the face is drawn


# ---------------------------------------------------------------- the command


def test_compact_plate_command(model_file, loaded, synthetic_root, tmp_path, capsys):
    from cli_helpers import run_cli

    out = tmp_path / "codec.fcm"
    code, _, err = run_cli(["compact", model_file, "-o", out, "--plate", synthetic_root], capsys)
    assert code == 0, err
    assert "with a background plate" in err
    plate = plate_of(load_model(out))
    assert plate is not None
    assert (plate.clip, plate.frame) == choose_frame(loaded, open_corpus(synthetic_root))
    # A corpus that is not the model's: one line naming the clip, no traceback, no file.
    empty = tmp_path / "empty"
    (empty / "video").mkdir(parents=True)
    (empty / "landmarks").mkdir()
    code, _, err = run_cli(["compact", model_file, "-o", tmp_path / "no.fcm", "--plate", empty], capsys)
    assert code != 0 and "Traceback" not in err and not (tmp_path / "no.fcm").exists()
    assert str(empty) in err and len(err.strip().splitlines()) == 1


def test_serve_sends_the_plate_kept_beside_the_model(loaded, model_file, synthetic_corpus, tmp_path):
    # compact.py's rule for serve: a codec model kept beside the model, made from it, is served
    # as it is, so `facecast compact MODEL -o MODEL.codec.fcm --plate CORPUS` makes serve send
    # the plate; with none kept, serve makes one without a plate.
    import shutil

    from facecast.net.models import codec_model_path, served_model

    path = tmp_path / "talker.fcm"
    shutil.copy(model_file, path)
    assert plate_of(served_model(loaded, path).load()) is None          # made by serve: no plate
    save_compact(loaded, codec_model_path(path), plate_corpus=synthetic_corpus)
    served = served_model(loaded, path)
    assert "read from" in served.how and plate_of(served.load()) is not None


def test_serve_of_the_models_own_corpus_makes_the_plate(loaded, model_file, synthetic_corpus, tmp_path):
    """`facecast serve MODEL CORPUS` where CORPUS is the one MODEL was built from: the codec
    model it serves carries the plate, and one kept without a plate is made again with one;
    serving anything else keeps the codec model as it is."""
    import shutil

    from facecast.net.models import served_model

    path = tmp_path / "talker.fcm"
    shutil.copy(model_file, path)
    bare = served_model(loaded, path, plate_source=tmp_path)            # not the model's corpus
    assert not bare.has_plate and plate_of(bare.load()) is None
    served = served_model(loaded, path, plate_source=synthetic_corpus.root)
    assert served.has_plate and plate_of(served.load()) is not None
    assert served.model_id != bare.model_id
    again = served_model(loaded, path, plate_source=None)              # kept beside it now
    assert again.model_id == served.model_id and "read from" in again.how


def test_decode_draws_into_the_plate(plated, tmp_path, capsys):
    """`facecast decode PLATE_MODEL s.fcs`: frames of the plate's size, the plate where no
    face is drawn (as the player); --background grey --size WxH still gives grey."""
    import av
    import numpy as np

    from cli_helpers import run_cli
    from facecast.codec.bitstream import write_stream
    from facecast.codec.encoder import encode_all, frames_of
    from facecast.codec.ratecontrol import plan_stream

    path, codec, plate = plated
    t = codec.t_combined
    pose = np.tile([plate.image.shape[1] * 0.004, 0.0, plate.image.shape[1] / 2,
                    plate.image.shape[0] / 2], (10, 1))
    settings = plan_stream(codec, 4.0, 25)
    encoder, packets = encode_all(settings, frames_of(pose, np.zeros((10, t))))
    fcs = tmp_path / "s.fcs"
    write_stream(fcs, settings.header, packets)
    out = tmp_path / "s.mp4"
    code, _, err = run_cli(["decode", path, fcs, "-o", out], capsys)
    assert code == 0, err
    with av.open(str(out)) as c:
        first = next(c.decode(video=0)).to_ndarray(format="rgb24")
    h, w = plate.image.shape[:2]
    assert first.shape == (h, w, 3)
    corner = np.abs(first[:8, :8].astype(int) - plate.image[:8, :8].astype(int))
    assert corner.mean() < 6            # the plate (through the mp4's lossy coding)
    code, _, err = run_cli(["decode", path, fcs, "-o", out, "--size", "64x48"], capsys)
    assert code == 0, err
    with av.open(str(out)) as c:
        assert next(c.decode(video=0)).to_ndarray(format="rgb24").shape == (48, 64, 3)
