"""The ``bullet`` env's camera: a pybullet TinyRenderer (or EGL) world (DIRECT, headless) around the ego car.

One :class:`BulletRenderer` owns one pybullet client. Per frame it

1. streams the route's scene chunks (:mod:`offenc_bench_plugins.envs.bullet.scene`) in and out: a chunk
   whose bounding circle comes within ``view_distance`` of the camera, and is not wholly behind it, is a
   set of bodies in the world; others are removed. TinyRenderer transforms every triangle of every body
   on every frame, so a whole 2-3 km route in the world would cost several times the frame budget;
2. poses a pool of car bodies on the nearest visible vehicles (unused ones wait far beyond the far plane);
3. renders the first-person RGB and depth images;
4. paints the ground (:mod:`offenc_bench_plugins.envs.bullet.ground`) where nothing was drawn (depth
   1), and the background where the ground is not either: TinyRenderer has no sky. The background is a
   360 degree panorama (sky, clouds, hills on the horizon, ground below it) sliced at the ego's heading,
   one panorama column per image column; distant pixels fade into it (haze, then a fade over the last
   quarter of ``view_distance``), so chunks never pop in.

Colours come from one texture atlas per :class:`~offenc_bench_plugins.envs.bullet.look.Appearance`.
TinyRenderer cannot update a loaded texture and never frees one until ``resetSimulation``, so a new
look resets the world and loads its atlas afresh (with the ground's tables about 50-90 ms; the env
changes looks only at a reset); mesh visual shapes are cached until then.

With ``labels`` a frame also has the ``highway`` env's
:class:`~offenc_bench.route_env.topdown.SceneLabels`: drivable area and lane paint from the
painted ground where it is visible, vehicle boxes from the segmentation mask (per-pixel body ids; every
car is a body of its own).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import shutil
import sys
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image


@contextlib.contextmanager
def _silence_c_output() -> Iterator[None]:
    """Drop what C code prints meanwhile: pybullet prints its build time (stderr) on import and
    ``argv[0]=`` (stdout) on every DIRECT connection, which would litter the CLI's output and logs.
    Python exceptions still propagate (they are printed later, by whoever handles them)."""
    try:
        fds = [sys.stdout.fileno(), sys.stderr.fileno()]
        libc = ctypes.CDLL(None)
    except (AttributeError, OSError, ValueError):  # no real stdout (a notebook): nothing to hide
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "w") as null:
            for fd in fds:
                os.dup2(null.fileno(), fd)
        yield
    finally:
        libc.fflush(None)  # C's buffers may still hold the text: flush it into /dev/null, then restore
        for fd, copy in zip(fds, saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)


with _silence_c_output():
    import pybullet
    from pybullet_utils.bullet_client import BulletClient

from offenc_bench.route_env.road import RoadLayout
from offenc_bench.route_env.topdown import SceneLabels
from offenc_bench_plugins.envs.bullet.ground import GroundPainter
from offenc_bench_plugins.envs.bullet.look import PARKED, Appearance, paint_atlas, paint_background
from offenc_bench_plugins.envs.bullet.scene import PARTS, MeshBuilder, RouteScene, car_mesh

NEAR = 0.1  # m, the near clipping plane
CAMERA_FORWARD = 1.0  # m ahead of the car's centre: the windscreen
CAR_RADIUS = 3.0  # m, a bounding circle of a car's footprint
PARK = (0.0, 0.0, -1.0e5)  # where unused car bodies wait (far beyond any far plane)
#: Kinds of bodies in the segmentation lookup.
KIND_NONE, KIND_PROPS, KIND_CAR = 0, 1, 2
_PART_KIND = {"props": KIND_PROPS}


@dataclass(frozen=True)
class CarPose:
    """A vehicle to draw: centre ``(x, y)`` on the ground, heading (rad), RGB colour."""

    x: float
    y: float
    heading: float
    colour: tuple[int, int, int]


class BulletRenderer:
    """First-person camera on a pybullet TinyRenderer world; see the module docstring.

    Args:
        layout: the road's cross-section (for the painted ground).
        size: image height and width (px).
        fov: vertical (= horizontal) field of view (degrees).
        camera_height: camera height above the road (m).
        camera_pitch: how far the camera looks down (degrees; negative looks up).
        view_distance: far plane (m); chunks and cars beyond it are not in the world.
        pool: how many moving cars can be drawn at once (the nearest ones).
        renderer: ``"tiny"``, pybullet's TinyRenderer on this CPU core, or ``"egl"``, pybullet's EGL
            plugin (OpenGL on the GPU where its driver offers EGL; Mesa's llvmpipe on a machine without
            one). EGL ignores TinyRenderer's lighting arguments, so its frames differ slightly
            (:data:`EGL_TOLERANCE`); mesh bodies go through OBJ files there, because the plugin crashes
            on meshes given as arrays.
    """

    def __init__(
        self,
        layout: RoadLayout,
        size: int,
        fov: float,
        camera_height: float,
        camera_pitch: float,
        view_distance: float,
        pool: int = 16,
        renderer: str = "tiny",
    ) -> None:
        if renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {renderer!r}")
        self.renderer = renderer
        self.size, self.fov = int(size), float(fov)
        self.camera_height, self.camera_pitch = float(camera_height), float(camera_pitch)
        self.view_distance, self.pool_size = float(view_distance), int(pool)
        self.ground = GroundPainter(layout, size, fov, camera_height, camera_pitch, view_distance)
        with _silence_c_output():
            self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self._tmp = tempfile.mkdtemp(prefix="offenc-bullet-")
        self._finalizer = weakref.finalize(self, _shutdown, self.client, self._tmp)
        self._meshes = 0  # OBJ files written (EGL)
        if renderer == "egl":
            load_egl(self.client)
        self.projection = self.client.computeProjectionMatrixFOV(self.fov, 1.0, NEAR, self.view_distance)
        self.look: Appearance | None = None
        self.scene: RouteScene | None = None
        self._scene_key: object = None
        self._chunk_bodies: dict[int, list[int]] = {}
        self._shapes: dict[tuple, int] = {}
        self._kind = np.zeros(64, np.int8)
        self.drawn: np.ndarray | None = None
        self._pano_cols = max(round(self.size * 360.0 / self.fov), self.size)
        half = math.tan(math.radians(self.fov) / 2)
        # The view wedge's half angle, a little wider than the image so nothing is cut at its edges.
        wedge = math.atan(half) + math.radians(3.0)
        self._wedge_cos, self._wedge_sin = math.cos(wedge), math.sin(wedge)

    # -- world -----------------------------------------------------------------------------------------------

    def set_scene(self, key: object, scene: RouteScene, look: Appearance) -> None:
        """Use ``scene`` (identified by ``key``; its builder's geometry paints the ground) with ``look``;
        rebuilds the world only when the look changes."""
        if look != self.look:
            self._reset_world(look)
        if key != self._scene_key:
            for index in list(self._chunk_bodies):
                self._remove_chunk(index)
            self._scene_key, self.scene = key, scene

    def _reset_world(self, look: Appearance) -> None:
        c = self.client
        c.resetSimulation()
        self._chunk_bodies.clear()
        self._shapes.clear()
        self._kind[:] = KIND_NONE
        # TinyRenderer loads textures from files; BMP is the quickest to write and read.
        path = os.path.join(self._tmp, "atlas.bmp")
        Image.fromarray(paint_atlas(look)).save(path)
        self.texture = c.loadTexture(path)
        if self.renderer == "egl":  # the material the OBJ meshes name (the same atlas)
            with open(os.path.join(self._tmp, "atlas.mtl"), "w") as handle:
                handle.write("newmtl atlas\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd atlas.bmp\n")
        self.look = look
        shape = self._car_shape("car_paint")
        self._pool = [self._body(shape, KIND_CAR) for _ in range(self.pool_size)]
        self._pool_colour: list[tuple | None] = [None] * self.pool_size
        for body in self._pool:
            c.resetBasePositionAndOrientation(body, PARK, (0, 0, 0, 1))
        self.ground.set_look(look)
        pano = paint_background(look, self.size, self.fov, self.camera_pitch, self._pano_cols)
        self.background = np.concatenate([pano, pano[:, : self.size]], axis=1)  # wraps around
        self._static_fade = self._fade(self.ground.distance.ravel())  # inf (the sky): 1
        self._ground_buffer = np.zeros((self.size * self.size, 3), np.uint8)
        light = np.asarray(look.light_direction, float)
        self._light = {
            "lightDirection": (light / np.linalg.norm(light)).tolist(),
            "lightColor": list(look.light_colour),
            "lightAmbientCoeff": look.ambient,
            "lightDiffuseCoeff": look.diffuse,
            "lightSpecularCoeff": look.specular,
        }

    def _car_shape(self, paint: str) -> int:
        key = ("car", paint)
        if key not in self._shapes:
            mesh = MeshBuilder()
            car_mesh(mesh, paint=paint)
            self._shapes[key] = self._mesh_shape(mesh.arrays())
        return self._shapes[key]

    def _mesh_shape(self, arrays: dict[str, list]) -> int:
        """A mesh visual shape: from the arrays (TinyRenderer), or from an OBJ file of them (EGL)."""
        if self.renderer == "tiny":
            return self.client.createVisualShape(pybullet.GEOM_MESH, **arrays)
        self._meshes += 1
        path = os.path.join(self._tmp, f"mesh-{self._meshes}.obj")
        write_obj(path, arrays, material="atlas.mtl")
        return self.client.createVisualShape(pybullet.GEOM_MESH, fileName=path)

    def _body(self, shape: int, kind: int, position=(0.0, 0.0, 0.0), orientation=(0, 0, 0, 1)) -> int:
        body = self.client.createMultiBody(
            baseVisualShapeIndex=shape, basePosition=position, baseOrientation=orientation
        )
        self.client.changeVisualShape(body, -1, textureUniqueId=self.texture)
        if body >= len(self._kind):
            self._kind = np.concatenate([self._kind, np.zeros(body + 64 - len(self._kind), np.int8)])
        self._kind[body] = kind
        return body

    def _add_chunk(self, index: int) -> None:
        chunk = self.scene.chunk(index)
        bodies = []
        for part in PARTS:
            mesh = chunk.meshes[part]
            if not len(mesh):
                continue
            key = (self._scene_key, index, part)
            if key not in self._shapes:
                self._shapes[key] = self._mesh_shape(mesh.arrays())
            bodies.append(self._body(self._shapes[key], _PART_KIND[part]))
        for x, y, heading, paint in chunk.parked:
            orientation = (0.0, 0.0, math.sin(heading / 2), math.cos(heading / 2))
            bodies.append(self._body(self._car_shape(PARKED[paint]), KIND_CAR, (x, y, 0.0), orientation))
        self._chunk_bodies[index] = bodies

    def _remove_chunk(self, index: int) -> None:
        for body in self._chunk_bodies.pop(index):
            self.client.removeBody(body)
            self._kind[body] = KIND_NONE

    def _stream(self, x: float, y: float, heading: float) -> None:
        """Chunks whose bounding circle meets the camera's view wedge are in the world; others are not."""
        scene = self.scene

        def visible() -> np.ndarray:
            return np.flatnonzero(self._in_view(scene.centres, scene.radii, x, y, heading))

        candidates = visible()
        if not all(scene.is_built(int(i)) for i in candidates):
            for i in candidates:
                scene.chunk(int(i))  # exact bounds replace the conservative ones
            candidates = visible()
        wanted = set(candidates.tolist())
        for index in [i for i in self._chunk_bodies if i not in wanted]:
            self._remove_chunk(index)
        for index in sorted(wanted - self._chunk_bodies.keys()):
            self._add_chunk(index)

    def _in_view(
        self, centres: np.ndarray, radii: np.ndarray, x: float, y: float, heading: float
    ) -> np.ndarray:
        """Which circles ``(N, 2)``, ``(N,)`` meet the horizontal view wedge (apex at ``(x, y)``) in reach."""
        rel = centres - (x, y)
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        ahead = rel[:, 0] * cos_h + rel[:, 1] * sin_h
        side = np.abs(rel[:, 1] * cos_h - rel[:, 0] * sin_h)
        distance = np.hypot(ahead, side)
        # Distance from the centre to the nearer edge ray of the wedge (<= 0 inside it).
        outside = side * self._wedge_cos - ahead * self._wedge_sin
        along = ahead * self._wedge_cos + side * self._wedge_sin
        to_wedge = np.where(outside <= 0, 0.0, np.where(along >= 0, outside, distance))
        return (to_wedge < radii) & (distance - radii < self.view_distance)

    # -- frames ----------------------------------------------------------------------------------------------

    def render(
        self, x: float, y: float, heading: float, cars: Sequence[CarPose], labels: bool = False
    ) -> tuple[np.ndarray, SceneLabels | None]:
        """The RGB frame ``(size, size, 3)`` uint8 from a car at ``(x, y)`` facing ``heading``.

        ``cars`` are the other moving vehicles (the nearest :attr:`pool_size` in view are drawn). With
        ``labels`` also the frame's :class:`SceneLabels`, else None.
        """
        c = self.client
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        eye_x, eye_y = x + CAMERA_FORWARD * cos_h, y + CAMERA_FORWARD * sin_h
        self._stream(eye_x, eye_y, heading)
        self._place_cars(eye_x, eye_y, heading, cars)
        pitch = math.radians(self.camera_pitch)
        eye = (eye_x, eye_y, self.camera_height)
        target = (
            eye_x + math.cos(pitch) * cos_h,
            eye_y + math.cos(pitch) * sin_h,
            self.camera_height - math.sin(pitch),
        )
        view = c.computeViewMatrix(eye, target, (0.0, 0.0, 1.0))
        flags = 0 if labels else pybullet.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth, seg = c.getCameraImage(
            self.size,
            self.size,
            view,
            self.projection,
            renderer=pybullet.ER_TINY_RENDERER if self.renderer == "tiny" else pybullet.ER_BULLET_HARDWARE_OPENGL,
            flags=flags,
            **self._light,
        )
        rgba = np.asarray(rgba, np.uint8).reshape(self.size, self.size, 4)
        depth = np.asarray(depth, np.float32).reshape(self.size, self.size)
        self.drawn = drawn = depth < 1.0  # what TinyRenderer drew (the rest is ground or sky)
        geometry = self.scene.builder.g
        ground, bits = self.ground.paint(geometry, eye_x, eye_y, heading, labels)
        frame = self._composite(rgba[:, :, :3], depth, drawn, ground, heading)
        if not labels:
            return frame, None
        seg = np.asarray(seg, np.int32).reshape(self.size, self.size)
        return frame, self._labels(seg, drawn, bits)

    def _place_cars(self, ex: float, ey: float, heading: float, cars: Sequence[CarPose]) -> None:
        c = self.client
        chosen: list[CarPose] = []
        if cars:
            centres = np.array([(car.x, car.y) for car in cars])
            seen = self._in_view(centres, np.full(len(cars), CAR_RADIUS), ex, ey, heading)
            order = np.argsort(np.hypot(centres[:, 0] - ex, centres[:, 1] - ey))
            chosen = [cars[i] for i in order if seen[i]][: self.pool_size]
        for k, body in enumerate(self._pool):
            if k < len(chosen):
                car = chosen[k]
                orientation = (0.0, 0.0, math.sin(car.heading / 2), math.cos(car.heading / 2))
                c.resetBasePositionAndOrientation(body, (car.x, car.y, 0.0), orientation)
                if self._pool_colour[k] != car.colour:
                    c.changeVisualShape(body, -1, rgbaColor=[v / 255 for v in car.colour] + [1.0])
                    self._pool_colour[k] = car.colour
            elif self._pool_colour[k] != "idle":
                c.resetBasePositionAndOrientation(body, PARK, (0, 0, 0, 1))
                self._pool_colour[k] = "idle"

    def _composite(
        self, rgb: np.ndarray, depth: np.ndarray, drawn: np.ndarray, ground: np.ndarray, heading: float
    ) -> np.ndarray:
        """TinyRenderer's pixels, the painted ground where it drew nothing, the background where neither;
        distant pixels fade into the background (haze, and a full fade at ``view_distance``)."""
        size = self.size
        # The panorama has one column per image column's angle, so the view is a slice of it.
        left_edge = heading + math.radians(self.fov) / 2
        start = round(-left_edge / (2 * math.pi) * self._pano_cols) % self._pano_cols
        background = self.background[:, start : start + size].reshape(-1, 3).astype(np.float32)
        self._ground_buffer[self.ground.index] = ground
        flat_drawn = drawn.ravel()
        colour = np.where(flat_drawn[:, None], rgb.reshape(-1, 3), self._ground_buffer).astype(np.float32)
        far, near = self.view_distance, NEAR
        distance = far * near / (far - (far - near) * depth.ravel())  # depth buffer -> metres
        # The ground's (and the sky's) fade never changes: each pixel always sees the same distance.
        fade = np.where(flat_drawn, self._fade(distance), self._static_fade)
        colour += (background - colour) * fade[:, None]
        return colour.astype(np.uint8).reshape(size, size, 3)

    def _fade(self, distance: np.ndarray) -> np.ndarray:
        """How much of the background shows through at ``distance`` (m): haze, then the far-end fade."""
        fade = np.clip((distance - 0.75 * self.view_distance) * (4.0 / self.view_distance), 0.0, 1.0)
        if self.look.haze > 0:
            fade = np.maximum(fade, 0.85 * (1 - np.exp2(-distance / self.look.haze)))
        return fade.astype(np.float32)

    def _labels(self, seg: np.ndarray, drawn: np.ndarray, bits: np.ndarray) -> SceneLabels:
        """Drivable area and lane paint from the visible ground pixels; boxes of the visible cars."""
        size = self.size
        ground_bits = np.zeros(size * size, np.uint8)
        index = self.ground.index
        ground_bits[index] = bits
        ground_bits = ground_bits.reshape(size, size) * ~drawn
        ids = np.where(seg >= 0, seg & 0xFFFFFF, 0)
        ids = np.minimum(ids, len(self._kind) - 1)
        kind = np.where(seg >= 0, self._kind[ids], KIND_NONE)
        boxes = []
        for body in np.unique(ids[kind == KIND_CAR]):
            rows, cols = np.nonzero((ids == body) & (kind == KIND_CAR))
            r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
            boxes.append(
                [0.0, (c0 + c1) / 2 / size, (r0 + r1) / 2 / size, (c1 - c0) / size, (r1 - r0) / size]
            )
        return SceneLabels(
            drivable=(ground_bits & 1).astype(bool),
            lanes=(ground_bits & 2).astype(bool),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 5),
        )

    def close(self) -> None:
        """Disconnect the pybullet client and delete the texture folder."""
        self._finalizer()


