"""Guards for refactoring: the cache keys of teapot-small are pinned, and the engine's products
for one fixed scene are compared with a stored fingerprint.

A change that moves code must leave both alone.  A deliberate change of numbers comes in a
commit of its own with a bake-version bump, which changes the pinned keys: update them (and
regenerate the fingerprint with ``python tests/test_guards.py``) in that commit.

The fingerprint is compared by value (relative 1e-4 of each component's largest value), not
by bytes: numba compiles for the host CPU, and the last bit of a float may differ between
machines.
"""

from pathlib import Path

import numpy as np
import pytest

from translume.assets.materials import get_material
from translume.bake.mesh import geometry_id, load_mesh
from translume.bake.pipeline import BakeParams, bake, single_key, transport_key

FINGERPRINT = Path(__file__).parent / "data" / "products-teapot-small.npz"

# transport_key, single_key of teapot-small (unit 1 mm) at the default BakeParams but the paper's
# dipole (the keys and products were pinned before thin-dipole became the default)
PINNED = {
    "marble": ("6ce911841307c2904d715aa22ebf3233990ae3be", "e30cde090f8835f5c16c625689252faeb8c0c188"),
    "paper-teapot": ("80c4809a5228ae2d7f26e2820ab8fe41b0ecb1cc", "4bdf3d917867373a5e159a6dc487d22ee55aabc4"),
}


@pytest.mark.parametrize("material", sorted(PINNED))
def test_cache_keys_are_pinned(material):
    gid = geometry_id(load_mesh("teapot-small"))
    mat = get_material(material)
    params = BakeParams(profile="dipole")
    assert (transport_key(gid, 1.0, mat, params), single_key(gid, 1.0, mat, params)) == PINNED[material]


def products(cache_dir) -> dict[str, np.ndarray]:
    """Every component of teapot-small in skin1 (1,500 samples) under park rotated 150 degrees,
    seen from (0, 80, 150) mm: every 8th vertex, (406, 3) float32 each."""
    from translume.app.relight import RelightEngine, load_transport
    from translume.assets.envmaps import load_environment
    from translume.cache.store import CacheStore

    res = bake("teapot-small", get_material("skin1"), BakeParams(max_samples=1500, profile="dipole"),
               store=CacheStore(cache_dir))
    eng = RelightEngine(load_transport(res))
    eng.set_environment(load_environment("park"), 150.0)
    eye = np.array([0.0, 80.0, 150.0])
    return {c: eng.shade(eye, (c,))[::8] for c in ("multiple", "single", "baseline", "specular")}


def test_engine_products_match_the_fingerprint(tmp_path):
    want = np.load(FINGERPRINT)
    got = products(tmp_path / "cache")
    assert sorted(got) == sorted(want.files)
    for name, value in got.items():
        ref = want[name]
        assert value.shape == ref.shape, name
        np.testing.assert_allclose(value, ref, rtol=0, atol=1e-4 * float(np.abs(ref).max()), err_msg=name)


if __name__ == "__main__":  # regenerate the fingerprint (only in a commit that changes numbers on purpose)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        np.savez_compressed(FINGERPRINT, **products(Path(d)))
    print(f"wrote {FINGERPRINT}")
