"""The viewer's widgets around the 3D view: side panel, timing overlay and help box.

:class:`Panel` builds them on the window (Open3D ``gui`` widgets), places them
(:meth:`Panel.layout`), shows a :class:`~translume.app.viewer.settings.Settings` value in
every control (:meth:`Panel.sync`) and writes the overlay line (:meth:`Panel.show_timing`).
Every control calls back into the window's apply path (``Viewer.edit`` and friends);
nothing here decides what a change costs.

Overlay: ``relight`` = lighting binning + wavelet selection + transport products
(RelightEngine.set_environment), ``shade`` = the view-dependent pass, ``render`` = the
window's frame time (interval between drawn frames) minus the time spent in the tick
handler, ``fps`` = frames actually drawn during the last
:data:`~translume.app.viewer.controls.FPS_WINDOW_S` seconds of wall-clock time divided by
that window (it falls to 0 when nothing changes and nothing is redrawn).
"""

from __future__ import annotations

from typing import Any

from translume.app.viewer.controls import SHORTCUTS

#: Shading check boxes (Settings field, label), in panel order.
CHECKBOXES = (("multiple", "multiple scattering"), ("single", "single scattering"), ("specular", "specular"),
              ("baseline", "no-scattering baseline"), ("shadows", "shadows (re-bakes)"),
              ("texture", "marble texture"), ("ground", "ground plane"))
#: Width of the side panel in font heights (em).
PANEL_EM = 22


