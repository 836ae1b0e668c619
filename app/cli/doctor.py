"""``translume doctor``: check the set-up (the work: ``app.doctor.cmd_doctor``)."""

from __future__ import annotations

from translume.app.cli.common import add_command, json_flag


def register(sub) -> None:
    from translume.app.doctor import cmd_doctor

    p = add_command(sub, "doctor", cmd_doctor,
                    help="check the set-up (versions, EGL, Vulkan, display, Embree, numba, cache)")
    json_flag(p)
    p.add_argument("--cache-dir", default=None, help="check this cache location (default: as `bake` would use)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S", help="seconds each subprocess check may take")
