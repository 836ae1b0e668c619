"""Where the chunk tasks of ``bake.chunks`` run: in this process (:class:`LocalRunner`) or on
a Dask cluster (:class:`DaskRunner`, ``translume bake --dask ADDRESS|local[:N]``).

Both offer the same four calls, so the bake has one driver for both:

* ``share(obj)``: the shared inputs of a stage (a job: mesh, samples, octree, per-sample
  vectors); a cluster gets them once (``Client.scatter(broadcast=True)``), never per task,
  and each worker copies their large arrays into memory of its own (:class:`OwnArrays`);
* ``keep(fn, shared, items)``: run ``fn(shared, item)`` per item and keep the results
  where they are (a cluster's workers; this process spills them to a temporary file), as
  handles for later tasks;
* ``each(fn, shared, handles_or_items, *args)``: run ``fn(shared, x, *args)`` per item
  and yield the results *in order*, fetching each as it is consumed (the client writes
  them into the entry's spills in order, so the entry is the same bytes whatever the
  completion order);
* ``release(handles)``.

A worker lost mid-bake costs only its tasks: Dask reruns them (the kept results from
their lineage, the shared inputs are on every worker), and since a task's result
depends on its inputs alone, the entry stays the same.
"""

from __future__ import annotations

import functools
import os
import pickle
import tempfile
from collections.abc import Iterable, Iterator

import numpy as np

from translume.errors import TranslumeError, one_line


class DaskError(TranslumeError):
    """A Dask cluster could not be started or reached, or dask is not installed."""


class LocalRunner:
    """Runs every task here, one after another; kept results go to a spill folder."""

    name = "local"
    workers = 1

    def __init__(self, spill_dir: str | os.PathLike | None = None) -> None:
        self._dir = None
        self._spill_root = spill_dir
        self._n = 0

    def share(self, obj):
        return obj

    def _folder(self) -> str:
        if self._dir is None:
            if self._spill_root is not None:
                os.makedirs(self._spill_root, exist_ok=True)
            self._dir = tempfile.mkdtemp(prefix=".spill-", dir=self._spill_root)
        return self._dir

    def keep(self, fn, shared, items: Iterable) -> list:
        out = []
        for item in items:
            value = fn(shared, item)
            path = os.path.join(self._folder(), f"{self._n}.bin")
            self._n += 1
            with open(path, "wb") as f:  # not page-mapped: the spill does not count as this process's memory
                pickle.dump(value, f, protocol=5)
            out.append(_Spilled(path))
        return out

    def each(self, fn, shared, items: Iterable, *args) -> Iterator:
        for item in items:
            if isinstance(item, _Spilled):
                item = item.load()
            yield fn(shared, item, *args)

    def each_with(self, fn, shared, items: Iterable, per_item: list) -> Iterator:
        """``each`` with one extra argument per item."""
        for item, extra in zip(items, per_item):
            if isinstance(item, _Spilled):
                item = item.load()
            yield fn(shared, item, extra)

    def release(self, handles) -> None:
        for h in handles:
            if isinstance(h, _Spilled):
                h.remove()

    def close(self) -> None:
        from .chunks import clear_scenes

        clear_scenes()
        if self._dir is not None:
            import shutil

            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