class Panel:
    """The controls of a viewer window.

    ``widgets[name]`` is the control of Settings field ``name`` (plus "preset"),
    ``handlers[name]`` the callback it fires (also "screenshot" and "help" for the two
    buttons); the test driver calls handlers directly, as the widgets would.
    ``root`` is the scrollable side panel; ``progress`` and ``bake_label`` show a bake,
    ``status`` the status / error line, ``overlay`` the timing line and ``help`` the
    shortcut box over the view.
    """

    def __init__(self, viewer):
        from translume.app.viewer.settings import EXPOSURE_RANGE, LIGHT_TERMS_RANGE
        from translume.assets.envmaps import list_environments
        from translume.assets.materials import PRESETS

        gui = viewer.gui
        self.gui = gui
        w = viewer.window
        em = w.theme.font_size
        self.em = em
        self.handlers: dict[str, Any] = {}
        self.widgets: dict[str, Any] = {}
        panel = gui.ScrollableVert(0.25 * em, gui.Margins(0.5 * em, 0.5 * em, 0.5 * em, 0.5 * em))
        self.root = panel

        def section(title):
            c = gui.CollapsableVert(title, 0.25 * em, gui.Margins(0.5 * em, 0, 0, 0))
            panel.add_child(c)
            return c

        def row(parent, label, widget):
            h = gui.Horiz(0.25 * em)
            h.add_child(gui.Label(label))
            h.add_child(widget)
            parent.add_child(h)

        # environment
        env_box = section("Environment")
        self.env_names = list(list_environments())
        combo = gui.Combobox()
        for n in self.env_names:
            combo.add_item(n)
        self._reg("env", combo, lambda text, idx: viewer.edit(env=text), combo.set_on_selection_changed)
        env_box.add_child(combo)
        btn = gui.Button("Open EXR / HDR / KTX...")
        btn.set_on_clicked(viewer.open_env_dialog)
        env_box.add_child(btn)
        rot = gui.Slider(gui.Slider.DOUBLE)
        rot.set_limits(0.0, 360.0)
        self._reg("env_rotation_deg", rot, lambda v: viewer.edit(env_rotation_deg=v), rot.set_on_value_changed)
        row(env_box, "rotation", rot)

        # material
        mat_box = section("Material")
        presets = gui.Combobox()
        self.preset_names = list(PRESETS) + ["custom"]
        for n in self.preset_names:
            presets.add_item(n)
        self._reg("preset", presets, lambda text, idx: viewer.edit_preset(text), presets.set_on_selection_changed)
        mat_box.add_child(presets)
        ss = gui.VectorEdit()
        self._reg("sigma_s", ss, lambda v: viewer.edit(sigma_s=tuple(float(x) for x in v)), ss.set_on_value_changed)
        row(mat_box, "sigma_s' (1/mm)", ss)
        sa = gui.VectorEdit()
        self._reg("sigma_a", sa, lambda v: viewer.edit(sigma_a=tuple(float(x) for x in v)), sa.set_on_value_changed)
        row(mat_box, "sigma_a (1/mm)", sa)
        for name, label in (("eta", "eta"), ("g", "g (HG)")):
            ne = gui.NumberEdit(gui.NumberEdit.DOUBLE)
            ne.decimal_precision = 3
            self._reg(name, ne, (lambda n: lambda v: viewer.edit(**{n: float(v)}))(name), ne.set_on_value_changed)
            row(mat_box, label, ne)
        size = gui.NumberEdit(gui.NumberEdit.DOUBLE)
        size.decimal_precision = 2
        self._reg("size_mm", size, lambda v: viewer.edit_size_mm(float(v)), size.set_on_value_changed)
        row(mat_box, "object size (mm)", size)
        self.progress = gui.ProgressBar()
        self.progress.visible = False
        mat_box.add_child(self.progress)
        self.bake_label = gui.Label("")
        mat_box.add_child(self.bake_label)

        # shading
        sh_box = section("Shading")
        for name, label in CHECKBOXES:
            cb = gui.Checkbox(label)
            self._reg(name, cb, (lambda n: lambda v: viewer.edit(**{n: bool(v)}))(name), cb.set_on_checked)
            sh_box.add_child(cb)
        ev = gui.Slider(gui.Slider.DOUBLE)
        ev.set_limits(*EXPOSURE_RANGE)
        self._reg("exposure_ev", ev, lambda v: viewer.edit(exposure_ev=v), ev.set_on_value_changed)
        row(sh_box, "exposure (EV)", ev)
        lt = gui.Slider(gui.Slider.INT)
        lt.set_limits(*LIGHT_TERMS_RANGE)
        self._reg("light_terms", lt, lambda v: viewer.edit(light_terms=int(v)), lt.set_on_value_changed)
        row(sh_box, "light terms", lt)

        # actions
        act = gui.Horiz(0.25 * em)
        shot = gui.Button("Screenshot")
        self.handlers["screenshot"] = lambda *_: viewer.screenshot()
        shot.set_on_clicked(self.handlers["screenshot"])
        act.add_child(shot)
        hb = gui.Button("Help")
        self.handlers["help"] = lambda *_: viewer.edit(show_help=not viewer.settings.show_help)
        hb.set_on_clicked(self.handlers["help"])
        act.add_child(hb)
        panel.add_child(act)
        self.status = gui.Label("")
        panel.add_child(self.status)
        w.add_child(panel)

        self.overlay = gui.Label("")
        self.overlay.text_color = gui.Color(1.0, 1.0, 0.3)
        self.overlay.background_color = gui.Color(0.0, 0.0, 0.0, 0.6)
        w.add_child(self.overlay)
        self.help = gui.Vert(0.2 * em, gui.Margins(em, em, em, em))
        self.help.background_color = gui.Color(0.1, 0.1, 0.1, 0.85)
        self.help.add_child(gui.Label("Keyboard and mouse"))
        for key, what in SHORTCUTS:
            self.help.add_child(gui.Label(f"{key:<30} {what}"))
        self.help.visible = False
        w.add_child(self.help)

    def _reg(self, name: str, widget, handler, connect) -> None:
        self.widgets[name] = widget
        self.handlers[name] = handler
        connect(handler)

    def layout(self, ctx, r, scene) -> None:
        """Place the panel on the right of the content rect ``r``, ``scene`` (the 3D view) left of
        it, the overlay in the view's top-left corner and the help box centred on the view."""
        gui = self.gui
        pw = int(PANEL_EM * self.em)
        self.root.frame = gui.Rect(r.get_right() - pw, r.y, pw, r.height)
        scene.frame = gui.Rect(r.x, r.y, r.width - pw, r.height)
        pref = self.overlay.calc_preferred_size(ctx, gui.Widget.Constraints())
        self.overlay.frame = gui.Rect(r.x + 4, r.y + 4, pref.width, pref.height)
        hp = self.help.calc_preferred_size(ctx, gui.Widget.Constraints())
        sw = r.width - pw
        self.help.frame = gui.Rect(r.x + max(0, (sw - hp.width) // 2), r.y + max(0, (r.height - hp.height) // 2),
                                   min(hp.width, sw), min(hp.height, r.height))

    def sync(self, s, extent: float | None, available: set | None) -> None:
        """Show settings ``s`` in every control (setting a widget's value does not fire its callback).

        ``extent``: largest bounding-box side of the shown mesh (mesh units; None before the
        first bake) for the size field; ``available``: the shading components the shown bake
        has (None: leave the check boxes enabled as they are).
        """
        wd = self.widgets
        if s.env in self.env_names:
            wd["env"].selected_index = self.env_names.index(s.env)
        wd["env_rotation_deg"].double_value = s.env_rotation_deg
        wd["preset"].selected_index = self.preset_names.index(s.preset) if s.preset in self.preset_names \
            else len(self.preset_names) - 1
        wd["sigma_s"].vector_value = list(s.sigma_s)
        wd["sigma_a"].vector_value = list(s.sigma_a)
        wd["eta"].double_value = s.eta
        wd["g"].double_value = s.g
        if extent:
            wd["size_mm"].double_value = extent * (s.unit_mm or 1.0)
        for name, _ in CHECKBOXES:
            wd[name].checked = bool(getattr(s, name))
        wd["exposure_ev"].double_value = s.exposure_ev
        wd["light_terms"].int_value = s.light_terms
        if available is not None:
            for name in ("multiple", "single", "baseline"):
                wd[name].enabled = name in available

    def show_timing(self, stats: dict, light_terms: int, vertices: int, baking: bool) -> None:
        """The overlay line (see the module doc) from the window's ``stats``."""
        st = stats
        text = (f"{st['fps']:5.1f} fps | relight {st['relight_ms']:6.1f} ms | shade {st['shade_ms']:5.1f} ms | "
                f"render {st['render_ms']:6.1f} ms | L={light_terms} | {vertices} vertices")
        if baking:
            text += " | baking..."
        if text != self.overlay.text:
            self.overlay.text = text


__all__ = ["CHECKBOXES", "PANEL_EM", "Panel"]
