"""Visual-generalization variants (paper §4.2): distractors, backgrounds and lighting.

`sample_visual(spec, seed)` is pure numpy (plus writing cached texture PNGs): it draws a
`VisualVariant` from its own RNG stream, so the task's objects and poses for a seed are the same
whatever the mode. The Drake helpers below apply a variant to a scene: `render_engine_params`
(lights) and `add_distractors`; a table or floor colour and texture goes through
`divla_drake.scene.visual_geometry.register_visual`.

The scenario field that chooses a variant, `VisualSpec`, lives with the other scenario
dataclasses in divla_drake/scenario.py.
"""

import colorsys
import hashlib
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from divla_drake.cache import cache_dir
from divla_drake.objects import Part
from divla_drake.scenario import VISUAL_MODES, VisualSpec
from divla_drake.scene.shapes import part_shape

if TYPE_CHECKING:
    from pydrake.geometry import RenderEngineVtkParams

DISTRACTOR_SHAPES: tuple[str, ...] = ("box", "cylinder", "sphere")
TEXTURE_KINDS: tuple[str, ...] = ("checker", "stripes", "wood")
_TEXTURE_VERSION = 1  # Bump when the generator changes, so stale cached PNGs are not reused.


@dataclass(frozen=True)
class Distractor:
    """A visual-only extra object. Parts use objects.py's object-frame convention (origin on the
    table under the centre, +z up); `radius` bounds the footprint for placement."""

    name: str
    parts: tuple[Part, ...]
    xyz: tuple[float, float, float]
    yaw: float
    radius: float


@dataclass(frozen=True)
class Light:
    """One light, mirroring pydrake's LightParameter with plain (hashable) values."""

    type: str  # "directional", "point" or "spot"
    color: tuple[float, float, float]
    intensity: float
    frame: str = "world"  # "world" or "camera"
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # where it points (not point lights)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # point and spot lights
    cone_angle: float = 0.0  # spot: half-angle of the cone, degrees


@dataclass(frozen=True)
class VisualVariant:
    """What an episode's scene builder applies. None / empty means "keep the task's default"."""

    mode: str
    table_rgba: tuple[float, float, float, float] | None = None
    floor_rgba: tuple[float, float, float, float] | None = None
    table_texture: str | None = None  # path of a cached PNG
    floor_texture: str | None = None
    lights: tuple[Light, ...] = ()  # empty: Drake's default camera headlight
    distractors: tuple[Distractor, ...] = ()


def sample_visual(spec: VisualSpec, seed: int, *,
                  keepout: Sequence[tuple[tuple[float, float], float]] = (),
                  table_z: float = 0.0) -> VisualVariant:
    """Draws episode `seed`'s visual variant.

    Args:
        spec: the scenario's visual field.
        seed: the episode seed (the same one the layout uses).
        keepout: ((x, y), radius) circles distractors must stay out of: the task's objects,
            the sorting box, the robot base.
        table_z: height of the surface distractors stand on.
    """
    if spec.mode == "none":
        return VisualVariant("none")
    # A stream of its own, never the layout's: the task's objects stay the same for a seed.
    rng = np.random.default_rng([int(seed), 0x5615, VISUAL_MODES.index(spec.mode)])
    if spec.mode == "distractors":
        return VisualVariant("distractors", distractors=_sample_distractors(rng, spec, keepout, table_z))
    if spec.mode == "background":
        table_tex = floor_tex = None
        table = _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.2, 0.9), rng.uniform(0.3, 0.95))
        floor = _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.1, 0.8), rng.uniform(0.15, 0.7))
        if rng.uniform() < spec.texture_probability:
            table_tex = _sample_texture(rng, spec)
            table = (1.0, 1.0, 1.0, 1.0)  # VTK multiplies the texture by the diffuse colour.
        if rng.uniform() < spec.texture_probability:
            floor_tex = _sample_texture(rng, spec)
            floor = (1.0, 1.0, 1.0, 1.0)
        return VisualVariant("background", table, floor, table_tex, floor_tex)
    return VisualVariant("lighting", lights=_sample_lights(rng, spec))


def _round(v) -> tuple[float, ...]:
    # Plain rounded floats keep variants compact in logs and hashable; all derive from the seed.
    return tuple(round(float(x), 4) for x in v)


def _hsv_rgba(h, s, v) -> tuple[float, float, float, float]:
    return (*_round(colorsys.hsv_to_rgb(h, s, v)), 1.0)


