"""Outputs in formats other tools read: a COLMAP text model, float depth as PFM (and OpenEXR where OpenCV can
write it).

COLMAP text model (colmap.github.io/format.html): ``cameras.txt`` (one camera shared by the frames: PINHOLE, or
RADIAL when radial distortion was calibrated), ``images.txt`` (per frame its cam_from_world pose as a unit
quaternion QW QX QY QZ and a translation, and the 2-D observations of the tracks it sees) and
``points3D.txt`` (the bundle-adjusted points with their colour in the reference, mean reprojection error and
track). World is the reference camera, in the gauge of cameras.json.

Our radial distortion maps distorted to pinhole coordinates (geometry.distortion); COLMAP's RADIAL maps the
other way, ``x_d = x_u (1 + k1 r_u^2 + k2 r_u^4)``. Its k1, k2 are fitted to ours by least squares over the
image, and cameras.txt states the fit's largest error in pixels.
"""

from pathlib import Path

import cv2
import numpy as np

from .geometry.camera import pixel_rays, project
from .geometry.distortion import NO_DISTORTION, Distortion, distort_pixels
from .geometry.rotation import rotation_to_quaternion
from .types import Burst, Reconstruction, Tracks, to_codes, to_unit

_FIT_SAMPLES = 64  # radii sampled (centre to corner) to fit COLMAP's radial model to ours


def _numbers(*values) -> str:
    """Numbers as text that reads back to the same float64 (shortest round-trip form), space-separated."""
    return " ".join(repr(float(value)) for value in values)


def write_pfm(path: Path, image: np.ndarray) -> None:
    """Write an (H, W) float image as a little-endian greyscale PFM (rows bottom to top, as the format has them)."""
    height, width = image.shape
    with open(path, "wb") as file:
        file.write(f"Pf\n{width} {height}\n-1.0\n".encode("ascii"))
        file.write(np.ascontiguousarray(image[::-1], dtype="<f4").tobytes())


def read_pfm(path: Path) -> np.ndarray:
    """The (H, W) float32 image of a greyscale PFM (either byte order)."""
    with open(path, "rb") as file:
        if file.readline().strip() != b"Pf":
            raise ValueError(f"{path}: not a greyscale PFM")
        width, height = (int(value) for value in file.readline().split())
        scale = float(file.readline())
        data = np.frombuffer(file.read(4 * width * height), dtype="<f4" if scale < 0 else ">f4")
    return data.reshape(height, width)[::-1].astype(np.float32)


def write_float_depth(out: Path, depth: np.ndarray) -> list[str]:
    """depth.pfm, and depth.exr where this OpenCV can write OpenEXR; (H, W) z-depth, 0 = unknown. Returns the
    names written."""
    write_pfm(out / "depth.pfm", depth)
    written = ["depth.pfm"]
    if cv2.haveImageWriter(str(out / "depth.exr")) and cv2.imwrite(str(out / "depth.exr"), depth.astype(np.float32)):
        written.append("depth.exr")
    return written


def radial_model(K: np.ndarray, distortion: Distortion, size: tuple[int, int]) -> tuple[float, float, float]:
    """COLMAP RADIAL's (k1, k2) fitted to our inverse model over the image, and the fit's largest error, px."""
    width, height = size
    corner = max(np.hypot(x - K[0, 2], y - K[1, 2]) for x in (0, width - 1) for y in (0, height - 1))
    radii_px = np.linspace(0.0, corner, _FIT_SAMPLES)[1:]
    pinhole = np.stack([K[0, 2] + radii_px, np.full_like(radii_px, K[1, 2])], axis=-1)
    distorted = distort_pixels(K, distortion, pinhole)
    kept = np.isfinite(distorted[:, 0])
    r_u = radii_px[kept] / K[0, 0]
    r_d = (distorted[kept, 0] - K[0, 2]) / K[0, 0]
    design = np.stack([r_u**3, r_u**5], axis=1)  # r_d - r_u = k1 r_u^3 + k2 r_u^5
    (k1, k2), *_ = np.linalg.lstsq(design, r_d - r_u, rcond=None)
    error_px = float(np.max(np.abs(design @ [k1, k2] + r_u - r_d)) * K[0, 0]) if kept.any() else 0.0
    return float(k1), float(k2), error_px


