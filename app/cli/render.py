"""``translume render``: relight a mesh under an environment and write an image (the work:
``app.render_cmd.cmd_render``)."""

from __future__ import annotations

from translume.app.cli.common import (MESH_OR_SCENE_HELP, add_command, bake_parent, camera_parent, json_flag,
                                      material_parent, progress_parent, scene_parent)


def register(sub) -> None:
    from translume.app.render_cmd import DEFAULT_COMPONENTS, RENDER_COMPONENTS, RENDER_LIGHT_TERMS

    p = add_command(sub, "render", _run,
                    help="relight a mesh under an environment and write an image (EXR, PNG, TIFF, JPEG)",
                    parents=[material_parent(), bake_parent(), progress_parent(), scene_parent(), camera_parent()])
    p.add_argument("mesh", help=MESH_OR_SCENE_HELP)
    json_flag(p, "print one JSON object on stdout (keys: app.render_cmd)")
    g = p.add_argument_group("render")
    g.add_argument("--env", default=None,
                   help="environment (required, here or in the scene file): bundled name (see `translume envs`) "
                        "or .ktx/.exr/.hdr")
    g.add_argument("--env-rotate", type=float, default=0.0, metavar="DEG", help="rotate the environment about +Y")
    g.add_argument("--components", default=",".join(DEFAULT_COMPONENTS),
                   help=f"comma list of {','.join(RENDER_COMPONENTS)} "
                        "(single is skipped when the bake has none unless named)")
    g.add_argument("--light-terms", type=int, default=RENDER_LIGHT_TERMS, metavar="L",
                   help=f"lighting coefficients kept; {RENDER_LIGHT_TERMS} keeps them all (the viewer keeps 256 "
                        "while interactive)")
    g.add_argument("--weighted", action="store_true", help="pick lighting terms weighted by transport energy")
    g.add_argument("--paper-path", action="store_true",
                   help="relight as the paper does: no exact key lights (sun) and no non-negative "
                        "projection (for comparisons; see docs/BENCHMARKS.md)")
    g.add_argument("--key-visibility", choices=("traced", "table"), default="traced",
                   help="key lights (a sun): traced (an Embree ray per vertex and per sample along the sun: sharp "
                        "shadow edges, the sun's multiple scattering integrated exactly, and its single scattering "
                        "traced along the view ray through the mesh, so light entering a thin part's far side "
                        "counts) or table (the bake's 16x16 visibility table, the wavelets and the slab model, as "
                        "the viewer's drags: staircase edges)")
    g.add_argument("--exposure", type=float, default=None, metavar="EV",
                   help="exposure of the 8-bit formats in stops (default: automatic, the object's bright parts "
                        "just below white)")
    g.add_argument("--texture", choices=("marble",), default=None, help="procedural texture on the object")
    g.add_argument("--samples", type=int, default=4, help="MSAA samples per pixel")
    g.add_argument("--alpha", action="store_true",
                   help="add an alpha channel from the object's coverage (the environment background is dropped; "
                        "EXR, PNG, TIFF)")
    g.add_argument("--out", required=True,
                   help="output FILE.exr (linear float), FILE.png, FILE.tif or FILE.jpg (tone-mapped sRGB)")


def _run(ns) -> int:
    from translume.app.render_cmd import cmd_render

    return cmd_render(ns)
