"""The robustness catalogue (issue 12): bad meshes, environment maps, flags, cache folders
and cache damage, each run through ``app.cli.main`` in this process.

Every bad input must end with the documented exit code, exactly one error line that
names the input, and no traceback; damage the cache can repair must end with exit 0 and
exactly one warning line naming the entry.  Then the properties the issue asks to show:
reoriented inward meshes, printed notes and sizes, scale messages, byte-identical
transport after ``--force``, one bake for one geometry in four formats, and one build
per stage for six concurrent identical bakes.

Bakes use the fuzz script's 42-vertex icosphere with a 64-sample cap (a second or two).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from translume.app.cli import main
from tests.test_cache_hardening import forge_array, fuzz
from tests.test_mesh import BROKEN, _ply, write_glb

REPO = Path(__file__).resolve().parents[1]
#: Cheap bake options (also what the damage cases rebuild with).
SMALL = ["--max-samples", "64", "--terms", "16", "--single-terms", "8", "--phase-terms", "2",
         "--single-samples", "2"]


def run(args: list[str], capsys) -> tuple[int, str, str]:
    """``translume ARGS`` in this process: (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        rc = exc.code if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    return rc, out, err


def one_error(err: str, needle: str) -> str:
    """The single error line of ``err``; it must name ``needle``; no traceback."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, err
    assert lines[0].startswith("translume") and needle.lower() in lines[0].lower(), (needle, err)
    return lines[0]


def first_use_order(v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Renumber the vertices in the order the triangles first use them (as an STL soup's
    merged vertices come back), so every format lists the same vertex order."""
    _, first = np.unique(t.ravel(), return_index=True)
    order = t.ravel()[np.sort(first)]
    rank = np.empty(len(v), np.int64)
    rank[order] = np.arange(len(order))
    return v[order], rank[t]


def sphere(radius: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """The 42-vertex icosphere at float32-exact positions, in first-use vertex order."""
    v, t = fuzz.icosphere(1, radius)
    return first_use_order(v.astype(np.float32).astype(np.float64), np.asarray(t, np.int64))


def tetra(size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-facing tetrahedron with edges of about ``size``."""
    v = size * np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    return v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_obj(path: Path, v, t) -> Path:
    path.write_text("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(v, float).tolist())
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in np.asarray(t).tolist()))
    return path


def write_ply(path: Path, v, t) -> Path:
    """Binary little-endian PLY with float32 positions."""
    v32, t32 = np.asarray(v, "<f4"), np.asarray(t, "<i4")
    head = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(v32)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(t32)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    faces = b"".join(b"\x03" + row.tobytes() for row in t32)
    path.write_bytes(head + v32.tobytes() + faces)
    return path


def write_stl(path: Path, v, t) -> Path:
    """Binary STL (a triangle soup with float32 corners)."""
    v = np.asarray(v, np.float64)
    body = b""
    for a, b, c in np.asarray(t):
        n = np.cross(v[b] - v[a], v[c] - v[a])
        n = n / np.linalg.norm(n)
        body += struct.pack("<12fH", *n, *v[a], *v[b], *v[c], 0)
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(t)) + body)
    return path


# ============================================================ meshes: one error line each

def _mesh_cases() -> dict[str, tuple[bytes | None, str]]:
    """file name -> (content, a fragment of the message); None: written by the case.

    The loader's own table (tests.test_mesh.BROKEN), through the command line here, and
    the cases only the command line meets."""
    return {
        **BROKEN,
        "inf.obj": (b"v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        "inf.ply": (_ply("inf 0 0\n1 0 0\n0 1 0\n", "3 0 1 2\n", 3, 1).encode(), "non-finite coordinate 'inf'"),
        "word.ply": (_ply("0 zero 0\n1 0 0\n0 1 0\n", "3 0 1 2\n", 3, 1).encode(), "not a number"),
        "points.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "has no triangles (3 vertices only"),
        "lines.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nl 2 3\n", "no triangles"),
        "huge.obj": (b"v 1e16 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n", "exceed"),
        "missing.obj": (None, "no such file"),
        "folder.obj": (None, "is a directory"),
        "metres.obj": (None, "--unit-mm 1000"),
        "nano.obj": (None, "--unit-mm 1e+08"),
    }


MESH_CASES = _mesh_cases()


@pytest.mark.parametrize("name", sorted(MESH_CASES))
def test_bad_mesh_file(name, tmp_path, capsys):
    data, fragment = MESH_CASES[name]
    path = tmp_path / name
    if data is not None:
        path.write_bytes(data)
    elif name == "folder.obj":
        path.mkdir()
    elif name == "metres.obj":  # a 20 cm tetrahedron in metres, read as mm: 0.2 mm
        write_obj(path, *tetra(0.2))
    elif name == "nano.obj":
        write_obj(path, *tetra(1e-6))
    rc, out, err = run(["bake", path, *SMALL, "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 2, err
    line = one_error(err, str(path))
    assert fragment in line, line
    assert out == ""


@pytest.mark.parametrize("spec, fragment", [("teapott", "not a bundled mesh"), ("", "mesh must be")])
def test_bad_mesh_name(spec, fragment, tmp_path, capsys):
    rc, _, err = run(["bake", spec, "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 2
    assert fragment in one_error(err, spec)


# ============================================================ flags

FLAG_CASES = {
    "bits": (["bake", "sphere", "--bits", "5"], "--bits"),
    "wavelet": (["bake", "sphere", "--wavelet", "daub4"], "--wavelet"),
    "resolution-cdf53": (["bake", "sphere", "--resolution", "128"], "--wavelet haar"),
    "resolution-odd": (["bake", "sphere", "--resolution", "30"], "--resolution"),
    "resolution-single": (["bake", "sphere", "--resolution", "8"], "--no-single"),
    "unit-negative": (["bake", "sphere", "--unit-mm", "-1"], "--unit-mm"),
    "unit-zero": (["bake", "sphere", "--unit-mm", "0"], "--unit-mm"),
    "unit-nan": (["bake", "sphere", "--unit-mm", "nan"], "--unit-mm"),
    "unit-inf": (["bake", "sphere", "--unit-mm", "inf"], "--unit-mm"),
    "sigma-s-nargs": (["bake", "sphere", "--sigma-s", "1", "1"], "--sigma-s"),
    "material": (["bake", "sphere", "--material", "unobtainium"], "unobtainium"),
    "terms-zero": (["bake", "sphere", "--terms", "0"], "--terms"),
    "terms-huge": (["bake", "sphere", "--terms", "999999"], "--terms"),
    "max-samples": (["bake", "sphere", "--max-samples", "3"], "--max-samples"),
    "epsilon": (["bake", "sphere", "--epsilon", "-1"], "--epsilon"),
    "spacing-zero": (["bake", "sphere", "--spacing", "0"], "--spacing"),
    "spacing-nan": (["bake", "sphere", "--spacing", "nan"], "--spacing"),
    "profile": (["bake", "sphere", "--profile", "gaussian"], "gaussian"),
    "phase-terms": (["bake", "sphere", "--phase-terms", "0"], "--phase-terms"),
    "single-samples": (["bake", "sphere", "--single-samples", "-1"], "--single-samples"),
    "single-terms": (["bake", "sphere", "--single-terms", "5000"], "--single-terms"),
    "terms-not-int": (["bake", "sphere", "--terms", "many"], "--terms"),
    "unknown-flag": (["bake", "sphere", "--frobnicate"], "frobnicate"),
    "unknown-command": (["nonsense"], "nonsense"),
    "render-size": (["render", "sphere", "--env", "white", "--size", "0", "10", "--out", "{tmp}/a.png"], "--size"),
    "render-fov": (["render", "sphere", "--env", "white", "--fov", "200", "--out", "{tmp}/a.png"], "--fov"),
    "render-components": (["render", "sphere", "--env", "white", "--components", "glow", "--out", "{tmp}/a.png"],
                          "glow"),
    "render-light-terms": (["render", "sphere", "--env", "white", "--light-terms", "0", "--out", "{tmp}/a.png"],
                           "--light-terms"),
    "render-resolution": (["render", "sphere", "--env", "white", "--resolution", "16", "--out", "{tmp}/a.png"],
                          "--resolution"),
    "render-rotate-nan": (["render", "sphere", "--env", "white", "--env-rotate", "nan", "--out", "{tmp}/a.png"],
                          "--env-rotate"),
    "render-out-format": (["render", "sphere", "--env", "white", "--out", "{tmp}/a.bmp"], "--out"),
    "render-out-slash": (["render", "sphere", "--env", "white", "--out", "{tmp}/rodir.exr/"], "rodir.exr/"),
    "render-out-folder": (["render", "sphere", "--env", "white", "--out", "{tmp}/sub.png"], "is a folder"),
    "render-out-missing": (["render", "sphere", "--env", "white", "--out", "{tmp}/nowhere/a.png"], "nowhere"),
}


@pytest.mark.parametrize("name", sorted(FLAG_CASES))
def test_bad_flag(name, tmp_path, capsys):
    args, needle = FLAG_CASES[name]
    (tmp_path / "sub.png").mkdir()
    args = [a.replace("{tmp}", str(tmp_path)) for a in args] + ["--cache-dir", str(tmp_path / "c")] \
        if args[0] in ("bake", "render") else args
    rc, out, err = run(args, capsys)
    assert rc == 2, err
    one_error(err, needle.replace("{tmp}", str(tmp_path)))
    assert not (tmp_path / "c").exists() or not list((tmp_path / "c").rglob("*.tlc")), "nothing is baked"
    assert not (tmp_path / "rodir.exr").exists()


# ============================================================ environment maps

def _write_env(path: Path, kind: str) -> None:
    from translume.assets.envmaps import write_exr

    img = np.ones((16, 32, 3), np.float32)
    if kind == "overflow":  # finite in float32, but its sums are not
        img[3, 5, 1] = 3e38
        write_exr(path, img)
    elif kind == "nan":  # the writer refuses NaN: write the file directly
        import OpenEXR

        img[0, 0, 0] = np.nan
        OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                     {c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}).write(str(path))
    elif kind == "garbage-exr":
        path.write_bytes(b"\x76\x2f\x31\x01" + bytes(200))
    elif kind == "magic-exr":
        path.write_bytes(b"not an exr at all")
    elif kind == "garbage-hdr":
        path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 4 +X 8\n" + b"\x02\x02" + bytes(5))
    elif kind == "truncated-ktx":
        path.write_bytes(b"\xabKTX 11\xbb\r\n\x1a\n" + bytes(20))
    elif kind == "unsupported":
        path.write_bytes(b"\x89PNG\r\n")


ENV_CASES = {
    "unknown-name": ("parc", None, "unknown environment 'parc'"),
    "missing-file": ("{tmp}/nope.hdr", None, "not found"),
    "overflow": ("{tmp}/sun.exr", "overflow", "largest 3e+38"),
    "nan": ("{tmp}/nan.exr", "nan", "non-finite"),
    "damaged-exr": ("{tmp}/bad.exr", "garbage-exr", "bad.exr"),
    "not-exr": ("{tmp}/magic.exr", "magic-exr", "bad magic"),
    "truncated-hdr": ("{tmp}/cut.hdr", "garbage-hdr", "cut.hdr"),
    "truncated-ktx": ("{tmp}/cut.ktx", "truncated-ktx", "cut.ktx"),
    "unsupported": ("{tmp}/sky.png", "unsupported", "unsupported environment file type"),
}


@pytest.mark.parametrize("name", sorted(ENV_CASES))
def test_bad_environment(name, tmp_path, capsys):
    spec, kind, fragment = ENV_CASES[name]
    spec = spec.replace("{tmp}", str(tmp_path))
    if kind is not None:
        _write_env(Path(spec), kind)
    rc, _, err = run(["render", "sphere", "--env", spec, "--out", tmp_path / "a.png",
                      "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 2, err
    assert fragment in one_error(err, spec if kind is not None or name == "unknown-name" else "nope.hdr")
    assert not (tmp_path / "c").exists(), "the map is checked before baking"


# ============================================================ the cache folder

def _cache_dir(tmp_path: Path, kind: str) -> str:
    if kind == "file":
        (tmp_path / "file").write_text("not a folder")
        return str(tmp_path / "file")
    if kind == "under-file":
        (tmp_path / "file").write_text("not a folder")
        return str(tmp_path / "file" / "sub")
    return os.devnull


CACHE_DIR_CASES = [(cmd, kind) for cmd in ("bake", "render", "list", "verify", "clear")
                   for kind in ("file", "devnull")] + [("bake", "under-file"), ("list", "under-file")]


@pytest.mark.parametrize("cmd, kind", CACHE_DIR_CASES)
def test_cache_dir_not_a_directory(cmd, kind, tmp_path, capsys):
    root = _cache_dir(tmp_path, kind)
    args = {"bake": ["bake", "sphere"],
            "render": ["render", "sphere", "--env", "white", "--out", tmp_path / "a.png"]}.get(cmd, ["cache", cmd])
    rc, out, err = run([*args, "--cache-dir", root], capsys)
    assert rc == 2, (out, err)
    assert "not a directory" in one_error(err, root)
    assert "warning" not in err  # no bogus damage report first
    if kind == "file":
        assert Path(root).read_text() == "not a folder"


def test_read_only_cache_is_refused_before_baking(tmp_path, capsys, monkeypatch):
    """Root ignores permission bits, so the write probe is made to fail as EACCES would."""
    import translume.cache.store as store_mod

    def denied(folder):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(store_mod, "_probe_write", denied)
    mesh = write_obj(tmp_path / "ball.obj", *sphere())
    rc, _, err = run(["bake", mesh, *SMALL, "--cache-dir", tmp_path / "ro"], capsys)
    assert rc == 2
    line = one_error(err, str(tmp_path / "ro"))
    assert "not writable" in line and "Permission denied" in line
    assert "sampling" not in err and "visibility" not in err  # no stage ran


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_cache_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, _, err = run(["bake", "sphere", *SMALL, "--cache-dir", ro], capsys)
    finally:
        ro.chmod(0o755)
    assert rc == 2 and "not writable" in one_error(err, str(ro))


# ============================================================ cache damage (repaired: one warning)

@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A baked icosphere cache to copy: (mesh path, cache root, bake --json report)."""
    d = tmp_path_factory.mktemp("baked")
    mesh = write_obj(d / "ball.obj", *sphere())
    root = d / "cache"
    proc = subprocess.run([sys.executable, "-m", "translume.app.cli", "bake", str(mesh), *SMALL, "--json",
                           "--cache-dir", str(root)], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return mesh, root, json.loads(proc.stdout)


def _entry(root: Path, stage: str) -> Path:
    (path,) = (root / "v1" / stage).glob("*/*.tlc")
    return path


def _truncate(p: Path):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _flip(p: Path):
    data = bytearray(p.read_bytes())
    data[-40] ^= 0xFF
    p.write_bytes(bytes(data))


def _zero(p: Path):
    p.write_bytes(bytes(p.stat().st_size))


def _header(p: Path):
    data = bytearray(p.read_bytes())
    data[8:24] = b"#" * 16
    p.write_bytes(bytes(data))


def _forge(name, edit):
    def damage(p: Path):
        forge_array(p, name, edit)
    return damage


def _set_first(value):
    def edit(a):
        a.reshape(-1)[len(a.reshape(-1)) // 2] = value
    return edit


#: stage damaged -> the entry built from it, removed so that the bake reads the damaged one
NEEDED_BY = {"irradiance": "transport", "vertex-visibility": "single"}

DAMAGE_CASES = {
    "transport-truncated": ("transport", _truncate),
    "transport-bitflip": ("transport", _flip),
    "transport-zeroed": ("transport", _zero),
    "transport-header": ("transport", _header),
    "transport-td_index": ("transport", _forge("td_index", _set_first(65535))),
    "transport-td_scale-nan": ("transport", _forge("td_scale", _set_first(np.nan))),
    "transport-triangles": ("transport", _forge("triangles", _set_first(10 ** 6))),
    "single-truncated": ("single", _truncate),
    "single-ss_offsets": ("single", _forge("ss_offsets", _set_first(10 ** 12))),
    "irradiance-truncated": ("irradiance", _truncate),
    "vertex-visibility-truncated": ("vertex-visibility", _truncate),
    "geometry-truncated": ("geometry", _truncate),
}


@pytest.mark.parametrize("name", sorted(DAMAGE_CASES))
def test_damaged_cache_entry_is_reported_once_and_rebuilt(name, baked, tmp_path, capsys):
    mesh, template, report = baked
    root = tmp_path / "cache"
    shutil.copytree(template, root)
    stage, damage = DAMAGE_CASES[name]
    path = _entry(root, stage)
    damage(path)
    if stage in NEEDED_BY:
        _entry(root, NEEDED_BY[stage]).unlink()
    rc, out, err = run(["bake", mesh, *SMALL, "--json", "--cache-dir", root], capsys)
    assert rc == 0, err
    assert "Traceback" not in err and "error" not in err.lower(), err
    warned = [ln for ln in err.splitlines() if ln.startswith("translume: warning:") and "cache entry" in ln]
    assert len(warned) == 1 and path.stem in warned[0], err
    again = json.loads(out)
    assert Path(again["cache_path"]).name == Path(report["cache_path"]).name
    assert again["samples"] == report["samples"]
    rc, out, _ = run(["cache", "verify", "--cache-dir", root], capsys)
    assert rc == 0, out


# ============================================================ behaviour the issue asks to show

def test_inward_mesh_is_reoriented_with_one_warning(tmp_path, capsys):
    from translume.bake.mesh import load_mesh

    v, t = sphere()
    inward = write_obj(tmp_path / "inward.obj", v, t[:, [0, 2, 1]])
    rc, out, err = run(["bake", inward, *SMALL, "--no-single", "--json", "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "reoriented" in ln]
    assert len(lines) == 1 and lines[0].startswith("translume: warning:") and str(inward) in lines[0]
    m = load_mesh(str(inward))
    assert m.signed_volume_mm3 > 0
    # what was baked faces outward too
    from translume.bake.mesh import signed_volume

    _, arrays = fuzz.read_entry(Path(json.loads(out)["cache_path"]))
    assert signed_volume(arrays["vertices"].astype(np.float64), arrays["triangles"]) > 0


def test_open_mesh_and_gltf_units_are_noted_every_run(tmp_path, capsys):
    v, t = sphere()
    cap = write_glb(tmp_path / "cap.glb", v, t[:-3]) or tmp_path / "cap.glb"
    for _ in range(2):  # baked, then a cache hit: the notes come from the geometry entry
        rc, out, err = run(["bake", cap, *SMALL, "--no-single", "--unit-mm", "1", "--json",
                            "--cache-dir", tmp_path / "c"], capsys)
        assert rc == 0, err
        notes = [ln for ln in err.splitlines() if ln.startswith("translume: note:")]
        assert any("open mesh:" in n and "light leaks at the boundary" in n for n in notes), err
    rc, out, err = run(["bake", cap, *SMALL, "--no-single", "--json", "--cache-dir", tmp_path / "c"], capsys)
    assert rc == 0, err
    assert any("glTF positions are metres" in ln for ln in err.splitlines() if ln.startswith("translume: note:"))
    assert any("metres" in n for n in json.loads(out)["mesh_notes"])


def test_size_in_mm_in_the_report(baked):
    _, _, report = baked
    assert report["size_mm"] == pytest.approx([20.0, 20.0, 20.0], rel=0.2)
    assert report["mesh_notes"] == []


def test_large_object_warns_with_a_unit(tmp_path):
    """1e6 mm across: a warning naming a --unit-mm that makes it ~10 cm (library level:
    the CLI prints a warning as one 'translume: warning:' line)."""
    import warnings

    from translume.assets.materials import get_material
    from translume.bake.pipeline import check_scale

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_scale("big.obj", 1e6, 1.0, get_material("marble"), 0.33, False)
    (w,) = caught
    assert "big.obj" in str(w.message) and "--unit-mm 0.0001" in str(w.message)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_scale("ok.obj", 150.0, 1.0, get_material("marble"), 0.33, False)
    assert caught == []


def _transport_arrays(path: str) -> dict[str, bytes]:
    _, arrays = fuzz.read_entry(Path(path))
    return {k: np.ascontiguousarray(a).tobytes() for k, a in arrays.items()}


def test_force_twice_and_another_history_give_identical_transport(baked, tmp_path, capsys):
    """A cache key determines its content: --force twice, and a cache that first baked a
    finer sampling of the same geometry (which bake version 7 would have reused)."""
    mesh, template, report = baked
    root = tmp_path / "cache"
    shutil.copytree(template, root)
    first = _transport_arrays(report["cache_path"])
    for _ in range(2):
        rc, out, err = run(["bake", mesh, *SMALL, "--force", "--json", "--cache-dir", root], capsys)
        assert rc == 0, err
        rep = json.loads(out)
        assert rep["cache_path"].endswith(Path(report["cache_path"]).name)
        assert _transport_arrays(rep["cache_path"]) == first
    other = tmp_path / "other"
    finer = [a if a != "64" else "80" for a in SMALL]  # same group, a finer spacing first
    assert run(["bake", mesh, *finer, "--no-single", "--cache-dir", other], capsys)[0] == 0
    rc, out, err = run(["bake", mesh, *SMALL, "--json", "--cache-dir", other], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["samples"] == report["samples"]
    assert _transport_arrays(rep["cache_path"]) == first


def test_one_geometry_in_four_formats_is_one_bake(tmp_path, capsys):
    v, t = sphere()
    files = [write_obj(tmp_path / "ball.obj", v, t), write_ply(tmp_path / "ball.ply", v, t),
             write_stl(tmp_path / "ball.stl", v, t), tmp_path / "ball.gltf"]
    write_glb(tmp_path / "ball.glb", v, t)
    files[3] = tmp_path / "ball.glb"
    root = tmp_path / "c"
    reports = []
    for f in files:
        unit = ["--unit-mm", "1"]  # glTF would otherwise be noted as metres (the key is the same)
        rc, out, err = run(["bake", f, *SMALL, *unit, "--json", "--cache-dir", root], capsys)
        assert rc == 0, err
        reports.append(json.loads(out))
    assert [r["cache_hit"] for r in reports] == [False, True, True, True]
    assert len({r["cache_path"] for r in reports}) == 1
    assert len({r["single_path"] for r in reports}) == 1
    assert len(list((root / "v1" / "transport").glob("*/*.tlc"))) == 1
    assert len(list((root / "v1" / "geometry").glob("*/*.tlc"))) == 4  # one per source file


def test_six_concurrent_bakes_build_each_stage_once(tmp_path):
    mesh = write_obj(tmp_path / "ball.obj", *sphere(9.0))
    root = tmp_path / "cache"
    procs = [subprocess.Popen([sys.executable, "-m", "translume.app.cli", "bake", str(mesh), *SMALL, "--json",
                               "--cache-dir", str(root)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=REPO) for _ in range(6)]
    results = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in results]
    reports = [json.loads(out) for out, _ in results]
    assert len({r["cache_path"] for r in reports}) == 1
    for stage in ("sampling", "visibility", "integration", "vertex-visibility", "single"):
        built = [r for r in reports if not r["stages"][stage]["reused"]]
        assert len(built) == 1, (stage, [r["stages"][stage] for r in reports])
    for stage in ("irradiance", "transport", "vertex-visibility", "single"):
        assert len(list((root / "v1" / stage).glob("*/*.tlc"))) == 1
        assert not list((root / "v1" / stage).glob("*/*.damaged"))
