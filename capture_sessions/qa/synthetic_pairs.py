"""Synthetic RS/GS pairs with known anchors under large, non-uniform motion.

A test set for the anchor estimator (``capture_sessions.qa.anchor``) that does not share
code with the simulator's renderer (``rig.backends.sim``): its own pinhole camera, its own
ray casting onto textured planes, its own motion. A pair is:

- one or two planes: a tilted background at depth ``FAR_DEPTH`` and, with two layers, a
  bounded tilted patch at a quarter to half that depth in front of it (parallax: under
  translation the two move by different amounts);
- a camera moving with random angular and linear velocity and acceleration (rotation in
  all three axes, translation in any direction); time ``t`` runs in RS readouts, the GS
  frame is the instant ``t = 0`` and RS row ``y`` the instant ``(y - k) / (H - 1)``, so
  the anchor row is ``k``;
- the motion scaled so that the 95th percentile of the RS-to-GS displacement over the
  image (``motion_px``, as ``rig qa anchor`` reports it) is the one asked for;
- textures of noise at several scales with shapes on top, mono or colour, and sensor
  noise on both images; the GS a little brighter or darker than the RS (another camera).

Images are instants (no exposure blur). ``large_motion_specs`` is the project's fixed set
(``tests/test_qa.py`` measures a subset, ``benchmarks/bench_anchor_accuracy.py`` all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

FAR_DEPTH = 10.0  # background distance along its normal (scene units)
NEAR_DEPTH_SHARE = (0.25, 0.5)  # foreground patch depth, of FAR_DEPTH
FOCAL_SHARE = (0.7, 1.1)  # focal length, of the image width
MAX_TILT_RAD = 0.45  # planes tilted up to about 26 degrees from facing the camera
PATCH_HALF_SHARE = (0.15, 0.35)  # foreground patch half-size, of the image size
TEXEL_PX = (0.7, 1.6)  # texture pixels per image pixel at the plane's depth (fine..coarse)
MAX_ACCELERATION_SHARE = 0.6  # velocity change over half a readout, of the velocity
NOISE_DN = 1.5  # sensor noise (standard deviation, grey levels)
GS_GAIN = (0.92, 1.08)  # GS brightness against RS
MOTION_FIT_ROUNDS = 8  # secant steps of the speed towards the requested displacement
REFERENCE_WIDTH_PX = 300  # ``large_motion_specs`` displacements are per this width


@dataclass(frozen=True)
class PairSpec:
    """What to synthesise: everything else follows from the seed."""

    seed: int
    height_px: int
    width_px: int
    anchor_fraction: float  # the anchor row is ``anchor_fraction * (height_px - 1)``
    motion_px: float  # requested 95th percentile of the RS-to-GS displacement (pair px)
    layers: int  # 1: the background alone; 2: a foreground patch in front of it
    colour: bool  # RGB (H, W, 3) or mono (H, W)


@dataclass(frozen=True)
class SyntheticPair:
    """A rendered pair and its truth."""

    spec: PairSpec
    rs: np.ndarray  # uint8, (H, W) or (H, W, 3) RGB
    gs: np.ndarray
    anchor_row: float
    displacement_px: np.ndarray  # (H, W, 2): from each RS pixel to its content in GS
    motion_px: float  # the 95th percentile of |displacement_px| achieved


@dataclass(frozen=True)
class _Plane:
    """A textured plane ``normal . X = offset``; ``half_extent`` None = unbounded."""

    normal: np.ndarray  # (3,)
    offset: float
    origin: np.ndarray  # (3,) the texture's centre
    axes: np.ndarray  # (2, 3) the texture's x and y directions
    texel: float  # scene units per texture pixel
    texture: np.ndarray  # uint8 (h, w) or (h, w, 3)
    half_extent: tuple[float, float] | None


@dataclass(frozen=True)
class _Motion:
    """Camera rotation vector and centre as quadratics in time (readouts)."""

    angular: np.ndarray  # (3,) rad per readout
    angular_acceleration: np.ndarray  # (3,) rad per readout squared
    linear: np.ndarray  # (3,) scene units per readout
    linear_acceleration: np.ndarray

    def scaled(self, factor: float) -> _Motion:
        """The same motion ``factor`` times faster (accelerations included)."""
        return _Motion(
            *(
                factor * v
                for v in (
                    self.angular,
                    self.angular_acceleration,
                    self.linear,
                    self.linear_acceleration,
                )
            )
        )


def _rotations(vectors: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 3) rotation vectors (Rodrigues)."""
    angle = np.linalg.norm(vectors, axis=1)
    axis = vectors / np.maximum(angle, 1e-12)[:, None]
    x, y, z = axis.T
    zero = np.zeros_like(x)
    cross = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + sin * cross + (1 - cos) * (cross @ cross)


