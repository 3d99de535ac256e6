"""Textured scene primitives and exact, vectorised ray casting.

Rays are ``X(t) = origin + t * d`` with one origin (a camera centre) shared by
all rays of a call, in world coordinates (metres). When ``d = R^T K^-1 [x, y, 1]``
for a camera ``cam_from_world = (R, t)``, the ray parameter t of a hit is its
z-depth in that camera. Geometry is float64 throughout; albedos are float32.
A scene tests each bounded primitive only on the rays that pass through its
bounding sphere (and, for a box, the cylinder about its longest axis): the same
hits, for less work where primitives are small or thin.
"""

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from ..geometry.rotation import so3_exp
from .textures import Texture, check_photos, line_texture, photo_albedo, photo_texture, random_texture

_EPS = 1e-9  # metres of ray parameter: hits closer than this to the origin are ignored
_CHUNK = 1 << 17  # rays shaded per batch (keeps the temporaries in cache)
_BOUND_MARGIN = 1e-6  # relative slack of the bounding spheres, far above rounding: culling never drops a hit
SCENE_KINDS = ("objects", "far_wall", "thin", "clutter")  # the layouts random_scene builds
_SMALL_TEXTURE_SIZE = 256  # texels, the smallest side of a procedural texture (small primitives, poles)
_NEAR_COVERAGE = (0.2, 0.4)  # fraction of the reference view the near objects of a far_wall scene cover
_COVERAGE_RAYS = (64, 48)  # rays across and down the coarse reference view that measures that fraction
_COVERAGE_ATTEMPTS = 30  # random layouts tried for it before the closest is kept
_UNTEXTURED = Texture(np.zeros((2, 2, 3), np.float32), 1.0)  # a shape's texture until the shape is kept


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

    @property
    def bounding_radius(self) -> float:
        """Radius of a sphere about the centre that holds the rectangle, metres (inf for a plane)."""
        return float(np.linalg.norm(self.half_size))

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

    @property
    def bounding_radius(self) -> float:
        """Radius of a sphere about the centre that holds the box, metres."""
        return float(np.linalg.norm(self.half_size))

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

    @property
    def bounding_radius(self) -> float:
        """The radius, metres."""
        return float(self.radius)

    def surface(self, points: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface coordinates (P, 2) metres and unit outward normals (P, 3)."""
        normal = (points - self.centre) / self.radius
        q = normal @ self.rotation  # (P, 3) sphere coordinates, unit length
        longitude = np.arctan2(q[:, 0], q[:, 2])
        latitude = np.arcsin(np.clip(q[:, 1], -1.0, 1.0))
        uv = self.radius * np.stack([longitude * np.cos(latitude), latitude], axis=1)
        return uv, normal


Primitive = Rectangle | Box | Sphere


def _may_hit(primitive: Primitive, origin: np.ndarray, dirs: np.ndarray, length_sq: np.ndarray) -> np.ndarray | None:
    """Indices of the (P, 3) rays that pass through the primitive's bounding sphere (and, for a box, the
    cylinder about its longest axis), or None: all may.

    ``length_sq`` is (P,) the squared lengths of the rays. The test is conservative
    (see _BOUND_MARGIN): the other rays miss the primitive.
    """
    radius = primitive.bounding_radius * (1.0 + _BOUND_MARGIN) + _BOUND_MARGIN
    to_centre = primitive.centre - origin
    outside = to_centre @ to_centre - radius * radius
    if not np.isfinite(radius) or outside <= 0.0:
        return None
    along = dirs @ to_centre
    rays = np.flatnonzero((along > 0.0) & (along * along >= length_sq * outside))
    if isinstance(primitive, Box):  # also within the cylinder about its longest axis (thin poles)
        long_axis = int(np.argmax(primitive.half_size))
        axis = primitive.rotation[:, long_axis]
        across = np.linalg.norm(np.delete(primitive.half_size, long_axis)) * (1.0 + _BOUND_MARGIN) + _BOUND_MARGIN
        d = dirs[rays]
        offset = d @ np.cross(axis, to_centre)  # |d x axis| times the distance between the ray and the axis
        sine_sq = length_sq[rays] - (d @ axis) ** 2  # |d x axis|^2
        along_axis = sine_sq <= _BOUND_MARGIN * length_sq[rays]  # (nearly) parallel: kept, the test is moot
        rays = rays[(offset * offset <= across * across * sine_sq) | along_axis]
    return rays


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
        length_sq = np.einsum("pi,pi->p", dirs, dirs)
        for k, primitive in enumerate(self.primitives):
            rays = _may_hit(primitive, origin, dirs, length_sq)
            if rays is None:
                t_k = primitive.intersect(origin, dirs)
                closer = t_k < t
                t = np.where(closer, t_k, t)
                index = np.where(closer, k, index)
            elif rays.size:  # the same per-ray arithmetic on fewer rays
                t_k = primitive.intersect(origin, dirs[rays])
                closer = t_k < t[rays]
                t[rays[closer]] = t_k[closer]
                index[rays[closer]] = k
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


class _Shape(NamedTuple):
    """A primitive still untextured, its nearest z-depth in the reference view and its largest extent, metres."""

    primitive: Primitive
    near_depth: float
    extent: float


@dataclass(frozen=True)
class _Builder:
    """Draws the shapes and textures of a random scene, all from one random generator.

    Each shape draws its geometry first and its texture's seed last, so the
    geometry does not depend on the textures.
    """

    rng: np.random.Generator
    half_fov: tuple[float, float]  # tan of the horizontal, tan of the vertical half field of view
    radians_per_pixel: float
    texture_size: int  # texels, side of the procedural textures of large primitives
    albedos: tuple[np.ndarray, ...] | None  # (S, S, 3) float32 photographs' albedos, or None: procedural textures

    def texture(self, near_depth: float, size: int | None = None) -> Texture:
        """A texture whose texel is about one pixel at ``near_depth`` metres: a photograph's where there are
        photographs, else procedural of side ``size`` texels (default texture_size)."""
        texture_rng = np.random.default_rng(int(self.rng.integers(2**63)))
        texel_size = near_depth * self.radians_per_pixel
        if self.albedos is not None:
            return photo_texture(texture_rng, self.albedos, texel_size)
        return random_texture(texture_rng, self.texture_size if size is None else size, texel_size)

    def textured(self, shape: _Shape, size: int | None = None) -> Primitive:
        """The shape's primitive with its own texture (see :meth:`texture`)."""
        return replace(shape.primitive, texture=self.texture(shape.near_depth, size))

    def fitted(self, shape: _Shape) -> Primitive:
        """The shape's primitive with a procedural texture no larger than the shape needs."""
        texels = shape.extent / (shape.near_depth * self.radians_per_pixel)
        size = min(self.texture_size, max(_SMALL_TEXTURE_SIZE, int(2 ** np.ceil(np.log2(texels)))))
        return self.textured(shape, size)

    def placed(self, depth: float, spread: float) -> np.ndarray:
        """A point at z = depth seen within ``spread`` of the half field of view."""
        tan_x, tan_y = self.half_fov
        fx, fy = self.rng.uniform(-spread, spread, 2)
        return depth * np.array([fx * tan_x, fy * tan_y, 1.0])

    def tilted_frame(self, max_slant: float) -> np.ndarray:
        """(3, 3) rows e1, e2, normal: the normal faces the camera, slanted up to max_slant radians."""
        azimuth = self.rng.uniform(0.0, 2.0 * np.pi)
        hinge = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        tilt = so3_exp(hinge * self.rng.uniform(0.0, max_slant))
        spin = so3_exp(np.array([0.0, 0.0, self.rng.uniform(0.0, 2.0 * np.pi)]))
        frame = tilt @ spin @ np.diag([1.0, -1.0, -1.0])  # normal column starts at -z
        return frame.T

    def background(self, max_tilt: float, z_far: tuple[float, float]) -> _Shape:
        """An unbounded plane tilted up to max_tilt radians whose deepest point in a 10 % enlarged view is at a
        depth drawn from the z_far range, metres."""
        tan_x, tan_y = self.half_fov
        e1, e2, normal = self.tilted_frame(max_tilt)
        corners = np.array([[sx * 1.1 * tan_x, sy * 1.1 * tan_y, 1.0] for sx in (-1, 1) for sy in (-1, 1)])
        depth_scale = normal[2] / (corners @ normal)  # z-depth at each corner over the plane's depth on the axis
        z_axis = self.rng.uniform(*z_far) / np.max(depth_scale)
        plane = Rectangle(np.array([0.0, 0.0, z_axis]), np.stack([e1, e2]), np.array([np.inf, np.inf]), _UNTEXTURED)
        return _Shape(plane, float(z_axis * np.min(depth_scale)), np.inf)

    def rectangle(self, depth: float, spread: float, half_fraction: tuple[float, float], max_slant: float,
                  z_limits: tuple[float, float]) -> _Shape:
        """A rectangle centred at ``depth``, its half sides a ``half_fraction`` of the half view's width, shrunk
        to lie within z_limits (metres)."""
        centre = self.placed(depth, spread)
        e1, e2, _normal = self.tilted_frame(max_slant)
        half = centre[2] * self.half_fov[0] * self.rng.uniform(*half_fraction, 2)
        dz = half[0] * abs(e1[2]) + half[1] * abs(e2[2])
        shrink = min(1.0, (centre[2] - z_limits[0]) / max(dz, 1e-12), (z_limits[1] - centre[2]) / max(dz, 1e-12))
        half = half * shrink
        near = centre[2] - shrink * dz
        return _Shape(Rectangle(centre, np.stack([e1, e2]), half, _UNTEXTURED), near, 2.0 * float(half.max()))

    def box(self, half_size: tuple[float, float], z_range: tuple[float, float], spread: float) -> _Shape:
        """A box of half sides drawn from half_size (metres), rotated, wholly within the z_range (metres)."""
        half = self.rng.uniform(*half_size, 3)
        reach = float(np.linalg.norm(half))
        centre = self.placed(self.rng.uniform(z_range[0] + reach, z_range[1] - reach), spread)
        yaw, pitch, roll = np.radians(self.rng.uniform([-50, -20, -10], [50, 20, 10]))
        rotation = so3_exp([0.0, 0.0, roll]) @ so3_exp([pitch, 0.0, 0.0]) @ so3_exp([0.0, yaw, 0.0])
        offsets = self.rng.uniform(-2.0, 2.0, (6, 2))
        return _Shape(Box(centre, rotation, half, _UNTEXTURED, offsets), centre[2] - reach, 2.0 * reach)

    def sphere(self, radius_range: tuple[float, float], z_range: tuple[float, float], spread: float) -> _Shape:
        """A sphere of radius drawn from radius_range (metres) wholly within the z_range (metres)."""
        radius = self.rng.uniform(*radius_range)
        centre = self.placed(self.rng.uniform(z_range[0] + radius, z_range[1] - radius), spread)
        z_axis_world = _unit(-centre)  # sphere's +z towards the cameras: the seam is hidden
        rolled = so3_exp(z_axis_world * self.rng.uniform(0.0, 2.0 * np.pi))
        x_axis = rolled @ _unit(np.cross([0.0, 1.0, 0.0], z_axis_world))
        rotation = np.stack([x_axis, np.cross(z_axis_world, x_axis), z_axis_world], axis=1)
        return _Shape(Sphere(centre, radius, rotation, _UNTEXTURED), centre[2] - radius, 2.0 * radius)

    def pole(self, z_range: tuple[float, float], width_px: tuple[float, float], max_tilt: float,
             z_limits: tuple[float, float]) -> _Shape:
        """A long thin box of square section, width_px pixels wide where it stands, at any angle in the image,
        tilted out of the image plane up to max_tilt radians, shortened to lie within z_limits (metres)."""
        depth = self.rng.uniform(*z_range)
        centre = self.placed(depth, 0.8)
        width = self.rng.uniform(*width_px) * depth * self.radians_per_pixel  # metres
        half_length = self.rng.uniform(0.25, 0.6) * 2.0 * depth * self.half_fov[1]  # 0.5-1.2 view heights long
        roll = self.rng.uniform(0.0, np.pi)
        tilt = self.rng.uniform(-max_tilt, max_tilt)
        axis = np.array([np.cos(roll) * np.cos(tilt), np.sin(roll) * np.cos(tilt), np.sin(tilt)])
        slope = max(abs(axis[2]), 1e-12)  # depth change per metre along the pole
        half_length = min(half_length, (centre[2] - z_limits[0]) / slope, (z_limits[1] - centre[2]) / slope)
        across = _unit(np.cross(axis, [0.0, 0.0, 1.0]))
        rotation = np.stack([axis, across, np.cross(axis, across)], axis=1)
        half = np.array([half_length, width / 2.0, width / 2.0])
        offsets = self.rng.uniform(-2.0, 2.0, (6, 2))
        near = centre[2] - half_length * abs(axis[2]) - width
        return _Shape(Box(centre, rotation, half, _UNTEXTURED, offsets), near, 2.0 * half_length)

    def light(self) -> np.ndarray:
        """(3,) float64 unit direction towards the light: from the upper left, behind the camera."""
        return _unit(np.array([-0.4, -0.6, -1.0]) + self.rng.uniform(-0.2, 0.2, 3))