def _sample_distractors(rng, spec: VisualSpec, keepout, table_z, *, tries=500):
    n = int(rng.integers(spec.n_distractors[0], spec.n_distractors[1] + 1))
    lo, hi = spec.distractor_size
    circles = [(np.asarray(xy, float), float(r)) for xy, r in keepout]
    out = []
    for i in range(n):
        parts, radius = _distractor_parts(rng, lo, hi)
        for _ in range(tries):
            xy = np.array([rng.uniform(*spec.distractor_area_x), rng.uniform(*spec.distractor_area_y)])
            if all(np.linalg.norm(xy - q) > radius + rq + spec.distractor_gap for q, rq in circles):
                break
        else:
            # A crowded area takes fewer: only below the minimum is the scenario at fault.
            if len(out) >= spec.n_distractors[0]:
                break
            raise RuntimeError(f"could not place distractor {i} outside the keepouts; enlarge "
                               f"visual.distractor_area_x/_y or lower visual.n_distractors")
        circles.append((xy, radius))
        out.append(Distractor(f"distractor_{i}", parts, (float(xy[0]), float(xy[1]), float(table_z)),
                              float(rng.uniform(-np.pi, np.pi)), radius))
    return tuple(out)


def _distractor_parts(rng, lo, hi) -> tuple[tuple[Part, ...], float]:
    """One or two random primitives stacked on the table, in one saturated colour each."""
    parts, z, radius = [], 0.0, 0.0
    for _ in range(int(rng.integers(1, 3))):
        shape = DISTRACTOR_SHAPES[int(rng.integers(len(DISTRACTOR_SHAPES)))]
        rgba = _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.75, 1.0), rng.uniform(0.6, 1.0))
        if shape == "box":
            size = _round(rng.uniform(lo, hi, 3))
            height, r = size[2], 0.5 * float(np.hypot(size[0], size[1]))
        elif shape == "cylinder":
            size = (round(float(rng.uniform(lo, hi)) / 2, 4), round(float(rng.uniform(lo, hi)), 4))
            height, r = size[1], size[0]
        else:
            size = (round(float(rng.uniform(lo, hi)) / 2, 4),)
            height, r = 2 * size[0], size[0]
        # collide=False: distractors are visual only (see add_distractors).
        parts.append(Part(shape, size, (0.0, 0.0, z + height / 2), rgba, collide=False))
        z, radius = z + height, max(radius, r)
    return tuple(parts), radius


def _sample_lights(rng, spec: VisualSpec) -> tuple[Light, ...]:
    n = int(rng.integers(spec.n_lights[0], spec.n_lights[1] + 1))
    total = rng.uniform(*spec.light_intensity)
    # The first (directional) light is the key light, with the largest share.
    shares = np.sort(rng.dirichlet(np.full(n, 2.0)))[::-1] if n > 1 else np.ones(1)
    lights = []
    for k in range(n):
        color = _round(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*spec.light_saturation), 1.0))
        intensity = round(float(total * shares[k]), 4)
        if k == 0:  # Directional, so the whole scene stays lit: VTK has no ambient term.
            elev, azim = rng.uniform(np.deg2rad(35), np.deg2rad(85)), rng.uniform(-np.pi, np.pi)
            d = (np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), -np.sin(elev))
            lights.append(Light("directional", color, intensity, direction=_round(d)))
            continue
        pos = np.array([rng.uniform(0.0, 0.9), rng.uniform(-0.6, 0.6), rng.uniform(0.5, 1.2)])
        if rng.uniform() < 0.5:
            lights.append(Light("point", color, intensity, position=_round(pos)))
        else:
            target = np.array([rng.uniform(0.3, 0.7), rng.uniform(-0.4, 0.4), 0.0])
            lights.append(Light("spot", color, intensity, position=_round(pos),
                                direction=_round((target - pos) / np.linalg.norm(target - pos)),
                                cone_angle=round(float(rng.uniform(25, 60)), 2)))
    return tuple(lights)


