"""The out-of-core build (model/outofcore.py) and its Dask engine (model/engine.py).

What must hold: the out-of-core appearance model spans what the in-memory one spans
(subspace angles, variances, PSNR on held-out frames); it never holds the textures of
the whole corpus (tracemalloc, with blocks smaller than the corpus); the default build
of a small corpus is still the in-memory one, the same model; the block sums are added
in exactly dask.array's tree, so a Dask build gives the same model id as one process;
and without the dask extra ``--scheduler`` is one clear error.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_cli
from facecast.corpus.reader import Corpus, open_corpus
from facecast.evaluation.reconstruct import reconstruct
from facecast.model import build as build_module
from facecast.model import outofcore
from facecast.model.build import build_model, choose_textures
from facecast.model.modelio import save_model
from scipy.linalg import subspace_angles

from facecast.errors import ModelError


@pytest.fixture(scope="module")
def both(train_corpus):
    """The same corpus built in memory and out of core (blocks of 32 rows, so the 90 frames
    take three blocks and two tree levels)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(outofcore, "BLOCK_ROWS", 32)
    try:
        memory = build_model(train_corpus, progress=False)[0]
        disk = build_model(train_corpus, progress=False, textures="disk")[0]
    finally:
        mp.undo()
    return memory, disk


# --------------------------------------------------------------------------- the tree


def test_tree_sum_adds_in_pairs_then_pairs_of_pairs():
    # 2^53 + 1 rounds back to 2^53: the grouping decides what survives.
    big, one = np.array([2.0 ** 53]), np.array([1.0])
    items = [big, one, one, one, -big]
    got = outofcore.tree_sum(items)
    expected = ((big + one) + (one + one)) + (-big)    # pairs, then the odd one carried up
    assert got[0] == expected[0] == 2.0
    assert got[0] != (((big + one) + one) + one - big)[0]   # a running sum gives 0


@pytest.mark.parametrize("count", [1, 2, 3, 5, 8, 11])
def test_tree_sum_is_dask_arrays_sum_bit_for_bit(count):
    da = pytest.importorskip("dask.array")
    import dask

    rng = np.random.default_rng(count)
    # Wide dynamic range, so any other grouping would change low bits.
    items = [rng.standard_normal((7, 5)) * 10.0 ** rng.integers(-8, 9, size=(7, 5))
             for _ in range(count)]
    stacked = da.stack([da.from_array(x, chunks=x.shape) for x in items])
    with dask.config.set(scheduler="synchronous"):
        theirs = stacked.sum(axis=0, split_every=2).compute()
    assert np.array_equal(outofcore.tree_sum(items), theirs)
    if count >= 4:                                       # (a+b)+c is also the running sum
        running = items[0].copy()
        for x in items[1:]:
            running = running + x
        assert not np.array_equal(running, theirs)     # the check can tell orders apart


# --------------------------------------------------------------------------- the model


def test_out_of_core_spans_the_in_memory_appearance_model(both):
    memory, disk = both
    assert disk.meta["appearance_pca"]["method"] == "subspace iteration"
    assert "appearance_pca" not in memory.meta
    assert disk.t_appearance == memory.t_appearance and disk.t_combined == memory.t_combined
    k = memory.t_appearance
    angles = subspace_angles(memory.appearance_modes[:, :k].astype(np.float64),
                             disk.appearance_modes[:, :k].astype(np.float64))
    assert np.degrees(angles.max()) < 0.05
    assert np.allclose(disk.appearance_variances, memory.appearance_variances, rtol=1e-4)
    assert np.allclose(disk.appearance_mean, memory.appearance_mean, atol=1e-3)
    assert np.array_equal(disk.shape_modes, memory.shape_modes)      # the shape PCA is untouched


GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")
def test_out_of_core_rebuilds_held_out_grid_clips_as_well(monkeypatch):
    """Six GRID clips (450 frames) in blocks of 128 rows: the held-out PSNR of two other clips
    within 0.05 dB of the in-memory model's (the synthetic talker's static texture could not
    tell: half its appearance modes rebuild it as well)."""
    monkeypatch.setattr(outofcore, "BLOCK_ROWS", 128)
    corpus = open_corpus(GRID_ROOT)
    train, test = Corpus(corpus.root, corpus.clips[:6]), Corpus(corpus.root, corpus.clips[6:8])
    psnr = {t: reconstruct(build_model(train, progress=False, textures=t)[0], test,
                           progress=False)["psnr_db"] for t in ("memory", "disk")}
    assert abs(psnr["memory"] - psnr["disk"]) < 0.05, psnr


