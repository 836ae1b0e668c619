"""``translume doctor``: is this machine set up for ``render`` and ``view``?

Every check gives one line (``ok``, ``warn``, ``FAIL`` or ``note``); a check that does not
pass adds one indented line saying what to install or set.  The checks:

* ``python``   - the interpreter against the lock (``requirements.lock`` is for CPython 3.11);
* ``packages`` - every package in ``requirements.lock`` installed at its locked version
  (a missing dependency of translume fails, other differences warn);
* ``egl``      - a standalone moderngl EGL context and its renderer string (llvmpipe or a GPU);
* ``vulkan``   - the Vulkan loader, the ICD files it reads (``$VK_ICD_FILENAMES``,
  ``$VK_DRIVER_FILES`` or the ``vulkan/icd.d`` folders) and the device Open3D's renderer
  would most likely pick (a discrete GPU before an integrated one, then a virtual one,
  then a CPU implementation such as lavapipe);
* ``display``  - ``$DISPLAY`` (the X server answers) or ``$WAYLAND_DISPLAY``;
* ``embree``   - ray throughput of ``open3d.t.geometry.RaycastingScene`` on a small sphere;
* ``numba``    - compiling a tiny ``njit`` function, and where numba caches (``$NUMBA_CACHE_DIR``);
* ``cache``    - the transport cache folder (``--cache-dir``, ``$TRANSLUME_CACHE_DIR`` or the
  platform user cache folder, as ``cache.store``): path, writable, free space, entries;
* ``extra:*``  - optional extras (``test``: pytest; ``reference``: mitsuba; ``dask``: dask and
  distributed); not installed is a note, never a failure.

The EGL, Vulkan, Embree and numba checks run in subprocesses (in parallel, each with
``--timeout``), so a driver that crashes or hangs cannot take the doctor down.

Exit status: 0 when ``render`` and ``view`` have what they need, 1 when a check that one
of them needs fails.  ``render`` needs the installed dependencies, EGL, numba, Embree and a
writable cache; ``view`` also needs Vulkan and a display.  A missing display alone is a
warning, not a failure: on a headless machine ``render`` still works, and the viewer runs
under Xvfb.  Version differences from the lock, little free space and an unwritable numba
cache are warnings too.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

from translume.errors import one_line

#: The interpreter the lock is made for (``scripts/lock.sh`` passes ``--python-version`` 3.11).
LOCK_PYTHON = (3, 11)
ROOT = Path(__file__).resolve().parents[1]
LOCK_FILE = ROOT / "requirements.lock"
BOOTSTRAP = "run scripts/bootstrap.sh (or: pip install --require-hashes -r requirements.lock)"
#: Optional extras reported by the doctor: extra name -> distributions that make it up.
EXTRAS = {"test": ("pytest",), "reference": ("mitsuba",), "dask": ("dask", "distributed")}
#: Below this much free space in the cache folder the doctor warns (a large bake is ~150 MB).
LOW_SPACE_BYTES = 1 << 30
#: Shared libraries that native wheels load, and the Debian/Ubuntu packages that provide them.
APT_FOR_LIBRARY = {"libusb-1.0": "libusb-1.0-0", "libgomp": "libgomp1", "libEGL": "libegl1 libgl1-mesa-dri",
                   "libGL": "libgl1 libglx-mesa0", "libvulkan": "libvulkan1 mesa-vulkan-drivers",
                   "libX11": "libx11-6", "libOpenGL": "libopengl0"}
SOFTWARE_GL = ("llvmpipe", "softpipe", "swrast", "swiftshader", "lavapipe")
OK, WARN, FAIL, NOTE = "ok", "warn", "fail", "note"
#: Which commands need each check to pass (a failed one makes the exit status 1). The display
#: is needed by `view` but only ever warns: a headless machine still renders.
NEEDS = {"packages": ("render", "view"), "egl": ("render", "view"), "embree": ("render", "view"),
         "numba": ("render", "view"), "cache": ("render", "view"), "vulkan": ("view",), "display": ("view",)}


@dataclass
class Check:
    """One line of the report; ``fix`` says what to install or set when it does not pass."""

    name: str
    status: str
    detail: str
    fix: str = ""
    needed_by: tuple[str, ...] = ()
    data: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.needed_by:
            self.needed_by = NEEDS.get(self.name, ())


# ----------------------------------------------------------------------------- helpers

def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _fix_for_import_error(text: str, package: str) -> str:
    """What to do about an import failure: the apt package for a missing shared library, else pip."""
    m = re.search(r"(lib[A-Za-z0-9_.+-]+?)\.so\b", text)
    if m and ("cannot open shared object" in text or "No such file" in text):
        lib = m.group(1)
        for prefix, apt in APT_FOR_LIBRARY.items():
            if lib.startswith(prefix):
                return f"install the system library: sudo apt-get install -y {apt} (scripts/bootstrap.sh does it)"
        return f"install the system package that provides {lib} (apt-file search {lib}.so)"
    return f"install {package}: {BOOTSTRAP}"


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def read_lock(path: Path = LOCK_FILE) -> dict[str, str]:
    """``{normalised name: version}`` of the ``name==version`` pins in a requirements lock."""
    pins = {}
    for line in path.read_text().splitlines():
        m = re.match(r"([A-Za-z0-9][A-Za-z0-9._-]*)(?:\[[^\]]*\])?==([^\s;\\]+)", line)
        if m:
            pins[_norm(m.group(1))] = m.group(2)
    return pins


def core_requirements() -> list[str]:
    """Names of translume's own (non-extra) dependencies, from its metadata or pyproject.toml."""
    from importlib import metadata

    try:
        reqs = metadata.requires("translume") or []
    except metadata.PackageNotFoundError:
        reqs = []
    if not reqs and (ROOT / "pyproject.toml").is_file():
        import tomllib

        reqs = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    out = []
    for r in reqs:
        if "extra" in r.partition(";")[2]:
            continue
        m = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", r.strip())
        if m:
            out.append(_norm(m.group(0)))
    return out


