"""A Rerun recording of a flight (``flexrig fly --rerun`` writes ``run.rrd``; open it with ``rerun run.rrd``).

Logged: the world's cubes and floor (static), every drone's pose and trajectory, their camera
frustums with the onboard images (JPEG, half resolution, at ``image_rate`` Hz to keep the file
small), and the sparse map as it grows. Needs the ``[viz]`` extra (rerun-sdk).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

AGENT_COLOURS = {"leader": (220, 60, 40), "follower": (40, 90, 220)}


def agent_colour(agent: str) -> tuple[int, int, int]:
    """The agent's colour (8-bit RGB): the pair's own, a rig's followers' as their drones are drawn."""
    from flexrig_env.assets.world import drone_rgba

    return AGENT_COLOURS.get(agent) or tuple(int(round(255 * c)) for c in drone_rgba(agent)[:3])


class RerunRecorder:
    def __init__(self, path: str | Path, env: Any, image_rate: float = 5.0) -> None:
        try:
            import rerun as rr
        except ImportError:
            raise ValueError("--rerun needs rerun-sdk: pip install 'flexrig-env[viz]'") from None
        self.rr = rr
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        self.rec = rr.RecordingStream("flexrig_env")
        self.rec.save(str(self.tmp))
        self.env = env
        self.image_every = max(1, round(env.control_rate / image_rate))
        self.frames = 0
        self._trail: dict[str, list[np.ndarray]] = {a: [] for a in env.possible_agents}
        self._map_points = -1
        self._static()

    def _static(self) -> None:
        rr, world = self.rr, self.env.world
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        centres = np.array([b.center for b in world.boxes]) if world.boxes else np.zeros((0, 3))
        halves = np.array([b.half_extents for b in world.boxes]) if world.boxes else np.zeros((0, 3))
        self.rec.log("world/cubes", rr.Boxes3D(centers=centres, half_sizes=halves, colors=(170, 170, 170)),
                     static=True)
        s = min(world.floor_half_size, 15.0)
        self.rec.log("world/floor", rr.Boxes3D(centers=[[0, 0, world.floor_height - 0.005]],
                                               half_sizes=[[s, s, 0.005]], colors=(120, 160, 120)), static=True)
        cam = self.env.scenario.camera
        k_half = self.env.intrinsics.copy()
        k_half[:2] /= 2.0  # images are logged at half resolution
        hull = self.env.scenario.quadrotor
        span = hull.arm_length + hull.rotor_radius
        for agent in self.env.possible_agents:
            self.rec.log(f"world/{agent}/body",
                         rr.Boxes3D(half_sizes=[[span, span, 0.03]], colors=agent_colour(agent)), static=True)
            self.rec.log(f"world/cameras/{agent}/image", rr.Pinhole(image_from_camera=k_half, width=cam.width // 2,
                                                                    height=cam.height // 2,
                                                                    camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def log(self, step: int, infos: dict[str, dict[str, Any]]) -> None:
        import cv2

        rr = self.rr
        t = float(infos["leader"]["time"])
        self.rec.set_time("sim_time", duration=t)
        for agent, info in infos.items():
            pos, q = np.asarray(info["position"]), np.asarray(info["quaternion"])
            self.rec.log(f"world/{agent}",
                         rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=[*q[1:], q[0]])))
            pose = self.env.camera_pose(agent)  # OpenCV axes: camera to world
            self.rec.log(f"world/cameras/{agent}", rr.Transform3D(translation=pose.position, mat3x3=pose.rotation))
            trail = self._trail[agent]
            trail.append(pos.copy())
            if step % 10 == 0:
                self.rec.log(f"world/trajectories/{agent}",
                             rr.LineStrips3D([np.array(trail)], colors=agent_colour(agent)))
        if step % self.image_every == 0:
            for agent in self.env.possible_agents:
                small = cv2.resize(self.env.camera_image(agent), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
                ok, jpg = cv2.imencode(".jpg", small[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 80])
                if ok:
                    self.rec.log(f"world/cameras/{agent}/image",
                                 rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
            self.frames += 1
        sfm = getattr(self.env, "sfm", None)
        if sfm is not None and len(sfm.map) != self._map_points:
            self._map_points = len(sfm.map)
            self.rec.log("world/map", rr.Points3D(sfm.map.points, colors=sfm.map.colors, radii=0.02))

    def close(self) -> None:
        import os

        self.rec.flush()
        self.rec.disconnect()
        os.replace(self.tmp, self.path)
