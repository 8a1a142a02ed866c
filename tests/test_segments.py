"""Segment models (the MAM): the plugin contract, building, the model file, projection, rendering."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from facecast.model.build import build_model
from facecast.model.combined import project, render
from facecast.model.modelfile import read_model_file, write_model_file
from facecast.model.modelio import load_model, save_model
from facecast.model.procrustes import apply_pose
from facecast.model.segments import (in_use, is_open, openness, relative_sensitivities, render_with_segments,
                                     resolve_specs, segment_variances, segment_weights)
from facecast.corpus.reader import iter_labelled_frames
from facecast.errors import ModelError, ModelFileError, PluginError
from facecast.model.regions import hull_mask
from facecast.plugins.registry import Registry
from facecast.plugins.segments import (SegmentModel, SegmentSpec, landmark_rows, scaled_ring,
                                       segment_models)
from facecast.evaluation.segments import standin_plan, standin_quantise
from facecast.evaluation.sharpness import Sharpness, gradient_magnitude
from facecast.corpus.synthetic import talker_shape
from cli_helpers import run_cli

# The synthetic talker opens its mouth less often than GRID's: a threshold it crosses.
SYN_PARAMS = {"mouth_open": 0.05}


@pytest.fixture(scope="module")
def mam(train_corpus):
    return build_model(train_corpus, variance=0.95, segments="mam", segment_params=SYN_PARAMS,
                       progress=False)[0]


@pytest.fixture(scope="module")
def mam_file(mam, tmp_path_factory):
    path = tmp_path_factory.mktemp("mam") / "mam.fcm"
    save_model(mam, path)
    return path


@pytest.fixture(scope="module")
def held_frames(held_out_corpus):
    return list(iter_labelled_frames(held_out_corpus, progress=False))


# --- the contract every registered segment plugin must pass ------------------------------

@pytest.mark.parametrize("name", segment_models.names())
def test_every_segment_plugin_keeps_the_contract(name, train_corpus, synthetic_corpus):
    plugin = segment_models.get(name)
    assert isinstance(plugin.name, str) and plugin.name == name
    assert all(isinstance(v, float) for v in plugin.defaults.values())
    specs, params = resolve_specs(name, None, 68)
    assert params == dict(plugin.defaults)
    assert len({s.name for s in specs}) == len(specs)
    base = talker_shape(0.8, 1.0)
    pose = np.array([1.3, 0.4, 20.0, -7.0])
    for s in specs:
        assert isinstance(s, SegmentSpec)
        assert np.allclose(np.asarray(s.mesh).sum(axis=1), 1.0)
        # the openness rule is similarity-invariant
        assert openness(s, base) == pytest.approx(openness(s, apply_pose(pose, base)), rel=1e-9)
    with pytest.raises(PluginError, match=f"segment model {name!r}: unknown parameter 'nope'"):
        resolve_specs(name, {"nope": 1.0}, 68)
    if not specs:
        return
    # it builds (thresholds lowered so the synthetic talker opens every segment),
    # survives the model file, and its segments render over the whole face
    params = {k: (-1.0 if "open" in k else v) for k, v in plugin.defaults.items()}
    model = build_model(train_corpus, variance=0.9, segments=name, segment_params=params,
                        progress=False)[0]
    assert [s.name for s in model.segments] == [s.name for s in resolve_specs(name, params, 68)[0]]
    for seg in model.segments:
        assert seg.n_open > 0 and seg.n_modes >= 1
    _, _, image, lm = next(iter(iter_labelled_frames(synthetic_corpus, progress=False)))
    pose, c = project(model, image, lm)
    w = segment_weights(model, image, lm, pose, c, [True] * len(model.segments))
    out = render_with_segments(model, pose, c, w, image)
    assert out.shape == image.shape and out.dtype == np.uint8


def test_registry_refuses_a_segment_plugin_without_segments():
    class Bad:
        name = "bad"
        defaults = {}

    reg = Registry("segment model", SegmentModel, "facecast.tests.segment_models")
    with pytest.raises(PluginError, match="'bad'.*segments.*SegmentModel"):
        reg.register(Bad(), source="package bad")


@dataclass(frozen=True)
class Unrooted:
    """A malformed third-party plugin: its mesh rows do not sum to one."""

    name: str = "unrooted"
    defaults: dict = field(default_factory=dict)

    def segments(self, n_landmarks):
        mesh = 2.0 * landmark_rows(range(60, 68), n_landmarks)
        return [SegmentSpec("x", mesh, tuple(range(8)), ((61, 67),), (60, 64), 0.1)]


def test_a_malformed_segment_is_refused_naming_the_plugin_and_segment(monkeypatch, train_corpus):
    monkeypatch.setitem(segment_models._plugins, "unrooted", Unrooted())
    with pytest.raises(ModelError, match="'unrooted', segment 'x'.*sum to 1"):
        build_model(train_corpus, segments="unrooted", progress=False)


def test_unknown_segment_model_lists_the_known_ones(train_corpus):
    with pytest.raises(PluginError, match="unknown segment model 'nosuch'.*mam.*whole"):
        build_model(train_corpus, segments="nosuch", progress=False)


def test_scaled_ring_is_an_affine_combination_that_follows_the_pose():
    shape = talker_shape(0.5, 0.7)
    ring = scaled_ring(range(36, 42), 2.0, 68)
    pose = np.array([0.8, -0.3, 5.0, 9.0])
    assert np.allclose(ring.sum(axis=1), 1.0)
    assert np.allclose(ring @ apply_pose(pose, shape), apply_pose(pose, ring @ shape))
    centre = shape[36:42].mean(axis=0)
    assert np.allclose(ring @ shape - centre, 2.0 * (shape[36:42] - centre))


# --- openness ------------------------------------------------------------------------------

def test_openness_follows_the_mouth_and_the_eyes(mam):
    shut = talker_shape(0.0, 0.0)
    wide = talker_shape(1.0, 1.0)
    names = [s.name for s in mam.segments]
    assert names == ["mouth", "closed_mouth", "right_eye", "left_eye"]
    # the closed mouth's lips are in use exactly when the open mouth is not
    assert is_open(mam, shut) == [False, True, False, False]
    assert is_open(mam, wide) == [True, False, True, True]
    assert is_open(mam, talker_shape(1.0, 0.0)) == [True, False, False, False]


def test_sub_models_are_trained_on_open_frames_only(mam, train_corpus):
    from facecast.model.build import collect_shapes

    shapes = collect_shapes(train_corpus, progress=False).shapes
    for k, seg in enumerate(mam.segments):
        expected = sum(bool(in_use(seg, openness(seg, s))) for s in shapes)
        assert seg.n_open == expected


# --- the model file ------------------------------------------------------------------------

def test_mam_model_round_trips_through_the_file(mam, mam_file):
    loaded = load_model(mam_file)
    assert len(loaded.segments) == len(mam.segments)
    for a, b in zip(mam.segments, loaded.segments):
        assert a.name == b.name and a.outline == b.outline and a.gap_pairs == b.gap_pairs
        assert a.threshold == b.threshold and a.predict == b.predict
        assert a.closed == b.closed and a.importance == b.importance and a.owns == b.owns
        for f in ("mesh", "alpha", "mean", "modes", "variances"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f
        assert np.array_equal(a.reference.pixels, b.reference.pixels)
        assert np.array_equal(a.reference.points, b.reference.points)
    # same content, same id: saving what was loaded reproduces the file
    again = mam_file.parent / "again.fcm"
    assert save_model(loaded, again) == loaded.model_id
    assert again.read_bytes() == mam_file.read_bytes()


def test_a_file_without_the_optional_segment_fields_reads_as_open_rule_importance_one(
        mam_file, tmp_path):
    def drop(meta, arrays):
        for e in meta["segment_list"]:
            e.pop("closed")
            e.pop("importance")
            e.pop("owns")
    old = load_model(_rewrite(mam_file, tmp_path / "old.fcm", drop))
    assert [s.closed for s in old.segments] == [False] * len(old.segments)
    assert [s.importance for s in old.segments] == [1.0] * len(old.segments)
    assert [s.owns for s in old.segments] == [False] * len(old.segments)


def test_closed_mouth_is_the_complement_of_the_mouth_and_importance_scales_its_rate_weight(mam):
    mouth, closed = mam.segments[0], mam.segments[1]
    assert (mouth.name, closed.name) == ("mouth", "closed_mouth") and closed.closed
    assert mouth.threshold == closed.threshold and mouth.gap_pairs == closed.gap_pairs
    for open_amount in np.linspace(0.0, 1.0, 21):
        flags = is_open(mam, talker_shape(open_amount, 0.5))
        assert flags[0] != flags[1]
    # the rate weight is proportional to the importance (the plugin's mouth_importance)
    from dataclasses import replace
    from facecast.codec.ratecontrol import segment_distortion_weights
    louder = replace(mam, segments=(replace(mouth, importance=3 * mouth.importance),) + mam.segments[1:])
    assert segment_distortion_weights(louder)[0] == pytest.approx(3 * segment_distortion_weights(mam)[0])
    assert segment_distortion_weights(louder)[1:] == pytest.approx(segment_distortion_weights(mam)[1:])
    with pytest.raises(PluginError, match="mouth_importance"):
        resolve_specs("mam", {"mouth_importance": 0.0}, 68)


def test_owned_mouth_pixels_are_left_to_the_segments(mam, train_corpus):
    """The mam's two mouth segments own the mouth: the whole-face appearance model holds
    it at its mean (no mode moves it), and the rest of the face is modelled as before."""
    from facecast.model.build import collect_shapes
    from facecast.model.procrustes import generalised_procrustes
    from facecast.model.segments import owned_pixel_weights

    specs = resolve_specs("mam", SYN_PARAMS, 68)[0]
    assert [s.owns for s in specs] == [True, True, False, False]
    aligned = generalised_procrustes(collect_shapes(train_corpus, progress=False).shapes)[1]
    weight = owned_pixel_weights(specs, mam.reference, aligned)
    assert weight is not None and weight.max() == 1.0 and 0 < (weight > 0).mean() < 0.2
    modes = mam.appearance_modes.reshape(mam.reference.n_pixels, 3, -1)
    owned = np.abs(modes[weight == 1.0]).max()
    free = np.abs(modes[weight == 0.0]).max()
    assert owned < 1e-3 * free
    # without the closed mouth nothing is owned, and the mouth is the whole model's again
    alone = resolve_specs("mam", {**SYN_PARAMS, "closed_mouth": 0.0}, 68)[0]
    assert not any(s.owns for s in alone)
    assert owned_pixel_weights(alone, mam.reference, aligned) is None
    kept = resolve_specs("mam", {**SYN_PARAMS, "own_mouth": 0.0}, 68)[0]
    assert [s.name for s in kept] == [s.name for s in specs] and not any(s.owns for s in kept)


def test_owning_a_region_some_frames_leave_uncovered_is_refused(train_corpus):
    from facecast.model.build import collect_shapes
    from facecast.model.procrustes import generalised_procrustes
    from facecast.model.segments import owned_pixel_weights

    mouth = resolve_specs("mam", SYN_PARAMS, 68)[0][0]
    from dataclasses import replace
    aligned = generalised_procrustes(collect_shapes(train_corpus, progress=False).shapes)[1]
    with pytest.raises(ModelError, match=r"'mouth' own their pixels, but none of them is in use in \d+"):
        owned_pixel_weights([replace(mouth, owns=True)], None, aligned)


def test_a_whole_model_file_holds_no_segment_fields(model, tmp_path):
    path = tmp_path / "whole.fcm"
    save_model(model, path)
    meta, arrays, _ = read_model_file(path)
    assert meta["segments"] == "whole" and "segment_list" not in meta and "segment_params" not in meta
    assert not any(n.startswith("segment") for n in arrays)
    assert load_model(path).segments == ()


def _rewrite(src, dst, edit):
    meta, arrays, _ = read_model_file(src)
    meta, arrays = dict(meta), {k: np.array(v) for k, v in arrays.items()}
    edit(meta, arrays)
    write_model_file(dst, meta, arrays)
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda m, a: m.pop("segment_list"), "without meta 'segment_list'"),
    (lambda m, a: a.pop("segment01_alpha"), "segment arrays do not match"),
    (lambda m, a: a.__setitem__("segment00_alpha", a["segment00_alpha"] * 3), "alpha must be"),
    (lambda m, a: a.__setitem__("segment00_modes", a["segment00_modes"][:-3]), "disagree"),
    (lambda m, a: a.__setitem__("segment00_triangles", a["segment00_triangles"] + 1000),
     "triangles out of range"),
    (lambda m, a: a.__setitem__("segment00_mesh", a["segment00_mesh"] * 2), "sum to 1"),
    (lambda m, a: m["segment_list"][0].pop("threshold"), "entry needs"),
    (lambda m, a: m["segment_list"][1].__setitem__("width_pair", [0, 900]), "name a landmark"),
    (lambda m, a: a.__setitem__("segment02_points", a["segment02_points"][:, ::-1].copy()),
     "folded|outside"),
    (lambda m, a: m["segment_list"][1].__setitem__("closed", 1), "entry needs"),
    (lambda m, a: m["segment_list"][0].__setitem__("importance", 0.0), "importance must be"),
    (lambda m, a: m["segment_list"][0].__setitem__("importance", "high"), "entry needs"),
    (lambda m, a: m["segment_list"][0].__setitem__("owns", "yes"), "entry needs"),
], ids=["no-list", "missing-array", "alpha", "modes-shape", "triangles", "mesh", "entry",
        "pair", "folded", "closed-not-bool", "importance-zero", "importance-text", "owns-not-bool"])
def test_a_corrupt_segment_is_refused_naming_the_file(mam_file, tmp_path, edit, message):
    bad = _rewrite(mam_file, tmp_path / "bad.fcm", edit)
    with pytest.raises(ModelFileError, match=message) as info:
        load_model(bad)
    assert str(bad) in str(info.value)


# --- projection and rendering --------------------------------------------------------------

def test_no_segment_weights_is_the_plain_render(mam, held_frames):
    _, _, image, lm = held_frames[5]
    pose, c = project(mam, image, lm)
    plain = render(mam, pose, c, image)
    assert np.array_equal(render_with_segments(mam, pose, c, None, image), plain)
    assert np.array_equal(render_with_segments(mam, pose, c, [None] * 4, image), plain)


def test_segment_weights_are_none_exactly_where_closed(mam, held_frames):
    for _, _, image, lm in held_frames[::7]:
        w = segment_weights(mam, image, lm)
        assert [x is not None for x in w] == is_open(mam, lm)
        for x, seg in zip(w, mam.segments):
            if x is not None:
                assert x.shape == (seg.n_modes,) and np.all(np.isfinite(x))


def test_segments_rebuild_the_open_mouth_better_on_held_out_frames(mam, held_frames):
    """The point of a MAM: inside the open mouth, d = {c, b_a} beats c alone."""
    whole_sse = mam_sse = 0.0
    n = 0
    for _, _, image, lm in held_frames:
        flags = is_open(mam, lm)
        if not flags[0]:
            continue
        pose, c = project(mam, image, lm)
        w = segment_weights(mam, image, lm, pose, c, flags)
        mask = hull_mask(lm[60:68], image.shape[:2], 2)
        whole = render(mam, pose, c, image).astype(float)
        rebuilt = render_with_segments(mam, pose, c, w, image).astype(float)
        whole_sse += ((whole - image)[mask] ** 2).sum()
        mam_sse += ((rebuilt - image)[mask] ** 2).sum()
        n += 1
    assert n >= 5
    assert mam_sse < 0.8 * whole_sse


def test_the_blend_changes_nothing_outside_the_segment_mesh(mam, held_frames):
    _, _, image, lm = next(f for f in held_frames if is_open(mam, f[3])[0])
    pose, c = project(mam, image, lm)
    w = segment_weights(mam, image, lm, pose, c, [True, False, False, False])
    w[0] = w[0] + 50.0                       # a loud change, to see where it lands
    plain = render(mam, pose, c, image)
    out = render_with_segments(mam, pose, c, w, image)
    lm_c = mam.renderer.landmarks(pose, c)
    inside = hull_mask(mam.segments[0].mesh @ lm_c, image.shape[:2], 3)
    changed = np.any(out != plain, axis=2)
    assert changed.any() and not (changed & ~inside).any()


def test_segment_weights_refuse_bad_input(mam, held_frames):
    _, _, image, lm = held_frames[0]
    pose, c = project(mam, image, lm)
    with pytest.raises(ModelError, match="4 segments"):
        render_with_segments(mam, pose, c, [None], image)
    with pytest.raises(ModelError, match="'mouth'.*modes"):
        render_with_segments(mam, pose, c, [np.zeros(999), None, None, None], image)
    with pytest.raises(ModelError, match="NaN"):
        render_with_segments(mam, pose, c, [np.full(2, np.nan), None, None, None], image)


def test_variances_and_sensitivities_for_the_rate_control(mam):
    variances = segment_variances(mam)
    rel = relative_sensitivities(mam)
    assert [len(v) for v in variances] == [s.n_modes for s in mam.segments]
    assert all(np.all(np.diff(v) <= 0) and np.all(v > 0) for v in variances)
    from facecast.model.segments import C_SMOOTHING

    # per mode: the alpha-weighted share of a unit-norm mode, at most 1, over C_SMOOTHING
    assert [len(r) for r in rel] == [s.n_modes for s in mam.segments]
    assert all(np.all((r > 0) & (r <= 1.0 / C_SMOOTHING + 1e-9)) for r in rel)
    assert [len(v) for v in mam.segment_variances] == [s.n_modes for s in mam.segments]


# --- the measurement's stand-in quantiser and sharpness ------------------------------------

def test_standin_water_filling_spends_the_budget_and_more_bits_keep_more():
    c_var = np.array([400.0, 100, 25, 4, 1])
    seg_var = [np.array([50.0, 10, 2])]
    plans = [standin_plan(c_var, seg_var, [0.5], [0.4], bits) for bits in (2.0, 6.0, 12.0)]
    for plan, bits in zip(plans, (2.0, 6.0, 12.0)):
        assert plan.bits_per_frame == pytest.approx(bits, rel=1e-6)
    kept = [int((p.c_steps > 0).sum() + (p.segment_steps[0] > 0).sum()) for p in plans]
    assert kept == sorted(kept) and kept[0] < kept[-1]
    alone = standin_plan(c_var, seg_var, [0.5], [0.4], 6.0, use_segments=False)
    assert not np.any(alone.segment_steps[0] > 0)
    cq, wq = standin_quantise(plans[1], np.array([30.0, -12, 3, 1, 0.5]), [np.array([5.0, 1, 0])])
    step = plans[1].c_steps[0]
    assert abs(cq[0] - 30.0) <= step / 2 + 1e-12 and cq[-1] == 0.0


def test_sharpness_ratio_is_one_for_the_original_and_below_for_a_blur(held_frames):
    import cv2

    _, _, image, _ = held_frames[0]
    s = Sharpness(rebuilt={"same": 0.0, "blur": 0.0})
    g = gradient_magnitude(image)
    s.original = {"same": float(g.sum()), "blur": float(g.sum())}
    s.rebuilt["same"] = float(gradient_magnitude(image.copy()).sum())
    s.rebuilt["blur"] = float(gradient_magnitude(cv2.GaussianBlur(image, (7, 7), 2.0)).sum())
    assert s.ratio("same") == pytest.approx(1.0)
    assert s.ratio("blur") < 0.8


# --- the command line --------------------------------------------------------------------

_run = run_cli    # facecast ARGV in process: (exit code, stdout, stderr)


def test_cli_builds_a_mam_model_and_refuses_bad_segment_arguments(synthetic_root, tmp_path, capsys):
    path = tmp_path / "m.fcm"
    code, _, err = _run(["build", synthetic_root, "-o", path, "--clips", 2, "--segments", "mam",
                         "--segment-param", "mouth_open=0.05", "--segment-param", "eye_modes=3", "-q"],
                        capsys)
    assert code == 0, err
    assert "mouth" in err and "right_eye 3 modes" in err
    loaded = load_model(path)
    assert loaded.meta["segments"] == "mam" and loaded.meta["segment_params"]["eye_modes"] == 3.0
    code, _, err = _run(["build", synthetic_root, "-o", tmp_path / "x.fcm", "--segments", "mam",
                         "--segment-param", "mouth_open", "-q"], capsys)
    assert code == 2 and "--segment-param" in err and "KEY=NUMBER" in err
    code, _, err = _run(["build", synthetic_root, "-o", tmp_path / "x.fcm", "--segments", "mam",
                         "--segment-param", "mouth_open=0.99", "-q"], capsys)
    assert code == 2 and "facecast: error: segment 'mouth': open in only" in err
    assert not (tmp_path / "x.fcm").exists()


def test_cli_eval_segments_of_a_mam_that_owns_the_mouth_needs_and_uses_a_whole_model(
        mam_file, model, synthetic_root, tmp_path, capsys):
    import json

    code, _, err = _run(["eval", "segments", mam_file, synthetic_root, "-q"], capsys)
    assert code == 2 and "own their pixels" in err and "--whole-model" in err
    whole = tmp_path / "whole.fcm"
    save_model(model, whole)
    code, out, err = _run(["eval", "segments", mam_file, synthetic_root, "--whole-model", whole,
                           "--kbps", "2", "--frame-step", "4", "--json", "-q"], capsys)
    assert code == 0, err
    rows = {r["comparison"]: r for r in json.loads(out)["summary"]}
    assert set(rows) == {"unquantised", "equal parameters", "2 kbit/s (stand-in)"}
    for r in rows.values():
        assert all(np.isfinite(v) for k, v in r.items() if k != "comparison")
    # the "whole" side is the whole model cut to the MAM's t: never better than all of it
    assert rows["unquantised"]["psnr_db_whole"] <= rows["equal parameters"]["psnr_db_whole"] + 1e-9


def test_eval_reconstruct_and_eval_codec_rebuild_a_mam_with_its_segments(mam, mam_file, synthetic_root,
                                                                          held_frames, capsys):
    """Both report the issue's mouth_sharpness_ratio, and draw the open segments as a
    decoder does: the mam's plain render holds its owned mouth at the mean, so a
    measure that forgot the segments would lose the mouth."""
    import json

    from facecast.model.regions import ErrorPool

    code, out, err = _run(["eval", "reconstruct", mam_file, synthetic_root, "--held-out", "--json", "-q"],
                          capsys)
    assert code == 0, err
    rec = json.loads(out)
    plain = ErrorPool()
    for _, _, image, lm in held_frames:
        pose, c = project(mam, image, lm)
        plain.add(image, render(mam, pose, c, image), lm)
    assert rec["mouth_psnr_db"] > plain.psnr("mouth") + 1.0
    assert rec["mouth_open_frames"] > 0 and 0 < rec["mouth_sharpness_ratio"] < 2
    code, out, err = _run(["eval", "codec", mam_file, synthetic_root, "--kbps", "8", "--clips", "2",
                           "--json", "-q"], capsys)
    assert code == 0, err
    cod = json.loads(out)
    assert cod["segments"] == [s.name for s in mam.segments]
    assert 0 < cod["mouth_sharpness_ratio"] < 2 and np.isfinite(cod["mouth_psnr_db"])
    assert cod["mouth_psnr_db"] > plain.psnr("mouth") and cod["psnr_loss_db"] < 3.0


def test_encoding_a_parameter_file_with_an_owning_mam_is_refused_and_writes_nothing(
        mam, mam_file, held_frames, tmp_path, capsys):
    from fractions import Fraction

    from facecast.params import Sequence, write_params

    pose, c = zip(*[project(mam, image, lm) for _, _, image, lm in held_frames[:5]])
    params = tmp_path / "p.npz"
    write_params(params, Sequence(np.array(pose), np.array(c), np.arange(5), rate=Fraction(25)))
    out, saved = tmp_path / "s.fcs", tmp_path / "saved.npz"
    code, _, err = _run(["encode", mam_file, params, "-o", out, "--kbps", "2",
                         "--save-params", saved], capsys)
    assert code == 2 and "carries no segment weights" in err and "own the mouth" in err
    assert not out.exists() and not saved.exists()
    from facecast.net.publisher import encoded_source      # serve encodes without segments too
    with pytest.raises(ModelError, match="own the mouth.*facecast encode"):
        encoded_source(mam, params, kbps=2.0)


def test_a_codec_model_of_a_mam_that_owns_the_mouth_is_refused(mam_file, tmp_path, capsys):
    out = tmp_path / "codec.fcm"
    code, _, err = _run(["compact", mam_file, "-o", out], capsys)
    assert code == 2 and "own pixels" in err and not out.exists()


def test_tracking_with_a_mam_that_owns_the_mouth_is_refused(mam):
    from facecast.track.aam import FittingModel

    with pytest.raises(ModelError, match="tracking: .*own the mouth.*--segments whole"):
        FittingModel(mam)


def test_an_inventory_is_refused_for_a_model_whose_segments_own_pixels(mam, train_corpus, tmp_path):
    """Synthesis makes pose and c only; with an owned mouth it would draw the mean mouth."""
    from facecast.speech.inventory import InventoryError, build_inventory

    with pytest.raises(InventoryError, match="own pixels.*--segments whole"):
        build_inventory(mam, train_corpus, tmp_path, cache=None, progress=False)


def test_cli_eval_segments_refuses_a_model_without_segments(model, synthetic_root, tmp_path, capsys):
    path = tmp_path / "whole.fcm"
    save_model(model, path)
    code, _, err = _run(["eval", "segments", path, synthetic_root, "-q"], capsys)
    assert code == 2 and "facecast: error: eval segments: the model has no segments" in err
    code, _, err = _run(["eval", "segments", path, synthetic_root, "--kbps", "-1", "-q"], capsys)
    assert code == 2 and "--kbps" in err


def test_cli_figure4_draws_the_three_panels_and_refuses_a_whole_model(mam_file, model, synthetic_root,
                                                                      tmp_path, capsys):
    import cv2

    out = tmp_path / "figure4.png"
    whole = tmp_path / "whole.fcm"
    save_model(model, whole)
    # the mam's mouth segments own the mouth, so its own whole-face part is no whole-face model
    code, _, err = _run(["figure4", mam_file, synthetic_root, "-o", out], capsys)
    assert code == 2 and "own their pixels" in err and "--whole-model" in err and not out.exists()
    code, _, err = _run(["figure4", mam_file, synthetic_root, "-o", out, "--whole-model", whole], capsys)
    assert code == 0, err
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > image.shape[0]      # three panels side by side
    code, _, err = _run(["figure4", whole, synthetic_root, "-o", tmp_path / "x.png"], capsys)
    assert code == 2 and "no segments" in err and not (tmp_path / "x.png").exists()


def test_the_player_draws_the_newest_decoded_segments(mam, held_frames):
    """The live player shows, at each display time, the segments of the newest frame
    decoded at or before it in the same session; without segments it draws the plain render."""
    from types import SimpleNamespace

    from facecast.params import FrameParams
    from facecast.player.playback import Player
    from facecast.player.timeline import Timeline
    from facecast.plugins.interpolation import interpolators

    _, _, image, lm = next(f for f in held_frames if is_open(mam, f[3])[0])
    pose, c = project(mam, image, lm)
    weights = tuple(segment_weights(mam, image, lm, pose, c))
    closed = (None,) * len(weights)
    timeline = Timeline(interpolators.get("linear"), 25.0)
    timeline.add(6, FrameParams(10, pose, c, weights), 0, 0.0)      # a session that ended
    for pts, segments in ((8, ()), (9, weights), (12, closed)):
        timeline.add(7, FrameParams(pts, pose, c, segments), 0, 0.0)
    assert timeline.segments_at(8.5) == ()
    assert timeline.segments_at(10.0) is weights           # pts 9 is the newest at or before 10
    assert timeline.segments_at(12.5) is closed
    player = Player("tcp://127.0.0.1:1", size=(image.shape[1], image.shape[0]))
    player.receiver = SimpleNamespace(model=mam, header=None)
    plain = player._render(FrameParams(0, pose, c))
    drawn = player._render(FrameParams(0, pose, c, timeline.segments_at(10.0)))
    grey = np.full_like(image, 128)
    assert np.array_equal(plain, render(mam, pose, c, grey))
    assert np.array_equal(drawn, render_with_segments(mam, pose, c, list(weights), grey))
    assert not np.array_equal(drawn, plain)
    assert np.array_equal(player._render(FrameParams(0, pose, c, closed)), plain)


def test_eval_segments_codec_codes_each_clip_at_its_own_frame_rate(mam_file, model, tmp_path,
                                                                   monkeypatch):
    """A 50 fps corpus is planned and timed at 50 fps: bits per frame halve, and the rate is over
    the clips' real seconds (before: 25 fps assumed, so the real rate was twice the one reported)."""
    import facecast.evaluation.segments as seg
    from facecast.corpus.reader import open_corpus
    from facecast.corpus.synthetic import write_synthetic_corpus

    root = write_synthetic_corpus(tmp_path / "c50", n_clips=4, n_frames=20, progress=False, fps=50)
    rates, real_code = [], seg._code

    def spy(model, kbps, seq, *a, **k):
        rates.append(seq.rate)
        return real_code(model, kbps, seq, *a, **k)

    monkeypatch.setattr(seg, "_code", spy)
    save_model(model, tmp_path / "whole.fcm")
    out = seg.eval_segments_codec(load_model(mam_file), open_corpus(root), kbps=(4.0,), clips=1,
                                  whole_model=load_model(tmp_path / "whole.fcm"), progress=False)
    assert rates and set(rates) == {50}
    # the held-out clip lasts 20 / 50 s: the reported rate is its bytes over that time
    assert out["results"]["whole@4"]["kbps"] > 0
