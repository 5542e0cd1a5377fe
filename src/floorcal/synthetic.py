"""Synthetic scenes with exact ground truth: pinhole cameras looking at the floor.

The floor frame is floorcal's (x forward, y to the left, z up, in floor units); the
camera frame is OpenCV's (X right, Y down, Z along the optical axis); pixels follow
OpenCV (integer values are pixel centres, p to the right, q down).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .projective import ProjectiveMap

# Floor axes expressed in the camera frame of a level camera looking along +x:
# camera X (right) = -floor y, camera Y (down) = -floor z, camera Z = floor x.
_LEVEL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@dataclass(frozen=True)
class Camera:
    """A distortion-free pinhole camera above the floor.

    Parameters
    ----------
    height : float
        Height of the projection centre above the floor, floor units.
    pitch_deg : float
        Angle of the optical axis below the horizontal, degrees (0 looks level,
        90 straight down).
    focal_px : float
        Focal length, pixels.
    size : (width, height)
        Image size, pixels.
    yaw_deg : float
        Turn of the optical axis to the left of the floor's x axis, degrees.
    roll_deg : float
        Rotation of the image about the optical axis, degrees (positive turns the
        image content counter-clockwise).
    x, y : float
        Floor point below the projection centre, floor units.
    """

    height: float
    pitch_deg: float
    focal_px: float
    size: tuple[int, int]
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    x: float = 0.0
    y: float = 0.0

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix, principal point at the image centre."""
        width, height = self.size
        return np.array(
            [
                [self.focal_px, 0.0, (width - 1) / 2.0],
                [0.0, self.focal_px, (height - 1) / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def R_camera_floor(self) -> np.ndarray:
        """Rotation taking floor-frame vectors to camera-frame vectors."""
        yaw = _rotation(2, np.radians(self.yaw_deg))  # about floor z (up): turn left
        pitch = _rotation(0, np.radians(self.pitch_deg))  # about camera X: tilt down
        roll = _rotation(2, -np.radians(self.roll_deg))  # about camera Z
        return roll @ pitch @ _LEVEL @ yaw.T

    @property
    def centre(self) -> np.ndarray:
        """Projection centre in the floor frame."""
        return np.array([self.x, self.y, self.height])

    def floor_map(self) -> ProjectiveMap:
        """The exact floor-to-image map of this camera."""
        R = self.R_camera_floor
        t = -R @ self.centre
        H = self.K @ np.column_stack([R[:, 0], R[:, 1], t])
        return ProjectiveMap.from_matrix(H)

    def project(self, points_xyz) -> np.ndarray:
        """Pixels of 3-D points (..., 3) in the floor frame; NaN behind the camera."""
        X = np.asarray(points_xyz, dtype=float)
        camera = (X - self.centre) @ self.R_camera_floor.T
        with np.errstate(divide="ignore", invalid="ignore"):
            pq = (camera @ self.K.T)[..., :2] / camera[..., 2:3]
        pq[camera[..., 2] <= 0] = np.nan
        return pq

    @classmethod
    def random(cls, rng=None, size=(640, 480), unit_per_metre: float = 100.0) -> Camera:
        """A realistic floor camera: a robot's or a hand-held phone's.

        Height 0.2 to 1.6 m, pitch 25 to 70 degrees down, horizontal field of view 50 to
        90 degrees, yaw within +-10 and roll within +-5 degrees.

        Parameters
        ----------
        rng : numpy.random.Generator or int, optional
        size : (width, height), pixels
        unit_per_metre : float
            Floor units per metre (100 for cm).
        """
        rng = np.random.default_rng(rng)
        fov = np.radians(rng.uniform(50.0, 90.0))
        return cls(
            height=rng.uniform(0.2, 1.6) * unit_per_metre,
            pitch_deg=rng.uniform(25.0, 70.0),
            focal_px=size[0] / 2.0 / np.tan(fov / 2.0),
            size=tuple(size),
            yaw_deg=rng.uniform(-10.0, 10.0),
            roll_deg=rng.uniform(-5.0, 5.0),
        )
