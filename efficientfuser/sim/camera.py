"""The rig's cameras in the embedded simulator: pinhole pictures of a flat world.

Geometry (``efficientfuser.rig.CameraSpec``: W x H pixels, horizontal field of view F, mount
x, y, z in the vehicle frame, pitch 0). The focal length is f = (W / 2) / tan(F / 2) pixels
and the principal point the image centre, so a point d m ahead of the camera, r m to its right
and u m above it lands at column W / 2 + f r / d and row H / 2 - f u / d; the horizon is row
H / 2. Every pixel below it sees one fixed ground point, (d, r) = (z f / (row - H / 2),
(col - W / 2) d / f), so the ground of a frame is one gather from the road raster at those
points turned by the ego's heading.

Distance-aware sampling: a pixel covers ``d / f`` m across and ``d^2 / (z f)`` m along the
road; it reads the raster level (the road drawn at ``sim.camera.ground_ppm``, then halved
``ground_levels - 1`` times by 2 x 2 averaging) whose cell is at least that large, so far lane
markings blend into the road instead of flickering from frame to frame.

On the ground: the sky (a gradient) above the horizon, the haze beyond
``sim.camera.max_range_m`` and a fog towards it over ``sim.camera.fog_m``; then every box in view,
farthest first (painter's order), each drawn as its faces towards the camera (shaded by the
town's sun): the other cars, the traffic lights' poles and heads, the roadside buildings and
trees. A head's face towards its approach is lit in the light's colour and ignores the fog.
The sky, the haze, the sun and the ground's colours are the town's (``RoadMap.look``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw

from efficientfuser.config.sim import CameraParams
from efficientfuser.rig import CameraSpec
from efficientfuser.sim.topdown import get_raster
from efficientfuser.sim.town_look import Scenery, TownLook

CAR = np.array([200.0, 170.0, 40.0])
CAR_CRASHED = np.array([210.0, 50.0, 40.0])
POLE = np.array([70.0, 70.0, 74.0])
HOUSING = np.array([30.0, 30.0, 32.0])
LAMP = {"red": (255, 40, 30), "yellow": (255, 200, 20), "green": (40, 235, 90)}
DIFFUSE = 0.45  # the sun's share of a face's light (the rest: the look's ambient)
VISOR_DEG = 50.0

# corners 0-3 the bottom (front-left, front-right, back-right, back-left), 4-7 the top
FACES = ((4, 5, 6, 7), (3, 2, 1, 0), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


@dataclass
class Box:
    """A box standing on the ground plane or above it: centre (x, y) in highway-env's world
    frame, ``heading`` of its length axis, ``z0`` .. ``z1`` its bottom and top heights;
    ``lit`` = (face index, RGB): that face glows in that colour."""

    center: np.ndarray
    heading: float
    length: float
    width: float
    z0: float
    z1: float
    color: np.ndarray
    lit: tuple | None = None

    def corners(self) -> np.ndarray:
        """(8, 3) world corners (x, y, up)."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        f = np.array([c, s]) * self.length / 2
        r = np.array([-s, c]) * self.width / 2
        base = np.array([self.center + f - r, self.center + f + r, self.center - f + r, self.center - f - r])
        return np.concatenate([np.c_[base, np.full(4, self.z0)], np.c_[base, np.full(4, self.z1)]])


class GroundPyramid:
    """The road raster (``sim.topdown.RoadRaster``) at ``ppm`` and its 2 x 2 averaged halvings."""

    def __init__(self, raster, levels: int) -> None:
        self.x0, self.y0, self.ppm, self.look = raster.x0, raster.y0, raster.ppm, raster.look
        self.levels = [raster.image]
        for _ in range(levels - 1):
            im = self.levels[-1].astype(np.float32)
            h, w = im.shape[0] // 2 * 2, im.shape[1] // 2 * 2
            im = im[:h, :w]
            half = (im[0::2, 0::2] + im[1::2, 0::2] + im[0::2, 1::2] + im[1::2, 1::2]) / 4
            self.levels.append(np.round(half).astype(np.uint8))


@lru_cache(maxsize=16)  # every map of the towns (data collection drives them all in turn)
def get_pyramid(map_name: str, ppm: float, levels: int) -> GroundPyramid:
    return GroundPyramid(get_raster(map_name, ppm, details=True), levels)


