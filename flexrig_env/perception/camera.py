"""Pinhole camera model: intrinsics K, radial-tangential distortion d, projection, MuJoCo pose.

Convention: OpenCV's camera frame (x right, y down, z forward). A MuJoCo camera looks along its
local -z with +y up, so ``R_cv = R_mujoco @ diag(1, -1, -1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from flexrig_env.params import CameraParams

MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraPose:
    """A camera pose in the world: ``x_world = rotation @ x_cam + position`` (OpenCV camera axes)."""

    rotation: np.ndarray
    position: np.ndarray

    @classmethod
    def from_mujoco(cls, cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> CameraPose:
        return cls(np.asarray(cam_xmat, dtype=float).reshape(3, 3) @ MUJOCO_TO_OPENCV,
                   np.asarray(cam_xpos, dtype=float).copy())

    def reason(self) -> str | None:
        """Why this pose cannot anchor a reconstruction (None when it can): wrong shapes, values that
        are not finite, or a rotation that is not one."""
        R, c = np.asarray(self.rotation, dtype=float), np.asarray(self.position, dtype=float)
        if R.shape != (3, 3) or c.shape != (3,):
            return f"pose of shapes {R.shape}, {c.shape}; expected (3, 3), (3,)"
        if not (np.isfinite(R).all() and np.isfinite(c).all()):
            return "pose not finite"
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            return "pose rotation is not a rotation matrix"
        return None

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the world to camera coordinates (N, 3)."""
        return (np.asarray(points, dtype=float) - self.position) @ self.rotation


def rendered_intrinsics(params: CameraParams) -> np.ndarray:
    """The intrinsic matrix (OpenCV convention) of the images MuJoCo renders: its optical axis meets
    the image at its geometric centre, ``((W - 1) / 2, (H - 1) / 2)`` in OpenCV's pixel coordinates
    (the top-left pixel's centre at 0, 0; measured by rendering a marker on a known ray, see
    tests/test_colmap_export.py). ``params.intrinsics``, which the pipeline uses, puts it half a
    pixel further, at ``(W / 2, H / 2)``; see docs/decisions.md."""
    K = params.intrinsics.copy()
    K[0, 2], K[1, 2] = (params.width - 1) / 2.0, (params.height - 1) / 2.0
    return K


class CameraModel:
    """Intrinsics and distortion of one camera, derived from :class:`CameraParams`."""

    def __init__(self, params: CameraParams) -> None:
        self.params = params
        self.K = params.intrinsics
        self.dist = np.asarray(params.distortion, dtype=float)
        self.width, self.height = params.width, params.height
        self._distort_maps: tuple[np.ndarray, np.ndarray] | None = None

    def project(self, points_cam: np.ndarray, distort: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) and a mask of points in front (z > 0)."""
        p = np.atleast_2d(np.asarray(points_cam, dtype=float))
        front = p[:, 2] > 1e-9
        z = np.where(front, p[:, 2], 1.0)
        xn = p[:, :2] / z[:, None]
        if distort and self.params.has_distortion:
            xn = self._apply_distortion(xn)
        uv = xn * self.K[0, 0] + self.K[:2, 2]
        return uv, front

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)

    def _apply_distortion(self, xn: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.dist
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([xd, yd])

    def distort_image(self, image: np.ndarray) -> np.ndarray:
        """Warp an ideal pinhole rendering into what a camera with distortion ``d`` would see.

        Each output (distorted) pixel samples the ideal image at ``K undistort(K^-1 pixel)``; the
        maps are computed once. With zero distortion the image is returned unchanged.
        """
        if not self.params.has_distortion:
            return image
        if self._distort_maps is None:
            u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
            pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            ideal = cv2.undistortPoints(pix, self.K, self.dist, P=self.K).reshape(self.height, self.width, 2)
            self._distort_maps = (ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32))
        return cv2.remap(image, *self._distort_maps, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)