def _writable(path: Path) -> tuple[bool, str, Path | None]:
    """Can ``path`` be used as a folder to write into (creating it if needed)?

    Returns (ok, reason, the nearest existing ancestor).  A temporary file is created and
    removed in ``path`` (or, when it does not exist yet, in that ancestor); nothing else is
    left behind.
    """
    p = path.absolute()
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            return False, "no existing parent folder", None
        probe = probe.parent
    if not probe.is_dir():
        return False, f"{probe} is not a folder", probe
    try:
        fd, name = tempfile.mkstemp(prefix=".translume-doctor-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        return False, f"cannot write in {probe}: {exc.strerror or exc}", probe
    return True, "writable" if probe == p else f"can be created (in {probe})", probe


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


# ----------------------------------------------------------------------------- subprocess probes

_VULKAN_PROBE = r"""
import ctypes, json, struct
try:
    lib = ctypes.CDLL("libvulkan.so.1")
except OSError as exc:
    print(json.dumps({"loader": False, "error": str(exc)})); raise SystemExit(0)

class AppInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_int), ("pNext", ctypes.c_void_p), ("pApplicationName", ctypes.c_char_p),
                ("applicationVersion", ctypes.c_uint32), ("pEngineName", ctypes.c_char_p),
                ("engineVersion", ctypes.c_uint32), ("apiVersion", ctypes.c_uint32)]

class InstanceInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_int), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.POINTER(AppInfo)), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]

app = AppInfo(0, None, b"translume-doctor", 1, b"none", 0, (1 << 22) | (1 << 12))  # Vulkan 1.1
info = InstanceInfo(1, None, 0, ctypes.pointer(app), 0, None, 0, None)
inst = ctypes.c_void_p()
lib.vkCreateInstance.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
lib.vkEnumeratePhysicalDevices.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
lib.vkGetPhysicalDeviceProperties.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
lib.vkDestroyInstance.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
res = lib.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(inst))
if res != 0:
    names = {-1: "VK_ERROR_OUT_OF_HOST_MEMORY", -3: "VK_ERROR_INITIALIZATION_FAILED",
             -9: "VK_ERROR_INCOMPATIBLE_DRIVER, no usable Vulkan driver"}
    print(json.dumps({"loader": True, "error": f"vkCreateInstance returned {res} ({names.get(res, 'error')})"}))
    raise SystemExit(0)
n = ctypes.c_uint32(0)
lib.vkEnumeratePhysicalDevices(inst, ctypes.byref(n), None)
handles = (ctypes.c_void_p * max(n.value, 1))()
lib.vkEnumeratePhysicalDevices(inst, ctypes.byref(n), handles)
devices = []
for i in range(n.value):
    buf = ctypes.create_string_buffer(8192)  # VkPhysicalDeviceProperties is ~830 bytes
    lib.vkGetPhysicalDeviceProperties(handles[i], buf)
    api, drv, vendor, device, kind, name = struct.unpack_from("<5I256s", buf.raw)
    devices.append({"name": name.split(b"\0")[0].decode(errors="replace"), "type": kind, "vendor": vendor,
                    "api": f"{api >> 22}.{(api >> 12) & 0x3ff}.{api & 0xfff}"})
lib.vkDestroyInstance(inst, None)
print(json.dumps({"loader": True, "devices": devices}))
"""

_EMBREE_PROBE = r"""
import json, time
import numpy as np
import open3d as o3d
mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_sphere(1.0, 20))
scene = o3d.t.geometry.RaycastingScene()
scene.add_triangles(mesh)
n = 100000
rng = np.random.default_rng(0)
d = rng.normal(size=(n, 3)).astype(np.float32)
o = np.zeros((n, 3), np.float32) + np.float32(0.25) * d / np.linalg.norm(d, axis=1, keepdims=True)
rays = o3d.core.Tensor(np.hstack([o, d]))
hits = scene.cast_rays(rays)  # warm-up (builds the BVH)
best = float("inf")
for _ in range(3):
    t = time.perf_counter()
    hits = scene.cast_rays(rays)
    best = min(best, time.perf_counter() - t)
frac = float(np.isfinite(hits["t_hit"].numpy()).mean())
print(json.dumps({"open3d": o3d.__version__, "triangles": int(len(mesh.triangle.indices)), "rays": n,
                  "seconds": best, "hit_fraction": frac}))
"""

_NUMBA_PROBE = r"""
import json, time
t0 = time.perf_counter()
import numba
import numpy as np
t1 = time.perf_counter()

@numba.njit(cache=False)
def total(a):
    s = 0.0
    for x in a:
        s += x
    return s

value = total(np.arange(10.0))
t2 = time.perf_counter()
try:
    import numba.np.ufunc.omppool  # noqa: F401
    omp = True
except ImportError:
    omp = False
print(json.dumps({"numba": numba.__version__, "import_s": t1 - t0, "compile_s": t2 - t1, "value": value,
                  "cache_dir": numba.config.CACHE_DIR, "omp": omp}))
"""


def run_probe(source: str, timeout: float) -> tuple[dict | None, str]:
    """Run ``python -c source`` (its last stdout line is JSON); (result, '') or (None, one-line error)."""
    try:
        proc = subprocess.run([sys.executable, "-c", source], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"did not finish within {timeout:g} s (a hanging driver?)"
    except OSError as exc:
        return None, f"could not start a Python subprocess: {exc}"
    if proc.returncode != 0:
        if proc.returncode < 0:
            import signal

            try:
                sig = signal.Signals(-proc.returncode).name
            except ValueError:
                sig = f"signal {-proc.returncode}"
            return None, f"the check crashed ({sig})"
        lines = [ln.strip() for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
        return None, lines[-1] if lines else f"exit code {proc.returncode}"
    out = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    try:
        return json.loads(out[-1]), ""
    except (IndexError, ValueError):
        return None, f"unexpected output: {one_line(proc.stdout)[:120]!r}"


def probe_egl(timeout: float) -> tuple[bool, str]:
    """(ok, renderer or reason), from the same subprocess probe the GL tests use."""
    try:
        from translume.bake.vis_gl import gl_available
    except Exception as exc:  # numpy missing, say
        return False, f"cannot import the GL backend: {one_line(exc)}"
    return gl_available(timeout)


def probe_vulkan(timeout: float):
    return run_probe(_VULKAN_PROBE, timeout)


def probe_embree(timeout: float):
    return run_probe(_EMBREE_PROBE, timeout)


def probe_numba(timeout: float):
    return run_probe(_NUMBA_PROBE, timeout)


# ----------------------------------------------------------------------------- checks

def check_python() -> Check:
    v = sys.version_info
    text = f"{v.major}.{v.minor}.{v.micro} ({sys.implementation.name})"
    want = ".".join(map(str, LOCK_PYTHON))
    if (v.major, v.minor) != LOCK_PYTHON or sys.implementation.name != "cpython":
        return Check("python", WARN, f"{text}; requirements.lock is for CPython {want}",
                     f"use CPython {want} for the locked set-up (PYTHON=python{want} scripts/bootstrap.sh); "
                     "other versions install from the ranges in pyproject.toml", data={"version": text})
    return Check("python", OK, f"{text}, as the lock", data={"version": text})


def check_packages(lock: Path = LOCK_FILE) -> Check:
    core = core_requirements()
    missing_core = [n for n in core if _version(n) is None]
    if not lock.is_file():
        if missing_core:
            return Check("packages", FAIL, f"not installed: {', '.join(missing_core)} (no requirements.lock here)",
                         "pip install translume (or from a clone: scripts/bootstrap.sh)")
        return Check("packages", NOTE, f"{len(core)} dependencies installed; no requirements.lock "
                     "(not a clone): versions not compared")
    pins = read_lock(lock)
    wrong, missing = [], []
    for name, want in sorted(pins.items()):
        have = _version(name)
        if have is None:
            missing.append(name)
        elif have != want and not _same_version(have, want):
            wrong.append(f"{name} {have} (lock {want})")
    missing_core += [n for n in missing if n in core and n not in missing_core]
    data = {"locked": len(pins), "missing": missing, "different": wrong}
    if missing_core:
        return Check("packages", FAIL, f"not installed: {', '.join(sorted(set(missing_core)))}", BOOTSTRAP,
                     data=data)
    if missing or wrong:
        parts = ([f"{len(wrong)} differ: " + ", ".join(wrong[:4]) + (" ..." if len(wrong) > 4 else "")] if wrong
                 else []) + ([f"not installed: {', '.join(missing[:6])}" + (" ..." if len(missing) > 6 else "")]
                             if missing else [])
        return Check("packages", WARN, f"{len(pins)} locked; " + "; ".join(parts), BOOTSTRAP, data=data)
    return Check("packages", OK, f"all {len(pins)} packages of requirements.lock at their locked versions",
                 data=data)


def _same_version(a: str, b: str) -> bool:
    try:
        from packaging.version import Version

        return Version(a) == Version(b)
    except Exception:
        return False


def check_egl(result: tuple[bool, str]) -> Check:
    ok, text = result
    if not ok:
        if "No module named" in text:
            fix = f"install moderngl: {BOOTSTRAP}"
        else:
            fix = ("install Mesa's EGL (llvmpipe works without a GPU): sudo apt-get install -y libegl1 "
                   "libgl1-mesa-dri (scripts/bootstrap.sh does it); check __EGL_VENDOR_LIBRARY_FILENAMES, EGL_PLATFORM")
        return Check("egl", FAIL, text, fix)
    software = any(s in text.lower() for s in SOFTWARE_GL)
    kind = "software rasteriser, no GPU" if software else "GPU"
    return Check("egl", OK, f"{text}: {kind}", data={"renderer": text, "gpu": not software})


def icd_files() -> tuple[list[Path], str]:
    """The Vulkan ICD manifests the loader reads, and where from (an environment variable or the folders)."""
    for var in ("VK_DRIVER_FILES", "VK_ICD_FILENAMES"):
        value = os.environ.get(var, "").strip()
        if value:
            return [Path(p) for p in value.split(os.pathsep) if p], f"${var}"
    dirs = [Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")]
    dirs += [Path(d) for d in (os.environ.get("XDG_CONFIG_DIRS") or "/etc/xdg").split(os.pathsep) if d]
    dirs += [Path("/etc")]
    dirs += [Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")]
    dirs += [Path(d) for d in (os.environ.get("XDG_DATA_DIRS") or "/usr/local/share:/usr/share").split(os.pathsep)
             if d]
    found = []
    for d in dirs:
        folder = d / "vulkan" / "icd.d"
        if folder.is_dir():
            found += sorted(folder.glob("*.json"))
    return found, "vulkan/icd.d folders"


_VK_TYPES = {0: "other", 1: "integrated GPU", 2: "discrete GPU", 3: "virtual GPU", 4: "CPU"}
_VK_RANK = {2: 0, 1: 1, 3: 2, 4: 3, 0: 4}
_VK_VENDOR_ICD = {0x10005: ("lvp",), 0x8086: ("intel",), 0x1002: ("radeon", "amd"), 0x10DE: ("nvidia",)}


def check_vulkan(result) -> Check:
    files, source = icd_files()
    names = [f.name for f in files]
    fix = ("install the Vulkan loader and Mesa's drivers (lavapipe runs on the CPU): sudo apt-get install -y "
           "libvulkan1 mesa-vulkan-drivers (scripts/bootstrap.sh does it)")
    data = {"icd_files": [str(f) for f in files], "icd_source": source}
    info, err = result
    if info is None:
        return Check("vulkan", FAIL, f"Vulkan probe failed: {err}", fix, data=data)
    if not info.get("loader"):
        return Check("vulkan", FAIL, f"no Vulkan loader (libvulkan.so.1): {one_line(info.get('error', ''))}",
                     fix, data=data)
    devices = info.get("devices") or []
    data["devices"] = devices
    if not devices:
        why = info.get("error") or "no Vulkan device"
        extra = f" (ICDs from {source}: {', '.join(names) or 'none'})"
        if source.startswith("$"):
            fix += f"; or unset {source[1:]}"
        return Check("vulkan", FAIL, why + extra, fix, data=data)
    best = min(devices, key=lambda d: _VK_RANK.get(d["type"], 9))
    icd = next((f for f in files for key in _VK_VENDOR_ICD.get(best["vendor"], ()) if key in f.name), None)
    data["selected"] = dict(best, icd=str(icd) if icd else None)
    kind = _VK_TYPES.get(best["type"], "device")
    more = f" (of {len(devices)} devices)" if len(devices) > 1 else ""
    via = f" via {icd}" if icd else ""
    return Check("vulkan", OK, f"{best['name']} ({kind}, Vulkan {best['api']}){more}{via}; "
                 f"{len(files)} ICD files from {source}", data=data)


def check_display_env() -> Check:
    try:
        from translume.app.viewer import check_display
    except Exception as exc:
        return Check("display", WARN, f"cannot check: {one_line(exc)}")
    try:
        check_display()
    except Exception as exc:
        return Check("display", WARN, one_line(exc).split(";")[0] + " (render works without one)",
                     "for `view` set DISPLAY (or WAYLAND_DISPLAY), or run it under Xvfb: xvfb-run -a translume view")
    if os.environ.get("WAYLAND_DISPLAY"):
        return Check("display", OK, f"WAYLAND_DISPLAY={os.environ['WAYLAND_DISPLAY']}")
    return Check("display", OK, f"DISPLAY={os.environ.get('DISPLAY')} (the X server answers)")


def check_embree(result) -> Check:
    info, err = result
    if info is None:
        return Check("embree", FAIL, f"Open3D ray casting failed: {err}", _fix_for_import_error(err, "open3d"))
    rate = info["rays"] / max(info["seconds"], 1e-9)
    if not info["hit_fraction"] > 0.99:
        return Check("embree", FAIL, f"RaycastingScene returned wrong hits ({info['hit_fraction']:.0%} of rays "
                     "from inside a sphere hit it)", f"reinstall open3d: {BOOTSTRAP}", data=info)
    return Check("embree", OK, f"{rate / 1e6:.1f} Mrays/s (open3d {info['open3d']} RaycastingScene, "
                 f"{info['triangles']} triangles)", data=dict(info, rays_per_s=rate))


def check_numba(result) -> Check:
    info, err = result
    if info is None:
        return Check("numba", FAIL, f"cannot compile with numba: {err}", _fix_for_import_error(err, "numba"))
    from translume.bake import kernel_cache_dir

    where = kernel_cache_dir()  # $NUMBA_CACHE_DIR (or bake/__pycache__/numba) / source digest
    label = f"{where} (one folder per version of the sources)"
    ok, why, _ = _writable(where)
    text = (f"{info['numba']}, a test function compiled in {info['compile_s']:.2f} s "
            f"(import {info['import_s']:.2f} s); cache: {label} ({why})")
    data = dict(info, cache_path=str(where), cache_writable=ok)
    if not ok:
        return Check("numba", WARN, text, "set NUMBA_CACHE_DIR to a writable folder (else kernels are compiled "
                     "again at every start)", data=data)
    return Check("numba", OK, text, data=data)


def check_cache(cache_dir: str | None) -> Check:
    if cache_dir is not None:
        root, source = Path(cache_dir).expanduser(), "--cache-dir"
    elif os.environ.get("TRANSLUME_CACHE_DIR", "").strip():
        root, source = Path(os.environ["TRANSLUME_CACHE_DIR"].strip()).expanduser(), "$TRANSLUME_CACHE_DIR"
    else:
        try:
            from translume.cache.store import default_root

            root, source = default_root(), "platformdirs user cache"
        except Exception as exc:
            return Check("cache", FAIL, f"cannot find the default cache folder: {one_line(exc)}",
                         f"install platformdirs: {BOOTSTRAP}")
    ok, why, existing = _writable(root)
    data = {"path": str(root), "source": source, "writable": ok}
    fix = "pass --cache-dir DIR or set TRANSLUME_CACHE_DIR to a writable folder"
    if not ok:
        return Check("cache", FAIL, f"{root} ({source}) is not writable: {why}", fix, data=data)
    free = shutil.disk_usage(existing).free if existing is not None else 0
    data["free_bytes"] = free
    entries = nbytes = 0
    if root.is_dir():
        try:
            from translume.cache.store import CacheStore

            infos = CacheStore(root, on_warning=lambda msg: None).list()
            entries, nbytes = len(infos), sum(i.nbytes for i in infos)
        except Exception as exc:
            data["list_error"] = one_line(exc)
    data.update(entries=entries, bytes=nbytes)
    text = f"{root} ({source}): {why}, {_gb(free)} free, {entries} entries ({nbytes / 1e6:.0f} MB)"
    if free < LOW_SPACE_BYTES:
        return Check("cache", WARN, text, "free some disk space or point --cache-dir / TRANSLUME_CACHE_DIR "
                     "elsewhere: a large bake takes ~150 MB", data=data)
    return Check("cache", OK, text, data=data)


def check_extras() -> list[Check]:
    out = []
    for extra, dists in EXTRAS.items():
        have = {d: _version(d) for d in dists}
        if all(have.values()):
            text = ", ".join(f"{d} {v}" for d, v in have.items())
            out.append(Check(f"extra:{extra}", OK, text, data=have))
        else:
            lacking = [d for d, v in have.items() if v is None]
            out.append(Check(f"extra:{extra}", NOTE, f"optional, not installed ({', '.join(lacking)})",
                             f"only if you want it: pip install {' '.join(lacking)}", data=have))
    return out


# ----------------------------------------------------------------------------- the command

def run_checks(cache_dir: str | None = None, timeout: float = 30.0) -> list[Check]:
    """All checks, the subprocess ones in parallel."""
    with ThreadPoolExecutor(max_workers=4) as pool:
        egl = pool.submit(probe_egl, timeout)
        vulkan = pool.submit(probe_vulkan, timeout)
        numba = pool.submit(probe_numba, timeout)
        checks = [check_python(), check_packages()]
        display = check_display_env()
        cache = check_cache(cache_dir)
        numba_result = numba.result()
        embree = pool.submit(probe_embree, timeout)  # after numba's compile: a fairer ray rate on few cores
        checks += [check_egl(egl.result()), check_vulkan(vulkan.result()), display,
                   check_embree(embree.result()), check_numba(numba_result), cache]
    return checks + check_extras()


def readiness(checks: list[Check]) -> dict[str, list[str]]:
    """``{"render": [failed checks it needs], "view": [...]}``."""
    return {cmd: [c.name for c in checks if c.status == FAIL and cmd in c.needed_by] for cmd in ("render", "view")}


def cmd_doctor(ns: argparse.Namespace) -> int:
    """``translume doctor``: print the report; exit 1 when `render` or `view` lacks something it needs."""
    t0 = time.perf_counter()
    checks = run_checks(getattr(ns, "cache_dir", None), getattr(ns, "timeout", 30.0))
    ready = readiness(checks)
    code = 1 if ready["render"] or ready["view"] else 0
    seconds = time.perf_counter() - t0
    if getattr(ns, "json", False):
        print(json.dumps({"exit_code": code, "render_ready": not ready["render"], "view_ready": not ready["view"],
                          "seconds": round(seconds, 2), "checks": [asdict(c) for c in checks]}))
        return code
    from translume import __version__

    print(f"translume {__version__} doctor ({sys.executable})")
    width = max(len(c.name) for c in checks)
    for c in checks:
        print(f"  {c.status.upper() if c.status == FAIL else c.status:<4}  {c.name:<{width}}  {c.detail}")
        if c.fix and c.status in (FAIL, WARN):
            print(f"  {'':<4}  {'':<{width}}  -> {c.fix}")
    display_warn = any(c.name == "display" and c.status == WARN for c in checks)

    def state(cmd: str) -> str:
        if ready[cmd]:
            return f"NOT ready (needs {', '.join(ready[cmd])})"
        return "ready, once a display is available" if cmd == "view" and display_warn else "ready"

    print(f"render: {state('render')}; view: {state('view')} ({seconds:.1f} s)")
    return code


__all__ = ["Check", "cmd_doctor", "read_lock", "readiness", "run_checks"]