def _near_coverage(primitives: Sequence[Primitive], half_fov: tuple[float, float]) -> float:
    """Fraction of a coarse reference view whose rays meet anything before the background (the first primitive)."""
    columns, rows = _COVERAGE_RAYS
    tan_x, tan_y = half_fov
    xs, ys = np.meshgrid(np.linspace(-tan_x, tan_x, columns), np.linspace(-tan_y, tan_y, rows))
    rays = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
    _, index = Scene(tuple(primitives), np.array([0.0, 0.0, -1.0]), 1.0).intersect(np.zeros(3), rays)
    return float(np.mean(index > 0))


@dataclass(frozen=True)
class _Layer:
    """The draw ranges of one layer of objects (rectangle, box or sphere, equally often); metres and radians.

    A rectangle's centre depth, its half sides as a share of the view's half width there, its slant, the view
    share it is placed within and the depths it is shrunk to; a box's half sides, a sphere's radius, the view
    share and depths the two keep to.
    """

    rectangle_depth: tuple[float, float]
    rectangle_half: tuple[float, float]
    max_slant: float
    rectangle_spread: float
    rectangle_limits: tuple[float, float]
    box_half: tuple[float, float]
    sphere_radius: tuple[float, float]
    solid_spread: float
    solid_range: tuple[float, float]

    def draw(self, build: "_Builder") -> "_Shape":
        kind = int(build.rng.integers(3))
        if kind == 0:
            return build.rectangle(build.rng.uniform(*self.rectangle_depth), self.rectangle_spread,
                                   self.rectangle_half, self.max_slant, self.rectangle_limits)
        if kind == 1:
            return build.box(self.box_half, self.solid_range, self.solid_spread)
        return build.sphere(self.sphere_radius, self.solid_range, self.solid_spread)


