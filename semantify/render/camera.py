"""Camera geometry: views around a model, fixed cameras framed once from its neutral mesh.

Plugin authors import these from :mod:`semantify.interfaces` (re-exported there); they live
with rendering because renderers are their only users.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from semantify.errors import InputError
from semantify.limits import MAX_VIEWS

_NAMED_VIEWS = {
    "front": (0.0, 0.0),
    "side": (90.0, 0.0),
    "back": (180.0, 0.0),
    "three-quarter": (45.0, 0.0),
    "left": (-90.0, 0.0),
    "top": (0.0, 89.0),
}


@dataclass(frozen=True)
class View:
    """A camera direction around the model: ``azimuth`` about the up axis (degrees, 0 = front,
    90 = the mesh turned 90 degrees, i.e. its side), ``elevation`` above the horizon (degrees)."""

    name: str
    azimuth: float = 0.0
    elevation: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> View:
        """``front``, ``side``, ``back``, ``three-quarter``, ``left``, ``top``, or ``AZ:EL`` / ``az=30,el=10``."""
        text = spec.strip().lower()
        if text in _NAMED_VIEWS:
            return cls(text, *_NAMED_VIEWS[text])
        m = re.fullmatch(r"(?:az=)?(-?\d+(?:\.\d+)?)(?:[:,](?:el=)?(-?\d+(?:\.\d+)?))?", text)
        if not m:
            raise InputError(
                f"unknown view {spec!r}; use one of {', '.join(_NAMED_VIEWS)} or AZIMUTH:ELEVATION in degrees"
            )
        az, el = float(m.group(1)), float(m.group(2) or 0.0)
        if not -90.0 <= el <= 90.0:
            raise InputError(f"view {spec!r}: elevation must be within -90..90 degrees")
        return cls(text, az, el)

    @classmethod
    def parse_list(cls, specs: str | Sequence[str]) -> list[View]:
        items = specs.split(",") if isinstance(specs, str) else list(specs)
        items = [s for s in items if str(s).strip()]
        check_view_count(len(items))
        views = [cls.parse(s) for s in items]
        if not views:
            raise InputError("no views given; use e.g. --views front,side")
        return views


def check_view_count(count: int) -> None:
    """At most :data:`~semantify.limits.MAX_VIEWS` views: checked before a camera (and a render
    per sample) is made for each."""
    if count > MAX_VIEWS:
        raise InputError(f"--views gives {count:,} views; at most {MAX_VIEWS}, e.g. --views front,side")


@dataclass(frozen=True)
class Camera:
    """A fixed perspective camera: ``eye`` looks at ``target`` with ``up``; ``yfov`` in radians."""

    view: View
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    yfov: float
    znear: float
    zfar: float

    def camera_to_world(self) -> np.ndarray:
        """4x4 pose in the OpenGL convention (camera looks down its -z, y up)."""
        eye, target, up = (np.asarray(a, np.float64) for a in (self.eye, self.target, self.up))
        z = eye - target
        z /= np.linalg.norm(z)
        x = np.cross(up, z)
        if np.linalg.norm(x) < 1e-8:  # looking along up: pick any perpendicular
            x = np.cross(np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]), z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
        return pose

    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_to_world())

    def projection(self, aspect: float = 1.0) -> np.ndarray:
        """4x4 OpenGL perspective projection."""
        f = 1.0 / math.tan(self.yfov / 2)
        n, fa = self.znear, self.zfar
        return np.array(
            [
                [f / aspect, 0, 0, 0],
                [0, f, 0, 0],
                [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
                [0, 0, -1, 0],
            ]
        )


#: how much larger than the neutral mesh's bounding sphere the cameras frame, by default
DEFAULT_MARGIN = 1.25


def frame_cameras(
    neutral_vertices: np.ndarray,
    views: Sequence[View],
    up: Sequence[float] = (0.0, 1.0, 0.0),
    front: Sequence[float] = (0.0, 0.0, 1.0),
    yfov: float = math.radians(30.0),
    margin: float = DEFAULT_MARGIN,
) -> list[Camera]:
    """Cameras framed once from a model's neutral mesh, to be kept fixed for every sample.

    The bounding sphere of the neutral mesh, enlarged by ``margin``, fills the field of view,
    so shapes larger than neutral (taller, fatter) still fit and their size stays visible.
    """
    v = np.asarray(neutral_vertices, np.float64)
    up_v = np.asarray(up, np.float64)
    up_v /= np.linalg.norm(up_v)
    front_v = np.asarray(front, np.float64)
    front_v = front_v - up_v * (front_v @ up_v)
    front_v /= np.linalg.norm(front_v)
    right_v = np.cross(up_v, front_v)
    center = (v.min(0) + v.max(0)) / 2
    radius = float(np.linalg.norm(v - center, axis=1).max()) * margin
    distance = radius / math.sin(yfov / 2)
    cameras = []
    for view in views:
        az, el = math.radians(view.azimuth), math.radians(view.elevation)
        # azimuth turns the viewing direction about up, from front towards right
        horizontal = math.cos(az) * front_v + math.sin(az) * right_v
        direction = math.cos(el) * horizontal + math.sin(el) * up_v
        eye = center + distance * direction
        cameras.append(
            Camera(
                view=view,
                eye=tuple(eye.tolist()),
                target=tuple(center.tolist()),
                up=tuple(up_v.tolist()),
                yfov=yfov,
                znear=max(distance - 3 * radius, distance * 0.01),
                zfar=distance + 3 * radius,
            )
        )
    return cameras
