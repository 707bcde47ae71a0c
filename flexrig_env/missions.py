"""The built-in scenarios (``flexrig scenarios`` lists them): the paper's experiment, variants of it, the survey.

Each is a function returning a fresh :class:`~flexrig_env.scenario.Scenario`;
:func:`~flexrig_env.scenario.builtin_scenario` and the env's ``scenario="name"`` look them up here.
"""

from __future__ import annotations

from flexrig_env.rig import FormationSpec
from flexrig_env.scenario import DronePose, InitialConditions, PathSpec, Scenario

SURVEY_DURATION = 60.0  # s
SURVEY_LANES = (3, 4.0, 1.5)  # lanes, lane length (m), spacing (m): 15 m of path
SURVEY_START = (2.0, 2.0, 2.0)  # m: 7.5 m before the cubes' front faces, 2 m up
# The three-drone line rig (docs/decisions.md, "Rigs of more than two drones"): baselines of 0.6 m
# and 1.4 m from one drone to the next, 2 m end to end, on the leader's right.
THREE_DRONE_LINE = ((0.0, -0.6, 0.0), (0.0, -2.0, 0.0))
FOUR_DRONE_LINE = ((0.0, -0.6, 0.0), (0.0, -1.4, 0.0), (0.0, -2.4, 0.0))  # 0.6, 0.8 and 1.0 m apart


def paper_rig(name: str, offsets: tuple[tuple[float, float, float], ...]) -> Scenario:
    """The paper's experiment flown by a rig with these slots (path frame), its followers taking off
    behind the leader in the rig's shape."""
    from flexrig_env.rig import span

    return Scenario(name=name, followers=len(offsets), baseline=span(offsets), formation=FormationSpec(offsets))


def _paper_sinusoid() -> Scenario:
    return Scenario()


def _hover() -> Scenario:
    return Scenario(
        name="hover",
        duration=20.0,
        path=PathSpec(speed=0.0, amplitude=0.0),
        initial=InitialConditions(follower=DronePose((0.0, -1.0, 2.0), 0.0)),
    )


def _paper_in_formation() -> Scenario:
    return Scenario(name="paper_in_formation",
                    initial=InitialConditions(follower=DronePose((0.0, -1.0, 2.0), 0.0)))


def _survey() -> Scenario:
    """A lawnmower over the approach to the paper's column world: lanes along the heading (+x)
    from 7.5 m to 3.5 m before the cubes' front faces, stepping right, in the 60 s; the rig in
    formation from the start at Dy = 1 m, and a baseline the leader may command from 0.6 to 4 m."""
    lanes, length, spacing = SURVEY_LANES
    x, y, z = SURVEY_START
    speed = (lanes * length + (lanes - 1) * spacing) / SURVEY_DURATION
    return Scenario(
        name="survey", duration=SURVEY_DURATION,
        path=PathSpec(kind="lawnmower", speed=speed, lanes=lanes, lane_length=length, lane_spacing=spacing),
        initial=InitialConditions(leader=DronePose((x, y, z), 0.0), follower=DronePose((x, y - 1.0, z), 0.0)),
    )


def _paper_three_drones() -> Scenario:
    """The paper's experiment flown by a line of three: both followers take off 4 m behind the
    leader, the second 1.4 m to the first's right (the rig's shape), and join their slots."""
    return paper_rig("paper_three_drones", THREE_DRONE_LINE)


def _paper_four_drones() -> Scenario:
    return paper_rig("paper_four_drones", FOUR_DRONE_LINE)


BUILTIN_SCENARIOS = {
    "paper_sinusoid": (_paper_sinusoid, "The paper's experiment: sinusoidal leader path, Dy = 1 m, "
                                        "follower taking off 4 m behind with yaw pi/2."),
    "paper_in_formation": (_paper_in_formation, "The paper's path with both drones starting in formation "
                                                "(the RL baselines' training task: no take-off and join)."),
    "paper_three_drones": (_paper_three_drones, "The paper's path flown by a line of three drones (baselines 0.6 and "
                                                "1.4 m, 2 m end to end), both followers taking off 4 m behind."),
    "paper_four_drones": (_paper_four_drones, "The paper's path flown by a line of four drones (0.6, 0.8 and 1 m "
                                              "apart, 2.4 m end to end), every follower taking off 4 m behind."),
    "hover": (_hover, "Both drones hovering in formation at the start; no path motion."),
    "survey": (_survey, "A 60 s lawnmower (3 lanes of 4 m, 1.5 m apart, 2 m up) before the column world, "
                        "in formation from the start: the active-sensing task (FlexRig/Survey-v0)."),
}
