"""A fast ego-rotated top-down camera for the ``highway`` env, in numpy (no pygame).

The image is a square window on the world that turns with the ego car: the car points up, sits
``view_behind`` metres above the bottom edge and sees ``view_ahead`` metres ahead. Per frame:

1. the pixel centres (precomputed in the ego frame) are turned and shifted into world coordinates;
2. each pixel is projected to Frenet coordinates ``(s, d)`` through the route's nearest-vertex grid
   (:meth:`RouteGeometry.frenet_grid`), so the road has the same crisp look at any image size;
3. a colour table over ``(d, s mod dash period)`` paints ground, barrier, shoulder, asphalt and markings
   (solid at the road edges, dashed between lanes). The table is box-filtered over one pixel's footprint
   when it is built, which anti-aliases the markings and keeps them visible at 64 px;
4. vehicles are painted as anti-aliased oriented rectangles with a dark windscreen showing their heading.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from offenc_bench_plugins.envs.road import RoadLayout, RouteGeometry

GROUND = (86, 116, 70)
BARRIER = (178, 178, 172)
SHOULDER = (104, 104, 108)
ASPHALT = (78, 78, 82)
MARKING = (236, 236, 236)
WINDSCREEN = (34, 40, 52)
EGO_COLOUR = (52, 132, 255)
TRAFFIC_COLOURS = ((230, 196, 56), (214, 76, 60), (206, 206, 214), (150, 92, 200), (240, 140, 40))

DASH_LENGTH = 3.0  # m of paint per dash
DASH_PERIOD = 9.0  # m from one dash to the next
MARKING_WIDTH = 0.15  # m; drawn at least one pixel wide


@dataclass(frozen=True)
class Car:
    """A vehicle to paint: centre ``(x, y)``, heading (rad), size (m) and RGB colour."""

    x: float
    y: float
    heading: float
    length: float
    width: float
    colour: tuple[int, int, int]


class EgoViewRenderer:
    """Renders ``(size, size, 3)`` uint8 frames of a road laid out by ``layout`` around the ego car.

    Args:
        layout: the road's cross-section (lanes, shoulders, barriers).
        size: image height and width in pixels.
        view_ahead: metres visible ahead of the ego car's centre.
        view_behind: metres visible behind it; the view is ``view_ahead + view_behind`` metres square.
        ego_size: ``(length, width)`` of the ego car (m), painted at a fixed place in every frame.
    """

    def __init__(
        self,
        layout: RoadLayout,
        size: int,
        view_ahead: float,
        view_behind: float,
        ego_size: tuple[float, float] = (5.0, 2.0),
    ) -> None:
        self.layout = layout
        self.size = size
        self.metres_per_px = (view_ahead + view_behind) / size
        self.ego_row = view_ahead / self.metres_per_px  # image row (from the top) of the ego centre
        self.ego_col = size / 2
        rows, cols = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
        # Pixel centres in the ego frame: forward is up the image, left is to the image's left.
        self._forward = ((self.ego_row - rows) * self.metres_per_px).ravel()
        self._left = ((self.ego_col - cols) * self.metres_per_px).ravel()
        self._build_colour_table()
        self._ego_sprite = self._car_sprite(self.ego_row, self.ego_col, 0.0, *ego_size, EGO_COLOUR)

    # -- the road's colour table ---------------------------------------------------------------------------

    def _build_colour_table(self) -> None:
        px = self.metres_per_px
        lay = self.layout
        step = px / 8  # eight table cells per pixel, so the box filter below is a good pixel average
        self._d_max = lay.barrier_offset + lay.barrier_width + 2 * px
        d = np.arange(-self._d_max, self._d_max, step) + step / 2
        s = np.arange(0.0, DASH_PERIOD, step) + step / 2
        self._d_step, self._s_step = step, step
        self._n_s = len(s)
        dd, ss = np.meshgrid(np.abs(d), s, indexing="ij")
        table = np.empty(dd.shape + (3,), dtype=np.float32)
        table[:] = GROUND
        table[dd < lay.barrier_offset + lay.barrier_width] = BARRIER
        table[dd < lay.barrier_offset] = SHOULDER
        table[dd < lay.half_width] = ASPHALT
        # About a pixel wide so markings survive small images, but at most a fifth of a lane.
        half_line = max(MARKING_WIDTH, min(px, lay.lane_width / 5)) / 2
        dashed = ss < DASH_LENGTH
        signed = np.broadcast_to(d[:, None], dd.shape)
        for k, offset in enumerate(lay.marking_offsets):
            on_line = np.abs(signed - offset) < half_line
            if 0 < k < lay.lanes:
                on_line &= dashed
            table[on_line] = MARKING
        # Average over one pixel: 'nearest' across the road (ground continues), 'wrap' along the dashes.
        table = ndimage.uniform_filter1d(table, size=8, axis=0, mode="nearest")
        table = ndimage.uniform_filter1d(table, size=8, axis=1, mode="wrap")
        self._table = np.clip(np.rint(table), 0, 255).astype(np.uint8).reshape(-1, 3)

    # -- frames --------------------------------------------------------------------------------------------

    def render(
        self, geometry: RouteGeometry, x: float, y: float, heading: float, cars: Iterable[Car] = ()
    ) -> np.ndarray:
        """One frame with the ego car at ``(x, y)`` facing ``heading``, and ``cars`` painted over the road."""
        c, s = np.float32(math.cos(heading)), np.float32(math.sin(heading))
        wx = self._forward * c - self._left * s + np.float32(x)
        wy = self._forward * s + self._left * c + np.float32(y)
        along, lateral = geometry.frenet_grid(wx, wy)
        di = ((lateral + np.float32(self._d_max)) * np.float32(1 / self._d_step)).astype(np.int32)
        np.clip(di, 0, len(self._table) // self._n_s - 1, out=di)
        si = (along * np.float32(1 / self._s_step)).astype(np.int32) % self._n_s
        frame = np.take(self._table, di * self._n_s + si, axis=0).reshape(self.size, self.size, 3)

        reach = (self.size * 1.5 * self.metres_per_px) ** 2  # squared distance beyond which a car is unseen
        for car in cars:
            dx, dy = car.x - x, car.y - y
            if dx * dx + dy * dy > reach:
                continue
            forward, left = dx * c + dy * s, -dx * s + dy * c
            row = self.ego_row - forward / self.metres_per_px
            col = self.ego_col - left / self.metres_per_px
            sprite = self._car_sprite(row, col, car.heading - heading, car.length, car.width, car.colour)
            _blend(frame, sprite)
        _blend(frame, self._ego_sprite)
        return frame

    def _car_sprite(
        self,
        row: float,
        col: float,
        rel_heading: float,
        length: float,
        width: float,
        colour: tuple[int, int, int],
    ) -> tuple[slice, slice, np.ndarray, np.ndarray] | None:
        """Coverage and colour of an oriented rectangle centred at image ``(row, col)``.

        ``rel_heading`` is the car's heading relative to the ego's (0 = pointing up the image).
        Returns the pixel window and its ``alpha (h, w, 1)`` and ``rgb (h, w, 3)``, or None off-image.
        """
        px = self.metres_per_px
        half_len, half_wid = length / 2 / px, width / 2 / px
        radius = math.hypot(half_len, half_wid) + 1
        r0, r1 = max(int(row - radius), 0), min(int(row + radius) + 1, self.size)
        c0, c1 = max(int(col - radius), 0), min(int(col + radius) + 1, self.size)
        if r0 >= r1 or c0 >= c1:
            return None
        pr = np.arange(r0, r1, dtype=np.float32)[:, None] + 0.5 - row
        pc = np.arange(c0, c1, dtype=np.float32)[None, :] + 0.5 - col
        # The car's forward axis in image coordinates: heading 0 points up (-row), +90 deg points left (-col).
        fr, fc = -math.cos(rel_heading), -math.sin(rel_heading)
        u = pr * fr + pc * fc  # along the car (pixels), positive towards its nose
        v = pc * fr - pr * fc  # across the car
        alpha = np.clip(half_len - np.abs(u) + 0.5, 0, 1) * np.clip(half_wid - np.abs(v) + 0.5, 0, 1)
        rgb = np.empty(alpha.shape + (3,), dtype=np.float32)
        rgb[:] = colour
        screen_from = 0.2 * half_len
        screen = (u > screen_from) & (u < screen_from + max(0.9 / px, 1.0)) & (np.abs(v) < half_wid - 0.5)
        rgb[screen] = WINDSCREEN
        return slice(r0, r1), slice(c0, c1), alpha[..., None], rgb


def _blend(frame: np.ndarray, sprite: tuple[slice, slice, np.ndarray, np.ndarray] | None) -> None:
    if sprite is None:
        return
    rows, cols, alpha, rgb = sprite
    under = frame[rows, cols].astype(np.float32)
    frame[rows, cols] = (under + alpha * (rgb - under) + 0.5).astype(np.uint8)
