#!/usr/bin/env python3
"""Compile translume's numba kernels into the on-disk cache before the test suite starts.

On a fresh clone the cache is empty, and the suite's worker processes, which start at the
same moment, each compiled the same large kernels (the hierarchy's, single scattering's,
the compression's: 20-45 s each on the CI machine) before either had written them. One
cold bake and render of a small ball compile about 200 s of kernels in one process.
``./test.sh`` runs this twice at once, in two parts that need few kernels in common:

  bake     a bake of the ball with single scattering (the bake's kernels);
  render   a render of the ball without single scattering (the relight, shade,
           lighting, key-light and ground kernels, and the bake's multiple scattering).

The kernels then load from the cache in every later process.  Usage:
``warm_kernels.py bake|render`` (NUMBA_CACHE_DIR as the suite's).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0] not in ("bake", "render"):
        print("usage: warm_kernels.py bake|render", file=sys.stderr)
        return 2
    part = argv[0]
    t0 = time.perf_counter()
    import open3d as o3d

    from translume.app.cli import main as cli

    with tempfile.TemporaryDirectory(prefix="translume-warm-") as d:
        ball = Path(d) / "ball.ply"
        o3d.io.write_triangle_mesh(str(ball), o3d.geometry.TriangleMesh.create_sphere(radius=8.0, resolution=16))
        common = [str(ball), "--max-samples", "256", "--cache-dir", str(Path(d) / "cache"), "--progress", "none",
                  "-q"]
        if part == "bake":
            rc = cli(["bake", *common])
        else:
            rc = cli(["render", *common, "--no-single", "--env", "park", "--size", "48", "36",
                      "--components", "multiple,specular,plane", "--out", str(Path(d) / "ball.exr")])
    print(f"translume: kernels of the {part} compiled in {time.perf_counter() - t0:.0f} s"
          + ("" if rc == 0 else f" (exit {rc})"), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
