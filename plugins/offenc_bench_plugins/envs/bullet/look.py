"""What the ``bullet`` env's world looks like: :class:`Appearance`, its random draws, and the texture atlas.

TinyRenderer colours a mesh by one texture (sampled at the mesh's UVs) times one RGBA tint per body, and
it ignores :func:`pybullet.changeTexture`. So everything TinyRenderer draws shares **one texture atlas**:
a 256 x 256 image divided into named :data:`REGIONS` (barrier concrete, facades, tree crowns, car paint,
...). The ground's colours (asphalt, markings, shoulder, verge) are used by
:mod:`offenc_bench_plugins.envs.bullet.ground`. Meshes are built once per route with UVs inside those regions
(:mod:`offenc_bench_plugins.envs.bullet.scene`), independent of colours; an :class:`Appearance` only
paints a new atlas (:func:`paint_atlas`), so changing the look never rebuilds geometry. Moving cars are
tinted per body (their paint region is near-white).

:func:`sample_appearance` draws a random look (sky, light, road and marking colours, surface textures,
building, tree and car colours, haze): the env's ``randomize_appearance`` option draws one per episode.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

RGB = tuple[int, int, int]

#: Atlas size (px) and the cell size (px) that region rectangles are measured in.
ATLAS_SIZE = 256
CELL = 32

#: Atlas regions: name -> (column, row, width, height) in cells of :data:`CELL` px.
REGIONS: dict[str, tuple[int, int, int, int]] = {
    "barrier": (4, 0, 2, 1),
    "barrier_top": (6, 0, 1, 1),
    "pole": (6, 1, 1, 1),
    "facade0": (0, 2, 2, 2),
    "facade1": (2, 2, 2, 2),
    "facade2": (4, 2, 2, 2),
    "facade3": (6, 2, 2, 2),
    "roof": (0, 4, 1, 1),
    "trunk": (1, 4, 1, 1),
    "crown0": (2, 4, 2, 2),
    "crown1": (4, 4, 2, 2),
    "lamp": (6, 4, 1, 1),
    "car_paint": (0, 6, 2, 1),
    "car_glass": (2, 6, 1, 1),
    "car_tyre": (3, 6, 1, 1),
    "parked0": (4, 6, 1, 1),
    "parked1": (5, 6, 1, 1),
    "parked2": (6, 6, 1, 1),
    "parked3": (7, 6, 1, 1),
}
FACADES = ("facade0", "facade1", "facade2", "facade3")
CROWNS = ("crown0", "crown1")
PARKED = ("parked0", "parked1", "parked2", "parked3")


@functools.cache
def region_uv(name: str) -> tuple[float, float, float, float]:
    """``(u0, v0, u1, v1)`` of a region, inset by one texel so nearest sampling never bleeds.

    TinyRenderer's ``v`` runs up from the image's bottom row, so image rows map to ``1 - v``.
    """
    col, row, w, h = REGIONS[name]
    x0, x1 = col * CELL + 1, (col + w) * CELL - 1
    y0, y1 = row * CELL + 1, (row + h) * CELL - 1
    return x0 / ATLAS_SIZE, 1 - y1 / ATLAS_SIZE, x1 / ATLAS_SIZE, 1 - y0 / ATLAS_SIZE


@dataclass(frozen=True)
class Appearance:
    """How the ``bullet`` world looks. ``Appearance()`` is the RL env's default look.

    Attributes:
        sky_zenith, sky_horizon: sky colours at the top of the sky and at the horizon (also the haze).
        ground: the ground beyond the modelled scene (painted behind everything below the horizon).
        hills: colour of the distant hill silhouette painted on the horizon.
        asphalt, shoulder, marking, edge_marking, barrier, verge, pole: road and roadside surface colours.
        facades: four building wall colours; ``windows`` their window colour; ``roof`` roofs.
        trunk, crowns: tree colours (two crown colours).
        cars: colours traffic cars and parked cars pick from.
        texture: amplitude of the surfaces' noise textures (0 = flat colours).
        texture_seed: seed of the noise and of the facades' window pattern.
        light_direction: direction the light comes from (world x, y, z; z up).
        light_colour: light colour, each channel in [0, 1].
        ambient, diffuse, specular: TinyRenderer's light coefficients.
        haze: distance (m) at which the scene is half faded into the horizon colour; 0 = no haze.
        clouds: cloud cover of the painted sky, in [0, 1].
    """

    sky_zenith: RGB = (96, 150, 218)
    sky_horizon: RGB = (196, 218, 236)
    ground: RGB = (96, 124, 72)
    hills: RGB = (110, 134, 108)
    asphalt: RGB = (84, 84, 88)
    shoulder: RGB = (104, 104, 106)
    marking: RGB = (236, 236, 232)
    edge_marking: RGB = (236, 236, 232)
    barrier: RGB = (176, 174, 166)
    verge: RGB = (92, 128, 68)
    pole: RGB = (120, 124, 128)
    facades: tuple[RGB, RGB, RGB, RGB] = ((186, 164, 140), (150, 90, 72), (208, 204, 190), (120, 130, 146))
    windows: RGB = (52, 64, 84)
    roof: RGB = (90, 80, 76)
    trunk: RGB = (92, 70, 50)
    crowns: tuple[RGB, RGB] = ((58, 110, 52), (84, 128, 58))
    cars: tuple[RGB, ...] = ((230, 196, 56), (214, 76, 60), (206, 206, 214), (150, 92, 200), (60, 110, 200))
    texture: float = 0.12
    texture_seed: int = 0
    light_direction: tuple[float, float, float] = (0.4, 0.6, 1.0)
    light_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.4
    specular: float = 0.05
    haze: float = 110.0
    clouds: float = 0.3

    def as_dict(self) -> dict:
        """Plain JSON-ready values (tuples become lists)."""
        return asdict(self)


def _jitter(rng: np.random.Generator, colour: RGB, amount: float) -> RGB:
    c = np.asarray(colour, float) * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, 255 * amount / 3, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def _hsv(
    rng: np.random.Generator, hue: tuple[float, float], sat: tuple[float, float], val: tuple[float, float]
) -> RGB:
    import colorsys

    h = rng.uniform(*hue) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return int(r * 255), int(g * 255), int(b * 255)


def sample_appearance(rng: np.random.Generator) -> Appearance:
    """A random look: time of day (sky and light), road, markings, textures, buildings, trees, cars, haze."""
    daytime = rng.choice(["day", "overcast", "dusk", "bright"], p=[0.4, 0.25, 0.15, 0.2])
    if daytime == "day":
        zenith, horizon = (
            _hsv(rng, (0.55, 0.62), (0.35, 0.65), (0.75, 0.95)),
            _hsv(rng, (0.53, 0.6), (0.08, 0.25), (0.85, 1.0)),
        )
        light, ambient = (1.0, 1.0, rng.uniform(0.85, 1.0)), rng.uniform(0.5, 0.7)
    elif daytime == "overcast":
        grey = int(rng.uniform(150, 210))
        zenith, horizon = _jitter(rng, (grey, grey, grey + 8), 0.05), _jitter(rng, (grey + 25,) * 3, 0.05)
        light, ambient = (0.9, 0.9, 0.95), rng.uniform(0.65, 0.85)
    elif daytime == "dusk":
        zenith, horizon = (
            _hsv(rng, (0.6, 0.72), (0.3, 0.6), (0.35, 0.6)),
            _hsv(rng, (0.02, 0.1), (0.35, 0.7), (0.75, 0.95)),
        )
        light, ambient = (1.0, rng.uniform(0.65, 0.85), rng.uniform(0.45, 0.7)), rng.uniform(0.35, 0.55)
    else:
        zenith, horizon = (
            _hsv(rng, (0.56, 0.6), (0.5, 0.8), (0.85, 1.0)),
            _hsv(rng, (0.54, 0.58), (0.1, 0.3), (0.95, 1.0)),
        )
        light, ambient = (1.0, 1.0, 1.0), rng.uniform(0.45, 0.6)
    grass = _hsv(rng, (0.12, 0.3), (0.25, 0.6), (0.3, 0.6))
    asphalt_v = int(rng.uniform(50, 130))
    asphalt = _jitter(rng, (asphalt_v, asphalt_v, asphalt_v + int(rng.uniform(-6, 10))), 0.06)
    marking = (236, 236, 230) if rng.random() < 0.7 else _hsv(rng, (0.11, 0.15), (0.6, 0.9), (0.8, 1.0))
    edge = marking if rng.random() < 0.6 else _jitter(rng, (236, 236, 230), 0.05)
    azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(0.25, 1.3)
    direction = (
        math.cos(azimuth) * math.cos(elevation),
        math.sin(azimuth) * math.cos(elevation),
        math.sin(elevation),
    )
    diffuse = float(rng.uniform(0.2, 0.55))
    return Appearance(
        sky_zenith=zenith,
        sky_horizon=horizon,
        ground=grass,
        hills=_jitter(rng, grass, 0.2),
        asphalt=asphalt,
        shoulder=_jitter(rng, asphalt, 0.12),
        marking=marking,
        edge_marking=edge,
        barrier=_jitter(rng, (176, 174, 166), 0.2),
        verge=_jitter(rng, grass, 0.12),
        pole=_jitter(rng, (120, 124, 128), 0.25),
        facades=tuple(_hsv(rng, (0.0, 1.0), (0.05, 0.5), (0.35, 0.9)) for _ in range(4)),
        windows=_hsv(rng, (0.5, 0.7), (0.1, 0.5), (0.12, 0.45)),
        roof=_jitter(rng, (90, 80, 76), 0.3),
        trunk=_jitter(rng, (92, 70, 50), 0.2),
        crowns=tuple(_hsv(rng, (0.15, 0.4), (0.35, 0.75), (0.25, 0.6)) for _ in range(2)),
        cars=tuple(_hsv(rng, (0.0, 1.0), (0.0, 0.9), (0.2, 0.95)) for _ in range(6)),
        texture=float(rng.uniform(0.0, 0.3)),
        texture_seed=int(rng.integers(2**31)),
        light_direction=direction,
        light_colour=light,
        ambient=float(ambient),
        diffuse=diffuse,
        specular=float(rng.uniform(0.0, 0.1)),
        haze=float(rng.uniform(50.0, 250.0)) if rng.random() < 0.85 else 0.0,
        clouds=float(rng.uniform(0.0, 0.8)),
    )


# -- painting ----------------------------------------------------------------------------------------------


def _noise(rng: np.random.Generator, h: int, w: int, grain: int) -> np.ndarray:
    """Smooth-ish noise in about [-1, 1]: coarse random values upsampled, plus a little fine noise."""
    coarse = rng.uniform(-1, 1, (max(h // grain, 1) + 1, max(w // grain, 1) + 1))
    rows = np.linspace(0, coarse.shape[0] - 1, h)
    cols = np.linspace(0, coarse.shape[1] - 1, w)
    r0, c0 = np.floor(rows).astype(int), np.floor(cols).astype(int)
    r1, c1 = np.minimum(r0 + 1, coarse.shape[0] - 1), np.minimum(c0 + 1, coarse.shape[1] - 1)
    fr, fc = (rows - r0)[:, None], (cols - c0)[None, :]
    smooth = (
        coarse[r0][:, c0] * (1 - fr) * (1 - fc)
        + coarse[r1][:, c0] * fr * (1 - fc)
        + coarse[r0][:, c1] * (1 - fr) * fc
        + coarse[r1][:, c1] * fr * fc
    )
    return 0.7 * smooth + 0.3 * rng.uniform(-1, 1, (h, w))


def paint_atlas(look: Appearance) -> np.ndarray:
    """The texture atlas ``(ATLAS_SIZE, ATLAS_SIZE, 3)`` uint8 for ``look`` (see :data:`REGIONS`)."""
    rng = np.random.default_rng(look.texture_seed)
    atlas = np.zeros((ATLAS_SIZE, ATLAS_SIZE, 3), np.float32)

    def fill(name: str, colour: RGB, amplitude: float, grain: int = 3) -> np.ndarray:
        col, row, w, h = REGIONS[name]
        block = atlas[row * CELL : (row + h) * CELL, col * CELL : (col + w) * CELL]
        noise = _noise(rng, block.shape[0], block.shape[1], grain)
        block[:] = np.asarray(colour, np.float32) * (1 + amplitude * noise[..., None])
        return block

    t = look.texture
    barrier = fill("barrier", look.barrier, 0.6 * t, 4)
    barrier[-6:] *= 0.7  # a darker foot, where road dirt collects
    fill("barrier_top", look.barrier, 0.4 * t)
    fill("pole", look.pole, 0.2 * t)
    windows = np.asarray(look.windows, np.float32)
    for k, name in enumerate(FACADES):
        block = fill(name, look.facades[k], 0.8 * t + 0.03, 6)
        # A grid of windows (its pitch differs per facade), with a plain ground floor band.
        n = 4 + int(rng.integers(0, 3))
        size = block.shape[0]
        pitch = size / n
        lit = rng.uniform(0.0, 0.25, (n, n))
        for i in range(n - 1):  # rows from the top; the last row is the ground floor
            for j in range(n):
                y0, x0 = int(i * pitch + pitch * 0.25), int(j * pitch + pitch * 0.22)
                y1, x1 = int((i + 1) * pitch - pitch * 0.2), int((j + 1) * pitch - pitch * 0.22)
                block[y0:y1, x0:x1] = windows * (1 + lit[i, j])
        floor = int((n - 1) * pitch + pitch * 0.3)
        block[floor:, int(size * 0.4) : int(size * 0.6)] = windows * 0.6  # a door
    fill("roof", look.roof, 0.5 * t)
    trunk = fill("trunk", look.trunk, 0.5 * t + 0.1, 2)
    trunk[:, ::5] *= 0.8
    for k, name in enumerate(CROWNS):
        fill(name, look.crowns[k], 2.0 * t + 0.15, 2)
    fill("lamp", (250, 246, 220), 0.0)
    paint = fill("car_paint", (232, 232, 232), 0.02)
    paint[: CELL // 4] *= 0.85  # roof edge highlight line
    fill("car_glass", (50, 58, 70), 0.05)
    fill("car_tyre", (28, 28, 30), 0.05)
    for k, name in enumerate(PARKED):
        fill(name, look.cars[k % len(look.cars)], 0.03)
    return np.clip(atlas, 0, 255).astype(np.uint8)


def paint_background(look: Appearance, size: int, fov_deg: float, pitch_deg: float, pano: int) -> np.ndarray:
    """The panorama behind the scene: ``(size, pano, 3)`` uint8, one column per ``360 / pano`` degrees.

    Above the horizon: the sky (horizon to zenith gradient, clouds); on the horizon a low hill
    silhouette; below: the ground fading into the haze. Rows follow the camera's pitch and field of view;
    :func:`offenc_bench_plugins.envs.bullet.render` takes the columns its heading sees.
    """
    rng = np.random.default_rng(look.texture_seed + 1)
    half = math.tan(math.radians(fov_deg) / 2)
    # Elevation angle of each image row's centre (rad), for a camera pitched down by pitch_deg.
    ndc = 1 - (np.arange(size) + 0.5) * 2 / size
    elevation = np.arctan(ndc * half) - math.radians(pitch_deg)
    elev = elevation[:, None]
    zenith, horizon = np.asarray(look.sky_zenith, np.float32), np.asarray(look.sky_horizon, np.float32)
    ground = np.asarray(look.ground, np.float32)
    up = np.clip(elev / 0.6, 0, 1) ** 0.7
    sky = horizon + (zenith - horizon) * up[..., None]
    # Clouds: noise along azimuth and elevation, thicker near the horizon.
    from scipy import ndimage

    clouds = ndimage.gaussian_filter(rng.standard_normal((size, pano)), (size / 16, pano / 40), mode="wrap")
    clouds /= 2 * clouds.std()
    cover = np.clip((clouds - (1 - 2 * look.clouds)) * 1.5, 0, 1) * np.clip(elevation[:, None] / 0.05, 0, 1)
    sky = sky + (np.float32(240) - sky) * (0.8 * cover)[..., None]
    # Hills: a smooth silhouette a few degrees high.
    azimuth = np.linspace(0, 2 * math.pi, pano, endpoint=False)
    height = 0.02 + 0.025 * (
        1 + np.sin(3 * azimuth + rng.uniform(0, 6)) * np.sin(7 * azimuth + rng.uniform(0, 6))
    )
    hill = (elev > 0) & (elev < height[None, :])
    hills = np.asarray(look.hills, np.float32)
    haze_mix = 0.55 if look.haze > 0 else 0.0
    hills = hills + (horizon - hills) * haze_mix
    image = np.where(hill[..., None], hills, sky)
    # Below the horizon: ground, hazier towards the horizon (farther away).
    below = (elev <= 0)[..., None]
    fade = np.clip(np.exp(elev / 0.05), 0, 1) * (0.8 if look.haze > 0 else 0.25)
    ground_img = ground + (horizon - ground) * fade[..., None]
    image = np.where(below, ground_img, image)
    return np.clip(image, 0, 255).astype(np.uint8)
