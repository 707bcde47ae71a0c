"""COLMAP's text model (``cameras.txt``, ``images.txt``, ``points3D.txt``): written and read back.

The format is COLMAP's documented one (https://colmap.github.io/format.html#text-format). Its
convention: an image's pose is world-to-camera, ``x_cam = R(q) x_world + t`` with the unit
quaternion ``q = (QW, QX, QY, QZ)``, and the camera frame is OpenCV's (x right, y down, z forward),
as :class:`~flexrig_env.perception.camera.CameraPose`'s, so ``R = pose.rotation.T`` and
``t = -R pose.position``. Pixel coordinates count from the top-left corner of the top-left pixel
(COLMAP's convention), which is OpenCV's plus one half; :func:`to_colmap_pixels` converts. The
camera model is ``PINHOLE`` without distortion, else ``OPENCV`` (k1, k2, p1, p2) while k3 is zero,
else ``FULL_OPENCV`` with k4-k6 zero: each reproduces OpenCV's model exactly.

COLMAP 4 adds rigs and frames (``rigs.txt``, ``frames.txt``); a model without them reads as one
trivial rig per camera, which is right here: the flexible rig's two cameras move relative to each
other, and a COLMAP rig is rigid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexrig_env.perception.camera import CameraPose
from flexrig_env.rotations import mat_to_quat, quat_to_mat
from flexrig_env.runs import atomic_write_text

MODEL_FILES = ("cameras.txt", "images.txt", "points3D.txt")


@dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: ``model`` and its ``params`` in COLMAP's order."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @classmethod
    def from_opencv(cls, camera_id: int, K: np.ndarray, dist: np.ndarray, width: int, height: int) -> ColmapCamera:
        """The camera of intrinsics ``K`` and OpenCV distortion ``dist`` (k1, k2, p1, p2, k3)."""
        K, d = np.asarray(K, dtype=float), np.zeros(5) if dist is None else np.asarray(dist, dtype=float)
        # COLMAP's principal point is OpenCV's plus half a pixel (its pixel centres sit at +0.5).
        pinhole = (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        if not np.any(d):
            return cls(camera_id, "PINHOLE", width, height, tuple(map(float, pinhole)))
        if d[4] == 0:
            return cls(camera_id, "OPENCV", width, height, tuple(map(float, (*pinhole, *d[:4]))))
        return cls(camera_id, "FULL_OPENCV", width, height, tuple(map(float, (*pinhole, *d, 0.0, 0.0, 0.0))))


@dataclass
class ColmapImage:
    """One registered image: its pose (camera-to-world, OpenCV axes) and its 2D points (COLMAP pixels)
    with the id of the 3D point each observes (-1: none)."""

    image_id: int
    camera_id: int
    name: str
    pose: CameraPose
    points2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass
class ColmapPoint:
    """One 3D point: position, colour, mean reprojection error (px) and track ``(image_id, point2d_idx)``."""

    point3d_id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    track: list[tuple[int, int]] = field(default_factory=list)


def world_to_camera(pose: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's ``(qvec (w, x, y, z), tvec)`` of a camera pose."""
    R = np.asarray(pose.rotation, dtype=float).T
    return mat_to_quat(R), -R @ np.asarray(pose.position, dtype=float)


def camera_pose(qvec: np.ndarray, tvec: np.ndarray) -> CameraPose:
    """The :class:`CameraPose` of COLMAP's ``(qvec, tvec)``: the inverse of :func:`world_to_camera`."""
    q = np.asarray(qvec, dtype=float)
    R = quat_to_mat(q / np.linalg.norm(q))
    return CameraPose(R.T, -R.T @ np.asarray(tvec, dtype=float))


