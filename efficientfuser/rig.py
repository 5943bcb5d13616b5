"""The camera rig, one definition for the CARLA agent and the embedded simulator.

``camera_rig(cfg)`` reads the recipe's camera fields once: the front camera (``agent.camera_x /
y / z``, ``agent.camera_fov``, ``data.camera_size``) and, when ``agent.focus_camera`` is on, a
narrow camera on the same mount (``agent.focus_fov``, rendered at ``model.focus_size``, since the
policy resizes it to that anyway). The CARLA agent turns it into leaderboard sensor entries and
the simulator renders exactly these pictures, so a recipe that drives in the simulator asks
CARLA for the same ones.

The mount is in CARLA's vehicle frame: x forward, y right, z up, metres from the vehicle's
centre at ground level; pitch, roll and yaw are 0 (TCP's rig).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

FRONT_ID, FOCUS_ID = "rgb", "rgb_focus"


@dataclass(frozen=True)
class CameraSpec:
    """One pinhole camera: ``width`` x ``height`` pixels, horizontal field of view ``fov``
    (degrees), mounted at (``x``, ``y``, ``z``) in the vehicle frame, looking straight ahead."""

    id: str
    width: int
    height: int
    fov: float
    x: float
    y: float
    z: float

    @property
    def focal_px(self) -> float:
        """Focal length in pixels: (W / 2) / tan(FOV / 2); square pixels."""
        return (self.width / 2.0) / math.tan(math.radians(self.fov) / 2.0)

    def intrinsics(self) -> list[list[float]]:
        """The 3x3 camera matrix K (principal point at the image centre)."""
        f = self.focal_px
        return [[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]]

    def describe(self) -> dict:
        """The camera as a JSON-ready dict: its fields, K, and the mount as extrinsics."""
        return {
            **asdict(self),
            "focal_px": self.focal_px,
            "intrinsics": self.intrinsics(),
            "extrinsics": {
                "frame": "vehicle (x forward, y right, z up), metres",
                "translation": [self.x, self.y, self.z],
                "rotation_rpy_deg": [0.0, 0.0, 0.0],
            },
        }


@dataclass(frozen=True)
class Rig:
    front: CameraSpec
    focus: Optional[CameraSpec]  # None: the focus view is the centre crop of the front image

    @property
    def cameras(self) -> list[CameraSpec]:
        return [self.front] + ([self.focus] if self.focus is not None else [])


def camera_rig(cfg) -> Rig:
    """The rig of ``cfg`` (a :class:`~efficientfuser.config.Config`)."""
    a = cfg.agent
    height, width = cfg.data.recorded_hw
    mount = dict(x=float(a.camera_x), y=float(a.camera_y), z=float(a.camera_z))
    front = CameraSpec(FRONT_ID, int(width), int(height), float(a.camera_fov), **mount)
    focus = None
    if a.focus_camera:
        fh, fw = cfg.model.focus_size
        focus = CameraSpec(FOCUS_ID, int(fw), int(fh), float(a.focus_fov), **mount)
    return Rig(front, focus)
