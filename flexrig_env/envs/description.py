"""What a policy may know about the env it flies: a small public description, and the env's plan board.

A policy is built from :class:`EnvDescription` (``env.description``, also on the Gymnasium views)
and acts on ``(observation, info)``; it never reads the env's internals. The description names the
agents, the action type, the control rate, the drone's parameters, the leader's reference path and
the formation (the env's own object: a baseline set during the flight is seen by every policy). Its
:class:`PlanBoard` is owned by the env instance, so that policies flying drones of one env can
share their plans (the leader's MPC plan for the follower) and a pickled env keeps them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from flexrig_env.envs.actuation import ActionType
from flexrig_env.formation import Formation
from flexrig_env.params import CameraParams, QuadrotorParams
from flexrig_env.paths import PathEvaluator


class PlanBoard:
    """Where the policies flying the drones of one env publish their plans (agent -> plan).

    The env owns one (``env.description.plans``); a policy publishes under its own agent's name and
    removes its entry when it is reset. The env does not read it.
    """

    def __init__(self) -> None:
        self.plans: dict[str, Any] = {}

    def __repr__(self) -> str:
        return f"PlanBoard(agents={sorted(self.plans)})"


@dataclass(frozen=True)
class EnvDescription:
    """The public description of an env that policies are built from.

    Attributes:
        agents: the agents' names (``("leader", "follower")``).
        action_type: ``"thrust_torque"``, ``"rotor_speeds"`` or ``"thrust_rates"`` (the env's docstring
            gives each one's mapping).
        control_rate: steps per simulated second (Hz); ``control_dt`` is its inverse.
        quadrotor: the drones' :class:`~flexrig_env.params.QuadrotorParams` (the simulator's own).
        path: the leader's reference path (:class:`~flexrig_env.paths.PathEvaluator`: position,
            velocity, acceleration and heading at any time).
        formation: the follower's slot relative to the leader (:class:`~flexrig_env.formation.Formation`),
            the env's object, changeable during the episode.
        plans: the env's :class:`PlanBoard`.
        camera: the onboard cameras' :class:`~flexrig_env.params.CameraParams` (both drones').
        baseline_command: with ``baseline_control=True``, the env's
            :class:`~flexrig_env.envs.baseline_command.BaselineCommand` (the leader's fifth action
            entry: its range, rate and encoding); None without.
    """

    agents: tuple[str, ...]
    action_type: ActionType
    control_rate: float
    quadrotor: QuadrotorParams
    path: PathEvaluator
    formation: Formation
    plans: PlanBoard = field(default_factory=PlanBoard, compare=False)
    camera: CameraParams | None = None
    baseline_command: Any = None

    @property
    def control_dt(self) -> float:
        """The control period (s)."""
        return 1.0 / self.control_rate

    @classmethod
    def of(cls, source: Any) -> EnvDescription:
        """The description of ``source``: an :class:`EnvDescription`, the parallel env, a Gymnasium
        view of it, or a wrapper around a view (``gymnasium.make``'s, through ``unwrapped``)."""
        for candidate in (source, getattr(source, "unwrapped", None)):
            description = candidate if isinstance(candidate, cls) else getattr(candidate, "description", None)
            if isinstance(description, cls):
                return description
        raise TypeError(f"{type(source).__name__} has no env description: pass a flexrig env, a Gymnasium view "
                        "of one, or its EnvDescription (env.description)")

    def check_agent(self, agent: str) -> str:
        """``agent`` when it is one of :attr:`agents`; else ``ValueError``."""
        if agent not in self.agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {list(self.agents)}")
        return agent