def _unit(rng: np.random.Generator) -> np.ndarray:
    """A random direction."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _texture(rng: np.random.Generator, shape: tuple[int, int], colour: bool) -> np.ndarray:
    """Noise at several scales (a random spectral slope) with random shapes on top."""
    height, width = shape
    slope = rng.uniform(0.2, 1.0)
    luma = np.zeros(shape, np.float32)
    for octave in range(5):  # noise blurred by 0.8 px, 1.6 px, ... (drawn coarse, enlarged)
        factor = 2 ** max(0, octave - 1)
        small = (max(2, height // factor), max(2, width // factor))
        noise = cv2.GaussianBlur(
            rng.normal(size=small).astype(np.float32), (0, 0), 0.8 * 2**octave / factor
        )
        noise = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
        luma += (0.8 * 2**octave) ** slope * noise / max(float(noise.std()), 1e-6)
    luma = (luma - luma.mean()) / luma.std()
    for _ in range(int(rng.integers(10, 40))):
        level = float(rng.normal(0, 1.5))
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        size = int(rng.integers(4, max(5, min(shape) // 6)))
        if rng.random() < 0.5:
            cv2.circle(luma, centre, size, level, -1, cv2.LINE_AA)
        else:
            corner = (centre[0] + size, centre[1] + int(rng.integers(4, 2 * size + 5)))
            cv2.rectangle(luma, centre, corner, level, -1, cv2.LINE_AA)
    luma = np.clip(128 + 45 * luma, 0, 255)
    if not colour:
        return luma.astype(np.uint8)
    tint = []
    for _ in range(3):
        coarse = rng.normal(size=(max(2, height // 16), max(2, width // 16))).astype(np.float32)
        coarse = cv2.resize(
            cv2.GaussianBlur(coarse, (0, 0), 1.6), (width, height), interpolation=cv2.INTER_CUBIC
        )
        tint.append(0.65 + 0.35 * np.tanh(coarse / max(float(coarse.std()), 1e-6)))
    return np.clip(luma[..., None] * np.stack(tint, axis=-1), 0, 255).astype(np.uint8)


def _plane(
    rng: np.random.Generator,
    depth: float,
    centre_ray: np.ndarray,
    texel: float,
    half_extent: tuple[float, float] | None,
    texture_px: tuple[int, int],
    colour: bool,
) -> _Plane:
    """A plane at ``depth`` along its normal, tilted at random, textured around the point
    ``centre_ray`` (a camera ray) hits."""
    tilt = _rotations((rng.uniform(-MAX_TILT_RAD, MAX_TILT_RAD, 3) * [1, 1, 0.5])[None])[0]
    normal, axes = tilt[:, 2], tilt[:, :2].T
    origin = centre_ray * depth / float(normal @ centre_ray)
    texture = _texture(rng, texture_px, colour)
    return _Plane(normal, depth, origin, axes, texel, texture, half_extent)


class _Scene:
    """The camera, the planes and the motion of one pair."""

    def __init__(self, spec: PairSpec) -> None:
        rng = np.random.default_rng(spec.seed)
        h, w = spec.height_px, spec.width_px
        self.shape = (h, w)
        self.focal_px = w * rng.uniform(*FOCAL_SHARE)
        ys, xs = np.indices(self.shape, dtype=np.float64)
        self.pixels = np.stack([xs, ys], axis=-1)
        self.rays = np.dstack(
            [
                (xs - (w - 1) / 2) / self.focal_px,
                (ys - (h - 1) / 2) / self.focal_px,
                np.ones_like(xs),
            ]
        )
        px_per_texel = rng.uniform(*TEXEL_PX)
        texel = FAR_DEPTH / self.focal_px / px_per_texel
        size = (round(1.8 * h * px_per_texel), round(1.8 * w * px_per_texel))
        self.planes = [
            _plane(rng, FAR_DEPTH, np.array([0.0, 0, 1]), texel, None, size, spec.colour)
        ]
        if spec.layers == 2:
            depth = FAR_DEPTH * rng.uniform(*NEAR_DEPTH_SHARE)
            centre = self.rays[int(rng.uniform(0.25, 0.75) * h), int(rng.uniform(0.2, 0.8) * w)]
            half_px = rng.uniform(*PATCH_HALF_SHARE, 2) * [w, h]
            texel_near = depth / self.focal_px / px_per_texel
            half = tuple(float(v) for v in half_px * depth / self.focal_px)
            size = tuple(int(2 * v / texel_near) + 8 for v in half[::-1])
            self.planes.insert(0, _plane(rng, depth, centre, texel_near, half, size, spec.colour))
        rotation_share = rng.uniform(0.0, 1.0)
        accelerations = [rng.uniform(0, MAX_ACCELERATION_SHARE) * 2 * _unit(rng) for _ in range(2)]
        angular = rotation_share * _unit(rng) / self.focal_px
        linear = (1 - rotation_share) * _unit(rng) * FAR_DEPTH / self.focal_px
        self.unit_motion = _Motion(
            angular,
            accelerations[0] * np.linalg.norm(angular),
            linear,
            accelerations[1] * np.linalg.norm(linear),
        )
        self.anchor_row = spec.anchor_fraction * (h - 1)
        self.gain = rng.uniform(*GS_GAIN)
        self.noise_rng = rng

    def row_times(self) -> np.ndarray:
        """The instant (readouts from the GS frame) each RS row was exposed."""
        return (np.arange(self.shape[0]) - self.anchor_row) / (self.shape[0] - 1)

    def hits(
        self, times: np.ndarray, motion: _Motion, step: int = 1
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Scene points (h, w, 3) the pixels of rows exposed at ``times`` (H,) see, and a
        mask of each plane (front first) where it is the one seen; every ``step``-th
        pixel of every ``step``-th row."""
        t = times[::step, None]
        rays = self.rays[::step, ::step]
        rotations = _rotations(motion.angular * t + 0.5 * motion.angular_acceleration * t * t)
        centres = motion.linear * t + 0.5 * motion.linear_acceleration * t * t  # (h, 3)
        directions = rays @ rotations  # each row's rays (as rows) times R: R^T ray, world frame
        points = np.full(rays.shape, np.nan)
        seen = np.zeros(rays.shape[:2], bool)
        masks = []
        for plane in self.planes:
            along = directions @ plane.normal
            distance = (plane.offset - centres @ plane.normal)[:, None] / along
            point = centres[:, None, :] + distance[..., None] * directions
            mask = (distance > 0) & ~seen
            if plane.half_extent is not None:
                local = (point - plane.origin) @ plane.axes.T
                mask &= (np.abs(local) <= plane.half_extent).all(axis=-1)
            points[mask] = point[mask]
            seen |= mask
            masks.append(mask)
        return points, masks

    def render(self, times: np.ndarray, motion: _Motion) -> np.ndarray:
        """The image (float32, texture grey levels) of rows exposed at ``times``."""
        points, masks = self.hits(times, motion)
        image = None
        for plane, mask in zip(self.planes, masks, strict=True):
            local = (np.nan_to_num(points) - plane.origin) @ plane.axes.T / plane.texel
            th, tw = plane.texture.shape[:2]
            map_x = (local[..., 0] + (tw - 1) / 2).astype(np.float32)
            map_y = (local[..., 1] + (th - 1) / 2).astype(np.float32)
            sampled = cv2.remap(
                plane.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
            ).astype(np.float32)
            if image is None:
                image = np.zeros_like(sampled)
            image[mask] = sampled[mask]
        assert image is not None
        return image

    def displacement(self, motion: _Motion, step: int = 1) -> np.ndarray:
        """(h, w, 2) from each RS pixel (every ``step``-th) to where its scene point is in
        the GS frame."""
        points, _ = self.hits(self.row_times(), motion, step)
        projected = points[..., :2] / points[..., 2:] * self.focal_px
        centre = np.array([(self.shape[1] - 1) / 2, (self.shape[0] - 1) / 2])
        return projected + centre - self.pixels[::step, ::step]

    def sensor(self, image: np.ndarray, gain: float) -> np.ndarray:
        """``image`` through a sensor: gain, noise, rounded to uint8."""
        noise = self.noise_rng.normal(0, NOISE_DN, image.shape)
        return np.clip(np.rint(gain * image + noise), 0, 255).astype(np.uint8)


