"""``--scheduler`` on the per-clip commands: ``track``, ``eval reconstruct|track|codec``, ``enrol``.

What must hold: each command's clips run as Dask tasks (one per clip, seen in the
scheduler's task stream) and its output is the one-process output: the same parameter
and landmark files, the same JSON but for the timings (fps), which measure the machine;
enrol's full model is the out-of-core build on the cluster, within 0.05 dB of held-out
PSNR of the in-memory one (issue 19's tolerance). Results come back in job order however
the tasks finish; without the dask extra ``--scheduler`` is one clear error.

One LocalCluster of two single-threaded workers serves the module: the commands' own
``--scheduler local:2`` is answered with it (``on_cluster``), as ``connect`` would with a
new one, which would cost seconds a command.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from contextlib import nullcontext

import numpy as np
import pytest
from cli_helpers import run_cli
from facecast.corpus.reader import open_corpus, read_landmarks
from facecast.enrol.labels import write_labels
from facecast.model.engine import in_order
from facecast.model.modelio import save_model

SPEC = "local:2"
# What differs between two runs of anything: seconds, and rates per second.
TIMINGS = {"fps", "cpu_fps", "encode_fps", "decode_fps", "seconds", "step_seconds"}


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two single-threaded worker processes on 127.0.0.1."""
    pytest.importorskip("distributed")
    from facecast.model.engine import connect

    with connect(SPEC) as client:
        client.wait_for_workers(2, timeout=120)
        yield client


@pytest.fixture()
def on_cluster(cluster, monkeypatch):
    """``--scheduler local:2`` answered with the module's cluster; the tasks that ran, by
    function name, in ``on_cluster.tasks()``."""
    from facecast.cli import codec, enrol, main, track

    def scheduler_client(spec, worker_memory=None):
        assert spec in (None, SPEC), spec
        return nullcontext(cluster if spec else None)

    for module in (codec, enrol, main, track):
        monkeypatch.setattr(module, "scheduler_client", scheduler_client)
    cluster.get_task_stream(start=0, stop=0)      # the scheduler keeps its tasks from now
    start = time.time()

    class Seen:
        @staticmethod
        def tasks(name: str) -> int:
            from dask.utils import key_split

            stream = cluster.get_task_stream(start=start)
            return len({t["key"] for t in stream if key_split(t["key"]) == name})

    return Seen


