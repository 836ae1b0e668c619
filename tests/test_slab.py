"""End-to-end physics check: a large flat slab under a uniform white environment.

With eta = 1 (no Fresnel) and V = 1, (1/pi) <T_d, L=1> at the centre of the top face
must equal the profile's closed-form total diffuse reflectance (semi-infinite medium).
"""

import numpy as np
import pytest

from translume.material import Material
from translume.bake.pipeline import BakeParams, bake
from translume.bake.profiles import profile_params, total_reflectance
from translume.bake.transport import SparseVectors
from translume.bake.wavelet import lighting_coefficients
from tests.meshgen import box_mesh


def write_box_obj(path, sx, sy, sz, n):
    """Closed box [-sx/2, sx/2] x [-sy, 0] x [-sz/2, sz/2] with an n x n grid on the top face."""
    verts, faces = box_mesh(sx, sy, sz, n, 8, (8, 2))
    with open(path, "w") as f:
        for v in verts:
            f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
        for a, b, c in faces:
            f.write(f"f {a + 1} {b + 1} {c + 1}\n")
    return path


@pytest.mark.parametrize("profile", ["dipole", "better-dipole"])
def test_slab_centre_matches_total_reflectance(tmp_path, store, profile):
    mesh = write_box_obj(tmp_path / "slab.obj", 24.0, 8.0, 24.0, 24)
    mat = Material((2.0, 1.5, 1.0), (0.5, 0.2, 0.4), eta=1.0, g=0.0)
    params = BakeParams(shadows=False, profile=profile, terms=128, max_samples=20000)
    res = bake(str(mesh), mat, params, store=store)
    a = res.entry.arrays
    td = SparseVectors.from_arrays(a, "td", res.entry.meta["bits"], res.entry.meta["size"])
    # uniform white, radiance 1, in the bake's basis (5/3 by default: six scaling terms)
    light = lighting_coefficients(np.ones((6, 32, 32, 1)), res.entry.meta["wavelet"])[:, 0]
    verts = a["vertices"].astype(np.float64)
    centre = (np.abs(verts[:, 0]) < 2.1) & (np.abs(verts[:, 2]) < 2.1) & (verts[:, 1] > -1e-6)
    assert centre.sum() >= 9
    rows = np.nonzero(centre)[0]
    got = np.array([td.dense(slice(i, i + 1))[0].T @ light for i in rows]) / np.pi  # (n, 3)
    want = total_reflectance(profile_params(mat, profile))
    np.testing.assert_allclose(got.mean(axis=0), want, rtol=0.02)