#: How far an EGL frame may differ from TinyRenderer's: the mean absolute difference per channel (0-255
#: levels) and the share of pixels whose largest channel difference exceeds 32 levels. Measured on 18
#: frames of routes 31, 35 and 46 at 64 px under Mesa's llvmpipe: 6.3 and 9.1% (EGL filters the atlas'
#: texture, TinyRenderer samples its nearest texel, and EGL ignores TinyRenderer's light arguments).
EGL_TOLERANCE = {"mean_abs": 10.0, "share_over_32": 0.15}


def egl_plugin() -> str | None:
    """The path of pybullet's EGL renderer plugin, or None where this pybullet has none."""
    import importlib.util

    spec = importlib.util.find_spec("eglRenderer")
    return spec.origin if spec is not None else None


def load_egl(client: BulletClient) -> None:
    """Load the EGL plugin into ``client``; a plugin that does not load is an error that says what to do."""
    path = egl_plugin()
    with _silence_c_output():
        plugin = client.loadPlugin(path, "_eglRendererPlugin") if path else -1
    if plugin < 0:
        raise RuntimeError("bullet env option renderer: 'egl', but pybullet's EGL plugin did not load "
                           f"({path or 'this pybullet has no eglRenderer module'}); use renderer: 'tiny', or "
                           "'auto' (EGL only where an NVIDIA GPU is)")


