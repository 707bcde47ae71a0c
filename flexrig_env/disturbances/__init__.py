"""Disturbances (the paper's future work): the ``[disturbances]`` table (:mod:`.table`), the air
(:mod:`.wind`: mean wind, Dryden turbulence, gusts, rotor drag) and its force in the physics step
(:mod:`.air`)."""

from flexrig_env.disturbances.air import AirLoads
from flexrig_env.disturbances.table import Disturbances, RotorEfficiency
from flexrig_env.disturbances.wind import (
    ROTOR_DRAG_COEFFICIENT,
    Gust,
    WindField,
    dryden_parameters,
    dryden_psd,
    rotor_drag,
)

__all__ = ["ROTOR_DRAG_COEFFICIENT", "AirLoads", "Disturbances", "Gust", "RotorEfficiency", "WindField",
           "dryden_parameters", "dryden_psd", "rotor_drag"]