def _sample_texture(rng, spec: VisualSpec) -> str:
    # Texture `index` of the pool has fixed parameters, so at most n_textures files are cached.
    rng, size = np.random.default_rng([int(rng.integers(spec.n_textures)), 0x7E57]), spec.texture_size
    kind = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
    a = _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.2, 0.9), rng.uniform(0.5, 1.0))[:3]
    b = _hsv_rgba(rng.uniform(0, 1), rng.uniform(0.2, 0.9), rng.uniform(0.1, 0.6))[:3]
    period = int(rng.integers(max(4, size // 24), max(8, size // 5)))
    return texture_png(kind, a, b, period=period, angle_deg=int(rng.integers(0, 180)),
                       noise_seed=int(rng.integers(2**31)), size=size)


def texture_image(kind: str, color_a, color_b, *, period: int, angle_deg: int = 0,
                  noise_seed: int = 0, size: int = 256) -> np.ndarray:
    """A (size, size, 3) uint8 RGB image: a two-colour checker, stripes, or wood-like grain."""
    if kind not in TEXTURE_KINDS:
        raise ValueError(f"unknown texture kind {kind!r}; choose one of {TEXTURE_KINDS}")
    y, x = np.mgrid[0:size, 0:size].astype(float)
    if kind == "checker":
        t = ((x // period + y // period) % 2).astype(float)
    else:
        th = np.deg2rad(angle_deg)
        u = x * np.cos(th) + y * np.sin(th)
        if kind == "stripes":
            t = ((u / period) % 1.0 < 0.5).astype(float)
        else:
            import cv2

            # Wood: rings along u, bent by smooth noise (a coarse random grid upsampled), with
            # fine grain that follows the rings (per-pixel noise would make 150 kB PNGs).
            # A noise_seed of its own keeps the image a function of the file name.
            r = np.random.default_rng(noise_seed)
            warp = cv2.resize(r.standard_normal((3, 3)), (size, size), interpolation=cv2.INTER_CUBIC)
            w = u + 0.8 * period * warp
            grain = r.standard_normal(4 * size)[(np.round(w * 2).astype(int)) % (4 * size)]
            t = np.clip((0.5 + 0.5 * np.sin(2 * np.pi * w / period)) ** 1.5 + 0.12 * grain, 0, 1)
    a, b = np.asarray(color_a, float)[:3], np.asarray(color_b, float)[:3]
    img = a * (1 - t[..., None]) + b * t[..., None]
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def texture_png(kind: str, color_a, color_b, *, period: int, angle_deg: int = 0,
                noise_seed: int = 0, size: int = 256) -> str:
    """Writes `texture_image(...)` under the cache as a PNG named after its parameters.

    The same parameters give the same file name and bytes, so episodes (and worker processes)
    share files; writing to a temporary name and `os.replace`-ing makes concurrent writers safe.
    """
    qa, qb = (tuple(int(round(c * 255)) for c in color[:3]) for color in (color_a, color_b))
    key = f"v{_TEXTURE_VERSION}|{kind}|{qa}|{qb}|{period}|{angle_deg}|{noise_seed}|{size}"
    path = cache_dir("textures") / f"{kind}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.png"
    if path.is_file():
        return str(path)
    import cv2

    img = texture_image(kind, np.array(qa) / 255, np.array(qb) / 255, period=period,
                        angle_deg=angle_deg, noise_seed=noise_seed, size=size)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the file from other users' workers.
        if not cv2.imwrite(tmp, img[:, :, ::-1]):  # cv2 writes BGR; the suffix picks PNG.
            raise OSError(f"cv2 could not write texture {tmp}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return str(path)


def render_engine_params(variant: VisualVariant,
                         base: "RenderEngineVtkParams | None" = None) -> "RenderEngineVtkParams":
    """RenderEngineVtk parameters with the variant's lights (a copy of `base`, or defaults)."""
    import copy

    from pydrake.geometry import LightParameter, RenderEngineVtkParams, Rgba

    params = copy.copy(base) if base is not None else RenderEngineVtkParams()
    if variant.lights:  # Giving any light replaces Drake's default camera headlight.
        params.lights = [LightParameter(type=li.type, color=Rgba(*li.color), intensity=li.intensity,
                                        frame=li.frame, direction=list(li.direction),
                                        position=list(li.position), cone_angle=li.cone_angle)
                         for li in variant.lights]
    return params


def add_distractors(plant, variant: VisualVariant) -> list:
    """Welds the variant's distractors to the world as visual geometry. Call before Finalize().

    They get no collision geometry on purpose: §4.2's distractors test what the policy *sees*,
    so the task's physics (contacts, reachable poses, the expert's plans) must stay identical to
    the "none" episode with the same seed. The arm may pass through a distractor.
    """
    from pydrake.math import RigidTransform, RollPitchYaw

    ids = []
    for d in variant.distractors:
        X_WD = RigidTransform(RollPitchYaw(0.0, 0.0, d.yaw), np.asarray(d.xyz, float))
        for k, part in enumerate(d.parts):
            X_DP = RigidTransform(RollPitchYaw(part.rpy), np.asarray(part.xyz, float))
            ids.append(plant.RegisterVisualGeometry(plant.world_body(), X_WD @ X_DP, part_shape(part),
                                                    f"{d.name}_v{k}", np.asarray(part.rgba)))
    return ids
