"""Controllers: the formation NMPC of the paper (the reference policy) and a geometric tracking controller."""

from flexrig_env.controllers.mpc import MPCConfig, MPCProblem, MPCResult
from flexrig_env.controllers.mpc_policy import MPCPolicy, PlanBoard
from flexrig_env.controllers.reference import ReferenceController

__all__ = ["MPCConfig", "MPCPolicy", "MPCProblem", "MPCResult", "PlanBoard", "ReferenceController"]
