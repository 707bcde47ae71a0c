"""Controllers: the formation NMPC of the paper (the reference policy) and a geometric tracking controller."""

from flexrig_env.controllers.mpc import CentralizedMPCProblem, MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.mpc_policy import CentralizedMPC, MPCPolicy, PlanBoard
from flexrig_env.controllers.reference import ReferenceController

__all__ = ["CentralizedMPC", "CentralizedMPCProblem", "MPCConfig", "MPCPolicy", "MPCProblem", "MPCResult",
           "PlanBoard", "ReferenceController"]
