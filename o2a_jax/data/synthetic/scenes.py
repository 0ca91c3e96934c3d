"""Scenes and cameras of the synthetic generator: one target object at the world origin, clutter
around it, cameras on a sphere with large viewpoint changes and in-plane rotation.

World frame = the target's model frame (metres). Camera poses are world -> camera (OpenCV: x
right, y down, z forward), so a camera pose is also the target's object -> camera pose. Each
view gets its own light (camera frame, from the camera side), an optional occluder between
camera and target, a background texture composited behind everything (no depth: background
pixels have depth 0 and instance -1) and optional Gaussian depth noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from o2a_jax.data.pairs import View
from o2a_jax.geometry.pose import random_rotation
from o2a_jax.render.base import Light, Renderer, RenderOutput
from o2a_jax.render.mesh import Mesh

from .config import SyntheticConfig
from .objects import SyntheticObject, make_distractor, noise_texture

DISTRACTOR_STREAM = 2
BACKGROUND_STREAM = 3
NUM_DISTRACTOR_MESHES = 24
NUM_BACKGROUNDS = 16


@dataclass(frozen=True, eq=False)
class Placed:
    """A mesh and its (4, 4) model -> world transform (rotation times a uniform scale, metres)."""

    mesh: Mesh
    pose: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """A target object at the world origin (identity pose) and clutter meshes around it."""

    target: SyntheticObject
    clutter: tuple[Placed, ...]


def intrinsics(config: SyntheticConfig) -> np.ndarray:
    """(3, 3) float64 K of the square full frame: focal from the fov, principal point at the
    image centre ((size - 1) / 2 under the pixel-centre convention of o2a_jax.render.base)."""
    size = config.image_size
    f = 0.5 * size / np.tan(np.deg2rad(config.fov_deg) / 2)
    c = (size - 1) / 2.0
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def random_unit(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the unit sphere, (3,) float64."""
    return _unit(rng.normal(size=3))