class CameraView:
    """One camera of the rig over the simulator's world; ``render(...)`` -> (H, W, 3) uint8."""

    def __init__(self, spec: CameraSpec, params: CameraParams) -> None:
        self.spec, self.params = spec, params
        h, w, f, z = spec.height, spec.width, spec.focal_px, spec.z
        self.h, self.w, self.f = h, w, f
        self._backgrounds: dict[TownLook, np.ndarray] = {}
        rows = np.arange(h) + 0.5 - h / 2  # (H,) below horizon > 0
        cols = np.arange(w) + 0.5 - w / 2  # (W,)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        with np.errstate(divide="ignore"):
            depth = np.where(rr > 0, z * f / rr, np.inf)  # (H, W) metres ahead
        ground = depth <= params.max_range_m
        self.pix = np.nonzero(ground.ravel())[0]  # ground pixels, flat
        d = depth.ravel()[self.pix]
        self.fwd = spec.x + d  # vehicle frame, m
        self.right = spec.y + cc.ravel()[self.pix] * d / f
        self.fog = (1.0 - np.exp(-d / params.fog_m))[:, None]  # (N, 1)
        footprint = np.maximum(d / f, d * d / (z * f))  # m a pixel spans
        level = np.ceil(np.log2(np.maximum(footprint * params.ground_ppm, 1.0)))
        level = np.clip(level, 0, params.ground_levels - 1).astype(int)
        self.by_level = [np.nonzero(level == k)[0] for k in range(params.ground_levels)]  # into pix

    def background(self, look: TownLook) -> np.ndarray:
        """(H, W, 3) float: the look's sky gradient above the horizon, its haze below."""
        if look not in self._backgrounds:
            h, w = self.h, self.w
            t = np.clip((np.arange(h) + 0.5) / (h / 2), 0.0, 1.0)[:, None]  # 0 top .. 1 horizon
            sky = np.asarray(look.sky_top, float) * (1 - t) + np.asarray(look.sky_horizon, float) * t
            image = np.broadcast_to(sky[:, None, :], (h, w, 3)).copy()
            image[np.arange(h) + 0.5 - h / 2 > 0] = look.haze
            self._backgrounds[look] = image
        return self._backgrounds[look]

    # -- projection
    def to_camera(self, pts: np.ndarray, ego_xy, heading: float) -> np.ndarray:
        """World points (N, 3) (x, y, up) -> camera frame (N, 3): ahead, right, up (metres)."""
        d = pts[:, :2] - np.asarray(ego_xy, dtype=float)
        c, s = np.cos(heading), np.sin(heading)
        fwd = d[:, 0] * c + d[:, 1] * s - self.spec.x
        right = -d[:, 0] * s + d[:, 1] * c - self.spec.y
        return np.stack([fwd, right, pts[:, 2] - self.spec.z], axis=1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) with ahead > 0 -> (N, 2) pixel (col, row)."""
        return np.stack(
            [self.w / 2 + self.f * cam[:, 1] / cam[:, 0], self.h / 2 - self.f * cam[:, 2] / cam[:, 0]], axis=1
        )

    # -- drawing
    def render(self, pyramid: GroundPyramid, ego_xy, heading: float, boxes: list[Box]) -> np.ndarray:
        look = pyramid.look
        haze = np.asarray(look.haze, dtype=float)
        img = self.background(look).copy()
        flat = img.reshape(-1, 3)
        flat[self.pix] = self._ground(pyramid, ego_xy, heading) * (1 - self.fog) + haze * self.fog
        img = np.clip(img, 0, 255).astype(np.uint8)
        if not boxes:
            return img
        centres = self.to_camera(np.array([[*b.center, (b.z0 + b.z1) / 2] for b in boxes]), ego_xy, heading)
        dists = np.linalg.norm(centres, axis=1)
        reach = np.array([max(b.length, b.width) for b in boxes])
        keep = (dists <= self.params.max_range_m) & (centres[:, 0] > -reach)
        visible = [(float(dists[i]), boxes[i]) for i in np.nonzero(keep)[0]]
        if not visible:
            return img
        canvas = Image.fromarray(img)
        draw = ImageDraw.Draw(canvas)
        eye = self.eye(ego_xy, heading)
        for dist, box in sorted(visible, key=lambda item: -item[0]):
            self._draw_box(draw, box, dist, ego_xy, heading, eye, look)
        return np.asarray(canvas).copy()

    def _ground(self, pyramid: GroundPyramid, ego_xy, heading: float) -> np.ndarray:
        c, s = np.cos(heading), np.sin(heading)
        wx = ego_xy[0] + self.fwd * c - self.right * s
        wy = ego_xy[1] + self.fwd * s + self.right * c
        out = np.empty((len(self.pix), 3), dtype=np.float32)
        for k, (image, sel) in enumerate(zip(pyramid.levels, self.by_level)):
            if not len(sel):
                continue
            ppm = pyramid.ppm / (1 << k)
            ci = np.clip(((wx[sel] - pyramid.x0) * ppm).astype(np.int64), 0, image.shape[1] - 1)
            ri = np.clip(((wy[sel] - pyramid.y0) * ppm).astype(np.int64), 0, image.shape[0] - 1)
            out[sel] = image[ri, ci]
        return out

    def eye(self, ego_xy, heading: float) -> np.ndarray:
        """The camera's position in the world (x, y, up)."""
        c, s = np.cos(heading), np.sin(heading)
        return np.array(
            [ego_xy[0] + c * self.spec.x - s * self.spec.y, ego_xy[1] + s * self.spec.x + c * self.spec.y, self.spec.z]
        )

    def _draw_box(
        self, draw: ImageDraw.ImageDraw, box: Box, dist: float, ego_xy, heading: float, eye: np.ndarray, look: TownLook
    ) -> None:
        world = box.corners()  # (8, 3)
        cam = self.to_camera(world, ego_xy, heading)  # (8, 3)
        near = self.params.near_m
        ahead = cam[:, 0] >= near
        if not ahead.any():
            return
        px = self.project(np.where(ahead[:, None], cam, [1.0, 0.0, 0.0]))
        if ahead.all() and (
            px[:, 0].max() < 0 or px[:, 0].min() > self.w or px[:, 1].max() < 0 or px[:, 1].min() > self.h
        ):
            return  # outside the picture
        normals, centres = box_faces(box)  # (6, 3) each
        facing = ((eye - centres) * normals).sum(1) > 0
        fog = 1.0 - np.exp(-dist / self.params.fog_m)
        shade = look.ambient + DIFFUSE * np.maximum(normals @ look.sun_direction, 0.0)
        haze = np.asarray(look.haze, dtype=float)
        for k in np.nonzero(facing)[0]:
            idx = list(FACES[k])
            if ahead[idx].all():
                poly = px[idx]
            else:
                cut = clip_near(cam[idx], near)
                if len(cut) < 3:
                    continue
                poly = self.project(cut)
            if box.lit is not None and box.lit[0] == k and _in_visor(normals[k], eye - centres[k]):
                color = tuple(int(v) for v in box.lit[1])
            else:
                color = tuple(int(v) for v in np.clip(box.color * shade[k] * (1 - fog) + haze * fog, 0, 255))
            draw.polygon([(float(x), float(y)) for x, y in poly], fill=color)


