"""Region models (facecast build --points) and per-recording centring (--centre-clips)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from facecast.cli.main import main
from facecast.model.build import build_model, centre_clips
from facecast.model.combined import project
from facecast.model.modelio import load_model, model_info, save_model
from facecast.model.pointsets import full_scheme, model_landmarks, point_set, take_points
from facecast.model.warp import sample_frame
from facecast.corpus.reader import iter_labelled_frames
from facecast.errors import FacecastError, ModelError

MOUTH = point_set("mouth")


@pytest.fixture(scope="module")
def mouth_model(train_corpus):
    return build_model(train_corpus, points=MOUTH, progress=False)[0]


def test_point_sets_and_their_errors():
    assert point_set("all") is None
    assert len(MOUTH) == 25 and {48, 54, 62, 66} <= set(MOUTH) and 36 not in MOUTH
    with pytest.raises(ModelError, match="--points: unknown point set 'nose'"):
        point_set("nose")
    with pytest.raises(ModelError, match="clip7.npy: 40 landmarks per frame.*index 67"):
        take_points(MOUTH, np.zeros((3, 40, 2)), "clip7.npy")


def test_a_mouth_model_takes_its_points_out_of_full_landmarks(mouth_model, train_corpus):
    assert mouth_model.n_landmarks == len(MOUTH) and mouth_model.meta["points"] == list(MOUTH)
    clip, index, image, lm = next(iter_labelled_frames(train_corpus, progress=False))
    pose_full, c_full = project(mouth_model, image, lm)
    pose_own, c_own = project(mouth_model, image, lm[list(MOUTH)])
    assert np.allclose(pose_full, pose_own) and np.allclose(c_full, c_own)
    # Its rebuilt landmarks sit at their corpus indices in the full scheme.
    rebuilt = mouth_model.renderer.landmarks(pose_full, c_full)
    full = full_scheme(mouth_model, rebuilt)
    assert full.shape == (68, 2) and np.isnan(full[36]).all()
    assert np.allclose(full[list(MOUTH)], rebuilt)
    assert np.abs(full[62] - lm[62]).max() < 2.0          # the projection fits its own frame
    assert np.array_equal(model_landmarks(mouth_model, rebuilt), rebuilt)  # already the model's points


def test_points_survive_the_model_file_and_a_bad_list_is_refused(mouth_model, tmp_path):
    path = tmp_path / "mouth.fcm"
    save_model(mouth_model, path)
    loaded = load_model(path)
    assert loaded.meta["points"] == list(MOUTH)
    assert model_info(loaded)["points"] == "25 of the corpus's"
    for bad in ([1, 2, 3], list(MOUTH[:-1]) + [MOUTH[0]], list(MOUTH[:-1]) + [-4],
                list(MOUTH[:-1]) + ["x"]):
        broken = dataclasses.replace(mouth_model, meta={**mouth_model.meta, "points": bad})
        save_model(broken, tmp_path / "bad.fcm")
        with pytest.raises(FacecastError, match=r"bad\.fcm.*meta 'points'"):
            load_model(tmp_path / "bad.fcm")


def test_centre_clips_moves_each_clip_to_the_overall_mean_and_keeps_its_spread():
    rng = np.random.default_rng(3)
    frames = [("a", k) for k in range(5)] + [("b", k) for k in range(7)]
    x = rng.standard_normal((12, 4)) + np.repeat([[10.0, 0, 0, 0], [-20.0, 5, 0, 0]], [5, 7], axis=0)
    before = x.copy()
    centre_clips(x, frames)
    assert np.allclose(x[:5].mean(axis=0), before.mean(axis=0))
    assert np.allclose(x[5:].mean(axis=0), before.mean(axis=0))
    assert np.allclose(x[:5] - x[:5].mean(axis=0), before[:5] - before[:5].mean(axis=0))
    assert np.allclose(x[5:] - x[5:].mean(axis=0), before[5:] - before[5:].mean(axis=0))


def test_a_centred_build_models_only_the_variation_inside_clips(train_corpus, mouth_model):
    centred = build_model(train_corpus, points=MOUTH, centre=True, progress=False)[0]
    assert centred.meta["centred_clips"] is True and "centred_clips" not in mouth_model.meta
    # The appearance total, worked out independently: textures sampled as the build
    # samples them, each clip's mean removed.
    rows, names = [], []
    for clip, _index, image, lm in iter_labelled_frames(train_corpus, progress=False):
        rows.append(sample_frame(centred.reference, image, lm[list(MOUTH)]).ravel().astype(np.float64))
        names.append(clip)
    g = np.array(rows)
    overall = float(g.var(axis=0, ddof=1).sum())
    for name in set(names):
        mine = np.array(names) == name
        g[mine] -= g[mine].mean(axis=0)
    within = float(g.var(axis=0, ddof=1).sum())
    assert centred.meta["appearance_variance_total"] == pytest.approx(within, rel=1e-3)
    assert mouth_model.meta["appearance_variance_total"] == pytest.approx(overall, rel=1e-3)
    assert overall > within
    with pytest.raises(ModelError, match="centre.*labelled frames"):
        build_model(train_corpus, centre=True, frames=[(train_corpus.clips[0].name, 0)] * 3,
                    progress=False)


def test_region_models_are_refused_where_a_whole_face_is_needed(train_corpus, mouth_model):
    from facecast.track.aam import FittingModel

    with pytest.raises(FacecastError, match="needs the 68 iBUG landmarks, the model has 25"):
        build_model(train_corpus, points=MOUTH, segments="mam", progress=False)
    with pytest.raises(ModelError, match="tracking: the model covers only some landmarks"):
        FittingModel(mouth_model)


def test_build_cli_writes_a_centred_mouth_model(tmp_path, synthetic_root, capsys):
    out = tmp_path / "m.fcm"
    assert main(["build", str(synthetic_root), "-o", str(out), "--clips", "2", "--points", "mouth",
                 "--centre-clips", "-q"]) == 0
    info = model_info(load_model(out))
    assert info["n_landmarks"] == 25 and info["centred_clips"] is True
    assert main(["build", str(synthetic_root), "-o", str(tmp_path / "x.fcm"), "--points", "lips"]) == 2
    assert "--points: unknown point set 'lips'" in capsys.readouterr().err
    assert not (tmp_path / "x.fcm").exists()


def test_eval_codec_of_a_mouth_model_is_valid_json(tmp_path, mouth_model, synthetic_root, capsys):
    """The eyes are outside a mouth model: no error there, so no PSNR (null, not Infinity)."""
    import json

    path = tmp_path / "mouth.fcm"
    save_model(mouth_model, path)
    assert main(["eval", "codec", str(path), str(synthetic_root), "--kbps", "2", "--clips", "1",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
    assert result["eyes_psnr_db"] is None and result["mouth_psnr_db"] > 20
