"""The ``bullet`` env's ground: asphalt, lane markings, shoulders and verge painted per pixel in numpy.

TinyRenderer's cost is per covered pixel (about 0.1-0.2 us each on our CPUs), and the road fills the
lower half of a first-person image: drawn as triangles it would take about half the frame budget at
128 px. But the ground is flat and the camera never rolls or pitches with the car, so every pixel below
the horizon sees the ground at a fixed offset from the camera (forward, left) and a fixed distance.
Per frame those offsets are turned and shifted to the camera's pose, projected to Frenet coordinates
``(s, d)`` through the route's nearest-vertex grid (:meth:`RouteGeometry.frenet_grid`, the ``highway``
env's renderer does the same), and coloured from a table over ``(d, s mod two dash periods)``: asphalt,
dashed lane markings, solid edge lines, shoulders, the barrier's foot, the verge, the ground beyond,
with the look's noise texture folded in.
Where a route crosses itself every pixel takes the nearer pass, so both roads are drawn.

The table comes in mip levels: level ``k`` is box-filtered over a pixel footprint of ``0.05 * 2**k`` m
across the road and the matching foreshortened footprint along it, and each pixel reads the level of
its own footprint, so markings stay crisp near the car and blend smoothly (no shimmer) far away.
TinyRenderer draws everything that stands on the ground (barriers, buildings, trees, poles, cars); the
renderer keeps this ground only where it drew nothing.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from offenc_bench.route_env.road import RoadLayout, RouteGeometry
from offenc_bench_plugins.envs.bullet.look import Appearance
from offenc_bench_plugins.envs.bullet.scene import DASH_LENGTH, DASH_PERIOD, MARKING_WIDTH, VERGE_WIDTH

CELL = 0.05  # m per table cell
LEVELS = 7  # mip levels: footprints 0.05 m to 3.2 m across
#: The table repeats every this many dash periods along the road (its noise texture with it).
TABLE_PERIODS = 2
#: Distinct noise patterns (a look's ``texture_seed`` picks one); each is computed once per painter.
NOISE_VARIANTS = 4
#: A pixel at least this much covered by paint counts as a lane-marking pixel in the labels.
MARKING_LABEL_COVER = 0.35
GROUND, VERGE, BARRIER_FOOT, SHOULDER, ASPHALT, PAINT = range(6)


class GroundPainter:
    """Colours the ground pixels of a fixed camera (height, pitch, field of view) on a road ``layout``.

    Args:
        layout: the road's cross-section.
        size: image height and width (px).
        fov: field of view (degrees, vertical = horizontal).
        camera_height: camera height above the ground (m).
        camera_pitch: downward pitch (degrees).
        view_distance: ground farther away than this (m) is left to the background.
    """

    def __init__(
        self,
        layout: RoadLayout,
        size: int,
        fov: float,
        camera_height: float,
        camera_pitch: float,
        view_distance: float,
    ) -> None:
        self.layout, self.size = layout, size
        half = math.tan(math.radians(fov) / 2)
        pitch = math.radians(camera_pitch)
        ndc = 1 - (np.arange(size) + 0.5) * 2 / size  # +1 at the top row / left column
        up, left = np.meshgrid(ndc * half, ndc * half, indexing="ij")  # ray (1, left, up) in the camera frame
        # Pitch the ray down: world forward and up components (left is unchanged).
        forward_w = math.cos(pitch) + up * math.sin(pitch)
        up_w = up * math.cos(pitch) - math.sin(pitch)
        with np.errstate(divide="ignore"):
            t = np.where(up_w < -1e-6, camera_height / -up_w, np.inf)
        forward_m, left_m = forward_w * t, left * t
        distance = np.hypot(forward_m, left_m)
        ground = np.isfinite(t) & (distance < view_distance)
        self.mask = ground  # (size, size): pixels that see the ground
        self.index = np.flatnonzero(ground.ravel())
        self.forward = forward_m.ravel()[self.index].astype(np.float32)
        self.left = left_m.ravel()[self.index].astype(np.float32)
        self.distance = np.full((size, size), np.inf, np.float32)
        self.distance.ravel()[self.index] = distance.ravel()[self.index]
        # Footprint of a pixel across the view direction (m) picks the mip level.
        pixel_angle = 2 * half / size
        footprint = distance.ravel()[self.index] * pixel_angle
        level = np.floor(np.log2(np.maximum(footprint / CELL, 1.0))).astype(np.int32)
        self.level = np.clip(level, 0, LEVELS - 1)
        self._pixel_angle, self._height = pixel_angle, camera_height
        self.d_max = layout.barrier_offset + layout.barrier_width + VERGE_WIDTH + 1.0
        self.n_d = round(2 * self.d_max / CELL)
        self.n_s = round(TABLE_PERIODS * DASH_PERIOD / CELL)
        self._surface, paint = self._surfaces()
        self._level_offset = (self.level * (self.n_d * self.n_s)).astype(np.int32)
        labels = []
        for k in range(LEVELS):
            wd, ws = self._filter_widths(k)
            cover = ndimage.uniform_filter1d(paint, size=wd, axis=0, mode="nearest")
            cover = ndimage.uniform_filter1d(cover, size=ws, axis=1, mode="wrap")
            drivable = self._surface >= ASPHALT
            labels.append(
                (drivable.astype(np.uint8) | ((cover >= MARKING_LABEL_COVER).astype(np.uint8) << 1)).ravel()
            )
        self._labels = np.concatenate(labels)
        self.look: Appearance | None = None
        self._noises: dict[int, np.ndarray] = {}

    def _filter_widths(self, level: int) -> tuple[int, int]:
        """Box filter widths (cells) across and along the road for mip ``level``."""
        across = CELL * 2**level
        distance = across / self._pixel_angle
        along = across * distance / self._height  # foreshortening of a pixel looking along the road
        return 2**level, int(min(max(round(along / CELL), 1), self.n_s))

    def _surfaces(self) -> tuple[np.ndarray, np.ndarray]:
        """Surface index and paint coverage per table cell ``(n_d, n_s)``."""
        lay = self.layout
        d = -self.d_max + (np.arange(self.n_d) + 0.5) * CELL
        s = ((np.arange(self.n_s) + 0.5) * CELL) % DASH_PERIOD
        dd = np.abs(d)[:, None] + np.zeros(self.n_s)[None, :]
        surface = np.full(dd.shape, GROUND, np.uint8)
        surface[dd < lay.barrier_offset + lay.barrier_width + VERGE_WIDTH] = VERGE
        surface[dd < lay.barrier_offset + lay.barrier_width] = BARRIER_FOOT
        surface[dd < lay.barrier_offset] = SHOULDER
        surface[dd < lay.half_width] = ASPHALT
        paint = np.zeros(dd.shape, np.float32)
        dashed = (s < DASH_LENGTH)[None, :]
        for k, offset in enumerate(lay.marking_offsets):
            on = np.abs(d[:, None] - offset) < MARKING_WIDTH / 2 + np.zeros((1, self.n_s))
            if k not in (0, lay.lanes):
                on &= dashed
            paint[on] = 1.0 if k in (0, lay.lanes) else 2.0  # 1 edge line, 2 lane marking
        return surface, paint

    def _noise(self, variant: int) -> np.ndarray:
        """Noise ``(n_d, n_s)`` in about [-1, 1] (three octaves); a few variants, each made once."""
        noise = self._noises.get(variant)
        if noise is None:
            rng = np.random.default_rng([variant, 2])
            noise = sum(
                w * ndimage.gaussian_filter(rng.standard_normal(self._surface.shape), sigma, mode="wrap")
                for sigma, w in ((1.5, 0.35), (6.0, 0.8), (24.0, 0.6))
            )
            noise = (noise / (2.5 * noise.std())).astype(np.float32)
            self._noises[variant] = noise
        return noise

    def set_look(self, look: Appearance) -> None:
        """Build the colour tables (all mip levels) and the noise texture for ``look``."""
        lay = self.layout
        colours = {
            GROUND: look.ground,
            VERGE: look.verge,
            BARRIER_FOOT: look.barrier,
            SHOULDER: look.shoulder,
            ASPHALT: look.asphalt,
        }
        base = np.empty(self._surface.shape + (3,), np.float32)
        for surface, colour in colours.items():
            base[self._surface == surface] = colour
        d = -self.d_max + (np.arange(self.n_d) + 0.5) * CELL
        dashed = (((np.arange(self.n_s) + 0.5) * CELL) % DASH_PERIOD < DASH_LENGTH)[None, :]
        for k, offset in enumerate(lay.marking_offsets):
            on = (np.abs(d[:, None] - offset) < MARKING_WIDTH / 2) & np.ones((1, self.n_s), bool)
            edge = k in (0, lay.lanes)
            base[on if edge else on & dashed] = look.edge_marking if edge else look.marking
        if look.texture > 0:
            # A noise texture in road coordinates (wrapping along the table's period), folded into the
            # table so that its mip levels filter it too: no per-pixel cost, no shimmer far away.
            noise = self._noise(look.texture_seed % NOISE_VARIANTS)
            amplitude = np.array([1.6, 1.8, 0.6, 1.0, 1.0, 0.3], np.float32) * look.texture  # per surface
            base *= (1 + amplitude[self._surface] * noise)[..., None]
        tables = []
        for k in range(LEVELS):
            wd, ws = self._filter_widths(k)
            table = ndimage.uniform_filter1d(base, size=wd, axis=0, mode="nearest")
            table = ndimage.uniform_filter1d(table, size=ws, axis=1, mode="wrap")
            tables.append(table.reshape(-1, 3))
        self._table = np.clip(np.rint(np.concatenate(tables)), 0, 255).astype(np.uint8)
        self.look = look

    def paint(
        self, geometry: RouteGeometry, x: float, y: float, heading: float, labels: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Colours ``(G, 3)`` uint8 of the ground pixels (:attr:`index`) for a camera at ``(x, y)``.

        With ``labels`` also their label bits ``(G,)`` (1 drivable, 2 lane paint), else None.
        """
        c, s = np.float32(math.cos(heading)), np.float32(math.sin(heading))
        wx = self.forward * c - self.left * s + np.float32(x)
        wy = self.forward * s + self.left * c + np.float32(y)
        along, lateral = geometry.frenet_grid(wx, wy)
        di = ((lateral + np.float32(self.d_max)) * np.float32(1 / CELL)).astype(np.int32)
        np.clip(di, 0, self.n_d - 1, out=di)
        si = (along * np.float32(1 / CELL)).astype(np.int32) % self.n_s
        cell = di * self.n_s + si
        colour = np.take(self._table, cell + self._level_offset, axis=0)
        bits = np.take(self._labels, cell + self._level_offset) if labels else None
        return colour, bits
