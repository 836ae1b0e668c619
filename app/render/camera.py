"""Look-at pinhole camera with OpenGL matrices and per-pixel world rays.

Conventions (docs/design.md section 4): world and camera coordinates are mesh units,
the camera looks from ``eye`` towards ``target`` with ``up`` roughly up, the
field of view is *vertical* and in degrees, and image row 0 is the *top* row.

Matrices follow OpenGL (column vectors, ``clip = P @ V @ [x, y, z, 1]``): the
eye space is right-handed with the camera looking down ``-Z`` and ``+Y`` up,
and ``projection_matrix`` maps ``[near, far]`` to NDC depth ``[-1, 1]``.
Upload them to GLSL as column-major bytes (``m.T.astype('f4').tobytes()``).

Pixel ``(row, col)`` has its centre at NDC
``x = 2 (col + 0.5) / W - 1`` and ``y = 1 - 2 (row + 0.5) / H``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]

#: Default viewing direction of ``frame_object`` (from the target towards the eye):
#: a little right of and above the front (+Z) of the object.
DEFAULT_DIRECTION: Vec3 = (0.35, 0.45, 1.0)


def _vec3(value, name: str) -> Vec3:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        eye: camera position (mesh units).
        target: point looked at (mesh units).
        up: approximate up direction (need not be unit or orthogonal to the view).
        fov_deg: vertical field of view in degrees, in ``(0, 180)``.
        width, height: image size in pixels.
        near, far: clip distances along the view axis (mesh units), ``0 < near < far``.
    """

    eye: Vec3
    target: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_deg: float = 35.0
    width: int = 640
    height: int = 480
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not 0.0 < float(self.fov_deg) < 180.0:
            raise ValueError(f"fov_deg must lie in (0, 180), got {self.fov_deg!r}")
        if not 0.0 < float(self.near) < float(self.far) < math.inf:
            raise ValueError(f"need 0 < near < far < inf, got near={self.near!r}, far={self.far!r}")
        object.__setattr__(self, "fov_deg", float(self.fov_deg))
        object.__setattr__(self, "near", float(self.near))
        object.__setattr__(self, "far", float(self.far))
        forward = np.subtract(self.target, self.eye)
        if np.linalg.norm(forward) == 0.0:
            raise ValueError("eye and target coincide")
        if np.linalg.norm(np.cross(forward, self.up)) <= 1e-9 * np.linalg.norm(forward) * np.linalg.norm(self.up):
            raise ValueError(f"up {self.up} is parallel to the viewing direction")

    @property
    def aspect(self) -> float:
        """Width over height."""
        return self.width / self.height

    def basis(self) -> np.ndarray:
        """Camera frame as a ``(3, 3)`` float64 matrix with rows ``right, true_up, forward`` (unit, world)."""
        forward = _normalize(np.subtract(self.target, self.eye))
        right = _normalize(np.cross(forward, self.up))
        true_up = np.cross(right, forward)
        return np.stack([right, true_up, forward])

    def view_matrix(self) -> np.ndarray:
        """World -> eye transform, ``(4, 4)`` float64 (OpenGL ``lookAt``)."""
        right, true_up, forward = self.basis()
        eye = np.asarray(self.eye)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = right, true_up, -forward
        m[:3, 3] = -m[:3, :3] @ eye
        return m

    def projection_matrix(self) -> np.ndarray:
        """Eye -> clip transform, ``(4, 4)`` float64 (OpenGL ``perspective``, vertical fov)."""
        f = 1.0 / math.tan(math.radians(self.fov_deg) / 2.0)
        n, fa = self.near, self.far
        m = np.zeros((4, 4))
        m[0, 0] = f / self.aspect
        m[1, 1] = f
        m[2, 2] = (fa + n) / (n - fa)
        m[2, 3] = 2.0 * fa * n / (n - fa)
        m[3, 2] = -1.0
        return m

    def view_projection(self) -> np.ndarray:
        """World -> clip transform ``P @ V``, ``(4, 4)`` float64."""
        return self.projection_matrix() @ self.view_matrix()

    def ray_directions(self) -> np.ndarray:
        """Unit world directions through every pixel centre: ``(H, W, 3)`` float64, row 0 = top.

        Built from the camera frame and the field of view directly (not from the
        matrices), so it independently checks what the renderer draws.
        """
        right, true_up, forward = self.basis()
        tan_half = math.tan(math.radians(self.fov_deg) / 2.0)
        x = (2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0) * tan_half * self.aspect
        y = (1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height) * tan_half
        d = (x[None, :, None] * right + y[:, None, None] * true_up) + forward
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to continuous pixel coordinates.

        Args:
            points: ``(..., 3)`` world positions (mesh units).

        Returns:
            ``(pixel, depth)``: ``pixel`` is ``(..., 2)`` float64 ``(col, row)`` with
            pixel ``(r, c)`` covering ``[c, c+1) x [r, r+1)`` (row 0 at the top, so
            its centre is ``(c + 0.5, r + 0.5)``); ``depth`` is ``(...)`` the distance
            along the viewing axis (positive in front of the camera).
        """
        p = np.asarray(points, dtype=np.float64)
        clip = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1) @ self.view_projection().T
        with np.errstate(divide="ignore", invalid="ignore"):
            ndc = clip[..., :2] / clip[..., 3:4]
        col = (ndc[..., 0] + 1.0) * 0.5 * self.width
        row = (1.0 - ndc[..., 1]) * 0.5 * self.height
        return np.stack([col, row], axis=-1), clip[..., 3]


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Sphere around the bounding-box centre containing every vertex: ``(centre (3,), radius)``."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be a non-empty (V, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices must be finite")
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.sqrt(((v - centre) ** 2).sum(axis=1).max()))
    return centre, radius


def frame_object(vertices: np.ndarray, width: int, height: int, fov_deg: float = 35.0,
                 direction: Vec3 = DEFAULT_DIRECTION, margin: float = 1.05) -> Camera:
    """Camera looking at the bounding sphere of ``vertices`` so that it fills the image.

    Args:
        vertices: ``(V, 3)`` mesh positions (mesh units).
        width, height: image size in pixels.
        fov_deg: vertical field of view in degrees.
        direction: from the object towards the eye (normalised here); ``+Y`` is up
            unless ``direction`` is vertical, then ``-Z`` is up.
        margin: the sphere's radius is scaled by this before fitting (>= 1 leaves a border).

    Returns:
        A ``Camera`` whose view cone (vertical and horizontal) contains the sphere,
        with ``near``/``far`` bracketing it and room for a ground plane.
    """
    centre, radius = bounding_sphere(vertices)
    radius = max(radius, 1e-6 * max(1.0, float(np.abs(centre).max())))
    d = np.asarray(_vec3(direction, "direction"))
    if np.linalg.norm(d) == 0.0:
        raise ValueError("direction must be non-zero")
    d = _normalize(d)
    half_v = math.radians(fov_deg) / 2.0
    half_h = math.atan(math.tan(half_v) * width / height)
    distance = margin * radius / math.sin(min(half_v, half_h))
    up = (0.0, 1.0, 0.0) if abs(d[1]) < 0.999 else (0.0, 0.0, -1.0)
    near = 0.05 * distance  # well in front of the object and of a ground plane under it
    return Camera(eye=tuple(centre + distance * d), target=tuple(centre), up=up, fov_deg=fov_deg,
                  width=width, height=height, near=near, far=distance + 8.0 * margin * radius)


__all__ = ["Camera", "DEFAULT_DIRECTION", "bounding_sphere", "frame_object"]