# far_wall's near layer, 1.1-2 m deep; thin's ordinary objects (a little smaller than the objects kind's);
# clutter's small objects (about half the objects kind's size, at any depth)
_NEAR_LAYER = _Layer((1.3, 1.8), (0.15, 0.45), np.radians(30.0), 0.6, (1.1, 2.0), (0.1, 0.25), (0.15, 0.4), 0.6,
                     (1.1, 2.0))
_ORDINARY_LAYER = _Layer((1.3, 3.2), (0.12, 0.3), np.radians(40.0), 0.8, (1.05, 3.5), (0.1, 0.25), (0.12, 0.3), 0.7,
                         (1.1, 3.4))
_SMALL_LAYER = _Layer((1.2, 3.3), (0.06, 0.2), np.radians(40.0), 0.9, (1.05, 3.5), (0.06, 0.2), (0.08, 0.22), 0.85,
                      (1.1, 3.4))


def _objects(build: _Builder) -> list[Primitive]:
    background = build.background(np.radians(4.0), (3.85, 3.97))
    primitives = [replace(background.primitive, texture=build.texture(3.4))]
    for _ in range(int(build.rng.integers(2, 5))):
        shape = build.rectangle(build.rng.uniform(1.3, 3.2), 0.8, (0.12, 0.4), np.radians(40.0), (1.05, 3.5))
        primitives.append(build.textured(shape))
    for _ in range(int(build.rng.integers(1, 3))):
        primitives.append(build.textured(build.box((0.1, 0.28), (1.1, 3.4), 0.7)))
    for _ in range(int(build.rng.integers(1, 3))):
        primitives.append(build.textured(build.sphere((0.12, 0.32), (1.1, 3.4), 0.7)))
    return primitives