def repeated_corpus(corpus, folder, times: int):
    """``corpus``'s clips ``times`` over, as symlinks: many frames, the rank of few."""
    for sub in ("video", "landmarks"):
        (folder / sub).mkdir(parents=True)
    for k in range(times):
        for clip in corpus.clips:
            for src in (clip.video, clip.landmarks):
                (folder / src.parent.name / f"r{k:02d}_{src.name}").symlink_to(src)
    return open_corpus(folder)


def _traced_peak(corpus, textures: str):
    tracemalloc.start()
    try:
        model = build_model(corpus, progress=False, variance=0.9, textures=textures)[0]
        return tracemalloc.get_traced_memory()[1], model
    finally:
        tracemalloc.stop()


def test_out_of_core_memory_does_not_grow_with_the_textures(train_corpus, tmp_path, monkeypatch):
    """The training clips 6 and 18 times over (540 and 1,620 frames of the same rank), in
    blocks of 64 rows, a 64-frame subsample: the peak traced by numpy's allocations grows by
    a small part of what the extra frames' textures take, while the in-memory build's peak
    holds them more than once."""
    monkeypatch.setattr(outofcore, "BLOCK_ROWS", 64)
    monkeypatch.setattr(outofcore, "SUBSAMPLE", 64)
    small = repeated_corpus(train_corpus, tmp_path / "small", 6)
    large = repeated_corpus(train_corpus, tmp_path / "large", 18)
    (p_small, m_small), (p_large, m_large) = _traced_peak(small, "disk"), _traced_peak(large, "disk")
    d = 3 * m_large.reference.n_pixels
    grown = (m_large.meta["n_train"] - m_small.meta["n_train"]) * d * 4
    assert m_large.meta["n_train"] == 3 * m_small.meta["n_train"] == 18 * 90
    assert p_large - p_small < 0.2 * grown, (p_small, p_large, grown)
    p_memory, _ = _traced_peak(large, "memory")
    assert p_memory > 1.5 * m_large.meta["n_train"] * d * 4      # the check sees a matrix held


