"""``facecast batch encode`` (evaluation/batch.py, cli/batch.py).

What must hold: every ``DIR/<clip>.fcs`` is the bytes ``facecast encode MODEL CORPUS --clip
<clip>`` writes, in this process and on a Dask LocalCluster; a second run skips what is
done (and redoes a stream that is not what the manifest recorded); a clip that fails is
in the manifest with its error and in the exit status, and the others are done; a worker
killed in the middle of a batch costs nothing: the batch completes, every stream as a
clean run's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cli_helpers import run_cli
from facecast.corpus.reader import open_corpus
from facecast.evaluation.batch import MANIFEST, BatchError, batch_encode
from facecast.model.modelio import save_model

KBPS = "2"


@pytest.fixture(scope="module")
def model_path(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("batch-model") / "m.fcm"
    save_model(model, path)
    return path


@pytest.fixture(scope="module")
def single_streams(model_path, synthetic_root, tmp_path_factory):
    """What ``facecast encode --clip`` writes for every clip: {clip: bytes}."""
    folder = tmp_path_factory.mktemp("single")
    out = {}
    for clip in open_corpus(synthetic_root).clips:
        path = folder / f"{clip.name}.fcs"
        done = subprocess.run([sys.executable, "-m", "facecast", "encode", str(model_path),
                               str(synthetic_root), "--clip", clip.name, "-o", str(path),
                               "--kbps", KBPS], check=False, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
        out[clip.name] = path.read_bytes()
    return out


def streams_in(folder) -> dict[str, bytes]:
    return {p.stem: p.read_bytes() for p in sorted(folder.glob("*.fcs"))}


def test_batch_streams_are_the_single_encodes(model_path, synthetic_root, single_streams, tmp_path,
                                              capsys):
    code, _out, err = run_cli(["batch", "encode", model_path, synthetic_root, "-o", tmp_path / "b",
                               "--kbps", KBPS, "-q"], capsys)
    assert code == 0, err
    assert streams_in(tmp_path / "b") == single_streams
    manifest = json.loads((tmp_path / "b" / MANIFEST).read_text())
    assert manifest["kbps"] == 2.0 and manifest["model_id"] and manifest["summary"]["done"] == 4
    for name, entry in manifest["clips"].items():
        assert entry["status"] == "done" and entry["frames"] == 30
        assert entry["bytes"] == len(single_streams[name])
        assert 0 < entry["kbps"] < 2.0 * 1.05
        assert 20 < entry["psnr_db"] < 60


def test_a_second_run_skips_what_is_done_and_redoes_a_wrong_stream(model_path, synthetic_root,
                                                                    single_streams, tmp_path):
    first = batch_encode(model_path, synthetic_root, tmp_path, 2.0, progress=False)
    assert first["summary"]["encoded"] == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.fcs")}
    again = batch_encode(model_path, synthetic_root, tmp_path, 2.0, progress=False)
    assert again["summary"]["skipped"] == 4 and again["summary"]["encoded"] == 0
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.fcs")} == stamps
    (tmp_path / "syn001.fcs").write_bytes(b"not the stream")
    (tmp_path / "syn002.fcs").unlink()
    third = batch_encode(model_path, synthetic_root, tmp_path, 2.0, progress=False)
    assert third["summary"]["skipped"] == 2 and third["summary"]["encoded"] == 2
    assert streams_in(tmp_path) == single_streams


def test_a_folder_of_another_batch_is_refused(model_path, synthetic_root, tmp_path):
    batch_encode(model_path, synthetic_root, tmp_path, 2.0, clips=1, progress=False)
    with pytest.raises(BatchError, match="kbps"):
        batch_encode(model_path, synthetic_root, tmp_path, 3.0, clips=1, progress=False)


def test_a_failing_clip_is_reported_and_the_others_done(model_path, synthetic_root, single_streams,
                                                        tmp_path, capsys):
    corpus = tmp_path / "corpus"
    for sub in ("video", "landmarks"):
        (corpus / sub).mkdir(parents=True)
    for clip in open_corpus(synthetic_root).clips:
        (corpus / "video" / clip.video.name).symlink_to(clip.video)
        (corpus / "landmarks" / clip.landmarks.name).symlink_to(clip.landmarks)
    bad = corpus / "landmarks" / "syn002.npy"                  # 10 landmark rows too many
    bad.unlink()
    marks = np.load(open_corpus(synthetic_root).clip("syn002").landmarks)
    np.save(bad, np.concatenate([marks, marks[:10]]))
    code, _out, err = run_cli(["batch", "encode", model_path, corpus, "-o", tmp_path / "b",
                               "--kbps", KBPS, "-q"], capsys)
    assert code == 2
    assert err.strip().splitlines()[-1].startswith(f"facecast: error: {tmp_path / 'b'}/{MANIFEST}: "
                                                   "1 clip(s) failed, first syn002: CorpusError")
    manifest = json.loads((tmp_path / "b" / MANIFEST).read_text())
    assert manifest["clips"]["syn002"]["status"] == "failed"
    assert "syn002" in manifest["clips"]["syn002"]["error"]
    assert manifest["summary"] == {**manifest["summary"], "done": 3, "failed": 1}
    done = streams_in(tmp_path / "b")
    assert done == {k: v for k, v in single_streams.items() if k != "syn002"}


def test_without_the_extra_scheduler_is_one_clear_error(model_path, synthetic_root, tmp_path):
    code = ("import sys; sys.modules['dask'] = None; sys.modules['distributed'] = None\n"
            "from facecast.cli.main import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", code, "batch", "encode", str(model_path),
                           str(synthetic_root), "-o", str(tmp_path / "b"), "--kbps", KBPS,
                           "--scheduler", "local", "-q"],
                          check=False, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    expected = ("facecast: error: --scheduler needs the dask extra: pip install "
                "'facecast[dask]' (dask and distributed)")
    assert done.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "b").exists()


# --------------------------------------------------------------------------- on Dask


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of two single-threaded worker processes on 127.0.0.1."""
    pytest.importorskip("distributed")
    from facecast.model.engine import connect

    with connect("local:2") as client:
        client.wait_for_workers(2, timeout=120)
        yield client


