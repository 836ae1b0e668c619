"""``translume cache``: list, verify or clear the transport cache."""

from __future__ import annotations

import argparse
import json

from translume.app.cli.common import CACHE_DIR_HELP, add_command, json_flag, say, store_from


def cache_stages() -> tuple[str, ...]:
    """The stages ``cache clear --stage`` accepts: the bake's (every ``*_STAGE`` of bake.pipeline)."""
    from translume.bake import pipeline

    return tuple(sorted({v for k, v in vars(pipeline).items() if k.endswith("_STAGE") and isinstance(v, str)}))


def register(sub) -> None:
    c = add_command(sub, "cache", cmd_cache, help="inspect or clear the transport cache")
    c.add_argument("action", choices=("list", "verify", "clear"))
    c.add_argument("--cache-dir", default=None, help=CACHE_DIR_HELP)
    c.add_argument("--stage", default=None, help="clear only this stage (one of the bake's: "
                                                 f"{', '.join(cache_stages())})")
    c.add_argument("--dry-run", action="store_true", help="clear: list what would be removed, remove nothing")
    json_flag(c, "print one JSON value on stdout")


def describe_entry(meta: dict) -> dict:
    """Mesh, material, profile and vertex count of a cache entry: its header's
    ``description`` (bake version 7 and later), else what older meta fields say."""
    d = meta.get("description")
    out = dict(d) if isinstance(d, dict) else {}
    mat = meta.get("material")
    params = meta.get("params") if isinstance(meta.get("params"), dict) else {}
    out.setdefault("mesh", meta.get("mesh"))
    out.setdefault("unit_mm", meta.get("unit_mm"))
    out.setdefault("material", mat.get("name") if isinstance(mat, dict) else None)
    out.setdefault("profile", params.get("profile"))
    out.setdefault("vertices", meta.get("vertices"))
    return {k: out.get(k) for k in ("mesh", "unit_mm", "material", "profile", "vertices")}


def _date(created: float) -> str:
    import time

    return time.strftime("%Y-%m-%d %H:%M", time.localtime(created)) if created else "-"


def _cache_list(ns, store) -> int:
    import time

    infos = store.list()
    rows = []
    for i in infos:
        d = describe_entry(i.meta)
        rows.append({"stage": i.stage, "key": i.key, "path": str(i.path), "bytes": i.nbytes,
                     "created": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(i.created)) if i.created else None,
                     **d})
    if ns.json:
        print(json.dumps(rows))
        return 0

    def cell(v) -> str:
        return "-" if v is None else str(v)

    cols = ("stage", "key", "mesh", "material", "profile", "vertices", "date", "size")
    table = [(r["stage"], r["key"][:12], cell(r["mesh"]), cell(r["material"]), cell(r["profile"]),
              cell(r["vertices"]), _date(i.created), f"{r['bytes'] / 1e6:.2f} MB") for r, i in zip(rows, infos)]
    widths = [max([len(c)] + [len(t[k]) for t in table]) for k, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)).rstrip())
    for t, i in zip(table, infos):
        print("  ".join(v.rjust(w) if k in (5, 7) else v.ljust(w) for k, (v, w) in enumerate(zip(t, widths))).rstrip())
        if ns.verbose:
            print(f"    {i.path}")
            for a in i.arrays:
                print(f"    {a.name:<16} {a.dtype:<8} {str(tuple(a.shape)):<16} {a.encoding:<5} "
                      f"{a.stored_nbytes / 1e6:8.2f} MB")
    say(ns, f"{len(infos)} entries, {sum(i.nbytes for i in infos) / 1e6:.2f} MB in {store.root}")
    return 0


def _cache_clear(ns, store) -> int:
    if ns.dry_run:
        found = store.entry_paths(ns.stage)
        if ns.json:
            print(json.dumps({"dry_run": True, "removed": 0, "would_remove": len(found), "root": str(store.root),
                              "stage": ns.stage,
                              "entries": [{"stage": st, "key": k, "path": str(p)} for st, k, p in found]}))
            return 0
        for st, key, path in found:
            print(f"would remove {st:<17} {key[:12]}  {path}")
        say(ns, f"{len(found)} cache entries would be removed from {store.root} (dry run: nothing removed)")
        return 0
    n = store.clear(ns.stage)
    if ns.json:
        print(json.dumps({"dry_run": False, "removed": n, "root": str(store.root), "stage": ns.stage}))
    else:
        say(ns, f"removed {n} cache entries from {store.root}")
    return 0


def _cache_verify(ns, store) -> int:
    results = store.verify()
    bad = sum(1 for _, ok, _ in results if not ok)
    if ns.json:
        entries = []
        for info, ok, reason in results:
            path = getattr(info, "path", info)
            entries.append({"path": str(path), "stage": getattr(info, "stage", None), "key": getattr(info, "key", None),
                            "ok": ok, "reason": None if ok else reason})
        print(json.dumps({"ok": bad == 0, "entries": len(results), "damaged": bad, "root": str(store.root),
                          "results": entries}))
        return 1 if bad else 0
    for info, ok, reason in results:
        if ok and ns.quiet:
            continue
        print(f"{'ok  ' if ok else 'BAD '} {getattr(info, 'path', info)}{'' if ok else ': ' + reason}")
    if bad:
        print(f"{bad} damaged entries")
    else:
        say(ns, "all entries verified")
    return 1 if bad else 0


def cmd_cache(ns: argparse.Namespace) -> int:
    if ns.dry_run and ns.action != "clear":
        raise ValueError("--dry-run only goes with `cache clear`")
    if ns.stage is not None and ns.action != "clear":
        raise ValueError("--stage only goes with `cache clear`")
    if ns.stage is not None and ns.stage not in cache_stages():
        raise ValueError(f"unknown cache stage {ns.stage!r} for --stage; choose from {', '.join(cache_stages())}")
    store = store_from(ns)
    if ns.action == "clear":
        return _cache_clear(ns, store)
    if ns.action == "list":
        return _cache_list(ns, store)
    return _cache_verify(ns, store)
