"""The ``facecast`` command line (facecast/cli.py), in process and once as a real process."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys

import av
import pytest

from facecast.cli.main import main
from facecast.model.modelfile import model_id_of
from cli_helpers import run_cli

INFO_KEYS = {"n_train", "n_landmarks", "n_pixels", "t_shape", "t_appearance", "t_combined",
             "variance", "reference", "model_id"}
EVAL_KEYS = {"frames", "psnr_db", "mouth_psnr_db", "eyes_psnr_db", "fps"}


run = run_cli    # facecast ARGV in process: (exit code, stdout, stderr)


def one_json_object(out: str) -> dict:
    lines = out.strip().splitlines()
    assert len(lines) == 1, out

    def refuse(constant):                  # Infinity and NaN are not JSON (RFC 8259)
        raise AssertionError(f"not JSON: {constant}")

    value = json.loads(lines[0], parse_constant=refuse)
    assert isinstance(value, dict)
    return value


@pytest.fixture(scope="module")
def built(synthetic_root, tmp_path_factory):
    """``facecast build`` of the whole synthetic corpus: the model file."""
    path = tmp_path_factory.mktemp("cli") / "talker.fcm"
    assert main(["build", str(synthetic_root), "-o", str(path), "-q"]) == 0
    return path


def test_build_writes_a_model_and_reports_it(synthetic_root, tmp_path, capsys):
    path = tmp_path / "m.fcm"
    code, out, err = run(["build", synthetic_root, "-o", path, "--variance", "0.9", "--clips", "2",
                          "-q"], capsys)
    assert code == 0 and out == ""
    model_id = model_id_of(path)
    assert str(path) in err and model_id in err and "60 frames used" in err


def test_info_json_prints_one_object_with_the_summary(built, capsys):
    code, out, err = run(["info", built, "--json"], capsys)
    assert code == 0 and err == ""
    info = one_json_object(out)
    assert INFO_KEYS <= set(info)
    assert info["n_train"] == 120 and info["n_landmarks"] == 68
    assert info["model_id"] == model_id_of(built)
    assert info["variance"] == 0.95 and info["reference"]["name"] == "mean"
    assert info["n_pixels"] > 1000
    assert 1 <= info["t_combined"] <= info["t_shape"] + info["t_appearance"]


def test_info_without_json_prints_every_field(built, capsys):
    code, out, _ = run(["info", built], capsys)
    assert code == 0
    for key in INFO_KEYS:
        assert re.search(rf"^\s*{key}: ", out, re.M), key


def test_eval_reconstruct_json(built, synthetic_root, capsys):
    code, out, _ = run(["eval", "reconstruct", built, synthetic_root, "--json", "-q"], capsys)
    assert code == 0
    result = one_json_object(out)
    assert EVAL_KEYS <= set(result)
    assert result["frames"] == 120
    assert 20.0 < result["psnr_db"] < 60.0
    assert math.isfinite(result["mouth_psnr_db"]) and math.isfinite(result["eyes_psnr_db"])
    assert result["fps"] > 0


def test_eval_reconstruct_held_out_skips_the_training_clips(synthetic_root, tmp_path, capsys):
    path = tmp_path / "three.fcm"
    assert run(["build", synthetic_root, "-o", path, "--clips", "3", "-q"], capsys)[0] == 0
    code, out, _ = run(["eval", "reconstruct", path, synthetic_root, "--held-out", "--json", "-q"],
                       capsys)
    assert code == 0
    assert one_json_object(out)["frames"] == 30


def test_eval_with_nothing_held_out_is_an_error_not_infinite_psnr(built, synthetic_root, capsys):
    # ``built`` is trained on every clip, so --held-out leaves nothing: exit 2, no JSON, and
    # one error line naming the corpus (never a result of 0 frames or an infinite PSNR).
    code, out, err = run(["eval", "reconstruct", built, synthetic_root, "--held-out", "--json",
                          "-q"], capsys)
    assert code == 2, (code, out, err)
    _check_refusal(code, out, err, str(synthetic_root))
    assert re.fullmatch(rf"facecast: error: {re.escape(str(synthetic_root))}: no held-out clips\b.*\n",
                        err), err


def _bad_inputs(tmp_path, built, synthetic_root):
    text = tmp_path / "notes.txt"
    text.write_text("not a model\n")
    missing = tmp_path / "no-such-corpus"
    return {
        "missing-corpus": (["build", missing, "-o", tmp_path / "x.fcm"], str(missing)),
        "eval-missing-corpus": (["eval", "reconstruct", built, missing], str(missing)),
        "not-a-model": (["info", text], str(text)),
        "eval-not-a-model": (["eval", "reconstruct", text, synthetic_root], str(text)),
        "variance-1.5": (["build", synthetic_root, "-o", tmp_path / "x.fcm", "--variance", "1.5"],
                         "--variance"),
        "clips-0": (["build", synthetic_root, "-o", tmp_path / "x.fcm", "--clips", "0"], "--clips"),
        "eval-clips-0": (["eval", "reconstruct", built, synthetic_root, "--clips", "0"], "--clips"),
    }


BAD = ["missing-corpus", "eval-missing-corpus", "not-a-model", "eval-not-a-model",
       "variance-1.5", "clips-0", "eval-clips-0"]


def _check_refusal(code, out, err, name):
    assert code not in (0, None), (code, err)
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err                  # one line says what is wrong ...
    assert name in errors[0], err                 # ... and names the file or argument
    assert out == ""


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_naming_the_culprit(case, tmp_path, built, synthetic_root, capsys):
    argv, name = _bad_inputs(tmp_path, built, synthetic_root)[case]
    code, out, err = run(argv, capsys)
    _check_refusal(code, out, err, name)
    assert not (tmp_path / "x.fcm").exists()


@pytest.mark.parametrize("case", ["missing-corpus", "not-a-model", "variance-1.5"])
def test_bad_input_as_a_process_has_no_traceback(case, tmp_path, built, synthetic_root):
    argv, name = _bad_inputs(tmp_path, built, synthetic_root)[case]
    proc = subprocess.run([sys.executable, "-m", "facecast", *map(str, argv)],
                          capture_output=True, text=True, timeout=60)
    _check_refusal(proc.returncode, proc.stdout, proc.stderr, name)


def test_demo_writes_a_video_and_prints_psnr(synthetic_root, tmp_path, capsys):
    out_dir = tmp_path / "demo"
    code, out, err = run(["demo", "--corpus", synthetic_root, "-o", out_dir, "-q"], capsys)
    assert code == 0, err
    video = out_dir / "demo.mp4"
    assert video.is_file() and video.stat().st_size > 0
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 30                                  # the held-out clip, syn003
    assert frames[0].shape == (128, 320, 3)                   # original | reconstruction
    match = re.search(r"PSNR: face ([\d.]+) dB, mouth ([\d.]+) dB, eyes ([\d.]+) dB", out)
    assert match, out
    assert 20.0 < float(match.group(1)) < 60.0
    assert "syn003" in out


def test_a_reader_that_goes_away_is_not_a_traceback(model_file):
    """`facecast info MODEL | head -0`: the pipe closes before facecast writes; it exits
    quietly with 141 (SIGPIPE's shell status), not with Python's 'Exception ignored ...
    BrokenPipeError' on stderr."""
    p = subprocess.Popen([sys.executable, "-m", "facecast.cli.main", "info", str(model_file)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.parametrize("command", [["relay", "--connect", "tcp://127.0.0.1:5555", "--bind"],
                                     ["play", "--connect"]])
@pytest.mark.parametrize("endpoint", ["tcp://127.0.0.1:99999", "tcp://127.0.0.1:-1", "127.0.0.1:5555",
                                      "tcp://:5555", "udp://127.0.0.1:5"])
def test_an_endpoint_libzmq_would_take_modulo_65536_is_refused(command, endpoint, capsys):
    code, _, err = run([*command, endpoint], capsys)
    assert code == 2 and endpoint in err and "Traceback" not in err, err