def _far_wall(build: _Builder) -> list[Primitive]:
    wall = build.background(np.radians(8.0), (3.3, 3.9))
    texel_size = wall.near_depth * build.radians_per_pixel
    wall_rng = np.random.default_rng(int(build.rng.integers(2**63)))
    background = replace(wall.primitive, texture=line_texture(wall_rng, build.texture_size, texel_size))
    low, high = _NEAR_COVERAGE
    best, best_miss = [], np.inf
    for _ in range(_COVERAGE_ATTEMPTS):
        shapes = [_NEAR_LAYER.draw(build) for _ in range(int(build.rng.integers(2, 5)))]
        coverage = _near_coverage([background, *(shape.primitive for shape in shapes)], build.half_fov)
        miss = max(low - coverage, coverage - high, 0.0)
        if miss < best_miss:
            best, best_miss = shapes, miss
        if miss == 0.0:
            break
    return [background, *(build.textured(shape) for shape in best)]


def _thin(build: _Builder) -> list[Primitive]:
    background = build.background(np.radians(4.0), (3.85, 3.97))
    primitives = [replace(background.primitive, texture=build.texture(3.4))]
    for _ in range(int(build.rng.integers(1, 4))):
        primitives.append(build.textured(_ORDINARY_LAYER.draw(build)))
    for _ in range(int(build.rng.integers(4, 9))):
        pole = build.pole((1.2, 3.2), (1.0, 4.0), np.radians(25.0), (1.05, 3.5))
        primitives.append(build.textured(pole, min(_SMALL_TEXTURE_SIZE, build.texture_size)))
    return primitives


