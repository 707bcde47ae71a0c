"""The rig's sensors (the paper's "measurement noise"): the ``[sensors]`` table (:mod:`.table`), a
drifting visual-inertial odometry (:mod:`.odometry`) and the cameras' lost frames, noise and blur
(:mod:`.camera`), applied between the simulator and the perception; the env scores against the truth."""

from flexrig_env.sensors.camera import CameraSensor
from flexrig_env.sensors.odometry import VioOdometry
from flexrig_env.sensors.table import Sensors

__all__ = ["CameraSensor", "Sensors", "VioOdometry"]