def test_out_of_core_is_deterministic_and_cleans_up(train_corpus, tmp_path):
    ids = [save_model(build_model(train_corpus, progress=False, textures="disk",
                                  scratch=tmp_path)[0], tmp_path / f"m{i}.fcm") for i in range(2)]
    assert ids[0] == ids[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m0.fcm", "m1.fcm"]   # no textures left


def test_out_of_core_centred_clips_match_in_memory(train_corpus):
    memory = build_model(train_corpus, progress=False, centre=True)[0]
    disk = build_model(train_corpus, progress=False, centre=True, textures="disk")[0]
    k = min(memory.t_appearance, disk.t_appearance)
    angles = subspace_angles(memory.appearance_modes[:, :k].astype(np.float64),
                             disk.appearance_modes[:, :k].astype(np.float64))
    assert np.degrees(angles.max()) < 0.05
    assert np.allclose(disk.appearance_variances[:k], memory.appearance_variances[:k], rtol=1e-4)


# --------------------------------------------------------------------------- the choice


def test_the_default_build_of_a_small_corpus_is_the_in_memory_one(train_corpus, model, tmp_path):
    """The model the session's fixtures build (the default arguments) is the in-memory one,
    to the byte: what every other test and `facecast enrol` rely on."""
    again = build_model(train_corpus, progress=False, textures="memory")[0]
    assert "appearance_pca" not in model.meta
    assert save_model(model, tmp_path / "a.fcm") == save_model(again, tmp_path / "b.fcm")


def test_choose_textures_keeps_memory_while_it_fits():
    d = 29046                                 # GRID's 9,682 model pixels
    four = 4 * outofcore.GIB
    assert choose_textures("auto", 7500, d, four, "auto", False) == "memory"
    assert choose_textures("auto", 90_000, d, four, "auto", False) == "disk"
    assert choose_textures("auto", 7500, d, four, "auto", True) == "disk"      # a Dask build
    with pytest.raises(ModelError, match="memory"):
        choose_textures("memory", 90_000, d, four, "auto", False)
    with pytest.raises(ModelError, match="pca"):
        choose_textures("disk", 7500, d, four, "gram", False)
    with pytest.raises(ModelError, match="scheduler"):
        choose_textures("memory", 7500, d, four, "auto", True)


def test_a_budget_too_small_even_out_of_core_is_refused_before_any_video(train_corpus, monkeypatch):
    def no_video(*a, **k):
        raise AssertionError("video decoded before the budget was checked")

    monkeypatch.setattr(build_module, "sample_appearance", no_video)
    monkeypatch.setattr(outofcore, "sample_clip", no_video)
    with pytest.raises(ModelError, match="memory"):
        build_model(train_corpus, progress=False, memory=300 << 20)


@pytest.mark.parametrize("text, value", [("4G", 4 << 30), ("512M", 512 << 20), ("1.5g", 3 << 29),
                                         ("6GiB", 6 << 30)])
def test_parse_size(text, value):
    assert outofcore.parse_size(text) == value


@pytest.mark.parametrize("text", ["4Q", "", "-1G", "10M"])
def test_parse_size_refuses(text):
    with pytest.raises(ModelError, match="memory"):
        outofcore.parse_size(text)


# --------------------------------------------------------------------------- Dask


_SAME_ON_DASK = """
import json, sys
from facecast.corpus.reader import open_corpus
from facecast.model import outofcore
from facecast.model.build import build_model
from facecast.model.engine import dask_runner
from facecast.model.modelio import save_model
from facecast.corpus.reader import Corpus, open_corpus

def main():
    # 120 frames in 8 blocks and 4 clips: sums of 4 and more, whose order a wrong tree changes
    outofcore.BLOCK_ROWS = 16
    corpus = open_corpus(sys.argv[1])
    out = {"local": save_model(build_model(corpus, progress=False, textures="disk")[0],
                               sys.argv[2] + "/local.fcm")}
    for spec in ("local:2", "local:1"):
        with dask_runner(spec) as runner:
            model = build_model(corpus, progress=False, runner=runner, scratch=sys.argv[2])[0]
        out[spec] = save_model(model, sys.argv[2] + "/" + spec.replace(":", "") + ".fcm")
    print(json.dumps(out))

if __name__ == "__main__":
    main()
"""


def test_a_dask_build_is_the_one_process_build(synthetic_root, tmp_path):
    """Same model id in one process and on LocalClusters of 2 and 1 workers. The BLAS runs one
    thread in all of them (Dask's workers always do): its results depend on its thread count."""
    pytest.importorskip("distributed")
    script = tmp_path / "same.py"
    script.write_text(_SAME_ON_DASK)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, str(script), str(synthetic_root), str(tmp_path)],
                          check=False, capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    ids = json.loads(done.stdout.strip().splitlines()[-1])
    assert ids["local"] == ids["local:2"] == ids["local:1"], ids


_NO_DASK = """
import sys
sys.modules["dask"] = None            # as if the extra were not installed
sys.modules["distributed"] = None
from facecast.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def test_scheduler_without_the_extra_is_one_clear_error(synthetic_root, tmp_path):
    done = subprocess.run([sys.executable, "-c", _NO_DASK, "build", str(synthetic_root), "-o",
                           str(tmp_path / "m.fcm"), "--scheduler", "local", "-q"],
                          check=False, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    expected = ("facecast: error: --scheduler needs the dask extra: pip install "
                "'facecast[dask]' (dask and distributed)")
    assert done.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "m.fcm").exists()


def test_a_bad_scheduler_is_named(synthetic_root, tmp_path, capsys):
    pytest.importorskip("distributed")
    code, _, err = run_cli(["build", synthetic_root, "-o", tmp_path / "m.fcm", "--scheduler",
                            "local:0", "-q"], capsys)
    assert code == 2 and "local:0" in err and len(err.strip().splitlines()) == 1


_DASK_UNLOADED = """
import json, sys
from facecast.cli.main import make_parser
from facecast.corpus.reader import Corpus, open_corpus
from facecast.model.build import build_model
make_parser()
corpus = open_corpus(sys.argv[1])
build_model(Corpus(corpus.root, corpus.clips[:2]), progress=False, textures="disk")
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed"))))
"""


def test_the_cli_and_a_one_process_build_never_import_dask(synthetic_root):
    done = subprocess.run([sys.executable, "-c", _DASK_UNLOADED, str(synthetic_root)],
                          check=False, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout) == []