def _in_visor(normal: np.ndarray, to_eye: np.ndarray) -> bool:
    """A lamp is seen lit only within VISOR_DEG of straight on (a signal's visor hides it from
    the crossing roads)."""
    return float(normal @ to_eye) >= np.cos(np.radians(VISOR_DEG)) * float(np.linalg.norm(to_eye))


def box_faces(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """The outward normals (6, 3) and centres (6, 3) of ``box``'s faces, in FACES' order: top,
    bottom, front, right, back, left."""
    c, s = np.cos(box.heading), np.sin(box.heading)
    f, r, up = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    normals = np.stack([up, -up, f, r, -f, -r])
    half = np.array([(box.z1 - box.z0) / 2] * 2 + [box.length / 2, box.width / 2] * 2)[:, None]
    centre = np.array([box.center[0], box.center[1], (box.z0 + box.z1) / 2])
    return normals, centre + normals * half


def clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """A camera-frame polygon (N, 3) cut to the part at least ``near`` m ahead (Sutherland-
    Hodgman against one plane)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[0] >= near, b[0] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[0]) / (b[0] - a[0])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


# -- what is drawn -------------------------------------------------------------------------------
def vehicle_box(vehicle, params: CameraParams) -> Box:
    color = CAR_CRASHED if vehicle.crashed else CAR
    return Box(
        np.asarray(vehicle.position, dtype=float),
        float(vehicle.heading),
        float(vehicle.LENGTH),
        float(vehicle.WIDTH),
        0.0,
        params.car_height_m,
        color,
    )


POLE_WIDTH_M, HEAD_DEPTH_M = 0.25, 0.4


def scenery_boxes(scenery: list[Scenery]) -> list[Box]:
    """The town's roadside objects as boxes."""
    return [
        Box(np.asarray(s.center, dtype=float), s.heading, s.length, s.width, s.z0, s.z1, np.asarray(s.color, float))
        for s in scenery
    ]


def light_boxes(stop, state: str, lights) -> list[Box]:
    """A signal's pole and head (``sim.lights`` sizes) at ``stop.pole``; the head's face towards
    the approach lit in ``state``'s colour."""
    half = lights.head_size_m / 2
    pole = Box(stop.pole, stop.heading, POLE_WIDTH_M, POLE_WIDTH_M, 0.0, lights.head_height_m - half, POLE)
    # the head's length axis along the approach's travel: its back face (index 4, corners 2-3)
    # faces the oncoming cars
    head = Box(
        stop.pole,
        stop.heading,
        HEAD_DEPTH_M,
        lights.head_size_m,
        lights.head_height_m - half,
        lights.head_height_m + half,
        HOUSING,
        lit=(4, LAMP[state]),
    )
    return [pole, head]
