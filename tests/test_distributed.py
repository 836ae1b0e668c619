"""Distributed bakes (bake.distributed): a LocalCluster of two worker processes writes the
entries of the plain bake, chunked differently, and still does when a worker is killed."""

import json
import os
import signal
import threading

import pytest

pytest.importorskip("dask.distributed")

from translume.assets.materials import get_material  # noqa: E402
from translume.bake.chunks import ChunkPlan  # noqa: E402
from translume.bake.distributed import _call  # noqa: E402
from translume.bake.pipeline import BakeParams, bake  # noqa: E402
from translume.cache.store import CacheStore  # noqa: E402
from translume.progress import NullProgress  # noqa: E402

PARAMS = BakeParams(max_samples=2000)
#: Many small tasks (the plain bake runs each stage as one chunk); single scattering in two
#: chunks of whole parts (teapot-small's 3,241 vertices: parts 0-1 and 2-3); vertex
#: visibility in chunks that are no whole number of anything (its results are per vertex).
SMALL = ChunkPlan(0, 700, 2048, 512, 2, 450)
MESH = "teapot-small"


def entry_content(path) -> tuple:
    """Everything of an entry file but ``created`` and the stage timings: the meta without
    ``stages``, the array table without offsets, and every stored byte of every array."""
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[16:24], "little")
    head = json.loads(raw[40:40 + n])
    meta = {k: v for k, v in head["meta"].items() if k != "stages"}
    rows = [{k: v for k, v in a.items() if k != "offset"} for a in head["arrays"]]
    data = b"".join(raw[a["offset"]:a["offset"] + a["stored_nbytes"]] for a in head["arrays"])
    return head["stage"], head["key"], json.dumps(meta, sort_keys=True), rows, data


