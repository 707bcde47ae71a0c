"""Controllers: the formation NMPC of the paper (the reference policy), the paper's cascade of an
outer and an inner MPC loop, and a geometric tracking controller."""

from flexrig_env.controllers.cascade import CascadeConfig, CascadeMPCPolicy
from flexrig_env.controllers.mpc import CentralizedMPCProblem, MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.mpc_policy import CentralizedMPC, MPCPolicy, PlanBoard
from flexrig_env.controllers.reference import ReferenceController

__all__ = ["CascadeConfig", "CascadeMPCPolicy", "CentralizedMPC", "CentralizedMPCProblem", "MPCConfig", "MPCPolicy",
           "MPCProblem", "MPCResult", "PlanBoard", "ReferenceController"]
