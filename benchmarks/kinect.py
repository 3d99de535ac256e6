"""The 7-Scenes kitchen frames of ../shared/data, and their Kinect depth registered to the colour camera.

7-Scenes records the Kinect v1's colour and depth images raw, neither
calibrated nor registered, with default intrinsics fx = fy = 585 px and
principal point (320, 240); 585 px is the usual focal length of the Kinect
v1's depth camera, and they are taken as its intrinsics here. Laid over the
colour image as recorded, the depth map is magnified: its edges line up with
the colour image's only after shrinking it by about 0.9 (the colour camera's
focal length comes out near 525 px) and shifting it by the cameras' baseline.

Model: a depth pixel p with depth z is the point ``X = z K_d^-1 [p, 1]`` of
the depth camera; the colour camera sees it at ``X + (b_x, b_y, 0)`` (parallel
axes, a baseline b in the image plane) through ``K_c`` (focal f_c, same
principal point), so at ``c + (f_c / f_d)(p - c) + f_c b / z`` with depth z.
f_c and b are fitted so that the depth edges fall on strong colour gradients
(only the images are used, no depth estimate), and the depth map is then
forward-warped into the colour camera (the nearest point wins each pixel;
pixels that no point reaches stay invalid).
"""

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from burstdepth.geometry.camera import intrinsics_matrix
from burstdepth.io import load_burst
from burstdepth.synth import exposure_offsets, simulate_capture
from burstdepth.types import Burst

from .common import KITCHEN

DEPTH_FOCAL_PX = 585.0  # 7-Scenes' default intrinsics, the depth camera's
PRINCIPAL_POINT = (320.0, 240.0)
_EDGE_PERCENTILE = 92.0  # depth pixels whose inverse-depth gradient is above this percentile are edges
_COARSE_FOCALS = np.arange(480.0, 620.1, 5.0)  # px
_COARSE_BASELINES = np.arange(-0.06, 0.0601, 0.01)  # m, each axis
_FINE_FOCAL_STEP, _FINE_BASELINE_STEP = 1.0, 0.0025  # px, m; +-5 steps around the coarse best


@dataclass(frozen=True)
class Registration:
    """Where the colour camera sees the depth camera's points.

    Attributes:
        colour_focal_px: f_c, px.
        baseline_m: (b_x, b_y), the depth camera's points in the colour camera's frame are X + (b_x, b_y, 0), m.
        edge_score: mean colour gradient on the registered depth edges (grey levels per px).
        unregistered_score: the same for the depth map laid over the colour image as recorded.
    """

    colour_focal_px: float
    baseline_m: tuple[float, float]
    edge_score: float
    unregistered_score: float


def _colour_pixels(xy: np.ndarray, depth: np.ndarray, focal_px: float, baseline_m: tuple[float, float]) -> np.ndarray:
    """(N, 2) colour-image positions of depth pixels xy (N, 2) with depths (N,) m."""
    centre = np.asarray(PRINCIPAL_POINT)
    return centre + (focal_px / DEPTH_FOCAL_PX) * (xy - centre) + focal_px * np.asarray(baseline_m) / depth[:, None]


