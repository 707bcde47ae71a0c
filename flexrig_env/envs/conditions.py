"""The disturbances and sensors an episode flies under: the scenario's, or drawn per episode.

Without randomization every episode flies the scenario's ``[disturbances]`` and ``[sensors]``
tables. With one (:class:`~flexrig_env.disturbances.randomize.Randomization`, the env's
``randomize``) each reset draws both from one draw of the reset's generator and hands them to
where they act: the simulation (rotors, air), the plan board (the link), the perception (the
sensors). ``episode_scenario`` is the scenario flown, tables included.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from flexrig_env.disturbances.randomize import Randomization
from flexrig_env.scenario import Scenario


class EpisodeConditions:
    """The conditions of ``scenario``'s episodes, drawn per episode from ``randomization`` when given."""

    def __init__(self, scenario: Scenario, randomization: Randomization | None) -> None:
        self.scenario, self.randomization = scenario, randomization
        self.episode_scenario = scenario

    def model_scenario(self) -> Scenario:
        """The scenario the MuJoCo model is built from: with a motor lag some episode may draw, one
        that carries the lag's state (each episode then sets its own time constant)."""
        r = self.randomization
        if r is None or not r.lagged or self.scenario.disturbances.motor_time_constant > 0:
            return self.scenario
        lagged = dataclasses.replace(self.scenario.disturbances, motor_time_constant=r.motor_time_constant[1])
        return self.scenario.replace(disturbances=lagged)

    def reset(self, rng: np.random.Generator, sim, board, perception) -> Scenario:
        """Draw this episode's conditions (randomization only: one draw from ``rng``) and set them."""
        if self.randomization is None:
            return self.scenario
        disturbances, sensors = self.randomization.draw(np.random.default_rng(int(rng.integers(2**63))),
                                                        self.scenario.disturbances, self.scenario.sensors)
        sim.apply_conditions(disturbances)
        board.set_link(disturbances.plan_delay, disturbances.plan_loss)
        perception.set_sensors(sensors)
        self.episode_scenario = self.scenario.replace(disturbances=disturbances, sensors=sensors)
        return self.episode_scenario
