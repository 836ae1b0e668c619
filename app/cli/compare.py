"""``translume compare``: the error of an image against a reference (the work: ``app.compare``)."""

from __future__ import annotations

from translume.app.cli.common import add_command, json_flag


def register(sub) -> None:
    from translume.app.compare import DEFAULT_BLUR, DEFAULT_ERODE, DEFAULT_SCALE

    p = add_command(sub, "compare", _run, help="error of an image against a reference (mean, MAE, channel ratios)")
    p.add_argument("a", metavar="A.exr", help="the image to judge (linear EXR, e.g. from translume render)")
    p.add_argument("b", metavar="B.exr", help="the reference (linear EXR, e.g. from translume reference)")
    p.add_argument("--mask", default=None, metavar="M", help="object mask (.png or .exr; none: the whole image)")
    p.add_argument("--blur", type=float, default=DEFAULT_BLUR, metavar="PX",
                   help="Gaussian blur (pixels) before the MAE, for Monte Carlo noise")
    p.add_argument("--erode", type=int, default=DEFAULT_ERODE, metavar="PX",
                   help="shrink the mask by this many pixels (silhouette pixels)")
    p.add_argument("--png", default=None, metavar="FILE", help="write a false-colour difference image")
    p.add_argument("--scale", type=float, default=DEFAULT_SCALE, help="relative difference at full colour in --png")
    json_flag(p)


def _run(ns) -> int:
    from translume.app.compare import cmd_compare

    return cmd_compare(ns)
