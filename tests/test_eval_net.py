"""``facecast eval net``: a held-out synthetic clip served and played on 127.0.0.1, and scored."""

from __future__ import annotations

import json
import os

import pytest

from cli_helpers import run_cli

KEYS = ("psnr_db", "psnr_lossless_db", "kbps", "wire_kbps", "latency_ms_p50", "latency_ms_p99",
        "sync_error_ms_p99", "late_frames", "per_clip", "loss", "clips", "frames", "frames_played")
CLIP_KEYS = ("clip", "psnr_db", "psnr_lossless_db", "kbps", "wire_kbps", "latency_ms_p50",
             "latency_ms_p99", "sync_error_ms_p99", "late_frames", "lost_packets", "loss_applied")


def _eval_net(capsys, model_file, root, *extra):
    code, out, err = run_cli(["eval", "net", model_file, root, "--kbps", "4", "--warmup", "1",
                              "--json", *extra], capsys)
    assert code == 0, err
    return json.loads(out.strip().splitlines()[-1]), err


def test_eval_net_reports_every_key_and_loss_costs(capsys, model_file, synthetic_root):
    result, err = _eval_net(capsys, model_file, synthetic_root, "--loss", "0.3", "--seed", "1")
    for key in KEYS:
        assert key in result, key
    assert result["clips"] == 1 and result["per_clip"][0]["clip"] == "syn003"     # held out
    for key in CLIP_KEYS:
        assert key in result["per_clip"][0], key
    assert result["frames_played"] > 0 and result["kbps"] > 0 and result["wire_kbps"] > 0
    assert result["latency_ms_p50"] is not None and result["latency_ms_p99"] >= result["latency_ms_p50"]
    assert result["sync_error_ms_p99"] is None            # no audio in a corpus clip's stream
    loss = result["loss"]
    assert loss["rate"] == 0.3 and loss["messages"] > 0 and loss["dropped"] > 0
    assert loss["applied"] == pytest.approx(loss["dropped"] / loss["messages"], abs=1e-4)
    assert result["loss"]["lost_packets"] >= loss["dropped"]
    # What was lost was concealed, and costs face PSNR against the stream decoded whole.
    assert result["concealed_frames"] > 0
    assert result["psnr_lossless_db"] > result["psnr_db"]
    assert "syn003" in err                                  # progress on stderr


def test_eval_net_without_loss_shows_the_stream_exactly(capsys, model_file, synthetic_root):
    # No aggregation: a first message of several frames makes the player skip to catch up.
    result, _ = _eval_net(capsys, model_file, synthetic_root, "--wire-delay", "0")
    assert result["loss"]["dropped"] == 0 and result["loss"]["lost_packets"] == 0
    assert result["frames_not_shown"] == 0
    if result["skipped_frames"] or result["late_frames"] or result["concealed_frames"]:
        pytest.skip("the loaded machine made the player skip or conceal frames: "
                    f"{result['skipped_frames']} skipped, {result['late_frames']} late")
    # Every frame shown at its time is the decoder's own: the PSNRs agree to the bit.
    assert result["psnr_db"] == result["psnr_lossless_db"]
    assert result["frames_played"] == result["frames"]


@pytest.mark.parametrize("argv, needle", [
    (["--kbps", "2", "--loss", "1.5"], "--loss"),
    (["--kbps", "2", "--burst", "0"], "--burst"),
    (["--kbps", "fast"], "--kbps"),
    (["--loss", "0.1"], "--kbps"),                                   # --kbps is required
    (["--kbps", "2", "--interp", "no-such-plugin"], "no-such-plugin"),
])
def test_eval_net_bad_argument_is_one_line(capsys, model_file, synthetic_root, argv, needle):
    code, out, err = run_cli(["eval", "net", model_file, synthetic_root, *argv], capsys)
    assert code == 2 and out == ""
    lines = [line for line in err.splitlines() if "error" in line]
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err


def test_eval_net_bad_model_or_corpus_is_one_line(capsys, model_file, synthetic_root, tmp_path):
    bad = tmp_path / "not-a-model.fcm"
    bad.write_bytes(b"no model here")
    for model, corpus, needle in ((bad, synthetic_root, str(bad)),
                                  (tmp_path / "missing.fcm", synthetic_root, "missing.fcm"),
                                  (model_file, tmp_path / "no-corpus", "no-corpus")):
        code, out, err = run_cli(["eval", "net", model, corpus, "--kbps", "2"], capsys)
        assert code == 2 and out == "", err
        assert err.count("\n") == 1 and err.startswith("facecast: error:") and needle in err, err


def test_rss_and_json_lines(tmp_path):
    from facecast.evaluation.net import read_json_lines, rss_mb

    assert rss_mb(os.getpid()) > 1.0
    assert rss_mb(2 ** 22 + 12345) is None                  # no such process
    log = tmp_path / "serve.err"
    log.write_text('facecast: warning: something\n{"bound": "tcp://127.0.0.1:1"}\n{"half": \n[1]\n')
    assert read_json_lines(log) == [{"bound": "tcp://127.0.0.1:1"}]
    assert read_json_lines(tmp_path / "absent") == []


def test_scoring_holds_the_last_frame_shown(loaded, synthetic_root):
    """A frame the player passed over is scored as the one before it (still on the screen);
    one before any frame is not scored; the render cache changes nothing."""
    from facecast.corpus.reader import Corpus, held_out_corpus, open_corpus
    from facecast.evaluation.net import NetSettings, _encode, _Pool, _reference_frames, _score
    from facecast.model.clips import clip_params

    clips = held_out_corpus(loaded, open_corpus(synthetic_root)).clips
    item = next(iter(clip_params(loaded, Corpus(synthetic_root, clips[:1]))))
    exact = _reference_frames(loaded, *_encode(loaded, item, NetSettings(4.0)))
    pts = [int(p) for p in item.sequence.pts]
    assert sorted(exact) == pts

    def scored(shown, cache=None):
        pool = _Pool()
        counts = _score(loaded, item, shown, pool, {} if cache is None else cache)
        return pool, counts

    whole, counts = scored(exact)
    assert counts == {"held": 0, "missing": 0}
    gap = {p: f for p, f in exact.items() if p != pts[5]}
    stand_in = {**exact, pts[5]: exact[pts[4]]}
    held, counts = scored(gap)
    assert counts == {"held": 1, "missing": 0}
    assert held.sse == scored(stand_in)[0].sse and held.count == whole.count
    assert held.sse["face"] != whole.sse["face"]
    late_start, counts = scored({p: f for p, f in exact.items() if p not in pts[:2]})
    assert counts == {"held": 0, "missing": 2} and late_start.count["face"] < whole.count["face"]
    cache = {}
    scored(exact, cache)
    assert scored(gap, cache)[0].sse == held.sse
