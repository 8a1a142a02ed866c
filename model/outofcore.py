"""The appearance model without holding the textures: spilled to disk, PCA by passes.

The in-memory build keeps every training texture in one (n, 3N) float32 matrix, and
its PCA copies it once more: about 0.3 MB a GRID frame, 29 GB for an hour of video.
Here each clip's textures are written to a scratch file as they are sampled (one
clip decoded at a time, never more than one frame of it held), and the appearance
PCA reads them back in blocks of ``BLOCK_ROWS`` rows, a few passes in all:

1. a Gram PCA of a random 1,500-frame subsample gives the rank to aim for and the
   starting basis (the in-memory randomised PCA guesses its rank the same way);
2. each pass is one step of subspace iteration on the covariance: ``Z = X^T (X Q)``
   summed block by block, ``Q <- orth(Z)``; the same pass gives the Rayleigh-Ritz
   estimate of the leading modes in the current ``Q`` (``Q^T Z``), and ``X Q``, from
   which every frame's weights ``b_a`` follow without another pass;
3. the rank grows (as the in-memory randomised PCA's does) until the modes kept
   cover the variance asked for.

Memory is then one block, the d-by-s basis and its partial sums, and the per-frame
vectors (landmarks, ``X Q``, ``b``), about 5 KB a frame instead of 300 KB.

What makes a model the same wherever it is built: the blocks are fixed (``BLOCK_ROWS``
rows, whatever the memory or the workers), each block's products are float32 and their
sums float64, which for such terms is nearly always exact in any order, and the sums
are added in a fixed binary tree (``tree_sum``), the one dask.array's
``sum(split_every=2)`` builds, so that a build on a Dask cluster (model/engine.py) adds
the same numbers in the same order as one in this process. What can still change the
bits is the BLAS: OpenBLAS's products differ in their last bits with its thread count
(Dask's workers run one thread; so must the one process, ``OPENBLAS_NUM_THREADS=1``,
for the same model id).

References
----------
Halko, Martinsson and Tropp, "Finding structure with randomness", SIAM Review 53(2),
2011 (section 4.5, subspace iteration; section 5.5, single-pass estimates).
Golub and Van Loan, "Matrix Computations", 4th ed., section 8.3.7 (orthogonal iteration).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facecast.corpus.reader import Clip, Corpus, iter_labelled_frames
from facecast.model.pca import PCA, modes_for, pca_gram
from facecast.model.pointsets import take_points
from facecast.model.warp import ReferenceFrame, sample_frame

from facecast.errors import ModelError
from facecast.progress import Progress

# Rows of textures per block of a pass. Fixed, whatever the memory or the workers, so
# that the sums (and so the model) come out the same however the work is spread.
BLOCK_ROWS = 1024
# Fan-in of the tree the block sums are added in (dask.array's split_every).
SPLIT_EVERY = 2
# Subspace-iteration passes from the subsample's basis before the variance is checked
# (benchmarks/bench_build_memory.py measured 2, 3 and 4 against the in-memory build).
PASSES = 3
# Frames of the subsample whose Gram PCA sets the rank and the starting basis.
SUBSAMPLE = 1500
# Extra basis columns beyond the modes aimed for (Halko et al.'s oversampling p).
OVERSAMPLE = 16
# Headroom for the filesystem beside the textures, on top of their own bytes.
DISK_SLACK = 1 << 30


# --------------------------------------------------------------------------- the tree


def tree_sum(items: Iterable[np.ndarray]) -> np.ndarray:
    """The sum of ``items`` in dask.array's reduction tree with ``split_every=2``.

    Consecutive pairs are added, then consecutive pairs of those, and so on, an odd
    one out carried up alone; at most one partial sum per level is held, so the memory
    is log2(items) arrays. Float addition is not associative: this order, not any
    other, is what a Dask build computes (``engine.DaskRunner``)."""
    levels: list[np.ndarray | None] = []
    count = 0
    for item in items:
        count += 1
        level = 0
        while level < len(levels) and levels[level] is not None:
            item = levels[level] + item       # left operand first, as in dask's np.sum of a pair
            levels[level] = None
            level += 1
        if level == len(levels):
            levels.append(None)
        levels[level] = item
    if not count:
        raise ModelError("tree_sum: nothing to add")
    # Flush: what is left at each level is the tail of that level, carried up in order.
    carry = None
    for pending in levels:
        if pending is None:
            continue
        carry = pending if carry is None else pending + carry
    return carry


# --------------------------------------------------------------------------- the files


@dataclass(frozen=True)
class ClipJob:
    """One clip's sampling: its frames, in order, into ``path`` (float32 rows, 3N each)."""

    clip: Clip
    root: str
    frames: tuple[int, ...]
    path: str
    points: tuple[int, ...] | None


