"""Drawing a :class:`View` through the pinhole camera: painter's algorithm with PIL.

Ground shapes (roads, kerbs, markings) lie in the plane ``z = 0`` and are drawn in the
order given, later over earlier. Objects (vehicles, pedestrians, poles) are drawn far to near
after the ground; an object is a few boxes (a car's body, then its cabin on top, then its
lamps) drawn layer by layer, and each box draws only its faces turned towards the camera,
shaded by a directional sun plus ambient light. Rendering at ``supersample`` times the resolution
and averaging blocks of pixels anti-aliases thin lane markings.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw

from .camera import CameraConfig, PinholeCamera

Colour = tuple[int, int, int]


@dataclass
class Solid:
    """A box standing on (or above) the ground: ``(x, y, heading, length, width)`` from ``z0`` to ``z1``."""

    box: tuple[float, float, float, float, float]
    z0: float
    z1: float
    colour: Colour
    emissive: bool = False  # lamps: drawn at full colour, unshaded
    layer: int = 0  # within an object, lower layers first; one layer's solids far to near
    mount: float | None = None  # direction (from the heading) of the face it sits on: hidden when
    # that face turns away from the camera (a car's headlights seen from behind)


@dataclass
class View:
    """Everything the camera sees, in the ego frame."""

    sky_zenith: Colour = (110, 160, 220)
    sky_horizon: Colour = (200, 215, 230)
    ground: Colour = (90, 110, 70)
    polygons: list[tuple[np.ndarray, Colour]] = field(
        default_factory=list
    )  # (V, 2) ground polygons, in order
    quads: list[tuple[np.ndarray, Colour]] = field(default_factory=list)  # (Q, 4, 2) small ground shapes
    objects: list[list[Solid]] = field(default_factory=list)  # each drawn as a unit, far to near
    sun: tuple[float, float, float] = (0.4, 0.3, 0.85)  # unit vector towards the sun
    ambient: float = 0.45  # light reaching faces turned away from the sun
    exposure: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gain applied to the image


# Box corner order: bottom front-left, rear-left, rear-right, front-right, then the same on top.
_ALONG = np.array([0.5, -0.5, -0.5, 0.5] * 2)
_ACROSS = np.array([0.5, 0.5, -0.5, -0.5] * 2)
_TOP = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=bool)
# Faces as corner indices (left, rear, right, front sides, then the top); each side's outward
# normal is at this angle from the heading.
_FACES = np.array([(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7)])
_SIDE_ANGLES = np.array([math.pi / 2, math.pi, -math.pi / 2, 0.0])


def solid_faces(solids: list[Solid]) -> tuple[np.ndarray, np.ndarray]:
    """Face polygons ``(S, 5, 4, 3)`` and outward unit normals ``(S, 5, 3)`` of boxes."""
    box = np.array([solid.box for solid in solids], dtype=np.float64)  # (S, 5)
    z = np.array([(solid.z0, solid.z1) for solid in solids], dtype=np.float64)  # (S, 2)
    c, s = np.cos(box[:, 2:3]), np.sin(box[:, 2:3])
    along, across = box[:, 3:4] * _ALONG, box[:, 4:5] * _ACROSS  # (S, 8)
    px = box[:, 0:1] + along * c - across * s
    py = box[:, 1:2] + along * s + across * c
    pz = np.where(_TOP, z[:, 1:2], z[:, 0:1])
    corners = np.stack([px, py, pz], axis=-1)  # (S, 8, 3)
    angles = box[:, 2:3] + _SIDE_ANGLES  # (S, 4)
    sides = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=-1)
    top = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (len(solids), 1, 3))
    return corners[:, _FACES], np.concatenate([sides, top], axis=1)


class Renderer:
    """Draws views for one camera; reuse it across scenes to skip the set-up."""

    def __init__(self, camera: CameraConfig, supersample: int = 1) -> None:
        self.output_size = (camera.width, camera.height)
        self.supersample = supersample
        big = dataclasses.replace(
            camera, width=camera.width * supersample, height=camera.height * supersample
        )
        self.camera = PinholeCamera(big)
        self.size = (big.width, big.height)

    # ------------------------------------------------------------------ pieces
    def _background(self, view: View) -> Image.Image:
        width, height = self.size
        horizon = self.camera.horizon_row()
        rows = np.arange(height) + 0.5
        # Sky fades from the zenith colour at the top to the horizon colour at the horizon.
        t = np.clip(rows / max(horizon, 1.0), 0.0, 1.0)[:, None]
        sky = (1 - t) * np.array(view.sky_zenith) + t * np.array(view.sky_horizon)
        column = np.where((rows < horizon)[:, None], sky, np.array(view.ground, dtype=np.float64))
        # One pixel wide, stretched sideways: far cheaper than filling the full array.
        strip = Image.fromarray(np.ascontiguousarray(column[:, None, :].astype(np.uint8)), "RGB")
        return strip.resize((width, height), Image.Resampling.NEAREST)

    def _polygon(self, draw: ImageDraw.ImageDraw, points3: np.ndarray, colour: Colour) -> None:
        uv = self.camera.clip_project(points3)
        if uv is None:
            return
        width, height = self.size
        if uv[:, 0].max() < 0 or uv[:, 0].min() > width or uv[:, 1].min() > height or uv[:, 1].max() < 0:
            return
        # PIL puts pixel centres on integer coordinates; ours are at +0.5.
        draw.polygon((uv - 0.5).ravel().tolist(), fill=colour)

    def _ground(self, draw: ImageDraw.ImageDraw, polygon: np.ndarray, colour: Colour) -> None:
        points3 = np.concatenate([polygon, np.zeros((len(polygon), 1))], axis=1)
        self._polygon(draw, points3, colour)

    def _quads(self, draw: ImageDraw.ImageDraw, quads: np.ndarray, colour: Colour) -> None:
        if len(quads) == 0:
            return
        points3 = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], axis=2)  # (Q, 4, 3)
        uv, depth = self.camera.project(points3)
        near = self.camera.config.near
        front = (depth >= near).all(axis=1)
        width, height = self.size
        visible = (uv[..., 0].max(1) >= 0) & (uv[..., 0].min(1) <= width) & (uv[..., 1].min(1) <= height)
        for q in np.nonzero(front & visible)[0]:
            draw.polygon((uv[q] - 0.5).ravel().tolist(), fill=colour)
        for q in np.nonzero(~front & (depth >= near).any(axis=1))[0]:
            self._polygon(draw, points3[q], colour)

    def _arrange(self, obj: list[Solid]) -> list[Solid]:
        """An object's solids in drawing order: by layer, far to near within a layer, without
        those fixed on a face turned away from the camera."""
        eye = self.camera.position
        keep = []
        for index, solid in enumerate(obj):
            x, y, heading = solid.box[:3]
            if solid.mount is not None:
                angle = heading + solid.mount
                if (eye[0] - x) * math.cos(angle) + (eye[1] - y) * math.sin(angle) <= 0.0:
                    continue
            keep.append((solid.layer, -((x - eye[0]) ** 2 + (y - eye[1]) ** 2), index, solid))
        return [item[-1] for item in sorted(keep)]

    def _solids(self, draw: ImageDraw.ImageDraw, solids: list[Solid], view: View) -> None:
        """Draw boxes in order, each face turned towards the camera shaded by the sun."""
        faces, normals = solid_faces(solids)  # (S, 5, 4, 3), (S, 5, 3)
        eye = self.camera.position
        centers = faces.mean(axis=2)
        visible = np.einsum("sfk,sfk->sf", eye - centers, normals) > 0.0  # (S, 5)
        light = np.clip(normals @ np.asarray(view.sun), 0.0, None)
        shade = view.ambient + (1.0 - view.ambient) * light  # (S, 5)
        colours = np.array([solid.colour for solid in solids], dtype=np.float64)  # (S, 3)
        emissive = np.array([solid.emissive for solid in solids])
        shade[emissive] = 1.0
        fills = (colours[:, None, :] * shade[..., None]).astype(int)  # (S, 5, 3)
        uv, depth = self.camera.project(faces)  # (S, 5, 4, 2), (S, 5, 4)
        near = self.camera.config.near
        front = (depth >= near).all(axis=-1)
        any_front = (depth >= near).any(axis=-1)
        width, height = self.size
        inside = (uv[..., 0].max(-1) >= 0) & (uv[..., 0].min(-1) <= width) & (uv[..., 1].min(-1) <= height)
        for index, face in zip(*np.nonzero(visible & any_front & (inside | ~front))):
            fill = tuple(fills[index, face].tolist())
            if front[index, face]:
                draw.polygon((uv[index, face] - 0.5).ravel().tolist(), fill=fill)
            else:
                self._polygon(draw, faces[index, face], fill)

    # ------------------------------------------------------------------ the image
    def render(self, view: View) -> Image.Image:
        """The RGB image of ``view`` at the camera's resolution."""
        image = self._background(view)
        draw = ImageDraw.Draw(image)
        for polygon, colour in view.polygons:
            self._ground(draw, polygon, colour)
        for quads, colour in view.quads:
            self._quads(draw, quads, colour)
        eye = self.camera.position
        order = sorted(
            (obj for obj in view.objects if obj),
            key=lambda obj: -((obj[0].box[0] - eye[0]) ** 2 + (obj[0].box[1] - eye[1]) ** 2),
        )
        # Objects well behind the camera cannot show; the rest go in one batch, far to near.
        solids = []
        for obj in order:
            if obj[0].box[0] - eye[0] > -2.0 * max(obj[0].box[3], 1.0) - 2.0:
                solids += self._arrange(obj)
        if solids:
            self._solids(draw, solids, view)
        if self.supersample > 1:
            image = image.reduce(self.supersample)
        if view.exposure != (1.0, 1.0, 1.0):
            pixels = np.asarray(image, dtype=np.float32) * np.asarray(view.exposure, dtype=np.float32)
            image = Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8), "RGB")
        return image
