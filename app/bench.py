"""``translume bench bake`` (the options: ``app.cli.bench``): a bake from an empty cache, timed
stage by stage, for docs/BENCHMARKS.md; and :func:`machine_info` for every benchmark record."""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time


def machine_info() -> dict:
    """A short description of this machine for benchmark records."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}"}


def bench_bake(ns, material, params) -> int:
    """Bake ``ns.mesh`` from an empty cache (a temporary one unless --cache-dir) and report."""
    from translume.app.cli.common import progress_from
    from translume.bake.pipeline import bake
    from translume.cache.store import CacheStore

    with tempfile.TemporaryDirectory(prefix="translume-bench-") as tmp:
        store = CacheStore(ns.cache_dir or tmp)
        t0 = time.perf_counter()
        res = bake(ns.mesh, material, params, unit_mm=ns.unit_mm, store=store, force=True,
                   progress=progress_from(ns))
        wall = time.perf_counter() - t0
        total_bytes = store.total_bytes()
    st = res.stages
    vis = st.get("visibility", {})
    out = {"mesh": ns.mesh, "material": material.name, "vertices": res.vertices,
           "triangles": res.triangles, "samples": res.samples, "seconds": round(wall, 3),
           "stages": st, "transport_bytes": res.bytes, "cache_bytes": total_bytes,
           "visibility_backend": vis.get("backend"),
           "rays_per_s": round(vis["rays"] / vis["seconds"]) if vis.get("seconds") else None,
           "single_bytes": res.single.nbytes if res.single is not None else 0,
           "vertex_rays_per_s": st.get("vertex-visibility", {}).get("rays_per_s"),
           "machine": machine_info()}
    if ns.json:
        print(json.dumps(out))
        return 0
    print(f"bench bake {ns.mesh} ({material.name}) on {out['machine']['cpu']}, {out['machine']['cores']} cores")
    print(f"  vertices {res.vertices}, triangles {res.triangles}, samples {res.samples}")
    for name, s in st.items():
        extra = ", ".join(f"{k}={v}" for k, v in s.items() if k not in ("seconds", "reused"))
        print(f"  {name:<17} {s['seconds']:9.3f} s  {extra}")
    if out["rays_per_s"]:
        print(f"  visibility: {out['rays_per_s'] / 1e6:.2f} M rays/s ({out['visibility_backend']})")
    if out["vertex_rays_per_s"]:
        print(f"  vertex visibility: {out['vertex_rays_per_s'] / 1e6:.2f} M rays/s")
    print(f"  total {wall:.2f} s; transport {res.bytes / 1e6:.1f} MB (single {out['single_bytes'] / 1e6:.1f} MB), "
          f"cache {total_bytes / 1e6:.1f} MB")
    return 0