def rotate_direction(direction: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vector at `angle` radians from unit `direction`, about a random perpendicular axis."""
    axis = _unit(np.cross(direction, random_unit(rng)))
    return np.cos(angle) * direction + np.sin(angle) * np.cross(axis, direction)


WORLD_UP = np.array([0.0, 0.0, 1.0])
"""Object/world +z: an upright camera (zero in-plane rotation) shows it pointing up."""


def look_at(eye: np.ndarray, target: np.ndarray, inplane: float) -> np.ndarray:
    """(4, 4) world -> camera pose (OpenCV axes: x right, y down, z forward) of a camera at `eye`
    looking at `target`, rolled by `inplane` radians about its optical axis.

    `inplane = 0` is the upright camera: its x axis is horizontal (orthogonal to WORLD_UP) and
    WORLD_UP points up in the image (negative camera y). Looking straight along WORLD_UP, world
    +y stands in for it. So the roll between two views is exactly the difference of their
    `inplane` angles, plus what the change of viewing direction implies.
    """
    z = _unit(target - eye)
    up = WORLD_UP if np.linalg.norm(np.cross(z, WORLD_UP)) > 1e-6 else np.array([0.0, 1.0, 0.0])
    y0 = _unit(-(up - np.dot(up, z) * z))
    x0 = np.cross(y0, z)
    c, s = np.cos(inplane), np.sin(inplane)
    x, y = c * x0 + s * y0, -s * x0 + c * y0
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def distractor_pool(config: SyntheticConfig) -> list[Mesh]:
    """NUM_DISTRACTOR_MESHES unit-diameter clutter meshes of `config.seed` (split independent)."""
    out = []
    for k in range(NUM_DISTRACTOR_MESHES):
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, DISTRACTOR_STREAM, k]))
        out.append(make_distractor(rng, 1.0))
    return out


def background_bank(config: SyntheticConfig) -> list[np.ndarray]:
    """4 x NUM_BACKGROUNDS contiguous (size, size, 3) uint8 background textures: each procedural
    texture in its four 90-degree rotations."""
    out = []
    for k in range(NUM_BACKGROUNDS):
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, BACKGROUND_STREAM, k]))
        tex = noise_texture(rng, config.image_size)
        out += [np.ascontiguousarray(np.rot90(tex, r)) for r in range(4)]
    return out


def _placed(mesh: Mesh, rng, size: float, position: np.ndarray) -> Placed:
    T = np.eye(4)
    T[:3, :3] = size * random_rotation(rng)
    T[:3, 3] = position
    return Placed(mesh, T)


def sample_scene(
    rng: np.random.Generator, target: SyntheticObject, config: SyntheticConfig, pool: list[Mesh]
) -> Scene:
    """The target at the origin and `config.num_distractors` clutter meshes next to it."""
    d = target.diameter_m
    clutter = []
    for _ in range(config.num_distractors):
        size = d * rng.uniform(0.4, 1.0)
        radius = 0.5 * d + 0.5 * size + d * rng.uniform(0.05, 0.4)
        mesh = pool[int(rng.integers(len(pool)))]
        clutter.append(_placed(mesh, rng, size, radius * random_unit(rng)))
    return Scene(target, tuple(clutter))


def sample_camera(
    rng: np.random.Generator, config: SyntheticConfig, diameter: float, direction: np.ndarray
) -> np.ndarray:
    """(4, 4) world -> camera pose at a drawn distance along unit `direction` (from the origin),
    aimed at a jittered point near the target, with a drawn in-plane rotation."""
    dist = diameter * rng.uniform(config.distance_min, config.distance_max)
    aim = diameter * rng.uniform(-0.1, 0.1, 3)
    inplane = np.deg2rad(rng.uniform(-config.inplane_max_deg, config.inplane_max_deg))
    return look_at(dist * direction, aim, inplane)


def query_direction(
    rng, config: SyntheticConfig, ref_direction: np.ndarray, angle_deg: float | None = None
) -> np.ndarray:
    """A viewing direction at `angle_deg` (default: drawn in [view_angle_min_deg,
    view_angle_max_deg]) from unit `ref_direction`."""
    if angle_deg is None:
        angle_deg = rng.uniform(config.view_angle_min_deg, config.view_angle_max_deg)
    return rotate_direction(ref_direction, np.deg2rad(angle_deg), rng)


def _occluder(rng, cam_pose: np.ndarray, diameter: float, pool: list[Mesh]) -> Placed:
    """A clutter mesh between the camera and the target, offset sideways to cover part of it."""
    eye = -cam_pose[:3, :3].T @ cam_pose[:3, 3]
    frac = rng.uniform(0.3, 0.6)
    lateral = cam_pose[:3, :3].T @ np.array([*_unit(rng.normal(size=2)), 0.0])
    position = (1 - frac) * eye + lateral * diameter * rng.uniform(0.4, 0.8)
    size = diameter * rng.uniform(0.3, 0.6)
    return _placed(pool[int(rng.integers(len(pool)))], rng, size, position)


def _light(rng) -> Light:
    direction = _unit(np.array([0.0, 0.0, -1.0]) + 0.9 * rng.uniform(-1, 1, 3))
    return Light(tuple(direction), ambient=rng.uniform(0.2, 0.5), diffuse=rng.uniform(0.5, 0.9))


@dataclass(frozen=True, eq=False)
class RenderedView:
    """A view of the target: the pair-record `View` and the raw render (instance 0 = target)."""

    view: View
    render: RenderOutput


def render_view(
    rng: np.random.Generator,
    renderer: Renderer,
    scene: Scene,
    cam_pose: np.ndarray,
    config: SyntheticConfig,
    pool: list[Mesh],
    backgrounds: list[np.ndarray],
    *,
    clutter: bool = True,
) -> RenderedView:
    """Render the target (instance 0), clutter and maybe an occluder from `cam_pose`.

    The view's mask is the target's visible pixels; depth (metres, 0 = background) gets
    Gaussian noise of std `config.depth_noise_std` on non-background pixels.
    """
    K = intrinsics(config)
    placed = [Placed(scene.target.mesh, np.eye(4))]
    if clutter:
        placed += list(scene.clutter)
        if config.occluders and rng.random() < config.occluder_probability:
            placed.append(_occluder(rng, cam_pose, scene.target.diameter_m, pool))
    out = renderer.render(
        [p.mesh for p in placed],
        [cam_pose @ p.pose for p in placed],
        K,
        config.image_size,
        config.image_size,
        _light(rng),
    )
    background = out.instance < 0
    rgb = out.rgb
    if config.background == "texture":
        tex = backgrounds[int(rng.integers(len(backgrounds)))]
        gain = rng.uniform(0.6, 1.2, 3)  # per-channel brightness of the background
        table = np.clip(np.arange(256.0)[:, None] * gain, 0, 255).astype(np.uint8)
        tex = cv2.LUT(tex, table.reshape(256, 1, 3))
        rgb = rgb.copy()
        cv2.copyTo(tex, background.view(np.uint8), rgb)
    depth = out.depth
    if config.depth_noise_std > 0:
        noise = rng.normal(0.0, config.depth_noise_std, depth.shape).astype(np.float32)
        depth = np.where(background, np.float32(0), np.maximum(depth + noise, np.float32(0)))
    view = View(rgb=rgb, depth=depth, mask=out.instance == 0, K=K, pose=cam_pose.copy())
    return RenderedView(view, out)
