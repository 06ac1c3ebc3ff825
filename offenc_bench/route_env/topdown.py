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

What it looks like is an :class:`Appearance`: the default is the RL env's look; the offline video corpus
(:mod:`offenc_bench.data.corpus`) renders other colours, world-fixed noise textures, lighting (colour
gain, vignette, car shadows) and view ranges, so encoders pretrained on it transfer zero-shot.
:meth:`EgoViewRenderer.render_labelled` also returns what every pixel shows (drivable area, lane
markings) and the vehicles' image boxes, for supervised pretraining.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from offenc_bench.route_env.road import RoadLayout, RouteGeometry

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

RGB = tuple[int, int, int]

#: The road's surfaces, in the order of :attr:`Appearance.texture`.
SURFACES = ("ground", "barrier", "shoulder", "asphalt", "marking")
#: A pixel at least this much covered by paint counts as a lane-marking pixel in the labels.
MARKING_LABEL_COVER = 0.35
#: Box classes of :meth:`EgoViewRenderer.render_labelled`.
BOX_CLASSES = ("vehicle", "ego")
NOISE_TILE = 256  # texels per side of the world-fixed texture tile (it repeats)


@dataclass(frozen=True)
class Appearance:
    """How the camera paints the scene. ``Appearance()`` is the RL env's look, pixel for pixel.

    Attributes:
        ground, barrier, shoulder, asphalt: surface colours (RGB).
        marking, edge_marking: colours of the dashed lane markings and of the solid edge lines.
        windscreen, ego, traffic: car colours; traffic cars pick one of ``traffic``.
        texture: amplitude of a world-fixed noise texture per surface (see :data:`SURFACES`); a pixel's
            colour is scaled by ``1 + amplitude * noise`` with noise in about [-1, 1]. 0 = flat.
        texture_scale: metres per texel of the noise (its grain).
        texture_seed: seed of the noise tile.
        gain: per-channel light multiplier applied last (brightness and colour temperature).
        vignette: how much darker the image corners are than its centre (0 = none, 0.3 = 30 %).
        shadow: opacity of the shadows cars cast on the road (0 = none).
        sun: world direction (rad) the shadows fall towards.
        shadow_length: how far (m) the shadows are offset from the cars.
    """

    ground: RGB = GROUND
    barrier: RGB = BARRIER
    shoulder: RGB = SHOULDER
    asphalt: RGB = ASPHALT
    marking: RGB = MARKING
    edge_marking: RGB = MARKING
    windscreen: RGB = WINDSCREEN
    ego: RGB = EGO_COLOUR
    traffic: tuple[RGB, ...] = TRAFFIC_COLOURS
    texture: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    texture_scale: float = 0.5
    texture_seed: int = 0
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignette: float = 0.0
    shadow: float = 0.0
    sun: float = 0.0
    shadow_length: float = 0.8

    def as_dict(self) -> dict:
        """Plain JSON-ready values (tuples become lists)."""
        return asdict(self)


