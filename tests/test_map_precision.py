"""The closest map so far, flown through the env: the COLMAP issue's precision target on a short flight."""


import pytest

import flexrig_env
from flexrig_env.controllers import ReferenceController
from flexrig_env.perception.evaluation import map_accuracy
from flexrig_env.perception.options import SfMOptions

CLOSEST = SfMOptions(map_fusion="inverse_variance", relative_pose="odometry_position", bias_trim=2.5,
                     lone_edge=0.95, slanted=True, max_depth=8.0)  # docs/scenarios.md's block


def fly(options: SfMOptions) -> dict:
    scenario = flexrig_env.builtin_scenario("paper_in_formation").replace(duration=12.0, sfm=options)
    env = flexrig_env.parallel_env(scenario=scenario, perception="sfm")
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
    report = map_accuracy(env.sfm.map.points, env.world)
    report["keyframes"] = env.sfm.keyframes
    env.close()
    return report


@pytest.mark.slow
def test_the_closest_map_is_precise_to_five_centimetres():
    closest, default = fly(CLOSEST), fly(SfMOptions())
    assert closest["keyframes"] >= 8 and closest["points"] > 0.8 * default["points"]
    assert closest["precision_5cm"] >= 0.95, closest  # the target, over every voxel
    assert closest["precision_5cm"] > default["precision_5cm"] + 0.02, (closest, default)
    assert closest["median"] < 0.8 * default["median"], (closest, default)
