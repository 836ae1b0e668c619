"""The shape of the code: one installed package, dependencies that point one way, small modules.

The layers, from the top (docs/design.md, "Layout"):

    app  ->  bake  ->  cache
      \\        \\
       +-> assets, shaders      and everything -> translume/*.py (errors, progress, material, topology)

Read from the source with ``ast`` (imports inside functions count too).
"""

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("app", "bake", "cache", "assets", "shaders")
MAX_LINES = 700


def _modules():
    """(folder, path) of every module of the package: the five folders and translume/ itself."""
    for folder in (*FOLDERS, "translume"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if "__pycache__" not in path.parts:
                yield folder, path


def _imported(path: Path) -> set[str]:
    """Absolute module names that ``path`` imports (relative imports resolved)."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    package = ["translume"] + (parts[:-1] if parts[0] != "translume" else parts[1:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _layer(module: str) -> str | None:
    """The top-level folder a ``translume.*`` module lives in ("top" for translume/*.py)."""
    parts = module.split(".")
    if parts[0] != "translume" or len(parts) == 1:
        return None
    return parts[1] if parts[1] in FOLDERS else "top"


def _edges() -> dict[tuple[str, str], set[str]]:
    edges: dict[tuple[str, str], set[str]] = {}
    for folder, path in _modules():
        src = "top" if folder == "translume" else folder
        if path.relative_to(ROOT).as_posix() == "translume/__main__.py":
            continue  # the entry point of ``python -m translume``
        for mod in _imported(path):
            dst = _layer(mod)
            if dst is not None and dst != src:
                edges.setdefault((src, dst), set()).add(path.relative_to(ROOT).as_posix())
    return edges


def test_no_cycle_between_top_level_folders():
    edges = _edges()
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}

    def visit(node, trail):
        if state.get(node) == 1:
            cycle = trail[trail.index(node):] + [node]
            pairs = [(cycle[i], cycle[i + 1]) for i in range(len(cycle) - 1)]
            pytest.fail("import cycle " + " -> ".join(cycle) + ": "
                        + "; ".join(f"{a}->{b} in {sorted(edges[(a, b)])}" for a, b in pairs))
        if state.get(node) == 2:
            return
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            visit(nxt, trail + [node])
        state[node] = 2

    for node in sorted(graph):
        visit(node, [])


@pytest.mark.parametrize("src, forbidden", [
    ("bake", {"app"}),
    ("cache", {"app", "bake", "assets", "shaders"}),
    ("assets", {"app", "bake", "cache", "shaders"}),
    ("shaders", {"app", "bake", "cache", "assets"}),
    ("top", set(FOLDERS)),
])
def test_dependencies_point_down(src, forbidden):
    bad = {f"{src} -> {dst}: {sorted(files)}" for (a, dst), files in _edges().items() if a == src and dst in forbidden}
    assert not bad, "\n".join(sorted(bad))


def test_the_layer_rules_see_real_imports():
    """The rules above read real edges (a parser that saw nothing would pass them all)."""
    edges = _edges()
    assert {("app", "bake"), ("app", "cache"), ("bake", "cache"), ("bake", "assets"), ("app", "top")} <= set(edges)
    assert "bake/pipeline.py" in edges[("bake", "cache")]


def test_no_module_over_700_lines():
    long = {path.relative_to(ROOT).as_posix(): n for _, path in _modules()
            if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


@pytest.mark.slow
def test_the_wheel_installs_one_top_level_package(tmp_path):
    """``pip install`` puts exactly one package, translume, into site-packages (built as a wheel,
    which is what pip installs; its shaders and bundled data come along)."""
    src = tmp_path / "src"  # a copy: setuptools leaves a build/ folder in the tree it builds
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for folder in (*FOLDERS, "translume"):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(src)], check=True, capture_output=True, timeout=300)
    wheel, = out.glob("translume-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"translume"}
    want = {("translume/" if folder != "translume" else "") + path.relative_to(ROOT).as_posix()
            for folder, path in _modules()}
    missing = sorted(want - set(names))
    assert not missing, f"modules missing from the wheel (pyproject.toml's packages list?): {missing}"
    assert "translume/shaders/display.glsl" in names
    assert any(n.startswith("translume/assets/data/") for n in names)
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "translume = translume.app.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()
