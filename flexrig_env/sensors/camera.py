"""The onboard cameras as sensors: lost frames, Gaussian sensor noise and motion blur on the rendered image.

:class:`CameraSensor` turns a rendered frame into the one a real camera would deliver:

- **Motion blur**: during the exposure ``T`` the image moves by the optical flow of the camera's
  motion. At the image centre, for a camera moving at ``v`` and turning at ``w`` (camera frame,
  OpenCV axes) before a surface at depth ``Z``, the flow is ``f (-w_y - v_x / Z, w_x - v_y / Z)``
  pixels per second (the motion field of a rigid scene, Longuet-Higgins and Prazdny 1980); the
  frame is convolved with a line of that length and direction (one kernel for the whole frame: the
  flow varies little over a 45 degree view at the rig's speeds). Blur shorter than half a pixel is
  left out.
- **Noise**: Gaussian, ``image_noise`` grey levels, added in float and rounded back to 8 bits.
- **Frame drops**: each frame is lost with probability ``frame_drop``; :meth:`dropped` draws it.

All draws come from the generator given to :meth:`reset`, so a seed gives the same frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from flexrig_env.sensors.table import Sensors


def blur_kernel(flow: np.ndarray) -> np.ndarray | None:
    """A normalised line kernel for a blur of ``flow`` pixels (2: x, y); None below half a pixel."""
    length = float(np.hypot(*flow))
    if length < 0.5:
        return None
    size = int(math.ceil(length)) | 1  # odd, centred
    kernel = np.zeros((size, size), np.float32)
    c = (size - 1) / 2.0
    steps = max(2, int(math.ceil(length * 4)))
    for s in np.linspace(-0.5, 0.5, steps):
        x, y = c + s * flow[0], c + s * flow[1]
        kernel[int(round(y)), int(round(x))] += 1.0
    return kernel / kernel.sum()


def centre_flow(focal: float, velocity: np.ndarray, rates: np.ndarray, depth: float) -> np.ndarray:
    """The image-centre optical flow (px/s) of a camera moving at ``velocity`` (m/s) and turning at
    ``rates`` (rad/s), both in its own OpenCV frame, before a surface ``depth`` m away."""
    z = max(float(depth), 1e-3)
    return focal * np.array([-rates[1] - velocity[0] / z, rates[0] - velocity[1] / z])


class CameraSensor:
    """What ``sensors`` do to the frames of the cameras of focal length ``focal`` (px)."""

    def __init__(self, sensors: Sensors, focal: float) -> None:
        self.sensors, self.focal = sensors, float(focal)
        self._rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def dropped(self) -> bool:
        """Whether the next frame is lost."""
        return self.sensors.frame_drop > 0 and bool(self._rng.random() < self.sensors.frame_drop)

    def deliver(self, image: np.ndarray, velocity: np.ndarray, rates: np.ndarray, depth: float) -> np.ndarray:
        """The frame the camera delivers for the rendered ``image`` (H, W, 3) uint8, its motion in its
        own frame (``velocity`` m/s, ``rates`` rad/s) and the depth ahead (m)."""
        s = self.sensors
        out = image
        if s.exposure_time > 0:
            kernel = blur_kernel(s.exposure_time * centre_flow(self.focal, velocity, rates, depth))
            if kernel is not None:
                out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        if s.image_noise > 0:
            noisy = out.astype(np.float32) + self._rng.normal(0.0, s.image_noise, out.shape).astype(np.float32)
            out = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return out