def sample_clip(job: ClipJob, ref: ReferenceFrame) -> np.ndarray:
    """Sample one clip's training frames into its scratch file; the sum of its rows, float64.

    The rows go to a temporary name renamed into place at the end, so a task that is
    retried (a worker lost mid-clip) starts again from nothing and never leaves half a
    file under the name a pass reads."""
    total = np.zeros(3 * ref.n_pixels, np.float64)
    expected = iter(job.frames)
    done = 0
    tmp = f"{job.path}.{os.getpid()}.part"
    corpus = Corpus(Path(job.root), (job.clip,))
    with open(tmp, "wb") as out:
        for name, index, image, landmarks in iter_labelled_frames(
                corpus, progress=False, frames=[(job.clip.name, i) for i in job.frames]):
            if index != next(expected, None):
                raise ModelError(f"{job.clip.video}: frame {index} was not in the landmark pass")
            row = sample_frame(ref, image, take_points(job.points, landmarks, name)).ravel()
            total += row
            out.write(row.tobytes())
            done += 1
    if done != len(job.frames):
        raise ModelError(f"{job.clip.video}: decoded {done} frames, the landmarks promised "
                         f"{len(job.frames)}")
    os.replace(tmp, job.path)
    return total


@dataclass(frozen=True)
class TextureFiles:
    """The spilled textures: one float32 file per clip, ``rows[i]`` rows of ``width`` values."""

    paths: tuple[str, ...]
    rows: tuple[int, ...]
    width: int

    @property
    def n(self) -> int:
        return int(sum(self.rows))

    def blocks(self) -> list[tuple[int, int]]:
        """(start, stop) of every pass block, BLOCK_ROWS rows each, the last one shorter."""
        return [(s, min(s + BLOCK_ROWS, self.n)) for s in range(0, self.n, BLOCK_ROWS)]

    def clip_of_rows(self, start: int, stop: int) -> np.ndarray:
        """The clip (index into ``paths``) of each row in [start, stop)."""
        ends = np.cumsum(self.rows)
        return np.searchsorted(ends, np.arange(start, stop), side="right")

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) as one (stop - start, width) float32 array, read (not mapped),
        so the pages of the files never count against this process."""
        out = np.empty((stop - start, self.width), np.float32)
        first = 0
        at = 0
        for path, rows in zip(self.paths, self.rows):
            lo, hi = max(start, first), min(stop, first + rows)
            if lo < hi:
                with open(path, "rb") as f:
                    f.seek((lo - first) * self.width * 4)
                    view = memoryview(out[at:at + hi - lo]).cast("B")
                    if f.readinto(view) != len(view):
                        raise ModelError(f"{path}: texture file shorter than its {rows} rows")
                at += hi - lo
            first += rows
            if first >= stop:
                break
        return out

    def read_rows(self, rows: np.ndarray) -> np.ndarray:
        """The given rows (sorted), one read each."""
        out = np.empty((len(rows), self.width), np.float32)
        for k, r in enumerate(rows):
            out[k] = self.read(int(r), int(r) + 1)[0]
        return out


@dataclass(frozen=True)
class Centring:
    """How a block of raw textures becomes the PCA's centred data, exactly as the in-memory
    build prepares its matrix: owned pixels pulled to their mean (segments.release_owned_pixels),
    each clip moved to the overall mean (build.centre_clips, ``centre``), then the mean removed."""

    mean: np.ndarray                    # (d,) float32: what is subtracted (the clip's if centred)
    release_cols: np.ndarray | None     # columns of owned pixels
    release_keep: np.ndarray | None     # float32 (len(cols),): 1 - ownership
    release_mean: np.ndarray | None     # float32 (len(cols),): the raw mean there
    clip_means: np.ndarray | None       # (clips, d) float32: each clip's mean after release

    def apply(self, files: TextureFiles, start: int, stop: int, x: np.ndarray) -> np.ndarray:
        """``x`` (rows start..stop, raw) centred, in place."""
        if self.release_cols is not None:
            cols = self.release_cols
            x[:, cols] = self.release_mean + self.release_keep * (x[:, cols] - self.release_mean)
        if self.clip_means is None:
            x -= self.mean
        else:
            x -= self.clip_means[files.clip_of_rows(start, stop)]
        return x


def make_centring(files: TextureFiles, clip_sums: Sequence[np.ndarray] | None, total: np.ndarray,
                  owned: np.ndarray | None, centre: bool) -> tuple[Centring, np.ndarray]:
    """(the Centring, the model's mean texture float64) from the sums of the sampling pass."""
    mean = total / files.n
    cols = keep = at = None
    if owned is not None:
        keep_all = np.repeat(1.0 - owned, 3)
        cols = np.flatnonzero(keep_all < 1.0)
        keep = keep_all[cols].astype(np.float32)
        at = mean[cols].astype(np.float32)
    clip_means = None
    if centre:
        clip_means = np.stack([s / r for s, r in zip(clip_sums, files.rows)]).astype(np.float32)
        if cols is not None:
            clip_means[:, cols] = at + keep * (clip_means[:, cols] - at)
    # After release and clip centring the data's mean is still the raw mean (both maps
    # keep it), so it is the model's mean either way.
    return Centring(mean.astype(np.float32), cols, keep, at, clip_means), mean


def centred_block(files: TextureFiles, centring: Centring, start: int, stop: int) -> np.ndarray:
    return centring.apply(files, start, stop, files.read(start, stop))


def block_pass(files: TextureFiles, centring: Centring, start: int, stop: int,
               q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One block's share of a pass: (X^T X Q float64 (d, s), X Q float32 (rows, s),
    [sum of squares]) of the centred rows [start, stop)."""
    x = centred_block(files, centring, start, stop)
    y = x @ q
    z = (x.T @ y).astype(np.float64)
    sq = np.array([np.einsum("ij,ij->", x, x, dtype=np.float64)])
    return z, y, sq


# --------------------------------------------------------------------------- runners


class LocalRunner:
    """Runs the sampling and the passes in this process, one clip and one block at a time."""

    workers = 1

    def sample(self, jobs: Sequence[ClipJob], ref: ReferenceFrame, progress: bool,
               keep: bool) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """Sample every clip: (the sum of all rows, in ``tree_sum``'s order over the clips;
        each clip's row sum if ``keep``, else None, so only log2(clips) sums are held)."""
        kept: list[np.ndarray] = []

        def clip_sums(bar):
            for job in jobs:
                s = sample_clip(job, ref)
                bar.update(len(job.frames))
                if keep:
                    kept.append(s)
                yield s

        with Progress("sampling textures", total=sum(len(j.frames) for j in jobs),
                      enabled=progress) as bar:
            total = tree_sum(clip_sums(bar))
        return total, (kept if keep else None)

    def run_pass(self, files: TextureFiles, centring: Centring,
                 q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(X^T X Q, X Q, sum of squares) over every block, the sums in ``tree_sum``'s order."""
        # One (n, s) array filled block by block: a list of block results joined at the end
        # would hold it twice, and leave the heap fragmented by a hundred 2 MB pieces.
        y = np.empty((files.n, q.shape[1]), np.float32)
        sqs = []

        def block_sums():
            for start, stop in files.blocks():
                z, y[start:stop], sq = block_pass(files, centring, start, stop, q)
                sqs.append(sq)
                yield z

        z = tree_sum(block_sums())
        return z, y, float(tree_sum(sqs)[0])


# --------------------------------------------------------------------------- the PCA


def _orth(a: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(a)
    return q


def stream_pca(files: TextureFiles, centring: Centring, mean: np.ndarray, runner,
               variance: float | None, count: int | None, seed: int = 0,
               passes: int | None = None, bar: Progress | None = None) -> tuple[PCA, np.ndarray, int]:
    """(the PCA, b float64 (n, k) of every row, passes made) of the centred spilled textures.

    Subspace iteration started from the subsample's Gram PCA; every pass gives the
    Rayleigh-Ritz modes of the basis it was given, and ``passes`` are made before the
    first check that the modes cover ``variance``; short of it the rank grows by half
    (with fresh random columns) and passes go on."""
    n, d = files.n, files.width
    passes = PASSES if passes is None else passes     # read now: a benchmark may set PASSES
    limit = min(n, d)
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(n, min(n, SUBSAMPLE), replace=False))
    sub_x = files.read_rows(rows)
    for k, r in enumerate(rows):                          # centred like any block
        centring.apply(files, int(r), int(r) + 1, sub_x[k:k + 1])
    sub = pca_gram(sub_x, variance, count)
    del sub_x
    # As the in-memory randomised PCA: a subsample needs fewer modes than the whole set
    # for the same fraction (Figure 1), so aim half as high again.
    k = min(count if count is not None else int(1.5 * sub.components.shape[1]) + OVERSAMPLE, limit)
    s = min(k + OVERSAMPLE, limit)
    start = sub.components[:, :s]
    if start.shape[1] < s:
        start = np.concatenate([start, rng.standard_normal((d, s - start.shape[1]))], axis=1)
    q = _orth(start).astype(np.float32)
    made = 0
    while True:
        z, y, sq = runner.run_pass(files, centring, q)
        made += 1
        if bar:
            bar.update()
        total = sq / max(n - 1, 1)
        h = q.astype(np.float64).T @ z
        vals, w = np.linalg.eigh((h + h.T) / 2)
        vals, w = np.maximum(vals[::-1], 0.0) / max(n - 1, 1), w[:, ::-1]
        covered = vals[:k].sum() / total if total > 0 else 1.0
        enough = made >= passes and (
            (count is not None and k >= min(count, limit))
            or (count is None and variance is not None and covered >= variance))
        if enough or (made >= passes and s >= limit):
            kept = modes_for(vals[:k], float(total), variance, count)
            components = q.astype(np.float64) @ w[:, :kept]
            # b = X V = (X Q) W, column for column, in blocks (no second (n, s) float64 copy)
            b = np.empty((n, kept), np.float64)
            for lo in range(0, n, BLOCK_ROWS):
                b[lo:lo + BLOCK_ROWS] = y[lo:lo + BLOCK_ROWS].astype(np.float64) @ w[:, :kept]
            return PCA(mean, np.ascontiguousarray(components), vals[:kept], float(total)), b, made
        if made >= passes:
            k = min(int(1.5 * k) + OVERSAMPLE, limit)
            s_new = min(k + OVERSAMPLE, limit)
            extra = rng.standard_normal((d, s_new - z.shape[1]))
            q = _orth(np.concatenate([z / np.linalg.norm(z, axis=0).clip(1e-300), extra],
                                     axis=1)).astype(np.float32)
            s = s_new
        else:
            q = _orth(z).astype(np.float32)
        y = z = None                   # the next pass makes its own: never two held at once


# --------------------------------------------------------------------------- memory


GIB = 1 << 30
# Below this no build starts (the interpreter and its libraries take most of it).
MIN_MEMORY = 512 << 20


def parse_size(text: str) -> int:
    """Bytes of ``"4G"``, ``"512M"``, ``"1.5G"``, ``"4096"`` (K, M, G, T: powers of 1024)."""
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    scale = units.get(t[-1:], None) if t else None
    number = t[:-1] if scale else t
    try:
        value = float(number) * (scale or 1)
    except ValueError:
        raise ModelError(f"memory: expected a size such as 4G or 512M, got {text!r}") from None
    if not value >= MIN_MEMORY:
        raise ModelError(f"memory: {text!r} is below the {describe(MIN_MEMORY)} a build needs "
                         "to start")
    return int(value)


# What a build holds besides the textures, measured with benchmarks/bench_build_memory.py:
# the interpreter, numpy, OpenCV and PyAV with a clip open.
BASE_BYTES = 400 << 20
# In memory, per frame and texture value: the matrix, its centred copy in the PCA, and the
# randomised PCA's temporaries (0.30 MB a GRID frame measured at 7,500 and 15,000 frames).
IN_MEMORY_BYTES_PER_VALUE = 10.5
# Per frame, besides its texture: landmarks, aligned shapes, b_s, poses (float64).
PER_FRAME_BYTES = 4096


def in_memory_bytes(n: int, d: int) -> int:
    """Peak bytes of the in-memory build of ``n`` frames of ``d`` texture values."""
    return int(BASE_BYTES + n * (d * IN_MEMORY_BYTES_PER_VALUE + PER_FRAME_BYTES))


def out_of_core_bytes(n: int, d: int, s: int, clips: int, centre: bool) -> int:
    """Peak bytes of the out-of-core build with a basis of ``s`` columns.

    One block read and centred, with its products; the basis (float32 and float64),
    its partial sums held by the tree (one per level, float64); the subsample; and per
    frame X Q (float32), b and the combined PCA's copy of it (float64)."""
    blocks = max(1, -(-n // BLOCK_ROWS))
    depth = int(np.ceil(np.log2(blocks))) + 1
    block = BLOCK_ROWS * d * 4 * 2 + BLOCK_ROWS * s * 4
    basis = d * s * (4 + 8 + 8) + depth * d * s * 8
    subsample = min(n, SUBSAMPLE) * d * 4 * 2 + min(n, SUBSAMPLE) ** 2 * 8
    per_frame = n * (PER_FRAME_BYTES + s * 4 + 2 * s * 8)
    centred = clips * d * 4 if centre else 0
    return int(BASE_BYTES + block + max(basis, subsample) + per_frame + centred)


def describe(nbytes: float) -> str:
    return f"{nbytes / GIB:.1f}G" if nbytes >= GIB / 10 else f"{nbytes / (1 << 20):.0f}M"


# --------------------------------------------------------------------------- scratch


@contextmanager
def scratch_folder(parent: str | os.PathLike | None, need: int):
    """A fresh folder for the textures under ``parent`` (the system's temporary folder if
    None), refused before anything is sampled if the disk cannot hold ``need`` bytes;
    removed afterwards, whatever happened."""
    parent = Path(parent) if parent is not None else Path(tempfile.gettempdir())
    try:
        free = shutil.disk_usage(parent).free
    except OSError as exc:
        raise ModelError(f"{parent}: cannot use as scratch for the textures: "
                         f"{exc.strerror or exc}") from None
    if free < need + DISK_SLACK:
        raise ModelError(f"{parent}: the textures need {describe(need)} of scratch space and "
                         f"{describe(free)} is free; give another folder (--scratch)")
    folder = Path(tempfile.mkdtemp(prefix=".facecast-textures-", dir=parent))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# --------------------------------------------------------------------------- the build's step


def appearance_out_of_core(corpus: Corpus, ref: ReferenceFrame, frames: Sequence[tuple[str, int]],
                           owned: np.ndarray | None, centre: bool, points, variance: float,
                           runner, scratch, progress: bool,
                           passes: int | None = None) -> tuple[PCA, np.ndarray, dict]:
    """The build's appearance step out of core: (the PCA, b_a (n, t_a) float64, what was done).

    ``frames`` are the training frames in corpus order (clip by clip), as the landmark
    pass found them."""
    d = 3 * ref.n_pixels
    by_clip: dict[str, list[int]] = {}
    for name, index in frames:
        by_clip.setdefault(name, []).append(index)
    clips = [c for c in corpus.clips if c.name in by_clip]
    with scratch_folder(scratch, len(frames) * d * 4) as folder:
        jobs = [ClipJob(c, str(corpus.root), tuple(by_clip[c.name]), str(folder / f"{i:06d}.f32"),
                        points) for i, c in enumerate(clips)]
        total, sums = runner.sample(jobs, ref, progress, keep=centre)
        files = TextureFiles(tuple(j.path for j in jobs), tuple(len(j.frames) for j in jobs), d)
        centring, mean = make_centring(files, sums, total, owned, centre)
        del sums
        with Progress("appearance PCA (out of core)", enabled=progress) as bar:
            app_pca, b_a, made = stream_pca(files, centring, mean, runner, variance, None,
                                            passes=passes, bar=bar)
    return app_pca, b_a, {"method": "subspace iteration", "passes": made, "block_rows": BLOCK_ROWS}


def check_out_of_core_fits(n: int, d: int, clips: int, centre: bool, memory: int,
                           guess_modes: int = 600) -> None:
    """A clear error before any work if even the out-of-core build cannot fit ``memory``
    (its per-frame vectors grow with the corpus, 100 times slower than the textures)."""
    need = out_of_core_bytes(n, d, guess_modes, clips, centre)
    if need > memory:
        raise ModelError(f"memory: {n} frames need about {describe(need)} even out of core "
                         f"(the per-frame vectors), over the budget of {describe(memory)}; "
                         "raise --memory")