@dataclass(frozen=True)
class SceneLabels:
    """What a frame shows, pixel for pixel (from :meth:`EgoViewRenderer.render_labelled`).

    Attributes:
        drivable: bool ``(size, size)``: road surface between the edge lines (markings included) not hidden
            by a vehicle.
        lanes: bool ``(size, size)``: pixels at least :data:`MARKING_LABEL_COVER` covered by lane-marking
            or edge-line paint, not hidden by a vehicle.
        boxes: float32 ``(K, 5)``: class (index into :data:`BOX_CLASSES`), centre x, centre y, width,
            height of each visible vehicle's axis-aligned image box, clipped to the image, in [0, 1]
            (x to the right, y down).
    """

    drivable: np.ndarray
    lanes: np.ndarray
    boxes: np.ndarray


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
        appearance: colours, textures and lighting; the default is the RL env's look.
    """

    def __init__(
        self,
        layout: RoadLayout,
        size: int,
        view_ahead: float,
        view_behind: float,
        ego_size: tuple[float, float] = (5.0, 2.0),
        appearance: Appearance | None = None,
    ) -> None:
        self.layout = layout
        self.appearance = look = appearance or Appearance()
        self.size = size
        self.metres_per_px = (view_ahead + view_behind) / size
        self.ego_row = view_ahead / self.metres_per_px  # image row (from the top) of the ego centre
        self.ego_col = size / 2
        rows, cols = np.mgrid[0:size, 0:size].astype(np.float32) + 0.5
        # Pixel centres in the ego frame: forward is up the image, left is to the image's left.
        self._forward = ((self.ego_row - rows) * self.metres_per_px).ravel()
        self._left = ((self.ego_col - cols) * self.metres_per_px).ravel()
        self._ego_size = ego_size
        self._build_colour_table()
        self._ego_sprite = self._car_sprite(self.ego_row, self.ego_col, 0.0, *ego_size, look.ego)
        self._textured = any(a > 0 for a in look.texture)
        if self._textured:
            rng = np.random.default_rng(look.texture_seed)
            # Three octaves of smoothed white noise on a wrapping tile (grain, blotches, patches), scaled
            # to about [-1, 1]; each octave is normalised first so the weights say how much of each.
            octaves = []
            for sigma, weight in ((1.0, 0.4), (5.0, 0.7), (20.0, 0.6)):
                white = rng.standard_normal((NOISE_TILE, NOISE_TILE))
                layer = ndimage.gaussian_filter(white, sigma, mode="wrap")
                octaves.append(weight * layer / layer.std())
            tile = sum(octaves)
            self._noise = (tile / (2.5 * tile.std())).astype(np.float32).ravel()
            self._texture_amp = np.asarray(look.texture, dtype=np.float32)
        self._lit = look.gain != (1.0, 1.0, 1.0) or look.vignette > 0
        if self._lit:
            radius2 = ((rows - size / 2) ** 2 + (cols - size / 2) ** 2) / (size * size / 2)  # 1 at corners
            light = (1 - look.vignette * radius2)[..., None] * np.asarray(look.gain, np.float32)
            self._light = light.astype(np.float32)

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
        look = self.appearance
        surface = np.zeros(dd.shape, dtype=np.uint8)  # index into SURFACES
        surface[dd < lay.barrier_offset + lay.barrier_width] = 1
        surface[dd < lay.barrier_offset] = 2
        surface[dd < lay.half_width] = 3
        table = np.empty(dd.shape + (3,), dtype=np.float32)
        table[:] = look.ground
        table[surface == 1] = look.barrier
        table[surface == 2] = look.shoulder
        table[surface == 3] = look.asphalt
        drivable = surface == 3  # before the paint: markings on the road are drivable
        # About a pixel wide so markings survive small images, but at most a fifth of a lane.
        half_line = max(MARKING_WIDTH, min(px, lay.lane_width / 5)) / 2
        dashed = ss < DASH_LENGTH
        signed = np.broadcast_to(d[:, None], dd.shape)
        paint = np.zeros(dd.shape, dtype=np.float32)
        for k, offset in enumerate(lay.marking_offsets):
            on_line = np.abs(signed - offset) < half_line
            edge = k in (0, lay.lanes)
            if not edge:
                on_line &= dashed
            table[on_line] = look.edge_marking if edge else look.marking
            surface[on_line] = 4
            paint[on_line] = 1.0
        # Average over one pixel: 'nearest' across the road (ground continues), 'wrap' along the dashes.
        table = ndimage.uniform_filter1d(table, size=8, axis=0, mode="nearest")
        table = ndimage.uniform_filter1d(table, size=8, axis=1, mode="wrap")
        self._table = np.clip(np.rint(table), 0, 255).astype(np.uint8).reshape(-1, 3)
        self._surface = surface.ravel()
        # Labels per cell: bit 0 drivable (at the pixel centre), bit 1 lane paint (pixel coverage).
        paint = ndimage.uniform_filter1d(paint, size=8, axis=0, mode="nearest")
        paint = ndimage.uniform_filter1d(paint, size=8, axis=1, mode="wrap")
        labels = drivable.astype(np.uint8)
        labels |= (paint >= MARKING_LABEL_COVER).astype(np.uint8) << 1
        self._label_table = labels.ravel()

    # -- frames --------------------------------------------------------------------------------------------

    def render(
        self, geometry: RouteGeometry, x: float, y: float, heading: float, cars: Iterable[Car] = ()
    ) -> np.ndarray:
        """One frame with the ego car at ``(x, y)`` facing ``heading``, and ``cars`` painted over the road."""
        return self._draw(geometry, x, y, heading, cars, labelled=False)[0]

    def render_labelled(
        self, geometry: RouteGeometry, x: float, y: float, heading: float, cars: Iterable[Car] = ()
    ) -> tuple[np.ndarray, SceneLabels]:
        """The frame :meth:`render` draws, plus what its pixels show (:class:`SceneLabels`)."""
        frame, labels = self._draw(geometry, x, y, heading, cars, labelled=True)
        assert labels is not None
        return frame, labels

    def _draw(
        self,
        geometry: RouteGeometry,
        x: float,
        y: float,
        heading: float,
        cars: Iterable[Car],
        labelled: bool,
    ) -> tuple[np.ndarray, SceneLabels | None]:
        look = self.appearance
        c, s = np.float32(math.cos(heading)), np.float32(math.sin(heading))
        wx = self._forward * c - self._left * s + np.float32(x)
        wy = self._forward * s + self._left * c + np.float32(y)
        along, lateral = geometry.frenet_grid(wx, wy)
        di = ((lateral + np.float32(self._d_max)) * np.float32(1 / self._d_step)).astype(np.int32)
        np.clip(di, 0, len(self._table) // self._n_s - 1, out=di)
        si = (along * np.float32(1 / self._s_step)).astype(np.int32) % self._n_s
        cell = di * self._n_s + si
        frame = np.take(self._table, cell, axis=0).reshape(self.size, self.size, 3)
        if self._textured:
            frame = self._texture(frame, cell, wx, wy)
        label_bits = np.take(self._label_table, cell).reshape(self.size, self.size) if labelled else None
        covered = np.zeros((self.size, self.size), dtype=bool) if labelled else None
        boxes: list[tuple[float, ...]] = []

        reach = (self.size * 1.5 * self.metres_per_px) ** 2  # squared distance beyond which a car is unseen
        # The shadows' offset in the image: the sun direction turned into the ego frame.
        sun_f = look.shadow_length * math.cos(look.sun - heading) / self.metres_per_px
        sun_l = look.shadow_length * math.sin(look.sun - heading) / self.metres_per_px
        placed = []
        for car in cars:
            dx, dy = car.x - x, car.y - y
            if dx * dx + dy * dy > reach:
                continue
            forward, left = dx * c + dy * s, -dx * s + dy * c
            row = self.ego_row - forward / self.metres_per_px
            col = self.ego_col - left / self.metres_per_px
            placed.append((row, col, car.heading - heading, car.length, car.width, car.colour, 0))
        placed.append((self.ego_row, self.ego_col, 0.0, *self._ego_size, look.ego, 1))
        if look.shadow > 0:  # shadows first, so no shadow darkens a car
            for row, col, rel, length, width, _, _ in placed:
                shade = self._car_sprite(row + sun_f, col + sun_l, rel, length, width, (0, 0, 0), False)
                _blend(frame, shade, look.shadow)
        for row, col, rel, length, width, colour, kind in placed:
            sprite = self._ego_sprite if kind == 1 else self._car_sprite(row, col, rel, length, width, colour)
            _blend(frame, sprite)
            if labelled and sprite is not None:
                rows, cols, alpha, _ = sprite
                covered[rows, cols] |= alpha[..., 0] > 0.5
                box = self._image_box(row, col, rel, length, width)
                if box is not None:
                    boxes.append((float(kind), *box))
        if self._lit:
            frame = np.clip(frame * self._light + 0.5, 0, 255).astype(np.uint8)
        if not labelled:
            return frame, None
        visible = ~covered
        labels = SceneLabels(
            drivable=(label_bits & 1).astype(bool) & visible,
            lanes=(label_bits & 2).astype(bool) & visible,
            boxes=np.array(boxes, dtype=np.float32).reshape(-1, 5),
        )
        return frame, labels

    def _texture(self, frame: np.ndarray, cell: np.ndarray, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
        """Scale each pixel by ``1 + amplitude(surface) * noise(world position)``: a world-fixed texture."""
        inv = np.float32(1 / self.appearance.texture_scale)
        tx = (wx * inv).astype(np.int32) % NOISE_TILE
        ty = (wy * inv).astype(np.int32) % NOISE_TILE
        noise = np.take(self._noise, ty * NOISE_TILE + tx)
        amp = np.take(self._texture_amp, np.take(self._surface, cell))
        scale = (1 + amp * noise).reshape(self.size, self.size, 1)
        return np.clip(frame * scale + 0.5, 0, 255).astype(np.uint8)

    def _image_box(
        self, row: float, col: float, rel_heading: float, length: float, width: float
    ) -> tuple[float, float, float, float] | None:
        """``(cx, cy, w, h)`` in [0, 1] of a car's axis-aligned image box clipped to the image, or None."""
        px = self.metres_per_px
        half_len, half_wid = length / 2 / px, width / 2 / px
        fr, fc = -math.cos(rel_heading), -math.sin(rel_heading)
        # Half extents of the rotated rectangle along the image axes.
        ext_r = abs(fr) * half_len + abs(fc) * half_wid
        ext_c = abs(fc) * half_len + abs(fr) * half_wid
        r0, r1 = max(row - ext_r, 0.0), min(row + ext_r, float(self.size))
        c0, c1 = max(col - ext_c, 0.0), min(col + ext_c, float(self.size))
        if r1 - r0 < 1.0 or c1 - c0 < 1.0:  # less than a pixel of it shows
            return None
        n = self.size
        return (c0 + c1) / 2 / n, (r0 + r1) / 2 / n, (c1 - c0) / n, (r1 - r0) / n

    def _car_sprite(
        self,
        row: float,
        col: float,
        rel_heading: float,
        length: float,
        width: float,
        colour: tuple[int, int, int],
        windscreen: bool = True,
    ) -> tuple[slice, slice, np.ndarray, np.ndarray] | None:
        """Coverage and colour of an oriented rectangle centred at image ``(row, col)``.

        ``rel_heading`` is the car's heading relative to the ego's (0 = pointing up the image); shadows are
        drawn with ``windscreen=False``.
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
        if windscreen:
            screen_from = 0.2 * half_len
            screen = (u > screen_from) & (u < screen_from + max(0.9 / px, 1.0)) & (np.abs(v) < half_wid - 0.5)
            rgb[screen] = self.appearance.windscreen
        return slice(r0, r1), slice(c0, c1), alpha[..., None], rgb


def _blend(
    frame: np.ndarray, sprite: tuple[slice, slice, np.ndarray, np.ndarray] | None, opacity: float = 1.0
) -> None:
    if sprite is None:
        return
    rows, cols, alpha, rgb = sprite
    if opacity != 1.0:
        alpha = alpha * np.float32(opacity)
    under = frame[rows, cols].astype(np.float32)
    frame[rows, cols] = (under + alpha * (rgb - under) + 0.5).astype(np.uint8)