def resolve_renderer(choice: str) -> str:
    """``auto``: EGL where an NVIDIA GPU's device file and pybullet's EGL plugin exist, TinyRenderer
    elsewhere; ``tiny`` and ``egl`` as given."""
    if choice != "auto":
        return choice
    import glob

    return "egl" if glob.glob("/dev/nvidia[0-9]*") and egl_plugin() else "tiny"


def write_obj(path: str, arrays: dict[str, list], material: str | None = None) -> None:
    """A mesh's vertices, texture coordinates, normals and triangles as a Wavefront OBJ file (one index per
    vertex for all three, as pybullet's arrays have), textured by ``material``'s first material (EGL takes
    a mesh's texture from its OBJ material, not from ``changeVisualShape``)."""
    lines = [f"mtllib {material}", "usemtl atlas"] if material else []
    lines += [f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in arrays["vertices"]]
    lines += [f"vt {u:.6g} {v:.6g}" for u, v in arrays["uvs"]]
    lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in arrays["normals"]]
    indices = arrays["indices"]
    for i in range(0, len(indices), 3):
        a, b, c = (k + 1 for k in indices[i:i + 3])
        lines.append(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}")
    with open(path, "w") as handle:
        handle.write("\n".join(lines) + "\n")


def _shutdown(client: BulletClient, folder: str) -> None:
    with contextlib.suppress(pybullet.error):  # already disconnected: nothing left to free
        client.disconnect()
    shutil.rmtree(folder, ignore_errors=True)