def all_entries(store) -> dict:
    return {(i.stage, i.key): entry_content(i.path) for i in store.list()}


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    store = CacheStore(tmp_path_factory.mktemp("plain"))
    bake(MESH, get_material("skin1"), PARAMS, store=store)
    return all_entries(store)


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes of one thread, started as ``--dask local:2`` starts them (a
    start that hangs is torn down and tried again)."""
    from translume.bake.distributed import start_local

    runner = start_local(2, threads=1)
    runner.share_timeout = 15.0  # a broadcast that hangs after a kill is tried again within the test's time
    yield runner
    runner.close()


def _check_same(plain, store):
    got = all_entries(store)
    assert sorted(got) == sorted(plain)
    for k in plain:
        assert got[k] == plain[k], f"{k[0]} differs"


@pytest.mark.slow
def test_local_cluster_bake_is_byte_identical(plain, cluster, tmp_path):
    store = CacheStore(tmp_path)
    res = bake(MESH, get_material("skin1"), PARAMS, store=store, runner=cluster, chunk_plan=SMALL)
    assert res.report()["chunks"]["runner"] == "dask"
    _check_same(plain, store)


class _KillAt(NullProgress):
    """Kills one worker process (SIGKILL) when the bake starts ``stage``."""

    def __init__(self, client, stage):
        self.client, self.stage, self.killed = client, stage, []

    def start(self, stage, total):
        if stage == self.stage and not self.killed:
            pids = self.client.run(os.getpid)
            addr, pid = sorted(pids.items())[0]
            self.killed.append(addr)
            threading.Timer(0.2, os.kill, (pid, signal.SIGKILL)).start()


@pytest.mark.slow
def test_a_killed_worker_does_not_change_the_entry(plain, cluster, tmp_path):
    store = CacheStore(tmp_path)
    prog = _KillAt(cluster.client, "compress")  # the candidates kept on the workers are lost with it
    bake(MESH, get_material("skin1"), PARAMS, store=store, runner=cluster, chunk_plan=SMALL, progress=prog)
    assert prog.killed
    _check_same(plain, store)


class _LosesOnce:
    """A local runner that, once, loses what the compress step needs: its tasks raise the
    CancelledError that Dask gives a task whose dependency died with a worker ("lost
    dependencies", "already forgotten"; the fresh-clone CI saw both)."""

    def __init__(self, inner):
        self.inner, self.failed = inner, 0
        self.name, self.workers = "dask", 2

    def __getattr__(self, attr):
        return getattr(self.inner, attr)

    def each_with(self, fn, shared, items, per_item):
        if not self.failed:
            from concurrent.futures import CancelledError

            self.failed += 1
            raise CancelledError("_call-0 cancelled for reason: already forgotten.")
        return self.inner.each_with(fn, shared, items, per_item)

    @staticmethod
    def lost(exc):
        from translume.bake.distributed import DaskRunner

        return DaskRunner.lost(exc)


def test_a_stage_whose_data_the_cluster_lost_runs_again(plain, tmp_path):
    """A stage whose kept results the cluster lost, and cannot recompute, runs again from
    its start (bake.pipeline._Run.retrying): the same entries, one message, and a runner
    that loses nothing (no ``lost``) lets the error through."""
    from translume.bake.distributed import LocalRunner

    class Messages(NullProgress):
        def __init__(self):
            self.lines = []

        def message(self, text):
            self.lines.append(text)

    store = CacheStore(tmp_path / "a")
    runner = _LosesOnce(LocalRunner(store.base))
    prog = Messages()
    bake(MESH, get_material("skin1"), PARAMS, store=store, runner=runner, chunk_plan=SMALL, progress=prog)
    assert runner.failed == 1
    assert sum("running the stage again" in m for m in prog.lines) == 1, prog.lines
    _check_same(plain, store)

    class Plain(_LosesOnce):
        lost = None

    with pytest.raises(Exception, match="already forgotten"):
        bake(MESH, get_material("skin1"), PARAMS, store=CacheStore(tmp_path / "b"),
             runner=Plain(LocalRunner(tmp_path / "b")), chunk_plan=SMALL)
    from concurrent.futures import CancelledError

    from translume.bake.distributed import DaskRunner

    assert DaskRunner.lost(CancelledError("_call-1 cancelled for reason: lost dependencies."))
    assert not DaskRunner.lost(CancelledError("_call-1 cancelled for reason: client-shutdown."))
    assert not DaskRunner.lost(ValueError("already forgotten"))


@pytest.mark.slow
def test_shared_inputs_reach_the_workers_while_one_restarts(cluster):
    """A broadcast to a worker that has just died fails; share() tries again on the workers
    there are (the fresh-clone CI once lost a bake to this race)."""
    import numpy as np

    pids = cluster.client.run(os.getpid)
    os.kill(sorted(pids.items())[0][1], signal.SIGKILL)
    fut = cluster.share(np.arange(10))
    assert cluster.client.submit(_call, lambda x: int(x.sum()), 1, fut, pure=False).result(timeout=60) == 45


@pytest.mark.slow
def test_shared_arrays_own_their_memory_on_every_worker(cluster):
    """share() sends a stage's inputs so that on every worker, the one the client sent them
    to and the ones they were replicated to, a large array has memory of its own (Dask
    rebuilds it as a view of the message it came in, which the integration kernel read
    1.25x slower), in its order, with its values, dtype, shape and read-only flag; two
    references to one array stay one array; what is small, a subclass, has no buffer form
    or is not an array at all arrives as it was sent."""
    import numpy as np

    cluster.client.wait_for_workers(2, timeout=60)  # a worker killed by another test restarts
    big = np.arange(300_000, dtype=np.float32).reshape(1000, 300)
    frozen = big.astype(">f8")
    frozen.flags.writeable = False
    job = {"a": big, "b": big, "f": np.asfortranarray(big), "ro": frozen,
           "m": np.ma.masked_array(big, mask=big > 7), "t": np.arange(20_000).astype("datetime64[s]"),
           "small": np.arange(5), "s": "text"}
    fut = cluster.share(job)

    def probe(shared):
        a, f, ro = shared["a"], shared["f"], shared["ro"]
        own = [x.flags.owndata or (x.base is not None and x.base.flags.owndata and x.base.base is None)
               for x in (a, f, ro)]
        return (own, shared["b"] is a, a.dtype.str, a.shape, f.flags.f_contiguous, ro.dtype.str, ro.flags.writeable,
                bool(np.array_equal(a, np.arange(300_000, dtype=np.float32).reshape(1000, 300))),
                bool(np.array_equal(f, a) and np.array_equal(ro, a)), type(shared["m"]).__name__,
                int(shared["m"].mask.sum()), str(shared["t"][-1]), shared["small"].tolist(), shared["s"])

    want = ([True, True, True], True, "<f4", (1000, 300), True, ">f8", False, True, True, "MaskedArray",
            299_992, str(np.datetime64(19_999, "s")), [0, 1, 2, 3, 4], "text")
    workers = sorted(cluster.client.scheduler_info()["workers"])
    assert len(workers) == 2
    for w in workers:
        got = cluster.client.submit(_call, probe, 1, fut, workers=[w], allow_other_workers=False,
                                    pure=False).result(timeout=60)
        assert got == want, w


@pytest.fixture()
def remote(tmp_path):
    """A scheduler and a worker started as the README says (``dask scheduler``, ``dask
    worker`` with its three ``DASK_`` settings), as separate processes on this machine;
    yields the scheduler's address."""
    import subprocess
    import sys
    import time

    bindir = os.path.dirname(sys.executable)
    dask_cli = os.path.join(bindir, "dask")
    if not os.path.exists(dask_cli):
        pytest.skip("the dask command line is not installed beside this Python")
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__LOGGING__DISTRIBUTED="error")
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    worker_env = dict(env, DASK_DISTRIBUTED__WORKER__MEMORY__TARGET="0.05",
                      DASK_DISTRIBUTED__WORKER__MEMORY__SPILL="0.4",
                      DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON='{"MALLOC_TRIM_THRESHOLD_": None}')
    procs = [subprocess.Popen([dask_cli, "scheduler", "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), "dask scheduler did not start"
        time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([dask_cli, "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--memory-limit", "2GB", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=worker_env))
        from dask.distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
def test_a_bake_on_a_scheduler_address_is_byte_identical(plain, remote, tmp_path):
    """``--dask tcp://HOST:PORT``: the README's commands, a scheduler and a worker of their own."""
    store = CacheStore(tmp_path)
    res = bake(MESH, get_material("skin1"), PARAMS, store=store, dask=remote)
    rep = res.report()["chunks"]
    assert rep["runner"] == "dask" and rep["workers"] == 2
    _check_same(plain, store)
    import dask
    from dask.distributed import Client

    with Client(remote, timeout=30) as c:  # the README's settings reached the workers (functions
        # the worker can import: this test module is not on its path)
        trim = c.run(os.getenv, "MALLOC_TRIM_THRESHOLD_")  # (os.environ.get would carry this os.environ)
        target = c.run(dask.config.get, "distributed.worker.memory.target")
    assert list(trim.values()) == [None, None] and list(target.values()) == [0.05, 0.05]


@pytest.mark.slow
def test_dask_local_starts_a_cluster_that_spills_and_writes_the_same_entries(plain, tmp_path, monkeypatch):
    """``--dask local:2``: the cluster starts in the background (a Starting runner) while the
    client samples; its workers spill kept results early (local_worker_memory) and run with
    glibc's own malloc thresholds (LOCAL_WORKER_ENVIRON: not Dask's MALLOC_TRIM_THRESHOLD_,
    which a nanny also writes into this process's environment)."""
    import os

    import dask

    from translume.bake.distributed import Starting, connect, local_worker_memory

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)  # a nanny takes a value set here
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # the nannies set it, here too, for their spawns
    monkeypatch.setenv("PYTHONHASHSEED", "123")
    runner = connect("local:2", 2 * 2**30, background=True)
    try:
        assert isinstance(runner, Starting) and runner.workers == 2
        store = CacheStore(tmp_path)
        res = bake(MESH, get_material("skin1"), PARAMS, store=store, runner=runner)
        assert res.report()["chunks"]["runner"] == "dask"
        _check_same(plain, store)
        want = local_worker_memory(2**30)
        got = runner.client.run(lambda: {k: dask.config.get(k) for k in want})
        assert len(got) == 2 and all(v == want for v in got.values())
        env = runner.client.run(lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")))
        assert list(env.values()) == [(None, "1")] * 2 and os.environ.get("MALLOC_TRIM_THRESHOLD_") is None
        # ... and this process's environment is its own again once the workers are up
        assert "OMP_NUM_THREADS" not in os.environ and os.environ["PYTHONHASHSEED"] == "123"
    finally:
        runner.close()
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["PYTHONHASHSEED"] == "123"


@pytest.mark.slow
def test_local_workers_keep_a_bounded_amount_of_kept_results_in_memory(monkeypatch):
    """Kept results beyond LOCAL_KEPT_BYTES go to the worker's disk, whatever the worker's
    share of the limit (a 30% share held every candidate of a 600k-vertex bake in memory);
    they come back intact."""
    import numpy as np
    from dask.distributed import wait

    from translume.bake import distributed as dist

    monkeypatch.setattr(dist, "LOCAL_KEPT_BYTES", 12 << 20)
    per = 1 << 30
    want = dist.local_worker_memory(per)["distributed.worker.memory.target"]
    assert abs(want - (12 << 20) / per) < 1e-4  # a byte budget, not a share
    runner = dist.start_local(2, 2 * per)
    try:
        n = 1 << 20  # 4 MB per chunk, 16 chunks: 64 MB kept, 32 MB per worker
        kept = runner.keep(lambda shared, i: np.full(shared, float(i), np.float32), n, range(16))
        wait(kept)
        held = runner.client.run(lambda dask_worker: (len(dask_worker.data.fast), len(dask_worker.data.slow)))
        in_memory = sum(f for f, _ in held.values())
        on_disk = sum(d for _, d in held.values())
        assert on_disk >= 8 and in_memory <= 8, held  # at most 12 MB (3 chunks) per worker in memory
        for i, x in enumerate(runner.each(lambda shared, v: (float(v.min()), float(v.max()), v.size), None, kept)):
            assert x == (float(i), float(i), n)
    finally:
        runner.close()


def test_a_starting_runner_waits_for_its_start_and_raises_its_error():
    from translume.bake.distributed import DaskError, LocalRunner, Starting

    ok = Starting(LocalRunner, 1, "local")
    assert list(ok.each(lambda shared, x: x * shared, 3, [1, 2])) == [3, 6]
    ok.close()

    def fail():
        raise DaskError("could not reach the Dask scheduler 'tcp://nowhere:1'")

    bad = Starting(fail, 2)
    assert bad.workers == 2
    with pytest.raises(DaskError, match="nowhere"):
        bad.share(1)
    bad.close()  # nothing started: nothing to close


class _FlakyCluster:
    """Stands in for LocalCluster: the first start hangs past its timeout, later ones work."""

    made: list = []

    def __init__(self, **kw):
        _FlakyCluster.made.append(self)
        self.kw, self.closed = kw, False
        if len(_FlakyCluster.made) == 1:
            raise TimeoutError("Nanny failed to start in 0.5 seconds")

    def close(self):
        self.closed = True


def test_a_local_start_that_hangs_is_torn_down_and_tried_again(monkeypatch):
    import dask.distributed

    from translume.bake import distributed as dist

    clients = []

    class FakeClient:
        def __init__(self, cluster, timeout):
            clients.append(self)
            self.cluster, self.closed = cluster, False

        def nthreads(self):
            return {"a": 1, "b": 1}

        def wait_for_workers(self, n, timeout):
            assert n == 2 and timeout == 0.5

        def submit(self, fn, *args, workers=None, **kw):  # the start's warm-up task, one per worker
            self.submitted.append((fn, tuple(workers)))
            return self

        def result(self, timeout=None):  # the warm-up's wait is bounded by the start's timeout
            assert timeout == 0.5

        def close(self):
            self.closed = True

    FakeClient.submitted = []
    _FlakyCluster.made = []
    monkeypatch.setattr(dask.distributed, "LocalCluster", _FlakyCluster)
    monkeypatch.setattr(dask.distributed, "Client", FakeClient)
    runner = dist.start_local(2, 2**30, threads=1, timeout=0.5)
    first, second = _FlakyCluster.made
    assert first.kw["death_timeout"] == 0.5 and first.kw["memory_limit"] == 2**29
    assert runner.cluster is second and runner.workers == 2 and len(clients) == 1
    assert FakeClient.submitted == [(dist._warm, ("a",)), (dist._warm, ("b",))]
    runner.close()
    assert second.closed and clients[0].closed

    _FlakyCluster.made = []
    monkeypatch.setattr(_FlakyCluster, "__init__", lambda self, **kw: (_ for _ in ()).throw(TimeoutError()))
    with pytest.raises(dist.DaskError, match=r"could not start the Dask cluster 'local:2': TimeoutError"):
        dist.start_local(2, threads=1, timeout=0.5, label="local:2")


def _alive_worker(p) -> bool:
    """Whether process p still runs and is not multiprocessing's resource tracker (this
    process's own helper, started by its first spawn, that lives as long as this process)."""
    import psutil

    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(p.cmdline())
    except psutil.Error:  # it ended between the calls
        return False


@pytest.mark.slow
def test_a_start_past_its_timeout_is_one_error_and_leaves_no_process():
    """A real LocalCluster whose workers cannot register in time: both tries give up, the
    error is one line, and no worker process outlives them."""
    import time

    import psutil

    from translume.bake.distributed import DaskError, start_local

    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    with pytest.raises(DaskError, match="could not start the Dask cluster"):
        start_local(2, threads=1, timeout=0.05)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        left = [p for p in me.children(recursive=True) if p.pid not in before and _alive_worker(p)]
        if not left:
            break
        time.sleep(0.2)
    assert not left, f"worker processes left behind: {[p.cmdline() for p in left]}"


def test_a_broadcast_that_hangs_is_given_up_and_tried_again():
    """share() bounds each broadcast by share_timeout and tries again: a client whose first
    scatter never returns still gets the inputs out; when every broadcast hangs the last
    try scatters to one worker; a client whose every scatter hangs gives a one-line
    DaskError."""
    import asyncio

    from translume.bake.distributed import DaskError, DaskRunner

    class Future(tuple):
        key = property(lambda self: id(self))

        def release(self):
            pass

    class Client:
        def __init__(self, hang):
            self.hang, self.calls = hang, 0

        def nthreads(self):
            return {"a": 1}

        def who_has(self, futures):
            return {f.key: ["a"] for f in futures}

        async def _scatter(self, obj, broadcast, hash):
            self.calls += 1
            self.broadcasts = getattr(self, "broadcasts", []) + [broadcast]
            if self.calls <= self.hang:
                await asyncio.sleep(3600)
            return Future(("future", obj))

        def sync(self, fn, *args, callback_timeout=None, **kw):
            return asyncio.run(asyncio.wait_for(fn(*args, **kw), callback_timeout))

    runner = DaskRunner(Client(hang=1))
    runner.share_timeout = 0.05
    fut = runner.share(7)
    assert fut[0] == "future" and fut[1].obj == 7 and runner.client.calls == 2
    assert runner.client.broadcasts == [True, True]
    last = DaskRunner(Client(hang=3))  # every broadcast hangs: the last try sends to one worker
    last.share_timeout = 0.05
    assert last.share(8)[1].obj == 8 and last.client.broadcasts == [True, True, True, False]
    stuck = DaskRunner(Client(hang=99))
    stuck.share_timeout = 0.05
    with pytest.raises(DaskError, match="could not send the shared inputs"):
        stuck.share(7, attempts=2)


def test_a_broadcast_that_reached_only_some_workers_is_sent_again():
    """The scheduler's replication skips a worker that dies during it, and a broadcast then
    returns with the inputs on fewer workers (in one fresh-clone CI run, only on the worker
    just killed: its tasks were cancelled for "lost dependencies"). share() sends such a
    copy again and releases the partial one."""
    import asyncio

    from translume.bake.distributed import DaskRunner

    class Future:
        def __init__(self, key):
            self.key, self.released = key, False

        def release(self):
            self.released = True

    class Client:
        def __init__(self):
            self.sent = []

        def nthreads(self):
            return {"a": 1, "b": 1}

        def who_has(self, futures):  # the first copy reached worker a only
            return {f.key: ["a"] if f.key == 0 else ["a", "b"] for f in futures}

        async def _scatter(self, obj, broadcast, hash):
            self.sent.append(Future(len(self.sent)))
            return self.sent[-1]

        def sync(self, fn, *args, callback_timeout=None, **kw):
            return asyncio.run(fn(*args, **kw))

    runner = DaskRunner(Client())
    fut = runner.share(7)
    assert fut.key == 1 and len(runner.client.sent) == 2
    assert runner.client.sent[0].released and not fut.released


def test_a_stage_error_while_the_cluster_starts_is_not_held_up_by_the_start():
    """An error raised before the cluster is up is the builder's own, at once: the retry
    does not wait for (or raise the error of) a cluster still starting."""
    from concurrent.futures import CancelledError

    from translume.bake.distributed import Starting
    from translume.bake.pipeline import _Run

    gate = threading.Event()

    def start():
        gate.wait(30)
        raise RuntimeError("the start failed")

    starting = Starting(start, 2)
    run = _Run(starting, SMALL, owned=False)

    def build():
        raise CancelledError("_call-2 cancelled for reason: lost dependencies.")

    class Quiet:
        progress = NullProgress()

    try:
        with pytest.raises(CancelledError, match="lost dependencies"):
            run.retrying(build, Quiet())()
        assert not starting.started()
    finally:
        gate.set()


def test_a_bad_dask_option_is_one_error_before_the_mesh_loads(tmp_path, monkeypatch):
    """The cluster starts before the mesh loads (bake._Run.start): an unusable ``--dask``
    fails there, with nothing loaded or started."""
    import translume.bake.mesh as mesh_module
    from translume.bake.distributed import DaskError

    loads = []
    monkeypatch.setattr(mesh_module, "load_mesh", lambda *a, **k: loads.append(a))
    with pytest.raises(DaskError, match="positive number of workers"):
        bake(MESH, get_material("skin1"), PARAMS, store=CacheStore(tmp_path), dask="local:0")
    assert loads == []


def test_dask_without_distributed_says_how_to_install(monkeypatch):
    import sys

    from translume.bake.distributed import DaskError, connect

    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    with pytest.raises(DaskError, match=r"pip install 'translume\[dask\]'"):
        connect("local:2")


def test_a_bad_dask_option_is_an_error_even_for_a_cached_entry(tmp_path):
    """check_dask runs before the cache is read: an unusable ``--dask`` never passes
    silently because the entries happen to be cached."""
    from translume.bake.distributed import DaskError

    params = BakeParams(max_samples=300, single=False)
    store = CacheStore(tmp_path)
    bake(MESH, get_material("skin1"), params, store=store)
    assert bake(MESH, get_material("skin1"), params, store=store).cache_hit
    with pytest.raises(DaskError, match="positive number of workers"):
        bake(MESH, get_material("skin1"), params, store=store, dask="local:0")
