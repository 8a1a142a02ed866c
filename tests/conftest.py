"""Shared fixtures: one synthetic corpus per session, and models built from it once each."""

from __future__ import annotations

from pathlib import Path

import pytest

from facecast.model.build import build_model
from facecast.corpus.reader import Corpus, open_corpus
from facecast.plugins.reference import ReferenceShape
from facecast.plugins.registry import Registry
from facecast.corpus.synthetic import write_synthetic_corpus

# Real data, read in place (never copied): ../shared/data/grid-s1 beside the checkout.
GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"

N_CLIPS, N_FRAMES = 4, 30
N_TRAIN_CLIPS = 3   # syn000..syn002 train; syn003 is held out


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """The synthetic talker corpus on disk: 4 clips of 30 frames, lossless."""
    root = tmp_path_factory.mktemp("synthetic-corpus")
    return write_synthetic_corpus(root, n_clips=N_CLIPS, n_frames=N_FRAMES, progress=False)


@pytest.fixture(scope="session")
def synthetic_corpus(synthetic_root) -> Corpus:
    return open_corpus(synthetic_root)


@pytest.fixture(scope="session")
def train_corpus(synthetic_corpus) -> Corpus:
    return Corpus(synthetic_corpus.root, synthetic_corpus.clips[:N_TRAIN_CLIPS])


@pytest.fixture(scope="session")
def held_out_corpus(synthetic_corpus) -> Corpus:
    return Corpus(synthetic_corpus.root, synthetic_corpus.clips[N_TRAIN_CLIPS:])


@pytest.fixture(scope="session")
def build(train_corpus):
    """``build(variance, sub_variance=None, reference="mean")``: a model of the training clips, cached."""
    cache = {}

    def _build(variance: float = 0.95, sub_variance: float | None = None,
               reference: str = "mean"):
        key = (variance, sub_variance, reference)
        if key not in cache:
            cache[key] = build_model(train_corpus, variance=variance, sub_variance=sub_variance,
                                     reference=reference, progress=False)[0]
        return cache[key]

    return _build


@pytest.fixture(scope="session")
def full_model(build):
    """Every mode of every PCA kept: reconstructs its training frames."""
    return build(1.0, 1.0)


@pytest.fixture(scope="session")
def model(build):
    """The default model (95 % of the variance)."""
    return build(0.95)


@pytest.fixture()
def fresh_registry() -> Registry:
    """An empty reference-shape registry on a group no installed package uses."""
    return Registry("reference shape", ReferenceShape, "facecast.tests.reference_shapes")


@pytest.fixture(scope="module")
def perceptual_study(tmp_path_factory, full_model, synthetic_root):
    """A perceptual study (tests t1, t2, one clip, three levels) served on 127.0.0.1:
    (study, port), one per test module."""
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual import store
    from facecast.perceptual.media import prepare_media
    from facecast.perceptual.movies import parse_tests
    from facecast.perceptual.server import Study, serve_in_thread

    folder = tmp_path_factory.mktemp("perceptual-study")
    specs = parse_tests(["t1", "t2"], full_model)
    db = folder / "answers.sqlite"
    conn = store.connect(db)
    store.init_study(conn, [{"key": s.key, "label": s.label(full_model), "kind": s.kind,
                             "value": s.value} for s in specs], {"model_id": full_model.model_id})
    conn.close()
    catalogue = prepare_media(full_model, open_corpus(synthetic_root), specs, ["gaussian_blur"],
                              folder / "media", n_clips=1, n_levels=3, max_frames=4, progress=False)
    study = Study(db, folder / "media", catalogue, ["gaussian_blur"], repetitions=3)
    server, _ = serve_in_thread(study, 0)
    yield study, server.server_port
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def model_file(model, tmp_path_factory):
    """The default model saved to a file, one per test module."""
    from facecast.model.modelio import save_model
    path = tmp_path_factory.mktemp("model") / "talker.fcm"
    save_model(model, path)
    return path


@pytest.fixture(scope="module")
def loaded(model_file):
    """The default model as read back from its file (with its model id)."""
    from facecast.model.modelio import load_model
    return load_model(model_file)
