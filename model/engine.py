"""Dask as the engine beyond one process: the ``dask`` extra (dask and distributed).

``connect("local")`` starts a ``distributed.LocalCluster`` on this machine (one
single-threaded worker process per core, or ``local:N`` workers, bound to 127.0.0.1,
no dashboard); ``connect("tcp://host:port")`` joins a running dask.distributed
scheduler. Work goes to it as Dask tasks, and Dask does the scheduling, the moving
of data and the retrying of tasks whose worker died: there is no pool, queue or
retry loop of our own.

``DaskRunner`` runs the out-of-core build's two kinds of work (model/outofcore.py):
the per-clip texture sampling, one task per clip, and each PCA pass, one task per
block whose sums are added by ``dask.array``'s ``sum(split_every=2)``, the tree that
``outofcore.tree_sum`` follows in one process, so both give the same model.

``in_order`` is the one way the per-clip commands (``track``, ``enrol``'s tracking, ``eval
reconstruct|track|codec``) run their clips: each clip's work is a function of a job (a
frozen dataclass of paths and numbers) and of objects every clip shares (the model, the
tracker's fitting constants), called here one clip after another, or submitted as one
Dask task per clip with the shared objects scattered once to every worker. Either way the
results come back in clip order, so the caller pools them exactly as one process does.

Nothing here imports dask until it is called: the decoder, the base commands and a
build in one process never load it.

What runs where, and what is trusted: the workers read the corpus and write the
textures at the paths this machine gives them (a shared filesystem on a cluster),
and tasks travel to them as Python code (cloudpickle), as in any Dask deployment:
join only a scheduler you run yourself.
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager

import numpy as np

from facecast.errors import FacecastError
from facecast.progress import Progress

# How many times Dask runs a task again after its worker died (then the error is ours).
RETRIES = 3
# Seconds to wait for a scheduler named by address, and for a local cluster to start.
CONNECT_TIMEOUT = 30


class SchedulerError(FacecastError, ValueError):
    """``--scheduler`` cannot be used: the dask extra is missing, or the scheduler is not there."""


EXTRA = ("--scheduler needs the dask extra: pip install 'facecast[dask]' "
         "(dask and distributed)")


def _distributed():
    """The distributed module, or a clear error naming the extra."""
    try:
        import dask.array  # noqa: F401  (the array reductions of the passes)
        import distributed
    except ImportError:
        raise SchedulerError(EXTRA) from None
    return distributed


def parse_scheduler(spec: str) -> tuple[str, int | None]:
    """("local", workers or None) or ("address", None) from ``local``, ``local:N`` or an address."""
    if spec == "local":
        return "local", None
    if spec.startswith("local:"):
        text = spec.split(":", 1)[1]
        if not text.isdigit() or not 1 <= int(text) <= 256:
            raise SchedulerError(f"scheduler: {spec!r}: local:N wants 1 to 256 workers")
        return "local", int(text)
    if "://" not in spec and ":" not in spec:
        raise SchedulerError(f"scheduler: {spec!r}: expected local, local:N or a scheduler "
                             "address such as tcp://10.0.0.5:8786")
    return "address", None


@contextmanager
def connect(spec: str, worker_memory: int | None = None):
    """A ``distributed.Client`` for ``spec`` (``parse_scheduler``); the local cluster, if this
    started one, is shut down on leaving."""
    kind, workers = parse_scheduler(spec)
    distributed = _distributed()
    if kind == "local":
        try:
            cluster = distributed.LocalCluster(
                n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR,
                memory_limit=worker_memory if worker_memory else "auto")
        except (OSError, RuntimeError, TimeoutError) as exc:
            raise SchedulerError(f"scheduler: cannot start a local cluster: {exc}") from None
        try:
            with distributed.Client(cluster, timeout=CONNECT_TIMEOUT) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = distributed.Client(spec, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"scheduler: cannot reach {spec}: {exc}") from None
    with client:
        yield client


@contextmanager
def dask_runner(spec: str, worker_memory: int | None = None):
    """A ``DaskRunner`` on ``spec`` (``connect``), for ``build_model(runner=...)``."""
    with connect(spec, worker_memory) as client:
        yield DaskRunner(client)


def in_order(work, jobs, shared: tuple = (), client=None, retries: int = RETRIES):
    """Yield ``work(job, *shared)`` for each of ``jobs``, in the order of ``jobs``.

    Without ``client``: called here, one job after another (the one-process path, nothing
    of Dask loaded). With a ``distributed.Client``: one task per job, retried by Dask
    ``retries`` times if its worker dies; ``shared`` (the model...) is sent once to each
    worker instead of once per task. A job's own error is raised here, as in one process,
    and the tasks not yet gathered are cancelled."""
    if client is None:
        for job in jobs:
            yield work(job, *shared)
        return
    # hash=False: tokenising a model's arrays to name them costs more than sending them.
    held = [client.scatter(obj, broadcast=True, hash=False) for obj in shared]
    pending = [client.submit(work, job, *held, retries=retries, pure=False) for job in jobs]
    try:
        while pending:
            future = pending.pop(0)
            result = future.result()
            future.release()        # the worker may drop the result now
            yield result
    finally:
        if pending:                 # an error, or the caller stopped: no work for nothing
            client.cancel(pending)


class FrameErrors:
    """One clip's additions to an ``ErrorPool``, frame by frame, for a clip run as a task.

    Floating-point addition is not associative: a clip's subtotal added to the pool of
    all clips need not give the bits of one process adding frame after frame. So a clip
    keeps each frame's sums (a fresh pool's, exact: 0.0 + x is x) and ``add_to`` adds them
    to the pool of all clips in the order one process does."""

    def __init__(self):
        self.rows: list[tuple[dict, dict]] = []      # (sse, count) by region, per frame

    def add(self, original, rebuilt, landmarks) -> None:
        from facecast.model.regions import ErrorPool

        one = ErrorPool()
        one.add(original, rebuilt, landmarks)
        self.rows.append((one.sse, one.count))

    def add_to(self, pool) -> None:
        for sse, count in self.rows:
            for region in sse:
                pool.sse[region] += sse[region]
                pool.count[region] += count[region]


def worker_count(client) -> int:
    return len(client.scheduler_info().get("workers", {}))


class DaskRunner:
    """The out-of-core build's sampling and passes as Dask tasks (see the module's docstring)."""

    def __init__(self, client, retries: int = RETRIES):
        self.client = client
        self.retries = retries
        self.workers = worker_count(client)
        self._centring = None     # (the Centring given, its future on the workers)

    def sample(self, jobs, ref, progress: bool,
               keep: bool) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """Sample every clip on the workers: (the sum of all rows, each clip's row sum if ``keep``).

        The sum is dask.array's tree over the clips, added on the workers."""
        import dask
        import dask.array as da
        from distributed import as_completed, futures_of
        from facecast.model.outofcore import sample_clip

        ref_f = self.client.scatter(ref, broadcast=True)
        tasks = [dask.delayed(sample_clip, pure=False)(job, ref_f) for job in jobs]
        held = self.client.persist(tasks, retries=self.retries)
        futures = [futures_of(h)[0] for h in held]
        frames = {f.key: len(j.frames) for f, j in zip(futures, jobs)}
        with Progress("sampling textures", total=sum(frames.values()), enabled=progress) as bar:
            for future in as_completed(futures):
                if future.status == "error":
                    future.result()           # the task's own error, once its retries are spent
                bar.update(frames[future.key])
        d = 3 * ref.n_pixels
        parts = da.stack([da.from_delayed(h, (d,), np.float64) for h in held])
        total = np.asarray(self.client.compute(parts.sum(axis=0, split_every=2),
                                               retries=self.retries).result())
        sums = list(self.client.gather(futures)) if keep else None
        del held, futures
        return total, sums

    def run_pass(self, files, centring, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """One pass, a task per block; (X^T X Q, X Q, sum of squares) as ``LocalRunner``'s."""
        import dask
        import dask.array as da
        from facecast.model.outofcore import block_pass

        if self._centring is None or self._centring[0] is not centring:
            self._centring = (centring, self.client.scatter(centring, broadcast=True))
        c_f = self._centring[1]
        q_f = self.client.scatter(q, broadcast=True)
        d, s = q.shape
        zs, ys, sqs = [], [], []
        for start, stop in files.blocks():
            z, y, sq = dask.delayed(block_pass, nout=3, pure=False)(files, c_f, start, stop, q_f)
            zs.append(da.from_delayed(z, (d, s), np.float64))
            ys.append(da.from_delayed(y, (stop - start, s), np.float32))
            sqs.append(da.from_delayed(sq, (1,), np.float64))
        z = da.stack(zs).sum(axis=0, split_every=2)
        sq = da.stack(sqs).sum(axis=0, split_every=2)
        y = da.concatenate(ys)
        z, y, sq = self.client.gather(self.client.compute([z, y, sq], retries=self.retries))
        return np.asarray(z), np.asarray(y), float(np.asarray(sq)[0])
