"""Controllers: the formation NMPC of the paper (the reference policy), the paper's cascade of an
outer and an inner MPC loop, and a geometric tracking controller. Each is built from the env's
public description (``env.description``) and acts on ``(observation, info)``."""

from flexrig_env.controllers.baseline_rules import AdaptiveBaseline, BaselineEntry, FixedBaseline, HoldBaseline
from flexrig_env.controllers.cascade import CascadeConfig, CascadeMPCPolicy
from flexrig_env.controllers.centralized import CentralizedMPC, CentralizedMPCProblem
from flexrig_env.controllers.mpc import MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.mpc_policy import MPCPolicy, PlanBoard
from flexrig_env.controllers.reference import ReferenceController

__all__ = ["AdaptiveBaseline", "BaselineEntry", "CascadeConfig", "CascadeMPCPolicy", "CentralizedMPC",
           "CentralizedMPCProblem", "FixedBaseline", "HoldBaseline", "MPCConfig", "MPCPolicy", "MPCProblem",
           "MPCResult", "PlanBoard", "ReferenceController"]
