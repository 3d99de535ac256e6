"""Textured scene primitives and exact, vectorised ray casting.

Rays are ``X(t) = origin + t * d`` with one origin (a camera centre) shared by
all rays of a call, in world coordinates (metres). When ``d = R^T K^-1 [x, y, 1]``
for a camera ``cam_from_world = (R, t)``, the ray parameter t of a hit is its
z-depth in that camera. Geometry is float64 throughout; albedos are float32.
"""

from dataclasses import dataclass

import numpy as np

from ..geometry.rotation import so3_exp
from .textures import Texture, random_texture

_EPS = 1e-9  # metres of ray parameter: hits closer than this to the origin are ignored
_CHUNK = 1 << 17  # rays shaded per batch (keeps the temporaries in cache)


def _towards_viewer(normals: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Flip (P, 3) normals that face away from the (P, 3) ray directions' origin."""
    facing_away = np.einsum("pi,pi->p", normals, dirs) > 0
    return np.where(facing_away[:, None], -normals, normals)


@dataclass(frozen=True, eq=False)
class Rectangle:
    """A planar rectangle (or, with infinite half sizes, a whole plane).

    Attributes:
        centre: (3,) float64 world position, metres.
        axes: (2, 3) float64 orthonormal in-plane directions e1, e2.
        half_size: (2,) float64 half extents along e1 and e2, metres (inf: unbounded).
        texture: albedo, mapped by the in-plane coordinates (u, v) = ((X - centre) . e1, (X - centre) . e2).
    """

    centre: np.ndarray
    axes: np.ndarray
    half_size: np.ndarray
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters of the hits, (P,) float64, inf where a ray misses."""
        normal = np.cross(self.axes[0], self.axes[1])
        rel = origin - self.centre
        d = dirs @ np.stack([normal, self.axes[0], self.axes[1]], axis=1)  # (P, 3): along normal, e1, e2
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(rel @ normal) / d[:, 0]
            u = rel @ self.axes[0] + t * d[:, 1]
            v = rel @ self.axes[1] + t * d[:, 2]
        hit = (t > _EPS) & (np.abs(u) <= self.half_size[0]) & (np.abs(v) <= self.half_size[1])
        return np.where(hit, t, np.inf)

    def surface(self, points: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface coordinates (P, 2) metres and unit normals (P, 3) facing the rays' origin."""
        rel = points - self.centre
        uv = rel @ self.axes.T
        normal = np.broadcast_to(np.cross(self.axes[0], self.axes[1]), points.shape)
        return uv, _towards_viewer(normal, dirs)


@dataclass(frozen=True, eq=False)
class Box:
    """A rotated rectangular box.

    Attributes:
        centre: (3,) float64 world position, metres.
        rotation: (3, 3) float64 world_from_box rotation; its columns are the box axes.
        half_size: (3,) float64 half extents along the box axes, metres.
        texture: albedo; each face is mapped by its two in-face box coordinates
            (metres) plus that face's offset.
        face_offsets: (6, 2) float64 texture offsets of the faces -x, +x, -y, +y, -z, +z, metres.
    """

    centre: np.ndarray
    rotation: np.ndarray
    half_size: np.ndarray
    texture: Texture
    face_offsets: np.ndarray

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters of the hits, (P,) float64, inf where a ray misses (slab test)."""
        o = (origin - self.centre) @ self.rotation  # (3,) box coordinates
        d = dirs @ self.rotation  # (P, 3)
        t_enter = np.full(len(dirs), -np.inf)
        t_exit = np.full(len(dirs), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis in range(3):
                inverse = 1.0 / d[:, axis]
                t_low = (-self.half_size[axis] - o[axis]) * inverse
                t_high = (self.half_size[axis] - o[axis]) * inverse
                t_enter = np.maximum(t_enter, np.minimum(t_low, t_high))
                t_exit = np.minimum(t_exit, np.maximum(t_low, t_high))
        hit = (t_enter <= t_exit) & (t_enter > _EPS)
        return np.where(hit, t_enter, np.inf)

    def surface(self, points: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface coordinates (P, 2) metres and unit outward normals (P, 3)."""
        q = (points - self.centre) @ self.rotation  # (P, 3) box coordinates
        axis = np.argmax(np.abs(q) / self.half_size, axis=1)  # (P,) face axis
        positive = np.take_along_axis(q, axis[:, None], axis=1)[:, 0] > 0
        in_face_axes = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (P, 2)
        face = 2 * axis + positive
        uv = np.take_along_axis(q, in_face_axes, axis=1) + self.face_offsets[face]
        normal = self.rotation.T[axis] * np.where(positive, 1.0, -1.0)[:, None]
        return uv, normal


@dataclass(frozen=True, eq=False)
class Sphere:
    """A textured sphere.

    Attributes:
        centre: (3,) float64 world position, metres.
        radius: metres.
        rotation: (3, 3) float64 world_from_sphere rotation; the texture seam lies on
            the sphere's -z axis side, chosen to face away from the cameras.
        texture: albedo, mapped by the sinusoidal projection
            (u, v) = radius * (longitude * cos(latitude), latitude), metres.
    """

    centre: np.ndarray
    radius: float
    rotation: np.ndarray
    texture: Texture

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters of the nearest hits, (P,) float64, inf where a ray misses."""
        oc = origin - self.centre
        a = np.einsum("pi,pi->p", dirs, dirs)
        b = dirs @ oc
        c = oc @ oc - self.radius**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        hit = (disc >= 0) & (t > _EPS)
        return np.where(hit, t, np.inf)

    def surface(self, points: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface coordinates (P, 2) metres and unit outward normals (P, 3)."""
        normal = (points - self.centre) / self.radius
        q = normal @ self.rotation  # (P, 3) sphere coordinates, unit length
        longitude = np.arctan2(q[:, 0], q[:, 2])
        latitude = np.arcsin(np.clip(q[:, 1], -1.0, 1.0))
        uv = self.radius * np.stack([longitude * np.cos(latitude), latitude], axis=1)
        return uv, normal


Primitive = Rectangle | Box | Sphere


@dataclass(frozen=True, eq=False)
class Scene:
    """Opaque Lambertian primitives under one distant light.

    Attributes:
        primitives: the primitives; the first is the unbounded background plane.
        light_direction: (3,) float64 unit vector from the surfaces towards the light.
        ambient: fraction of the shading independent of the light direction.

    Shading: radiance = albedo * (ambient + (1 - ambient) * max(0, normal . light)),
    the same from every viewpoint.
    """

    primitives: tuple[Primitive, ...]
    light_direction: np.ndarray
    ambient: float

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hits of rays sharing one origin.

        Args:
            origin: (3,) float64 ray origin, world metres.
            dirs: (P, 3) float64 ray directions (any length).

        Returns:
            t: (P,) float64 ray parameters of the nearest hits, inf where none.
            index: (P,) int index of the primitive hit, -1 where none.
        """
        t = np.full(len(dirs), np.inf)
        index = np.full(len(dirs), -1)
        for k, primitive in enumerate(self.primitives):
            t_k = primitive.intersect(origin, dirs)
            closer = t_k < t
            t = np.where(closer, t_k, t)
            index = np.where(closer, k, index)
        return t, index

    def radiance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Linear radiance seen along rays sharing one origin.

        Args:
            origin: (3,) float64 ray origin, world metres.
            dirs: (P, 3) float64 ray directions (any length).

        Returns:
            (P, 3) float32 linear RGB radiance; 0 where a ray hits nothing.
        """
        out = np.zeros((len(dirs), 3), np.float32)
        for start in range(0, len(dirs), _CHUNK):
            chunk = dirs[start : start + _CHUNK]
            t, index = self.intersect(origin, chunk)
            for k, primitive in enumerate(self.primitives):
                rays = np.flatnonzero(index == k)
                if rays.size == 0:
                    continue
                d = chunk[rays]
                uv, normal = primitive.surface(origin + t[rays, None] * d, d)
                lambert = np.maximum(normal @ self.light_direction, 0.0)
                shading = (self.ambient + (1.0 - self.ambient) * lambert).astype(np.float32)
                out[start + rays] = primitive.texture.sample(uv) * shading[:, None]
        return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def random_scene(
    rng: np.random.Generator, half_fov: tuple[float, float], radians_per_pixel: float, texture_size: int
) -> Scene:
    """A random small-motion stereo scene in front of the reference camera (the world frame).

    The background plane (tilted up to 4 degrees, 3.45-3.97 m deep in the view)
    covers the whole field of view; in front of it stand 2-4 rectangles (slanted up
    to 40 degrees), 1-2 rotated boxes and 1-2 spheres, all within 1.05-3.5 m depth.

    Args:
        rng: random generator for the geometry; each texture gets its own generator
            seeded from it, so the geometry does not depend on ``texture_size``.
        half_fov: (tan of the horizontal, tan of the vertical) half field of view.
        radians_per_pixel: angle of one pixel (1 / focal length in pixels); each
            texture's texel is about one pixel at the primitive's nearest depth.
        texture_size: side of every texture image, texels.

    Returns:
        The scene; its primitives' depths are z-depths in the reference camera.
    """
    tan_x, tan_y = half_fov

    def texture(near_depth: float) -> Texture:
        texture_rng = np.random.default_rng(int(rng.integers(2**63)))
        return random_texture(texture_rng, texture_size, near_depth * radians_per_pixel)

    def placed(depth: float, spread: float) -> np.ndarray:
        """A point at z = depth seen within ``spread`` of the half field of view."""
        fx, fy = rng.uniform(-spread, spread, 2)
        return depth * np.array([fx * tan_x, fy * tan_y, 1.0])

    def tilted_frame(max_slant: float) -> np.ndarray:
        """(3, 3) rows e1, e2, normal: the normal faces the camera, slanted up to max_slant radians."""
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        hinge = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        tilt = so3_exp(hinge * rng.uniform(0.0, max_slant))
        spin = so3_exp(np.array([0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi)]))
        frame = tilt @ spin @ np.diag([1.0, -1.0, -1.0])  # normal column starts at -z
        return frame.T

    # Background: deepest corner of a 10 % enlarged view at z_far.
    e1, e2, normal = tilted_frame(np.radians(4.0))
    corners = np.array([[sx * 1.1 * tan_x, sy * 1.1 * tan_y, 1.0] for sx in (-1, 1) for sy in (-1, 1)])
    z_far = rng.uniform(3.85, 3.97)
    z_axis = z_far / np.max(normal[2] / (corners @ normal))
    primitives: list[Primitive] = [
        Rectangle(np.array([0.0, 0.0, z_axis]), np.stack([e1, e2]), np.array([np.inf, np.inf]), texture(3.4))
    ]

    for _ in range(int(rng.integers(2, 5))):
        centre = placed(rng.uniform(1.3, 3.2), 0.8)
        e1, e2, _normal = tilted_frame(np.radians(40.0))
        half = centre[2] * tan_x * rng.uniform(0.12, 0.4, 2)
        dz = half[0] * abs(e1[2]) + half[1] * abs(e2[2])
        shrink = min(1.0, (centre[2] - 1.05) / max(dz, 1e-12), (3.5 - centre[2]) / max(dz, 1e-12))
        half = half * shrink
        primitives.append(Rectangle(centre, np.stack([e1, e2]), half, texture(centre[2] - shrink * dz)))

    for _ in range(int(rng.integers(1, 3))):
        half = rng.uniform(0.1, 0.28, 3)
        reach = float(np.linalg.norm(half))
        centre = placed(rng.uniform(1.1 + reach, 3.4 - reach), 0.7)
        yaw, pitch, roll = np.radians(rng.uniform([-50, -20, -10], [50, 20, 10]))
        rotation = so3_exp([0.0, 0.0, roll]) @ so3_exp([pitch, 0.0, 0.0]) @ so3_exp([0.0, yaw, 0.0])
        offsets = rng.uniform(-2.0, 2.0, (6, 2))
        primitives.append(Box(centre, rotation, half, texture(centre[2] - reach), offsets))

    for _ in range(int(rng.integers(1, 3))):
        radius = rng.uniform(0.12, 0.32)
        centre = placed(rng.uniform(1.1 + radius, 3.4 - radius), 0.7)
        z_axis_world = _unit(-centre)  # sphere's +z towards the cameras: the seam is hidden
        rolled = so3_exp(z_axis_world * rng.uniform(0.0, 2.0 * np.pi))
        x_axis = rolled @ _unit(np.cross([0.0, 1.0, 0.0], z_axis_world))
        rotation = np.stack([x_axis, np.cross(z_axis_world, x_axis), z_axis_world], axis=1)
        primitives.append(Sphere(centre, radius, rotation, texture(centre[2] - radius)))

    light = _unit(np.array([-0.4, -0.6, -1.0]) + rng.uniform(-0.2, 0.2, 3))
    return Scene(tuple(primitives), light, ambient=0.3)