@pytest.fixture(scope="module")
def model_path(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("scheduler-model") / "m.fcm"
    save_model(model, path)
    return path


def cli_json(capsys, *argv) -> dict:
    code, out, err = run_cli([*argv, "--json", "-q"], capsys)
    assert code == 0, err
    return json.loads(out)


def without_timings(result):
    """``result`` with every timing left out, at any depth; dicts as (key, value) lists, so
    the order of the clips counts."""
    if isinstance(result, dict):
        return [(k, without_timings(v)) for k, v in result.items() if k not in TIMINGS]
    return result


def npz_arrays(folder) -> dict:
    out = {}
    for path in sorted(folder.glob("*.npz")):
        with np.load(path, allow_pickle=False) as z:
            out[path.name] = {k: z[k] for k in z.files}
    return out


def same_arrays(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
        for x, y in zip(a.values(), b.values()))


# --------------------------------------------------------------------------- the helper


def _slow_square(job, pause):
    """The first jobs are the slowest, so the tasks finish in the reverse of job order."""
    time.sleep(pause * (4 - job))
    return job * job


def test_results_come_back_in_job_order_here_and_on_the_cluster(cluster):
    assert list(in_order(_slow_square, range(4), (0.0,))) == [0, 1, 4, 9]
    assert list(in_order(_slow_square, range(4), (0.3,), cluster)) == [0, 1, 4, 9]


def test_frame_by_frame_pooling_is_one_process_bit_for_bit(model, synthetic_corpus):
    """A clip's errors and mouth sharpness kept frame by frame (a task's result) and added
    clip after clip give the very sums of one pool adding every frame."""
    from facecast.corpus.reader import Corpus, iter_labelled_frames
    from facecast.evaluation.reconstruct import FrameSharpness
    from facecast.evaluation.sharpness import Sharpness, add_sharpness
    from facecast.model.engine import FrameErrors
    from facecast.model.regions import ErrorPool

    rng = np.random.default_rng(0)
    one, one_sharp, clips = ErrorPool(), Sharpness(), []
    for clip in synthetic_corpus.clips[:3]:
        kept, kept_sharp = FrameErrors(), FrameSharpness()
        for _c, _i, image, lm in iter_labelled_frames(Corpus(synthetic_corpus.root, (clip,)),
                                                      progress=False):
            rebuilt = np.clip(image + rng.normal(0, 7, image.shape), 0, 255).astype(np.uint8)
            one.add(image, rebuilt, lm)
            add_sharpness(one_sharp, model, image, lm, {"rebuilt": rebuilt})
            kept.add(image, rebuilt, lm)
            kept_sharp.add(model, image, lm, {"rebuilt": rebuilt})
        clips.append((kept, kept_sharp))
    pooled, sharp = ErrorPool(), Sharpness()
    for kept, kept_sharp in clips:
        kept.add_to(pooled)
        kept_sharp.add_to(sharp)
    assert pooled.sse == one.sse and pooled.count == one.count
    assert one_sharp.frames > 10
    assert (sharp.rebuilt, sharp.original, sharp.frames) == \
        (one_sharp.rebuilt, one_sharp.original, one_sharp.frames)


# --------------------------------------------------------------------------- the commands


def test_track_of_a_corpus_writes_the_same_files_on_the_cluster(model_path, synthetic_root,
                                                                on_cluster, tmp_path, capsys):
    here = cli_json(capsys, "track", model_path, synthetic_root, "-o", tmp_path / "here")
    there = cli_json(capsys, "track", model_path, synthetic_root, "-o", tmp_path / "there",
                     "--scheduler", SPEC)
    assert on_cluster.tasks("track_one") == 4
    assert list(here["clips"]) == list(there["clips"]) == [f"syn00{i}" for i in range(4)]
    for result in (here, there):      # where each file went differs; nothing else does
        for clip in result["clips"].values():
            clip["output"] = clip["output"].rsplit("/", 1)[1]
        result["output"] = None
    assert without_timings(there) == without_timings(here)
    files = npz_arrays(tmp_path / "here")
    assert len(files) == 4 and same_arrays(npz_arrays(tmp_path / "there"), files)


def test_eval_reconstruct_is_the_same_on_the_cluster(model_path, synthetic_root, on_cluster,
                                                    capsys):
    here = cli_json(capsys, "eval", "reconstruct", model_path, synthetic_root)
    there = cli_json(capsys, "eval", "reconstruct", model_path, synthetic_root, "--scheduler", SPEC)
    assert on_cluster.tasks("reconstruct_clip") == 4 and here["clips"] == 4
    assert without_timings(there) == without_timings(here)


def test_eval_track_is_the_same_on_the_cluster(model_path, synthetic_root, on_cluster, capsys):
    here = cli_json(capsys, "eval", "track", model_path, synthetic_root, "--all")
    there = cli_json(capsys, "eval", "track", model_path, synthetic_root, "--all",
                     "--scheduler", SPEC)
    assert on_cluster.tasks("track_and_score") == 4 and here["clips"] == 4
    assert without_timings(there) == without_timings(here)


def test_eval_codec_is_the_same_on_the_cluster(model_path, synthetic_root, on_cluster, capsys):
    args = ["eval", "codec", model_path, synthetic_root, "--kbps", "2", "--all-clips"]
    here = cli_json(capsys, *args)
    there = cli_json(capsys, *args, "--scheduler", SPEC)
    assert on_cluster.tasks("codec_clip") == 4 and here["clips"] == 4
    assert without_timings(there) == without_timings(here)


@pytest.fixture(scope="module")
def labels(synthetic_root, tmp_path_factory):
    """Every third frame of the synthetic corpus, its exact landmarks."""
    folder = tmp_path_factory.mktemp("scheduler-labels")
    write_labels(folder, {(c.name, i): read_landmarks(c)[i]
                          for c in open_corpus(synthetic_root).clips for i in range(0, 30, 3)})
    return folder


# The model's own fields, and where things went: enrol's full model on a cluster is the
# out-of-core build (its PSNR compared below), in another folder.
MODEL_FIELDS = {"model", "model_id", "model_bytes", "work", "labelled_model", "held_out_psnr_db",
                "held_out_mouth_psnr_db", "held_out_eyes_psnr_db"}


def test_enrol_tracks_the_same_landmarks_on_the_cluster(synthetic_root, labels, on_cluster,
                                                        tmp_path, capsys):
    def enrol(where, *more):
        return cli_json(capsys, "enrol", synthetic_root / "video", "-o", tmp_path / where / "t.fcm",
                        "--labels", labels, *more)

    here = enrol("here")
    there = enrol("there", "--scheduler", SPEC)
    assert on_cluster.tasks("track_recording") == 4
    assert on_cluster.tasks("sample_clip") > 0          # the full build's, on the workers
    assert on_cluster.tasks("reconstruct_clip") > 0     # the held-out measure's
    for sub in ("tracked", "train/landmarks", "held-out/landmarks"):
        a = sorted((tmp_path / "here" / "t.work" / sub).glob("*.npy"))
        b = sorted((tmp_path / "there" / "t.work" / sub).glob("*.npy"))
        assert [p.name for p in a] == [p.name for p in b] and a, sub
        assert all(np.array_equal(np.load(x), np.load(y), equal_nan=True) for x, y in zip(a, b)), sub
    skip = MODEL_FIELDS | TIMINGS
    assert {k: v for k, v in there.items() if k not in skip} == \
        {k: v for k, v in here.items() if k not in skip}
    for field in ("held_out_psnr_db", "held_out_mouth_psnr_db", "held_out_eyes_psnr_db"):
        assert there[field] == pytest.approx(here[field], abs=0.05), field


def test_enrol_auto_runs_the_detector_on_each_recording_as_a_task(synthetic_root, on_cluster,
                                                                  tmp_path, capsys, monkeypatch):
    from test_enrol import fake_detector

    truth = {c.name: read_landmarks(c) for c in open_corpus(synthetic_root).clips}
    monkeypatch.setattr("facecast.enrol.detect.detect_clip", fake_detector(truth, noise=0.0))
    monkeypatch.setattr("facecast.enrol.detect.detector_version", lambda: "fake 1")

    def enrol(where, *more):
        return cli_json(capsys, "enrol", synthetic_root / "video", "-o", tmp_path / where / "t.fcm",
                        "--auto", "--auto-frames", 12, *more)

    here = enrol("here")
    there = enrol("there", "--scheduler", SPEC)
    assert on_cluster.tasks("detect_recording") == 4
    for sub in ("detected", "tracked", "train/landmarks"):
        a = sorted((tmp_path / "here" / "t.work" / sub).glob("*.npy"))
        b = sorted((tmp_path / "there" / "t.work" / sub).glob("*.npy"))
        assert [p.name for p in a] == [p.name for p in b] and a, sub
        assert all(np.array_equal(np.load(x), np.load(y), equal_nan=True) for x, y in zip(a, b)), sub
    assert there["detected_training_frames"] == here["detected_training_frames"] == 108


# --------------------------------------------------------------------------- without the extra


def test_without_the_extra_scheduler_is_one_clear_error(model_path, synthetic_root):
    code = ("import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None\n"
            "from facecast.cli.main import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", code, "eval", "reconstruct", str(model_path),
                           str(synthetic_root), "--scheduler", "local", "-q"],
                          check=False, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    expected = ("facecast: error: --scheduler needs the dask extra: pip install "
                "'facecast[dask]' (dask and distributed)")
    assert done.stderr.strip().splitlines() == [expected]
