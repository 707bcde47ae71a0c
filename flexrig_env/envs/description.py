"""What a policy may know about the env it flies: a small public description, and the env's plan board.

A policy is built from :class:`EnvDescription` (``env.description``, also on the Gymnasium views)
and acts on ``(observation, info)``; it never reads the env's internals. The description names the
agents, the action type, the control rate, the drone's parameters, the leader's reference path and
the formation (the env's own object: a baseline set during the flight is seen by every policy). Its
:class:`PlanBoard` is owned by the env instance, so that policies flying drones of one env can
share their plans (the leader's MPC plan for the follower) and a pickled env keeps them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from flexrig_env.envs.actuation import ActionType
from flexrig_env.formation import Formation
from flexrig_env.params import CameraParams, QuadrotorParams
from flexrig_env.paths import PathEvaluator


class PlanBoard:
    """Where the policies flying the drones of one env publish their plans, and the link that carries them.

    The env owns one (``env.description.plans``); a policy publishes under its own agent's name
    (:meth:`publish`) and withdraws its plan when it is reset (:meth:`withdraw`); the others read
    what has reached them (:meth:`received`). ``plans`` holds what each agent published last.
    The env does not read it.

    The link is the scenario's ``[disturbances]`` ``plan_delay`` (s: a message published at ``t``
    arrives at ``t + delay``) and ``plan_loss`` (each message is lost with this probability, drawn
    from the generator the env gives :meth:`reset` from its reset seed). A reader keeps the last
    plan that reached it until a newer one arrives: a lost message leaves it flying an older plan.
    With neither, :meth:`received` is the plan just published.
    """

    def __init__(self, delay: float = 0.0, loss: float = 0.0) -> None:
        self.plans: dict[str, Any] = {}
        self.set_link(delay, loss)
        self._in_flight: dict[str, deque[tuple[float, Any]]] = {}
        self._arrived: dict[str, Any] = {}
        self._rng: Any = None
        self.sent = self.lost = 0

    def set_link(self, delay: float, loss: float) -> None:
        """The link's latency (s) and loss probability (an episode's draw of domain randomization)."""
        if not (math.isfinite(delay) and delay >= 0 and 0 <= loss <= 1):
            raise ValueError(f"PlanBoard: delay = {delay!r} (a latency >= 0 s) and loss = {loss!r} (a probability "
                             "in [0, 1])")
        self.delay, self.loss = float(delay), float(loss)

    @property
    def link(self) -> bool:
        """Whether messages are delayed or lost."""
        return self.delay > 0 or self.loss > 0

    def reset(self, rng: Any = None) -> None:
        """Empty the board and the link for a new episode; ``rng`` (a NumPy generator) draws the losses."""
        self.plans.clear()
        self._in_flight.clear()
        self._arrived.clear()
        self._rng, self.sent, self.lost = rng, 0, 0

    def publish(self, agent: str, plan: Any, t: float) -> None:
        """``agent``'s new plan, sent at time ``t`` (s; the times of one episode never decrease)."""
        self.plans[agent] = plan
        if not self.link:
            return
        self._deliver(agent, t)  # what has arrived by now leaves the link, read or not
        self.sent += 1
        if self.loss > 0:
            if self._rng is None:
                raise RuntimeError("PlanBoard.publish() on a lossy link before reset(rng)")
            if self._rng.random() < self.loss:
                self.lost += 1
                return
        self._in_flight.setdefault(agent, deque()).append((t + self.delay, plan))

    def received(self, agent: str, t: float) -> Any:
        """The newest plan of ``agent`` that has reached a reader by time ``t`` (None: none yet)."""
        if not self.link:
            return self.plans.get(agent)
        self._deliver(agent, t)
        return self._arrived.get(agent)

    def _deliver(self, agent: str, t: float) -> None:
        queue = self._in_flight.get(agent)
        while queue and queue[0][0] <= t + 1e-9:
            self._arrived[agent] = queue.popleft()[1]

    def withdraw(self, agent: str) -> None:
        """``agent`` has no plan any more (its policy was reset): nothing of it is read from now on."""
        self.plans.pop(agent, None)
        self._in_flight.pop(agent, None)
        self._arrived.pop(agent, None)

    def __repr__(self) -> str:
        link = f", delay={self.delay:g}, loss={self.loss:g}" if self.link else ""
        return f"PlanBoard(agents={sorted(self.plans)}{link})"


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
