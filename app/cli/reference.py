"""``translume reference``: path trace the scene of ``render`` with Mitsuba 3 (the work:
``app.reference.cmd_reference``)."""

from __future__ import annotations

from translume.app.cli.common import add_command, camera_parent, json_flag, material_parent, progress_parent


def register(sub) -> None:
    p = add_command(sub, "reference", _run, help="path trace the same scene with Mitsuba 3 (a reference for render)",
                    parents=[material_parent(), camera_parent(), progress_parent()])
    p.add_argument("mesh", help="bundled name (see `translume meshes`) or a mesh file")
    g = p.add_argument_group("reference")
    g.add_argument("--env", required=True, help="environment: bundled name (see `translume envs`) or .ktx/.exr/.hdr")
    g.add_argument("--env-rotate", type=float, default=0.0, metavar="DEG", help="rotate the environment about +Y")
    g.add_argument("--spp", type=int, required=True, help="samples per pixel")
    g.add_argument("--seed", type=int, default=0, help="random seed")
    g.add_argument("--max-depth", type=int, default=-1, metavar="D",
                   help="path depth limit (-1: unlimited; 2: at most one scattering event)")
    g.add_argument("--ground", action="store_true",
                   help="add render's ground plane (off by default; here it also lights the object)")
    g.add_argument("--variant", default="auto",
                   help="Mitsuba variant (auto: LLVM/CUDA if they work here, else scalar_rgb)")
    g.add_argument("--mask", default=None, metavar="FILE", help="also write the object mask (.png or .exr)")
    g.add_argument("--out", required=True, help="output FILE.exr (linear float) or FILE.png (tone-mapped)")
    g.add_argument("--exposure", type=float, default=None, metavar="EV", help="PNG exposure (automatic when not given)")
    json_flag(g)


def _run(ns) -> int:
    from translume.app.reference import cmd_reference

    return cmd_reference(ns)
