"""Scene files (app.scene_file): reading, flags over the file, --save-scene round trips,
and a scene file renders the same image as the equivalent flags."""

import argparse

import numpy as np
import pytest

from translume.app.cli import build_parser, main
from translume.app.scene_file import apply_scene, explicit_dests, read_scene, scene_text
from translume.errors import TranslumeError
from tests.conftest import require_gl

FLAGS = ["--material", "skin1", "--max-samples", "700", "--terms", "96", "--no-shadows", "--env", "sun",
         "--env-rotate", "40", "--size", "64", "48", "--samples", "1", "--components", "multiple,specular",
         "--fov", "30", "--light-terms", "128"]
SCENE = """
mesh = "teapot-small"

[material]
preset = "skin1"

[bake]
max_samples = 700
terms = 96
shadows = false

[environment]
map = "sun"
rotate = 40.0

[camera]
fov = 30.0
size = [64, 48]

[render]
components = ["multiple", "specular"]
samples = 1
light_terms = 128
"""
COMPARED = ("mesh", "material", "max_samples", "terms", "no_shadows", "env", "env_rotate", "fov", "size",
            "samples", "components", "light_terms", "bits", "wavelet", "profile", "eye", "alpha")


def _parsed(argv):
    parser = build_parser()
    ns = parser.parse_args(argv)
    apply_scene(parser, ns, argv)
    return ns


def _same(a, b, names=COMPARED):
    for name in names:
        x, y = getattr(a, name), getattr(b, name)
        x = list(x) if isinstance(x, tuple) else x
        y = list(y) if isinstance(y, tuple) else y
        assert x == y, (name, x, y)


def test_scene_sets_what_the_flags_set(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    by_flags = _parsed(["render", "teapot-small", *FLAGS, "--out", "x.png"])
    by_file = _parsed(["render", str(scene), "--out", "x.png"])
    _same(by_flags, by_file)
    assert by_file.scene == str(scene)


def test_flags_override_the_file_abbreviated_or_not(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    ns = _parsed(["render", str(scene), "--out", "x.png", "--terms", "64", "--env-rot=5", "--material", "marble",
                  "--bits", "7"])
    assert (ns.terms, ns.env_rotate, ns.material, ns.bits) == (64, 5.0, "marble", 7)
    assert ns.max_samples == 700 and ns.no_shadows is True  # the rest still from the file
    # an explicit flag equal to the default still wins over the file
    ns = _parsed(["render", str(scene), "--out", "x.png", "--terms", "128"])
    assert ns.terms == 128


def test_explicit_dests_sees_only_given_options():
    parser = build_parser()
    given = explicit_dests(parser, ["render", "bunny", "--env", "park", "--max-s", "9", "--out=a.png", "-q"])
    assert {"env", "max_samples", "out", "quiet"} <= given
    assert "terms" not in given and "bits" not in given
    assert parser.parse_args(["bake", "bunny"]).terms == 128  # defaults restored afterwards


def test_save_scene_round_trips(tmp_path):
    argv = ["render", "teapot-small", *FLAGS, "--eye", "0", "40", "200", "--alpha", "--out", "x.png"]
    ns = _parsed(argv)
    text = scene_text(ns, tmp_path)
    (tmp_path / "saved.toml").write_text(text)
    back = _parsed(["render", str(tmp_path / "saved.toml"), "--out", "x.png"])
    _same(ns, back)
    assert back.eye == [0.0, 40.0, 200.0] and back.alpha is True
    assert read_scene(tmp_path / "saved.toml")["bake"]["shadows"] is False
    # the same text again from the loaded scene: a fixed point
    assert scene_text(back, tmp_path) == text


def test_scene_for_bake_ignores_render_sections_and_paths_are_relative_to_it(tmp_path):
    mesh = tmp_path / "m" / "tri.obj"
    mesh.parent.mkdir()
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "m" / "s.toml").write_text('mesh = "tri.obj"\n[camera]\nfov = 20.0\n[bake]\nterms = 64\n')
    ns = _parsed(["bake", str(tmp_path / "m" / "s.toml")])
    assert ns.mesh == str(mesh) and ns.terms == 64 and not hasattr(ns, "fov")
    # and --save-scene writes it back relative to the new file's folder
    text = scene_text(ns, tmp_path)
    assert 'mesh = "m/tri.obj"' in text


def test_view_takes_the_scene_too(tmp_path):
    (tmp_path / "s.toml").write_text(SCENE + 'texture = "marble"\n')
    ns = _parsed(["view", str(tmp_path / "s.toml")])
    assert (ns.mesh, ns.material, ns.env, ns.env_rotate, ns.texture) == ("teapot-small", "skin1", "sun", 40.0, True)


@pytest.mark.parametrize("text, needle", [
    ('mesh = "bunny"\n[bake]\nterms = "many"\n', "bake.terms must be an integer"),
    ('mesh = "bunny"\n[bake]\nterm = 3\n', "unknown key 'term' in [bake]"),
    ('mesh = "bunny"\n[lights]\nx = 1\n', "unknown section [lights]"),
    ('[bake]\nterms = 3\n', "has no mesh"),
    ('mesh = "bunny"\n[bake]\nbits = 5\n', "bake.bits = 5 is not one of"),
    ('mesh = "bunny"\n[camera]\neye = [1, 2]\n', "camera.eye must be a list of three numbers"),
    ('mesh = "bunny"\nterms = = 3\n', "not valid TOML"),
])
def test_bad_scene_files_are_one_line_exit_2(tmp_path, capsys, text, needle):
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    # render reads every section, so each case fails before any baking
    assert main(["render", str(scene), "--cache-dir", str(tmp_path / "c"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "bad.toml" in err[0], err


def test_missing_scene_file_and_bad_save_target(tmp_path, capsys):
    assert main(["bake", str(tmp_path / "nope.toml")]) == 2
    assert "scene file not found" in capsys.readouterr().err
    assert main(["bake", "teapot-small", "--save-scene", str(tmp_path / "x.txt")]) == 2
    assert ".toml" in capsys.readouterr().err


def test_scene_file_renders_the_same_image_as_the_flags(tmp_path, capsys):
    require_gl()
    from translume.assets.imageio import read_exr

    cache = ["--cache-dir", str(tmp_path / "cache"), "-q"]
    a, b = tmp_path / "flags.exr", tmp_path / "scene.exr"
    saved = tmp_path / "saved.toml"
    assert main(["render", "teapot-small", *FLAGS, *cache, "--out", str(a), "--save-scene", str(saved)]) == 0
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    assert main(["render", str(scene), *cache, "--out", str(b)]) == 0
    np.testing.assert_array_equal(read_exr(a), read_exr(b))
    c = tmp_path / "saved.exr"
    assert main(["render", str(saved), *cache, "--out", str(c)]) == 0
    np.testing.assert_array_equal(read_exr(a), read_exr(c))
    capsys.readouterr()


def test_apply_scene_is_a_no_op_without_a_scene():
    parser = build_parser()
    ns = parser.parse_args(["bake", "bunny"])
    before = dict(vars(ns))
    assert apply_scene(parser, ns, ["bake", "bunny"]) is False
    assert vars(ns) == before
    with pytest.raises(TranslumeError):
        apply_scene(parser, argparse.Namespace(mesh="missing.toml", command="bake"), ["bake", "missing.toml"])
