"""``translume bench scale``: bake time and peak memory against the vertex count.

Generated meshes (a torus 110 mm across, tube radius 15 mm, the issue's test object: a
smooth surface whose sample count stays at ``--max-samples`` while the vertices grow), one
fresh cache and one fresh process per bake, single process and ``--dask local:N``.
Reports per size: seconds, stage seconds, peak RSS (the largest process, and the sum
over the process tree for a cluster), entry bytes; the growth exponents of time and
memory (least-squares slope of log against log vertices); and a cost model of a bake on
N machines from the measured per-stage times and transfer sizes.

The cluster's overhead is a ratio of two bakes, and on a shared machine one bake of a
minute moves by 20-40% with the hour. ``pairs`` > 1 bakes each size that many times in
each mode, alternated (single, cluster, cluster, single, ...), and reports the median of
the pairs' ratios next to each pair's (of an even count, the lower middle one).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

#: Vertex counts of ``bench scale`` (torus segments chosen to come closest).
DEFAULT_SIZES = (10_000, 40_000, 150_000, 600_000, 1_200_000)
TORUS_MAJOR_MM = 40.0
TORUS_TUBE_MM = 15.0
#: Stages that run over vertex or sample chunks (they spread over workers).
PARALLEL_STAGES = ("visibility", "irradiance", "integration", "compress", "thickness", "vertex-visibility",
                   "single")
#: Network bandwidth of the cost model (bytes/s): 1 Gbit/s Ethernet.
NETWORK_BYTES_PER_S = 125e6


def torus_segments(vertices: int) -> tuple[int, int]:
    """(around the axis, around the tube) with about ``vertices`` vertices, 2:1 like the bundled torus."""
    nv = max(3, int(round(np.sqrt(vertices / 2))))
    return 2 * nv, nv


def write_torus(path: Path, vertices: int) -> int:
    """A binary little-endian PLY of the torus; returns its vertex count."""
    from translume.assets.shapes import torus

    v, f = torus(TORUS_MAJOR_MM, TORUS_TUBE_MM, torus_segments(vertices))
    write_ply(path, v, f)
    return len(v)


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    """A binary little-endian PLY of vertices ``v`` (n, 3) and triangles ``f`` (m, 3)."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    with open(path, "wb") as fh:
        fh.write(head)
        fh.write(np.ascontiguousarray(v, "<f4").tobytes())
        fh.write(faces.tobytes())


class _TreeRss:
    """Samples the RSS of a process and its descendants (psutil) every ``dt`` seconds."""

    def __init__(self, pid: int, dt: float = 0.25) -> None:
        self.pid, self.dt = pid, dt
        self.peak_total = self.peak_one = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        try:
            import psutil
        except ImportError:
            return
        try:
            root = psutil.Process(self.pid)
        except psutil.Error:
            return
        while not self._stop.is_set():
            try:
                procs = [root, *root.children(recursive=True)]
                rss = []
                for p in procs:
                    try:
                        rss.append(p.memory_info().rss)
                    except psutil.Error:
                        pass
                self.peak_total = max(self.peak_total, sum(rss))
                self.peak_one = max(self.peak_one, max(rss, default=0))
            except psutil.Error:
                return
            self._stop.wait(self.dt)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def run_one(mesh: Path, material: str, dask: str | None, memory_limit: str | None, max_samples: int,
            workdir: Path) -> dict:
    """One bake in a fresh process and a fresh cache: its --json report plus peak memory."""
    cache = Path(tempfile.mkdtemp(dir=workdir, prefix="cache-"))
    args = [sys.executable, "-c", "from translume.app.bench_scale import child; child()", str(mesh), material,
            str(cache), dask or "", memory_limit or "", str(max_samples)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mon = _TreeRss(proc.pid)
    out, err = proc.communicate()
    mon.stop()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"bake of {mesh.name} failed: {err.strip().splitlines()[-1] if err.strip() else proc.returncode}")
    rep = json.loads(out.strip().splitlines()[-1])
    import shutil

    shutil.rmtree(cache, ignore_errors=True)
    rep.update(wall_seconds=round(wall, 3), peak_rss=int(rep.get("peak_rss_self", 0)),
               peak_rss_sampled=int(mon.peak_one), peak_rss_tree=int(mon.peak_total))
    rep["peak_rss"] = max(rep["peak_rss"], rep["peak_rss_sampled"])
    return rep