def _observations(tracks: Tracks, reconstruction: Reconstruction, K: np.ndarray,
                  distortion: Distortion) -> list[list[tuple[float, float, int]]]:
    """Per frame the (x, y, point index) of every inlier observation, in the frame's own (distorted) pixels."""
    per_frame = []
    for i in range(len(reconstruction.cam_from_world_R)):
        points = np.flatnonzero(reconstruction.inliers[i])
        xy = tracks.xy[i, reconstruction.track_indices[points]]
        if i == reconstruction.reference:
            xy = reconstruction.reference_xy[points]
        if distortion != NO_DISTORTION:
            xy = distort_pixels(K, distortion, xy)
        usable = np.all(np.isfinite(xy), axis=1)
        per_frame.append([(x, y, int(p)) for (x, y), p in zip(xy[usable], points[usable])])
    return per_frame


def write_colmap_model(folder: Path, burst: Burst, tracks: Tracks, reconstruction: Reconstruction,
                       distortion: Distortion = NO_DISTORTION) -> None:
    """Write cameras.txt, images.txt and points3D.txt into ``folder`` (created).

    Args:
        burst: the frames as the reconstruction sees them (names, size, the pinhole K of the reconstruction).
        tracks: the tracks the reconstruction indexes (pinhole pixels where distortion was calibrated).
        reconstruction: cameras and sparse points.
        distortion: the frames' calibrated radial distortion, or none.
    """
    folder.mkdir(parents=True, exist_ok=True)
    K, (width, height) = burst.K, burst.size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if distortion == NO_DISTORTION:
        camera, comment = f"1 PINHOLE {width} {height} {_numbers(fx, fy, cx, cy)}", ""
    else:
        k1, k2, error_px = radial_model(K, distortion, burst.size)
        camera = f"1 RADIAL {width} {height} {_numbers(0.5 * (fx + fy), cx, cy, k1, k2)}"
        comment = (f"# RADIAL fitted to burstdepth's radial distortion (cameras.json): largest error "
                   f"{error_px:.3f} px\n")
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: 1\n{comment}{camera}\n")

    observations = _observations(tracks, reconstruction, K, distortion)
    image_lines = []
    track_of_point: dict[int, list[str]] = {p: [] for p in range(reconstruction.n_points)}
    for image_id, (name, R, t, seen) in enumerate(zip(burst.files, reconstruction.cam_from_world_R,
                                                      reconstruction.cam_from_world_t, observations), start=1):
        qw, qx, qy, qz = rotation_to_quaternion(R)
        image_lines.append(f"{image_id} {_numbers(qw, qx, qy, qz, *t)} 1 {name}")
        image_lines.append(" ".join(f"{_numbers(x, y)} {p + 1}" for x, y, p in seen))
        for index, (_, _, p) in enumerate(seen):
            track_of_point[p].append(f"{image_id} {index}")
    (folder / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(image_lines) // 2}\n" + "\n".join(image_lines) + "\n")

    world = pixel_rays(K, reconstruction.reference_xy) / reconstruction.inverse_depth[:, None]
    cols = np.clip(np.round(reconstruction.reference_xy[:, 0]).astype(int), 0, width - 1)
    rows = np.clip(np.round(reconstruction.reference_xy[:, 1]).astype(int), 0, height - 1)
    colours = to_codes(to_unit(burst.images[burst.reference][rows, cols]), 8)
    errors = _reprojection_errors(tracks, reconstruction, K, world)
    point_lines = [
        f"{p + 1} {_numbers(*X)} {r} {g} {b} {_numbers(error)} {' '.join(track_of_point[p])}"
        for p, (X, (r, g, b), error) in enumerate(zip(world, colours, errors)) if track_of_point[p]
    ]
    (folder / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        f"# Number of points: {len(point_lines)}\n" + "\n".join(point_lines) + ("\n" if point_lines else ""))


def _reprojection_errors(tracks: Tracks, reconstruction: Reconstruction, K: np.ndarray,
                         world: np.ndarray) -> np.ndarray:
    """(P,) mean reprojection error of each point over its inlier observations, pinhole pixels."""
    total = np.zeros(reconstruction.n_points)
    count = np.zeros(reconstruction.n_points)
    for i, (R, t) in enumerate(zip(reconstruction.cam_from_world_R, reconstruction.cam_from_world_t)):
        if i == reconstruction.reference:
            continue
        inliers = reconstruction.inliers[i]
        seen = tracks.xy[i, reconstruction.track_indices[inliers]]
        error = np.linalg.norm(project(K, world[inliers] @ R.T + t) - seen, axis=1)
        total[inliers] += np.nan_to_num(error)
        count[inliers] += 1
    return np.divide(total, count, out=np.zeros_like(total), where=count > 0)