def _p95(displacement_px: np.ndarray) -> float:
    """95th percentile of the displacement magnitude (NaN-free pixels)."""
    magnitude = np.hypot(displacement_px[..., 0], displacement_px[..., 1])
    return float(np.percentile(magnitude[np.isfinite(magnitude)], 95))


def _speed_for(scene: _Scene, motion_px: float) -> float:
    """The factor of ``scene.unit_motion`` whose 95th percentile displacement is
    ``motion_px`` (secant steps on the logarithms: the displacement grows faster than
    linearly with the speed at large rotations)."""

    def log_p95(speed: float) -> float:
        return math.log(_p95(scene.displacement(scene.unit_motion.scaled(speed), 4)))

    target = math.log(motion_px)
    x0, x1 = math.log(motion_px), math.log(motion_px) + 0.1
    y0, y1 = log_p95(math.exp(x0)), log_p95(math.exp(x1))
    for _ in range(MOTION_FIT_ROUNDS):
        if abs(y1 - target) < 1e-3 or y1 == y0:
            break
        x0, x1 = x1, x1 + (target - y1) * (x1 - x0) / (y1 - y0)
        y0, y1 = y1, log_p95(math.exp(x1))
    return math.exp(x1)


def synthesise(spec: PairSpec) -> SyntheticPair:
    """Render the pair ``spec`` describes (the same spec always gives the same pixels)."""
    scene = _Scene(spec)
    motion = scene.unit_motion.scaled(_speed_for(scene, spec.motion_px))
    displacement = scene.displacement(motion)
    gs = scene.render(np.zeros(spec.height_px), motion)
    rs = scene.render(scene.row_times(), motion)
    return SyntheticPair(
        spec,
        scene.sensor(rs, 1.0),
        scene.sensor(gs, scene.gain),
        scene.anchor_row,
        displacement.astype(np.float32),
        _p95(displacement),
    )


def large_motion_specs(pairs_per_kind: int = 15, seed: int = 2100) -> list[PairSpec]:
    """The project's large-motion set: for each size (300x300, 640x400), layer count (1,
    2) and mono or colour, ``pairs_per_kind`` pairs whose displacement spans 1 to 60 px at
    300 px width (log-spaced, scaled with the width) and whose anchors span 0..1 (both
    ends included), shuffled against each other with a fixed seed."""
    rng = np.random.default_rng(seed)
    specs = []
    kinds = [
        (size, layers, colour)
        for size in ((300, 300), (400, 640))
        for layers in (1, 2)
        for colour in (False, True)
    ]
    for kind_index, ((height, width), layers, colour) in enumerate(kinds):
        displacements = np.geomspace(1.0, 60.0, pairs_per_kind) * width / REFERENCE_WIDTH_PX
        anchors = np.linspace(0.0, 1.0, pairs_per_kind)
        order = rng.permutation(pairs_per_kind)
        for i in range(pairs_per_kind):
            specs.append(
                PairSpec(
                    seed + 1000 * kind_index + i,
                    height,
                    width,
                    float(anchors[order[i]]),
                    float(displacements[i]),
                    layers,
                    colour,
                )
            )
    return specs