def _gradient_magnitude(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 Sobel gradient magnitude of a float32 image."""
    return np.hypot(cv2.Sobel(image, cv2.CV_32F, 1, 0), cv2.Sobel(image, cv2.CV_32F, 0, 1))


def _depth_edges(depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge pixels (N, 2) of the depth map and their depths (N,) m: steep inverse depth, holes excluded."""
    inverse = np.where(valid, 1.0 / np.maximum(depth, 1e-3), 0.0).astype(np.float32)
    filled = inverse.copy()
    for _ in range(10):  # holes take their neighbours' values, so that their borders are no edges
        filled = np.where(filled > 0, filled, cv2.dilate(filled, np.ones((3, 3), np.uint8)))
    gradient = _gradient_magnitude(cv2.GaussianBlur(filled, (0, 0), 1.0))
    edges = valid & (gradient > np.percentile(gradient[valid], _EDGE_PERCENTILE))
    rows, cols = np.nonzero(edges)
    return np.stack([cols, rows], axis=1).astype(np.float64), depth[rows, cols].astype(np.float64)


def _colour_gradient(colour: np.ndarray) -> np.ndarray:
    """(H, W) float32 gradient magnitude of the grey colour image (uint8 RGB), blurred by 2 px."""
    grey = cv2.GaussianBlur(cv2.cvtColor(colour, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1.0)
    return cv2.GaussianBlur(_gradient_magnitude(grey), (0, 0), 2.0)


def _score(edges: list[tuple[np.ndarray, np.ndarray, np.ndarray]], focal_px: float,
           baseline_m: tuple[float, float]) -> float:
    """Mean colour gradient at the depth edges of every frame, moved into the colour images."""
    total, count = 0.0, 0
    for xy, depth, gradient in edges:
        moved = _colour_pixels(xy, depth, focal_px, baseline_m).astype(np.float32)
        sampled = cv2.remap(gradient, moved[:, 0].reshape(-1, 1), moved[:, 1].reshape(-1, 1), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0).ravel()
        inside = sampled >= 0
        total, count = total + float(sampled[inside].sum()), count + int(inside.sum())
    return total / max(count, 1)


def register(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Registration:
    """Fit f_c and the baseline on (depth (H, W) m, valid (H, W) bool, colour (H, W, 3) uint8 RGB) frames.

    A grid search (f_c 480-620 px by 5, b_x and b_y within +-6 cm by 1 cm), then a finer one around its best
    (by 1 px and 2.5 mm), maximising the mean colour gradient at the moved depth edges.
    """
    edges = [(*_depth_edges(depth, valid), _colour_gradient(colour)) for depth, valid, colour in frames]

    def best(focals, baselines_x, baselines_y):
        return max((_score(edges, f, (bx, by)), f, bx, by) for f in focals for bx in baselines_x for by in baselines_y)

    _, focal, bx, by = best(_COARSE_FOCALS, _COARSE_BASELINES, _COARSE_BASELINES)
    steps = np.arange(-5, 6)
    score, focal, bx, by = best(focal + _FINE_FOCAL_STEP * steps, bx + _FINE_BASELINE_STEP * steps,
                                by + _FINE_BASELINE_STEP * steps)
    return Registration(float(focal), (float(bx), float(by)), score, _score(edges, DEPTH_FOCAL_PX, (0.0, 0.0)))


def depth_in_colour(depth: np.ndarray, valid: np.ndarray, registration: Registration) -> tuple[np.ndarray, np.ndarray]:
    """The depth map (H, W) m forward-warped into the colour camera: (depth (H, W) float32 m, valid (H, W) bool).

    Each depth pixel lands on its nearest colour pixel; where several land, the nearest point wins. The depth
    is the colour camera's z (= the depth camera's: the baseline lies in the image plane).
    """
    height, width = depth.shape
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float64)
    moved = _colour_pixels(np.stack([cols, rows], axis=1).astype(np.float64), z, registration.colour_focal_px,
                           registration.baseline_m)
    target = np.round(moved).astype(int)
    inside = (target[:, 0] >= 0) & (target[:, 0] < width) & (target[:, 1] >= 0) & (target[:, 1] < height)
    target, z = target[inside], z[inside]
    nearest = np.full((height, width), np.inf)
    np.minimum.at(nearest, (target[:, 1], target[:, 0]), z)
    reached = np.isfinite(nearest)
    return np.where(reached, nearest, 0.0).astype(np.float32), reached


def depth_cam_from_reference(pose_files: list, reference: int) -> tuple[np.ndarray, np.ndarray]:
    """The 7-Scenes poses (camera-to-world 4x4 text files, of the depth camera) relative to the reference frame.

    Returns:
        (F, 3, 3) rotations and (F, 3) translations (m) taking the reference depth camera's points into each
        frame's.
    """
    world_from_cam = [np.loadtxt(str(path)) for path in pose_files]
    cam_from_ref = np.stack([np.linalg.inv(pose) @ world_from_cam[reference] for pose in world_from_cam])
    return cam_from_ref[:, :3, :3], cam_from_ref[:, :3, 3]


def colour_cam_from_reference(pose_files: list, reference: int,
                              registration: Registration) -> tuple[np.ndarray, np.ndarray]:
    """:func:`depth_cam_from_reference` moved to the colour camera.

    With X_c = X_d + b (the registration's baseline b): R_c = R_d and t_c = t_d + (I - R_d) b.
    """
    rotations, translations = depth_cam_from_reference(pose_files, reference)
    baseline = np.array([*registration.baseline_m, 0.0])
    return rotations, translations + baseline - rotations @ baseline


def colour_files() -> list[Path]:
    """The 14 colour frames (JPEG), in capture order."""
    return sorted(KITCHEN.glob("frame-*.color.jpg"))


def pose_files(files: list[Path]) -> list[str]:
    """The 7-Scenes pose file (camera-to-world 4x4, of the depth camera) beside each colour frame."""
    return [str(file).replace(".color.jpg", ".pose.txt") for file in files]


def kinect_depth(colour_file: Path) -> tuple[np.ndarray, np.ndarray]:
    """The Kinect depth (H, W) float32 m beside a 7-Scenes colour frame, as recorded, and its validity (H, W) bool."""
    raw = cv2.imread(str(colour_file).replace(".color.jpg", ".depth.png"), cv2.IMREAD_UNCHANGED)
    valid = (raw > 0) & (raw < 65535)
    return np.where(valid, raw, 0).astype(np.float32) / np.float32(1000.0), valid


@functools.cache
def kitchen_registration() -> Registration:
    """The depth camera registered to the colour camera (:func:`register`) on the first, middle and last frame."""
    files = colour_files()
    frames = []
    for file in (files[0], files[len(files) // 2], files[-1]):
        colour = cv2.cvtColor(cv2.imread(str(file)), cv2.COLOR_BGR2RGB)
        frames.append((*kinect_depth(file), colour))
    return register(frames)


def kitchen_burst(sigma: float, bracketed: bool, registered: bool = True) -> tuple[Burst, np.ndarray, np.ndarray]:
    """The 14 kitchen frames re-exposed (simulate_capture), the Kinect depth of the reference (m) and its validity.

    registered: the depth warped into the colour camera and the colour camera's fitted focal length
    (kitchen_registration); else the depth map as recorded and 7-Scenes' default intrinsics (585 px, the
    depth camera's).
    """
    files = colour_files()
    depth, valid = kinect_depth(files[0])
    focal = DEPTH_FOCAL_PX
    if registered:
        registration = kitchen_registration()
        depth, valid = depth_in_colour(depth, valid, registration)
        focal = registration.colour_focal_px
    real = load_burst(files, intrinsics_matrix(focal, focal, *PRINCIPAL_POINT))
    frames = simulate_capture(real.as_float().images, exposure_offsets(real.n_frames, bracketed), sigma, seed=0)
    burst = dataclasses.replace(real, images=frames.astype(np.float32) / np.float32(255.0))
    return burst, depth, valid