class _Spilled:
    """A kept result in a spill file (only this process reads it: our own pickle)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def load(self):
        with open(self.path, "rb") as f:
            return pickle.load(f)

    def remove(self) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass


#: The reasons Dask gives a cancelled task whose inputs died with a worker and cannot be
#: recomputed (``DaskRunner.lost``); other cancellations (a closing client) are errors.
LOST_REASONS = ("lost dependencies", "already forgotten")


class DaskRunner:
    """Runs the tasks on a dask.distributed cluster through ``client``."""

    name = "dask"

    def __init__(self, client, cluster=None, threads: int | None = None, restore_environ=None) -> None:
        self.client = client
        self.cluster = cluster
        self.threads = threads
        self.restore_environ = restore_environ  # a local cluster's: see _environ_keeper
        self.workers = max(1, len(client.nthreads()))

    #: Seconds one broadcast of the shared inputs may take before it is given up and tried
    #: again. Dask bounds only the wait for workers: the sends and the replication to
    #: every worker are unbounded, and a broadcast that reached a worker just killed once
    #: never returned (the fresh-clone CI stalled there, both workers idle).
    share_timeout = 120.0

    def share(self, obj, attempts: int = 4):
        """Scatter ``obj`` to every worker; a worker lost (or restarting) while the inputs go
        out fails the broadcast (or leaves it waiting past :attr:`share_timeout`: Dask's
        replication to every worker can wait for ever on a worker that has just died), so
        it is tried again on the workers there are then. A broadcast can also return with the
        inputs on fewer workers than it was sent to (the scheduler's replication skips a
        worker that dies during it, and its first copy may have gone to that very worker:
        the data is then lost with it, and every task that needs it is cancelled for "lost
        dependencies", since scattered data has no lineage to recompute it from); a copy
        that is not on every worker is therefore sent again too. The last try sends it to one
        worker only (no replication; the others fetch it from there when a task needs it)."""
        import time

        last = None
        for k in range(attempts):
            broadcast = k < attempts - 1 or attempts == 1
            try:
                # Client.scatter's own call, with a bound on the whole of it (callback_timeout)
                fut = self.client.sync(self.client._scatter, OwnArrays(obj), broadcast=broadcast,
                                       hash=False, callback_timeout=self.share_timeout)
                if not broadcast or k == attempts - 1:
                    return fut
                workers = set(self.client.nthreads())  # every worker (scheduler_info may list a few)
                have = set(self.client.who_has([fut]).get(fut.key, ()))
                if have and workers <= have:  # on every worker the scheduler knows now
                    return fut
                last = f"the copy reached {len(have)} of {len(workers)} workers"
                fut.release()
            except (OSError, TimeoutError) as exc:  # CommClosedError is an OSError
                last = one_line(exc)
            time.sleep(0.5 * (k + 1))
        raise DaskError(f"could not send the shared inputs to the Dask workers: {last}")

    def _submit(self, fn, *args):
        return self.client.submit(_call, fn, self.threads, *args, pure=False)

    def keep(self, fn, shared, items: Iterable) -> list:
        return [self._submit(fn, shared, item) for item in items]

    def _ordered(self, futures: list) -> Iterator:
        for i, fut in enumerate(futures):
            value = fut.result()
            futures[i] = None  # the client holds one result at a time
            fut.release()
            yield value

    def each(self, fn, shared, items: Iterable, *args) -> Iterator:
        return self._ordered([self._submit(fn, shared, item, *args) for item in items])

    def each_with(self, fn, shared, items: Iterable, per_item: list) -> Iterator:
        return self._ordered([self._submit(fn, shared, item, extra) for item, extra in zip(items, per_item)])

    def release(self, handles) -> None:
        for h in handles:
            h.release()

    @staticmethod
    def lost(exc: BaseException) -> bool:
        """Whether ``exc`` says the cluster lost data that it cannot recompute (a task
        cancelled for "lost dependencies" or "already forgotten" after a worker died
        with the only copy): the stage can be run again (``bake.pipeline._Run.retrying``)."""
        from concurrent.futures import CancelledError

        return isinstance(exc, CancelledError) and any(r in str(exc) for r in LOST_REASONS)

    def close(self) -> None:
        try:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            if self.restore_environ is not None:  # a nanny that restarted a worker wrote them again
                self.restore_environ()


def _call(fn, threads, *args):
    """A task: ``fn(*args)`` with numba limited to ``threads`` (workers sharing a machine);
    shared inputs arrive as :class:`OwnArrays` and are passed on unwrapped."""
    if threads:
        import numba

        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    return fn(*(a.obj if isinstance(a, OwnArrays) else a for a in args))


#: Arrays of at least this many bytes in a stage's shared inputs get an allocation of their
#: own on each worker (:class:`OwnArrays`).
OWN_ARRAY_BYTES = 1 << 16


class OwnArrays:
    """A stage's shared inputs as a worker holds them: unpickled, every large array in them
    is copied out of the message it came in, into memory of its own.

    Dask rebuilds a scattered object's arrays as views of the frames they arrived in. The
    integration kernel, whose reads of the octree's and the samples' vectors jump across
    tens of megabytes, ran about 1.25x slower on such views than on the same arrays copied
    (40k-vertex torus, two workers: 8.5 s per chunk against 6.9 s; alignment and
    writeability were the same; docs/BENCHMARKS.md, scale section). The copy costs one
    memcpy of the inputs per worker and stage. The object stays wrapped on the worker, so
    that a copy the scheduler replicates to a second worker is unpickled the same way;
    :func:`_call` unwraps it for the task. Plain ndarrays of at least
    :data:`OWN_ARRAY_BYTES` in C or Fortran order are copied, keeping their order and their
    read-only flag; anything else (subclasses, non-contiguous views, dtypes without a buffer
    form) is pickled as Dask would, with cloudpickle, so what a job may hold is unchanged.
    """

    def __init__(self, obj) -> None:
        self.obj = obj

    def __reduce__(self):
        import io

        buffers: list = []
        head = io.BytesIO()
        _array_pickler()(head, protocol=5, buffer_callback=buffers.append).dump(self.obj)
        return _own_arrays, (head.getvalue(), *buffers)  # the buffers go out of band in Dask's pickle


@functools.cache
def _array_pickler():
    """cloudpickle's Pickler (Dask's own fallback for what plain pickle cannot do), with
    large plain arrays reduced to :func:`_own_array` (imported here: dask brings cloudpickle)."""
    import cloudpickle

    class ArrayPickler(cloudpickle.Pickler):
        def reducer_override(self, obj):
            if (type(obj) is np.ndarray and obj.nbytes >= OWN_ARRAY_BYTES and not obj.dtype.hasobject
                    and (obj.flags.c_contiguous or obj.flags.f_contiguous)):
                fortran = not obj.flags.c_contiguous
                try:  # a Fortran-ordered array goes as its transpose, C-ordered
                    buf = pickle.PickleBuffer(obj.T if fortran else obj)
                except (ValueError, BufferError):  # datetime64 and the like have no buffer form
                    return super().reducer_override(obj)
                return _own_array, (buf, obj.dtype, obj.shape, fortran, bool(obj.flags.writeable))
            return super().reducer_override(obj)

    return ArrayPickler


def _own_array(buffer, dtype, shape, fortran=False, writeable=True):
    c_shape = tuple(shape)[::-1] if fortran else tuple(shape)
    out = np.empty(c_shape, dtype=dtype)
    out[...] = np.frombuffer(buffer, dtype=dtype).reshape(c_shape)
    out = out.T if fortran else out
    out.flags.writeable = writeable
    return out


def _own_arrays(head: bytes, *buffers) -> OwnArrays:
    return OwnArrays(pickle.loads(head, buffers=buffers))


#: Bytes of kept results (the integration's candidates, about 4 KB per vertex) a worker
#: of ``--dask local`` holds in memory; beyond them they go to the worker's disk, as
#: :class:`LocalRunner` spills every one, so that a worker's memory is set by the chunks
#: and the shared inputs, not by the mesh.  As a fraction of the worker's share of
#: ``--memory-limit`` (30% before, 1.8 GB of a 6 GB share) it spilled nothing below about
#: 900k vertices, and a 1.2M-vertex bake's worker peaked at 3.75 GiB (docs/BENCHMARKS.md).
LOCAL_KEPT_BYTES = 384 << 20
#: The share of a worker's memory limit at which Dask spills whatever it holds, whatever
#: it is (process memory; Dask's default is 70%).
LOCAL_SPILL_FRACTION = 0.4


def local_worker_memory(per_worker: int | None, workers: int = 2) -> dict:
    """The memory thresholds of a ``--dask local`` worker with a limit of ``per_worker``
    bytes (None: Dask's own, the RAM over the ``workers``): kept results are spilled beyond
    :data:`LOCAL_KEPT_BYTES` (Dask's "target", a fraction of the limit), anything beyond
    :data:`LOCAL_SPILL_FRACTION` of it."""
    from .chunks import physical_memory

    share = per_worker or physical_memory() // max(1, workers)
    target = min(LOCAL_SPILL_FRACTION - 0.1, max(0.01, LOCAL_KEPT_BYTES / max(share, 1)))
    return {"distributed.worker.memory.target": round(target, 4),
            "distributed.worker.memory.spill": LOCAL_SPILL_FRACTION}


#: Changes to the environment Dask's nannies give the local workers they spawn (None: not
#: set). Dask sets ``MALLOC_TRIM_THRESHOLD_=65536`` there, so that workers hand freed
#: memory back to the OS; setting it turns off glibc's sliding mmap threshold, and every
#: temporary array above 128 KB is then mapped afresh and faulted in page by page. The
#: visibility chunks, which allocate ray buffers of tens of MB per batch, ran 1.25x slower
#: in such a worker than in a plain process (docs/BENCHMARKS.md, "The workers' malloc").
#: The chunk plan bounds a worker's memory; glibc's defaults are those of the single process.
LOCAL_WORKER_ENVIRON = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


def parse_dask(spec: str) -> tuple[str, int | None]:
    """``local`` / ``local:N`` -> ("local", N or None); anything else is a scheduler address."""
    s = spec.strip()
    if s == "local":
        return "local", None
    if s.startswith("local:"):
        try:
            n = int(s[6:])
        except ValueError:
            n = 0
        if n < 1:
            raise DaskError(f"--dask local:N needs a positive number of workers, got {spec!r}")
        return "local", n
    if not s:
        raise DaskError("--dask needs an address (tcp://host:8786) or local[:N]")
    return s, None


def check_dask(spec: str) -> tuple[str, int | None]:
    """:func:`parse_dask` of ``spec``, after checking that dask.distributed is installed
    (without importing it, 0.3 s: :func:`connect` imports it in the cluster's start)."""
    import importlib.util

    try:
        found = importlib.util.find_spec("distributed") is not None
    except (ImportError, ValueError):  # a parent package missing, or a module without a spec
        found = False
    if not found:
        raise DaskError("--dask needs dask.distributed: pip install 'translume[dask]'")
    return parse_dask(spec)


def connect(spec: str, memory_limit: int | None = None, background: bool = False):
    """A DaskRunner for ``spec``: ``local[:N]`` starts a LocalCluster of N worker processes
    (default: one per two cores, at least 2) with one thread each and numba's threads split
    between them; an address connects to a running scheduler.

    background : start a local cluster in a thread and return a :class:`Starting` runner
        at once, so the cluster's start (a few seconds: N processes importing numba and
        Embree) overlaps the client's own first stages (mesh, sampling)."""
    import logging

    where, n = check_dask(spec)
    cores = os.cpu_count() or 1
    if where == "local":
        n = n or max(2, cores // 2)

    def start() -> DaskRunner:
        try:
            from dask.distributed import Client
        except ImportError as exc:  # installed but broken (check_dask found it)
            raise DaskError(f"--dask needs dask.distributed, which failed to import: {one_line(exc)}") from None
        # after the import: importing distributed sets its loggers' levels
        for name in ("distributed", "distributed.nanny", "distributed.worker", "distributed.scheduler"):
            logging.getLogger(name).setLevel(logging.ERROR)
        if where == "local":
            return start_local(n, memory_limit, threads=max(1, cores // n), label=spec)
        try:
            return DaskRunner(Client(where, timeout=30))
        except (OSError, TimeoutError, ValueError) as exc:
            raise DaskError(f"could not reach the Dask scheduler {spec!r}: {one_line(exc)}") from None
        except Exception as exc:  # anything else a client's start raises: one line, not a traceback
            raise DaskError(f"could not connect to the Dask scheduler {spec!r}: {one_line(exc)}") from None

    if background and where == "local":
        return Starting(start, n)
    return start()


#: Seconds a local worker process may take to start and register (its nanny gives up
#: then, and the start is tried again). Without a bound a lost start-up message leaves
#: the cluster's start waiting for ever: the fresh-clone CI once stalled there, two
#: started workers idle and the client still waiting for them.
LOCAL_START_TIMEOUT = 120.0
#: Starts of a local cluster tried before giving up.
LOCAL_START_ATTEMPTS = 2


def start_local(n: int, memory_limit: int | None = None, threads: int = 1, label: str = "local",
                timeout: float = LOCAL_START_TIMEOUT, attempts: int = LOCAL_START_ATTEMPTS) -> "DaskRunner":
    """A DaskRunner on a new LocalCluster of ``n`` worker processes of one thread each
    (numba runs ``threads`` threads in each), every worker holding at most
    ``memory_limit / n`` bytes. A start that fails or takes longer than ``timeout`` is
    torn down and tried again, ``attempts`` times in all; then it is a DaskError."""
    import dask
    from dask.distributed import Client, LocalCluster

    per = memory_limit // n if memory_limit else None  # None: Dask's "auto", the RAM over the workers
    thresholds = {**local_worker_memory(per, n), **LOCAL_WORKER_ENVIRON}
    restore = _environ_keeper(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    last = None
    for _ in range(max(1, attempts)):
        cluster = client = None
        try:
            with dask.config.set(thresholds):  # the nannies pass it on to their workers
                # no dashboard; the scheduler's HTTP routes (health, metrics) on a free local port,
                # not on 8787 (a second cluster there warned "Port 8787 is already in use")
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, memory_limit=per or "auto",
                                       dashboard_address=None, death_timeout=timeout,
                                       scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            client = Client(cluster, timeout=timeout)
            runner = DaskRunner(client, cluster, threads=threads, restore_environ=restore)
            runner.client.wait_for_workers(n, timeout=timeout)
            restore()  # the workers are spawned
            # a task on each worker (numba's thread pool belongs to the thread that starts it),
            # bounded like the rest of the start: a worker lost meanwhile leaves its task waiting
            warm = [runner.client.submit(_warm, workers=[w], allow_other_workers=False, pure=False)
                    for w in runner.client.nthreads()]
            for fut in warm:
                fut.result(timeout=timeout)
            return runner
        except BaseException as exc:  # a worker that died or hung while starting: start afresh
            for part in (client, cluster):  # never leave the worker processes behind
                if part is not None:
                    try:
                        part.close()
                    except Exception:  # already broken; the next attempt starts new processes
                        pass
            restore()
            if not isinstance(exc, Exception):
                raise
            last = (exc.__cause__ or exc) if isinstance(exc, RuntimeError) else exc
    raise DaskError(f"could not start the Dask cluster {label!r}: {one_line(last)}")


def _environ_keeper(pre_spawn: dict):
    """A function that puts back this process's values of the variables a nanny sets here.

    Before it spawns a worker, a nanny writes ``distributed.nanny.pre-spawn-environ``
    (``OMP_NUM_THREADS=1`` and the like, and ``PYTHONHASHSEED``) into the *spawning*
    process's ``os.environ`` and leaves it there, so the client's later subprocesses (the
    mesh sampler's, a caller's own) would run with one OpenMP thread."""
    saved = {k: os.environ.get(k) for k in (*pre_spawn, "PYTHONHASHSEED")}

    def restore() -> None:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            elif os.environ.get(k) != v:
                os.environ[k] = v

    return restore


def _warm() -> None:
    """Prepare a worker for the chunk tasks while the client samples the mesh:
    import what they use (the kernels' modules, numba, Open3D's Embree: 0.6 s) and start
    numba's thread pool with a parallel kernel's first call (0.3 s). Each would otherwise
    fall on the worker's first visibility chunk, with every core busy."""
    from . import chunks, hierarchy, single, transport_kernels, visibility  # noqa: F401
    from .cubemap import texel_directions
    from .single_kernels import build_hemisphere_rays

    try:
        import open3d  # noqa: F401
    except Exception:  # the first task that needs it reports the BackendError
        pass
    dirs = np.ascontiguousarray(texel_directions(1).reshape(6, 3))
    build_hemisphere_rays(np.zeros((1, 3)), dirs, np.ones((1, 6), dtype=bool), np.array([0, 6], dtype=np.int64))


class Starting:
    """A runner being started in a background thread; its calls wait for it.

    ``name`` and ``workers`` are known before it is up (they set the chunk plan); an
    error of the start is raised by the first call that needs the runner.
    """

    def __init__(self, start, workers: int, name: str = "dask") -> None:
        import threading

        self.name, self.workers = name, workers
        self._box: dict = {}
        self._thread = threading.Thread(target=self._run, args=(start,), name="translume-dask-start", daemon=True)
        self._thread.start()

    def _run(self, start) -> None:
        try:
            self._box["runner"] = start()
        except BaseException as exc:  # raised again in the caller's thread by ready()
            self._box["error"] = exc

    def started(self) -> bool:
        """Whether the start has ended (successfully or not), without waiting for it."""
        return not self._thread.is_alive()

    def lost(self, exc: BaseException) -> bool:
        """:meth:`DaskRunner.lost`, False while the cluster is still starting (nothing of
        it can have been lost, and an error then is not held up by the start)."""
        return self.started() and "runner" in self._box and DaskRunner.lost(exc)

    def ready(self):
        """The started runner (waits for the start; raises its error)."""
        self._thread.join()
        if "error" in self._box:
            raise self._box["error"]
        return self._box["runner"]

    def __getattr__(self, attr):  # share, keep, each, each_with, release, client, ...
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self.ready(), attr)

    def close(self) -> None:
        self._thread.join()
        runner = self._box.get("runner")
        if runner is not None:
            runner.close()