def _clutter(build: _Builder) -> list[Primitive]:
    background = build.background(np.radians(4.0), (3.85, 3.97))
    primitives = [replace(background.primitive, texture=build.texture(3.4))]
    for _ in range(int(build.rng.integers(8, 15))):
        primitives.append(build.fitted(_SMALL_LAYER.draw(build)))
    return primitives


_LAYOUTS = {"objects": _objects, "far_wall": _far_wall, "thin": _thin, "clutter": _clutter}


def random_scene(
    rng: np.random.Generator,
    half_fov: tuple[float, float],
    radians_per_pixel: float,
    texture_size: int,
    kind: str = "objects",
    photos: Sequence[np.ndarray] | None = None,
) -> Scene:
    """A random small-motion stereo scene in front of the reference camera (the world frame).

    Every kind has an unbounded background plane covering the whole field of
    view and everything within 1.05-4 m depth:

    - "objects": the plane (tilted up to 4 degrees, 3.45-3.97 m deep in the view),
      2-4 rectangles (slanted up to 40 degrees), 1-2 rotated boxes and 1-2 spheres
      in front of it, within 1.05-3.5 m.
    - "far_wall": a far wall (tilted up to 8 degrees, at most 3.9 m deep) with a weak
      texture, sparse thin lines on a nearly flat albedo (see textures.line_texture),
      even with photographs; 2-4 rectangles, boxes or spheres within 1.1-2 m cover
      about 20-40 % of the view in front of it.
    - "thin": the objects kind's plane, 1-3 ordinary objects and 4-8 thin poles (long
      boxes 1-4 pixels wide, at any angle in the image) at mixed depths.
    - "clutter": the objects kind's plane and 8-14 small rectangles, boxes and spheres
      at mixed depths.

    Args:
        rng: random generator for the geometry; each texture gets its own generator
            seeded from it, so the geometry depends neither on ``texture_size`` nor on ``photos``.
        half_fov: (tan of the horizontal, tan of the vertical) half field of view.
        radians_per_pixel: angle of one pixel (1 / focal length in pixels); each
            texture's texel is about one pixel at the primitive's nearest depth.
        texture_size: side of the procedural textures (of the large primitives), texels.
        kind: one of SCENE_KINDS.
        photos: (S, S, 3) float32 RGB photographs in [0, 1], gamma-encoded, or None; when given, every
            texture but the far wall's is one of them (see textures.photo_albedo), picked at random,
            rotated by a multiple of 90 degrees and flipped at random.

    Returns:
        The scene; its primitives' depths are z-depths in the reference camera.

    Raises:
        ValueError: an unknown kind, or photos that are not square RGB float32 images in [0, 1].
    """
    if kind not in _LAYOUTS:
        raise ValueError(f"unknown scene kind {kind!r}: choose one of {', '.join(SCENE_KINDS)}")
    albedos = None
    if photos is not None:
        check_photos(photos)
        albedos = tuple(photo_albedo(photo) for photo in photos)
    build = _Builder(rng, half_fov, radians_per_pixel, texture_size, albedos)
    primitives = _LAYOUTS[kind](build)
    return Scene(tuple(primitives), build.light(), ambient=0.3)