def test_batch_on_a_local_cluster_gives_the_same_bytes(model_path, synthetic_root, single_streams,
                                                       cluster, tmp_path):
    result = batch_encode(model_path, synthetic_root, tmp_path, 2.0, client=cluster,
                          progress=False)
    assert result["summary"]["done"] == 4 and result["summary"]["workers"] == 2
    assert streams_in(tmp_path) == single_streams


def test_a_worker_killed_mid_batch_costs_nothing(model_path, synthetic_root, single_streams,
                                                 cluster, tmp_path):
    """A worker is killed (SIGKILL) while it holds a clip; Dask runs the clip again on a worker
    that lives, the batch completes, and every stream is a clean run's."""
    result, failure = {}, []

    def run():
        try:
            result.update(batch_encode(model_path, synthetic_root, tmp_path, 2.0, client=cluster,
                                       progress=False))
        except Exception as exc:  # noqa: BLE001 (reported below, not lost in the thread)
            failure.append(exc)

    pids = cluster.run(os.getpid)
    worker = threading.Thread(target=run)
    worker.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and worker.is_alive():
        busy = [addr for addr, keys in cluster.processing().items() if keys]
        if busy:
            killed = busy[0]
            os.kill(pids[killed], signal.SIGKILL)
        else:
            time.sleep(0.05)
    worker.join(timeout=600)
    assert not worker.is_alive() and not failure, failure
    assert killed is not None, "no clip was ever running: nothing was killed"
    assert result["summary"]["done"] == 4 and result["summary"]["failed"] == 0
    assert streams_in(tmp_path) == single_streams
