"""The compact run-time layout (app.relight.compact) against the previous blocked layout.

* On real teapot-small bakes in both bases (the default LeGall 5/3 and Haar), the compact
  layout's products equal the blocked layout's to float32 rounding for every transport
  group (multiple, single with K = 1 and K > 1, baseline), and so do the shaded components.
* Fuzzed CSR groups (duplicates, empty vertices, extreme codes, a short last block, every
  kernel mode): every byte the kernel reads lies inside the stream, every run is well
  formed, and the products equal a float64 numpy sum.
"""

import numpy as np
import pytest

from translume.app.relight import SIZE, RelightEngine, load_transport
from translume.app.relight.compact import CBLOCK, PAD, build_compact, kernel_mode, relight_compact
from translume.app.relight.kernels import _block_counts
from translume.app.relight.layout import _group


@pytest.fixture(scope="module", params=[("cdf53", "marble"), ("haar", "paper-teapot")],
                ids=["cdf53-marble", "haar-paper-teapot"])
def baked(request, tmp_path_factory):
    from translume.assets.materials import get_material
    from translume.bake.pipeline import BakeParams, bake
    from translume.cache.store import CacheStore

    wavelet, material = request.param
    store = CacheStore(tmp_path_factory.mktemp("cache"))
    res = bake("teapot-small", get_material(material), BakeParams(max_samples=3000, wavelet=wavelet), store=store)
    return load_transport(res), wavelet


def _cube(seed=3):
    from translume.app.lighting import LightingSource, lighting_cube
    from translume.assets.envmaps import load_environment

    src = LightingSource.from_environment(load_environment("park"), 32)
    return lighting_cube(src, 32, None).astype(np.float32)


@pytest.mark.parametrize("terms", [17, 256, 6144])
def test_compact_products_equal_the_blocked_layout(baked, terms):
    data, wavelet = baked
    assert data.groups["multiple"].basis == wavelet
    cube = _cube()
    eng = {lay: RelightEngine(data, terms, layout=lay, key_lights=False, nonnegative=False)
           for lay in ("blocks", "compact")}
    assert set(eng["compact"].layouts.values()) == {"compact"}
    for e in eng.values():
        e.set_lighting(cube)
    for name in data.groups:
        a, b = eng["blocks"].products[name], eng["compact"].products[name]
        scale = float(np.abs(a).max())
        assert scale > 0
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-6 * scale, err_msg=name)
    eye = data.vertices.mean(0) + np.array([0.0, 40.0, 150.0])
    for comps in (("multiple",), ("single",), ("baseline",), ("multiple", "single", "specular")):
        a, b = (eng[lay].shade(eye, comps) for lay in ("blocks", "compact"))
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-6 * float(np.abs(a).max()), err_msg=str(comps))
    # the bytes a lighting change reads: fewer in the compact layout
    g = data.groups["multiple"]
    keep = eng["compact"].kept[g.basis]
    assert g.touched(keep, "compact")[0] == g.touched(keep, "blocks")[0]


def test_compact_layout_with_key_lights_and_projection_matches(baked):
    data, _ = baked
    cube = _cube()
    eng = {lay: RelightEngine(data, 256, layout=lay) for lay in ("blocks", "compact")}
    eye = data.vertices.mean(0) + np.array([30.0, 60.0, 120.0])
    for e in eng.values():
        e.set_lighting(cube)
    a, b = (e.shade(eye, ("multiple", "single", "baseline")) for e in eng.values())
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-5 * float(np.abs(a).max()))


def _fuzz_group(rng, nv, cq, dups=True):
    counts = rng.integers(0, 40, nv)
    counts[rng.random(nv) < 0.1] = 0                      # vertices without entries
    popular = rng.choice(SIZE, 24, replace=False)
    rows = []
    for n in counts:
        r = np.concatenate([popular[: rng.integers(0, 24)], rng.choice(SIZE, n, replace=False)])
        if dups and len(r) and rng.random() < 0.1:
            r = np.concatenate([r, r[:2]])                # a coefficient repeated within a vertex
        rows.append(r)
    offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    index = np.concatenate(rows).astype(np.int64)
    q = rng.integers(-128, 128, size=(len(index), cq)).astype(np.int8)
    q[rng.random(len(index)) < 0.05] = -128                 # the extreme code
    return offsets, index, q


def _reads(c, cq, co):
    """Largest stream position the kernel reads (+1), per the record widths of its modes."""
    mode = kernel_mode(cq, co)
    width = {0: 4, 1: 2, 2: 8, 4: 16}.get(mode, cq + 1)
    top = 0
    nb = c.off.shape[0]
    for b in range(nb):
        for s in np.nonzero(np.diff(c.off[b]))[0]:
            a, e = c.off[b, s], c.off[b, s + 1]
            if c.kind[b, s]:
                assert e - a == cq * CBLOCK
                top = max(top, e)
            else:
                assert (e - a) % (cq + 1) == 0
                loc = (c.stream[a + cq:e:cq + 1].astype(np.int64) & 255)
                blen = min(CBLOCK, c.nv - b * CBLOCK)
                assert loc.max() < blen and np.all(np.diff(loc) >= 0)
                top = max(top, e - (cq + 1) + width)
    return top


@pytest.mark.parametrize("cq,co", [(3, 3), (1, 3), (6, 18), (9, 27), (16, 48), (2, 6), (6, 6)])
@pytest.mark.parametrize("seed", [0, 1])
def test_fuzzed_compact_groups_stay_in_bounds_and_sum_exactly(cq, co, seed):
    rng = np.random.default_rng(100 * cq + seed)
    nv = int(rng.integers(1, 3)) * CBLOCK + int(rng.integers(1, CBLOCK))  # a short last block
    offsets, index, q = _fuzz_group(rng, nv, cq)
    scale = rng.uniform(0.5, 2.0, size=(nv, co)).astype(np.float32)
    g = _group("g", offsets, index, q, scale, SIZE, co)
    assert g.supports("compact")
    c = build_compact(g.offsets, g.index, g.q, g.col_count, co, _block_counts, dense_fraction=0.3)
    c.nv = nv
    assert c.off[0, 0] == 0 and np.all(np.diff(c.off.ravel()) >= 0)
    assert len(c.stream) == c.off[-1, -1] + PAD
    assert _reads(c, cq, co) <= len(c.stream)
    assert c.kind.any() and not c.kind.all()                # both run kinds are exercised
    keep = np.unique(np.concatenate([np.unique(index)[:30], rng.choice(SIZE, 300, replace=False)]))
    lvals = rng.uniform(-1, 1, size=(len(keep), 3)).astype(np.float32)
    out = np.full((nv, co), np.nan, np.float32)
    relight_compact(c, scale, keep, lvals, out)
    L = np.zeros((SIZE, 3))
    L[keep] = lvals
    vrow = np.repeat(np.arange(nv), np.diff(offsets))
    code = q.astype(np.float64) * np.abs(q.astype(np.float64))
    want = np.zeros((nv, co))
    for j in range(co):
        src = j if co == cq else j // 3
        want[:, j] = np.bincount(vrow, code[:, src] * scale[vrow, j] * L[index, j % 3], minlength=nv)
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
