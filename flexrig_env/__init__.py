"""flexrig_env: two camera quadrotors forming a flexible stereo rig, as PettingZoo and Gymnasium envs.

``import flexrig_env`` registers the Gymnasium ids ``FlexRig/Follower-v0``, ``FlexRig/Pair-v0`` and
``FlexRig/Survey-v0`` (the active-sensing task: a learner chooses the baseline).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ:  # must be set before mujoco is first imported
    os.environ["MUJOCO_GL"] = "egl"

import gymnasium

from flexrig_env.envs.formation_v0 import FlexRigParallelEnv, env, parallel_env
from flexrig_env.params import CameraParams, QuadrotorParams
from flexrig_env.scenario import Scenario, builtin_scenario

__version__ = "0.1.0"
__all__ = ["CameraParams", "FlexRigParallelEnv", "QuadrotorParams", "Scenario", "__version__",
           "builtin_scenario", "env", "parallel_env"]


def _register() -> None:
    from flexrig_env.envs.config import EnvConfig

    steps = EnvConfig.default_episode_steps()  # the env truncates itself at its scenario's duration too
    for name, entry in (("Follower-v0", "FollowerEnv"), ("Pair-v0", "PairEnv")):
        env_id = f"FlexRig/{name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"flexrig_env.envs.gym_views:{entry}", max_episode_steps=steps)
    if "FlexRig/Survey-v0" not in gymnasium.registry:  # 60 s at 4 decisions/s (the env ends itself there too)
        from flexrig_env.missions import SURVEY_DURATION

        gymnasium.register(id="FlexRig/Survey-v0", entry_point="flexrig_env.envs.survey:SurveyEnv",
                           max_episode_steps=int(SURVEY_DURATION * 4))


_register()