def child() -> None:
    """The bake process of :func:`run_one` (argv: mesh material cache dask memory max_samples)."""
    import resource

    from translume.assets.materials import get_material
    from translume.bake.chunks import parse_memory
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    from translume.progress import NullProgress

    class PeakByStage(NullProgress):
        """The process's peak RSS so far at the end of each stage (which stage raised it)."""

        def __init__(self):
            self.peaks = {}

        def finish(self, stage, seconds, reused):
            self.peaks[stage] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    mesh, material, cache, dask, memory, max_samples = sys.argv[1:7]
    prog = PeakByStage()
    res = bake(mesh, get_material(material), BakeParams(max_samples=int(max_samples)), store=CacheStore(cache),
               dask=dask or None, memory_limit=parse_memory(memory) if memory else None, progress=prog)
    rep = res.report()
    rep["peak_rss_self"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    rep["peak_rss_by_stage"] = prog.peaks
    rep.pop("mesh_notes", None)
    print(json.dumps(rep))


def growth_exponent(x, y) -> float:
    """Slope of log y against log x (least squares)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])


def cost_model(rep: dict, machines: tuple[int, ...] = (1, 2, 4, 8, 16)) -> list[dict]:
    """Predicted seconds of the bake on N machines from one measured single-process bake:
    the chunked stages divide by N (each machine as fast as this one), the rest stays
    serial on the client, and the transfers add the shared inputs sent to each machine once
    plus the results sent back once, at :data:`NETWORK_BYTES_PER_S`."""
    st = rep["stages"]
    par = sum(st.get(k, {}).get("seconds", 0.0) for k in PARALLEL_STAGES)
    total = rep["seconds"]
    serial = max(0.0, total - par)
    shared = rep.get("shared_bytes_estimate", 0)
    results = rep["bytes"]
    out = []
    for n in machines:
        transfer = (n * shared + results) / NETWORK_BYTES_PER_S if n > 1 else 0.0
        out.append({"machines": n, "seconds": round(serial + par / n + transfer, 1),
                    "parallel_s": round(par / n, 1), "serial_s": round(serial, 1), "transfer_s": round(transfer, 1)})
    return out


def shared_bytes_estimate(vertices: int, samples: int, terms: int = 128) -> int:
    """Bytes of the shared inputs a worker gets once: the mesh (positions, normals, triangles
    in float64/int64), the samples and their float64 vectors."""
    return int(vertices * (3 * 8 * 2 + 2 * 3 * 8) + samples * (7 * 8 + terms * (8 + 4)))


def pair_order(dask: str | None, pairs: int) -> list[tuple[int, str | None]]:
    """(pair, mode) in the order the bakes of one size run: single then cluster, then the
    other way round, and so on (A B B A A B ...), so that a drift of the machine's speed
    within the size's runs falls on both modes alike; single process only without dask."""
    if not dask:
        return [(i, None) for i in range(pairs)]
    out = []
    for i in range(pairs):
        out += [(i, None), (i, dask)] if i % 2 == 0 else [(i, dask), (i, None)]
    return out


def lower_median(values, key=None):
    """The median of an odd count, the lower of the middle two of an even count: a value
    that was measured (a run, with ``key`` its seconds), not an average of two."""
    ranked = sorted(values, key=key)
    return ranked[(len(ranked) - 1) // 2]


def bench_scale(sizes=DEFAULT_SIZES, material: str = "skin1", dask: str | None = "local:2",
                memory_limit: str | None = None, max_samples: int = 40000, log=print, pairs: int = 1,
                runner=None) -> dict:
    """Run the benchmark; returns the rows, the exponents and the cost model.  pairs: bakes
    per size and mode, alternated (:func:`pair_order`); runner: :func:`run_one` (a test's
    stand-in)."""
    if pairs < 1:
        raise ValueError(f"--pairs must be at least 1, got {pairs}")
    runner = runner or run_one
    rows = []
    with tempfile.TemporaryDirectory(prefix="translume-scale-") as d:
        work = Path(d)
        done = set()
        for n in sizes:
            mesh = work / f"torus-{n}.ply"
            nv = write_torus(mesh, n)
            if nv in done:  # a size repeated, or two that give the same torus
                log(f"{n} vertices: the torus of {nv} vertices is already measured; skipped")
                os.unlink(mesh)
                continue
            done.add(nv)
            for pair, mode in pair_order(dask, pairs):
                rep = runner(mesh, material, mode, memory_limit, max_samples, work)
                rep["shared_bytes_estimate"] = shared_bytes_estimate(nv, rep["samples"])
                row = {"vertices": nv, "mode": mode or "single", "pair": pair, "seconds": rep["seconds"],
                       "peak_rss": rep["peak_rss"], "peak_rss_tree": rep["peak_rss_tree"], "bytes": rep["bytes"],
                       "samples": rep["samples"], "chunks": rep.get("chunks"),
                       "stages": {k: v.get("seconds") for k, v in rep["stages"].items()},
                       "peak_rss_by_stage": rep.get("peak_rss_by_stage"), "report": rep}
                rows.append(row)
                log(f"{nv:>9} vertices  {row['mode']:>8}{'' if pairs == 1 else f' (pair {pair + 1}/{pairs})'}  "
                    f"{row['seconds']:8.1f} s  peak RSS "
                    f"{row['peak_rss'] / 2**30:5.2f} GiB (tree {row['peak_rss_tree'] / 2**30:5.2f} GiB)  "
                    f"entries {row['bytes'] / 1e6:7.1f} MB")
            os.unlink(mesh)
    out = {"rows": [{k: v for k, v in r.items() if k != "report"} for r in rows], "pairs": pairs}
    # one row per size and mode for the exponents and the cost model: the median run
    single = [lower_median([r for r in rows if r["mode"] == "single" and r["vertices"] == nv],
                           key=lambda r: r["seconds"]) for nv in dict.fromkeys(r["vertices"] for r in rows)]
    if len(single) >= 2:
        big = [r for r in single if r["vertices"] >= 100_000] or single
        out["time_exponent"] = round(growth_exponent([r["vertices"] for r in big], [r["seconds"] for r in big]), 3)
        out["memory_exponent"] = round(growth_exponent([r["vertices"] for r in big],
                                                       [r["peak_rss"] for r in big]), 3)
        out["exponents_from"] = [r["vertices"] for r in big]
    if single:
        out["cost_model"] = {"vertices": single[-1]["vertices"], "machines": cost_model(single[-1]["report"])}
    if dask:
        seconds = {(r["vertices"], r["mode"], r["pair"]): r["seconds"] for r in rows}
        out["dask_over_single"] = []
        for s in single:
            nv = s["vertices"]
            ratios = [seconds[nv, dask, p] / seconds[nv, "single", p] for p in range(pairs)]
            entry = {"vertices": nv, "ratio": round(lower_median(ratios), 3)}
            if pairs > 1:
                entry["pair_ratios"] = [round(x, 3) for x in ratios]
            out["dask_over_single"].append(entry)
    return out