def to_colmap_pixels(uv: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates (the top-left pixel's centre at 0, 0) to COLMAP's (at 0.5, 0.5)."""
    return np.asarray(uv, dtype=float) + 0.5


def _number(v: float) -> str:
    return repr(float(v))  # the shortest text that reads back as the same double


def write_model(folder: str | Path, cameras: list[ColmapCamera], images: list[ColmapImage],
                points: list[ColmapPoint]) -> Path:
    """Write the three text files into ``folder`` (made if missing), each atomically. Tracks and the
    images' 2D points must agree (checked: a model COLMAP would refuse is not written)."""
    folder = Path(folder)
    ids = {im.image_id: im for im in images}
    for p in points:
        for image_id, idx in p.track:
            im = ids.get(image_id)
            if im is None or not 0 <= idx < len(im.point3d_ids) or im.point3d_ids[idx] != p.point3d_id:
                raise ValueError(f"point {p.point3d_id}: track entry ({image_id}, {idx}) is not an observation of it")
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(cameras)}"]
    lines += [" ".join([str(c.camera_id), c.model, str(c.width), str(c.height), *map(_number, c.params)])
              for c in cameras]
    cam_text = "\n".join(lines) + "\n"
    observations = sum(len(im.point3d_ids) for im in images)
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(images)}, mean observations per image: "
             f"{observations / max(1, len(images)):g}"]
    for im in images:
        if any(c in im.name for c in " \n"):
            raise ValueError(f"image name {im.name!r}: COLMAP's text format takes no spaces in names")
        q, t = world_to_camera(im.pose)
        lines.append(" ".join([str(im.image_id), *map(_number, q), *map(_number, t), str(im.camera_id), im.name]))
        lines.append(" ".join(f"{_number(x)} {_number(y)} {int(i)}" for (x, y), i in zip(im.points2d, im.point3d_ids)))
    img_text = "\n".join(lines) + "\n"
    track_len = sum(len(p.track) for p in points) / max(1, len(points))
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points)}, mean track length: {track_len:g}"]
    for p in points:
        track = [f"{i} {j}" for i, j in p.track]
        lines.append(" ".join([str(p.point3d_id), *map(_number, p.xyz), *(str(int(c)) for c in p.rgb),
                               _number(p.error), *track]))
    pts_text = "\n".join(lines) + "\n"
    for name, text in zip(MODEL_FILES, (cam_text, img_text, pts_text)):
        atomic_write_text(folder / name, text)
    return folder


def _rows(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip() != "" and not line.startswith("#")]


def read_model(folder: str | Path) -> tuple[dict[int, ColmapCamera], dict[int, ColmapImage], dict[int, ColmapPoint]]:
    """Read a text model written by :func:`write_model` (or by COLMAP) back: cameras, images and
    points by id. An image's line of 2D points may be empty; ``images.txt`` keeps it as a blank
    line, which is why that file is read line by line rather than by :func:`_rows`."""
    folder = Path(folder)
    cameras = {}
    for row in _rows(folder / "cameras.txt"):
        cameras[int(row[0])] = ColmapCamera(int(row[0]), row[1], int(row[2]), int(row[3]),
                                            tuple(float(v) for v in row[4:]))
    images = {}
    lines = [line for line in (folder / "images.txt").read_text().split("\n") if not line.startswith("#")]
    for head, body in zip(lines[0::2], lines[1::2]):
        row = head.split()
        if not row:
            continue
        values = body.split()
        pts = np.array(values, dtype=float).reshape(-1, 3) if values else np.zeros((0, 3))
        images[int(row[0])] = ColmapImage(int(row[0]), int(row[8]), row[9],
                                          camera_pose(np.array(row[1:5], float), np.array(row[5:8], float)),
                                          pts[:, :2], pts[:, 2].astype(np.int64))
    points = {}
    for row in _rows(folder / "points3D.txt"):
        track = [int(v) for v in row[8:]]
        points[int(row[0])] = ColmapPoint(int(row[0]), np.array(row[1:4], float), np.array(row[4:7], int),
                                          float(row[7]), list(zip(track[0::2], track[1::2])))
    return cameras, images, points
