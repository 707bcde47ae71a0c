"""RLlib multi-agent training (baselines/train_rllib.py) and RLlib checkpoints as policies (flexrig_env.rllib).

RLlib pins its own gymnasium (the ``[rllib]`` extra installs gymnasium 1.2.2), so these run in a
second virtual environment: CI's ``.venv-rllib``, the README's RLlib test command. In the main
environment they are skipped, saying so; the checks that need no RLlib are at the end and run in both.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import pytest

import flexrig_env
from flexrig_env import rllib
from flexrig_env.run_folder import policy_problem

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "baselines"))

HAVE_RLLIB = importlib.util.find_spec("tree") is not None and importlib.util.find_spec("ray") is not None
needs_rllib = pytest.mark.skipif(not HAVE_RLLIB, reason="RLlib is not installed here: the [rllib] extra pins "
                                 "gymnasium 1.2.2, so CI runs these tests in its own .venv-rllib")

SMALL = """
algorithm = "PPO"
env_id = "flexrig_formation_v0"
policies = "{policies}"
iterations = 1
seed = 3
num_env_runners = {runners}
num_envs_per_env_runner = 1

[env]
scenario = "paper_in_formation"
action_type = "thrust_rates"
perception = "none"

[training]
lr = 3e-4
train_batch_size_per_learner = 256
minibatch_size = 64
num_epochs = 2
use_kl_loss = false

[model]
fcnet_hiddens = [16, 16]

[evaluation]
seeds = [1000]
"""


def _config(tmp_path: Path, policies: str = "per_agent", runners: int = 1) -> Path:
    path = tmp_path / f"rllib_{policies}_{runners}.toml"
    path.write_text(SMALL.format(policies=policies, runners=runners))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One iteration with one env runner: the run folder (``--out`` relative, as users give it)."""
    import os

    import train_rllib

    work = tmp_path_factory.mktemp("rllib_run")
    here = os.getcwd()
    os.chdir(work)
    try:
        assert train_rllib.main(["--config", str(_config(work)), "--out", "run"]) == 0
    finally:
        os.chdir(here)
    return work / "run"


@pytest.fixture(scope="module")
def shared_checkpoint(tmp_path_factory):
    """One iteration of the shared-module config: its checkpoint."""
    import train_rllib

    work = tmp_path_factory.mktemp("rllib_shared")
    assert train_rllib.main(["--config", str(_config(work, policies="shared")), "--out", str(work / "run")]) == 0
    return work / "run" / "checkpoints" / "iter_0001"


@pytest.mark.slow
@needs_rllib
def test_one_iteration_with_one_env_runner_writes_a_run_that_flies(trained):
    import json

    ckpt = trained / "checkpoints" / "iter_0001"
    info = rllib.read_description(ckpt)
    assert info["policy_mapping"] == {"leader": "leader", "follower": "follower"}
    assert info["agents"]["follower"]["action_type"] == "thrust_rates"
    rows = (trained / "progress.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[0].startswith("iteration,wall_s,env_steps")
    assert int(float(rows[1].split(",")[2])) >= 256  # a train batch was sampled
    evaluation = json.loads((trained / "evaluation.json").read_text())
    assert evaluation["seeds"] == [1000] and len(evaluation["episodes"]) == 1
    assert evaluation["episodes"][0]["outcome"] in ("crashed", "completed")
    env = flexrig_env.parallel_env(scenario="paper_in_formation", action_type="thrust_rates", perception=None)
    leader, follower = (rllib.RLlibPolicy.load(ckpt, a, env=env) for a in ("leader", "follower"))
    assert leader.module is not follower.module
    obs, _ = env.reset(seed=1000)
    a = follower.act(obs["follower"], {})
    assert a.shape == (4,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
    env.close()


@pytest.mark.slow
@needs_rllib
def test_policy_acts_as_rllibs_own_env_runner(tmp_path):
    """The checkpoint flown through RLlibPolicy takes the actions RLlib's env runner takes without
    exploration, on the observations that runner saw."""
    import ray
    import train_rllib

    cfg = train_rllib.load_config(_config(tmp_path, runners=0))
    train_rllib.start_ray(cfg)
    try:
        algo, agent_module, config = train_rllib.build(cfg)
        algo.train()
        ckpt = train_rllib.save(algo, config, cfg, agent_module, tmp_path / "ckpt")
        episodes = algo.env_runner_group.local_env_runner.sample(num_timesteps=40, explore=False,
                                                                     force_reset=True)
        algo.stop()
    finally:
        ray.shutdown()
    env = flexrig_env.parallel_env(**train_rllib.env_kwargs(cfg))
    compared = 0
    for agent in ("leader", "follower"):
        policy = rllib.RLlibPolicy.load(ckpt, agent, env=env)
        for episode in episodes:
            single = episode.agent_episodes[agent]
            actions = np.clip(single.get_actions(), -1.0, 1.0)  # what RLlib sent the env (bounds [-1, 1])
            observations = single.get_observations()
            for obs, action in zip(observations, actions):
                np.testing.assert_allclose(policy.act(obs, {}), action, atol=1e-6)
                compared += 1
    assert compared >= 40
    env.close()


@pytest.mark.slow
@needs_rllib
def test_learner_batch_flags_the_ends_of_the_episodes_it_holds(tmp_path):
    """In the learner's batch, each row's loss mask and episode-end flags belong to that row's data:
    real steps are masked in, PPO's appended bootstrap step (the episode's last observation) is
    masked out, and a step is flagged terminated exactly where its agent's episode crashed. Episodes
    of several lengths (two envs) are needed: the order OrderEpisodes sorts them into must be
    settled before PPO's own first connector writes the mask and the flags."""
    import ray
    import train_rllib

    path = _config(tmp_path, policies="shared", runners=0)
    path.write_text(path.read_text().replace("num_envs_per_env_runner = 1", "num_envs_per_env_runner = 2"))
    cfg = train_rllib.load_config(path)
    train_rllib.start_ray(cfg)
    try:
        algo, _, _ = train_rllib.build(cfg)
        episodes = algo.env_runner_group.local_env_runner.sample(num_timesteps=600, explore=True, force_reset=True)
        where = {}  # observation bytes -> (step index, episode length, terminated)
        for episode in episodes:
            for single in episode.agent_episodes.values():
                observations = np.asarray(single.get_observations(), dtype=np.float32)
                for k, obs in enumerate(observations):
                    where[obs.tobytes()] = (k, len(single), bool(single.is_terminated))
        assert len({n for _, n, _ in where.values()}) > 2  # episodes of different lengths
        learner = algo.learner_group._learner
        batch = learner._learner_connector(rl_module=learner.module, batch={}, episodes=episodes, shared_data={},
                                           metrics=learner.metrics)[train_rllib.SHARED_MODULE]
        algo.stop()
    finally:
        ray.shutdown()
    obs = batch["obs"].numpy().astype(np.float32)
    mask, terminated = batch["loss_mask"].numpy(), batch["terminateds"].numpy()
    ends = 0
    for i in range(len(obs)):
        k, n, crashed = where[obs[i].tobytes()]
        assert bool(mask[i]) == (k < n), f"row {i}: step {k} of {n} masked {'in' if mask[i] else 'out'}"
        assert bool(terminated[i]) == (crashed and k == n - 1), f"row {i}: step {k} of {n}, terminated flag wrong"
        ends += bool(terminated[i])
    assert ends >= 4


@pytest.mark.slow
@needs_rllib
def test_shipped_pair_holds_the_formation_on_a_held_out_seed():
    """baselines/checkpoints/rllib_ppo_pair/ (both drones learned by RLlib's PPO) flown
    deterministically on seed 1002, which training never reset to: 15 s without a failure, the
    baseline within 5 cm of its reference after the first second (its evaluation.json: 1.4 cm RMSE
    over the whole 40 s, no crash on the ten held-out seeds on an AMD EPYC). Which seeds a pair
    crashes on can depend on the CPU: torch's float32 kernels round differently on an Intel Xeon and
    an AMD EPYC, and the flights drift apart from there (the stage-2 pair crashed on seed 1006 on
    the one and on 1000 and 1001 on the other; docs/decisions.md). Seed 1002 flew whole on both."""
    ckpt = ROOT / "baselines" / "checkpoints" / "rllib_ppo_pair"
    env = flexrig_env.parallel_env(scenario="paper_in_formation", action_type="thrust_rates", perception=None)
    policies = {a: rllib.RLlibPolicy.load(ckpt, a, env=env) for a in env.possible_agents}
    obs, infos = env.reset(seed=1002)
    errors = []
    for step in range(1500):
        obs, _, terminations, truncations, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        assert not any(terminations.values()), f"step {step}: {infos['leader']['failures']}"
        if step >= 100:
            errors.append(infos["follower"]["baseline"] - infos["follower"]["baseline_reference"])
    env.close()
    assert np.sqrt(np.mean(np.square(errors))) < 0.05


@pytest.mark.slow
@needs_rllib
def test_two_env_runners_train_bit_for_bit_from_a_seed(tmp_path):
    """Two runs of one seed with two remote env runners give the same weights, whichever runner's
    episodes reach the learner first (flexrig_env.rllib_connectors.OrderEpisodes)."""
    import train_rllib

    states = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert train_rllib.main(["--config", str(_config(tmp_path, runners=2)), "--out", str(out),
                                 "--iterations", "3"]) == 0
        modules = out / "checkpoints" / "iter_0003" / "learner_group" / "learner" / "rl_module"
        states.append({m: (modules / m / "module_state.pkl").read_bytes() for m in ("leader", "follower")})
    assert states[0] == states[1]


@pytest.mark.slow
@needs_rllib
def test_shared_policy_config_maps_both_drones_to_one_module(shared_checkpoint):
    ckpt = shared_checkpoint
    assert rllib.read_description(ckpt)["policy_mapping"] == {"leader": "shared", "follower": "shared"}
    env = flexrig_env.parallel_env(scenario="paper_in_formation", action_type="thrust_rates", perception=None)
    obs, _ = env.reset(seed=1000)
    leader, follower = (rllib.RLlibPolicy.load(ckpt, a, env=env) for a in ("leader", "follower"))
    np.testing.assert_array_equal(leader.act(obs["leader"], {}), follower.act(obs["leader"], {}))
    env.close()


@pytest.mark.slow
@needs_rllib
def test_init_from_starts_each_drones_module_from_a_shared_checkpoint(shared_checkpoint, tmp_path):
    """``init_from`` a shared run: both per-drone modules start with the shared module's weights."""
    import ray
    import torch
    import train_rllib

    ckpt = shared_checkpoint
    shared = rllib.RLlibPolicy.load(ckpt, "leader").module.state_dict()
    path = _config(tmp_path, runners=0)
    path.write_text(path.read_text().replace("seed = 3", f"seed = 3\ninit_from = {str(ckpt)!r}"))
    cfg = train_rllib.load_config(path)
    train_rllib.start_ray(cfg)
    try:
        algo, agent_module, _ = train_rllib.build(cfg)
        for module_id in ("leader", "follower"):
            results = algo.learner_group.foreach_learner(lambda learner, m=module_id: learner.module[m].state_dict())
            learned = next(iter(results)).get()  # the one (local) learner's answer
            assert all(torch.equal(learned[k], shared[k]) for k in shared)  # the modules that train
            acting = algo.get_module(module_id).state_dict()  # the env runner's, inference only: no value head
            assert all(torch.equal(acting[k], shared[k]) for k in acting if not k.startswith("vf."))
        algo.stop()
    finally:
        ray.shutdown()
    path.write_text(path.read_text().replace(str(ckpt), str(tmp_path / "nothing")))
    with pytest.raises(ValueError, match="init_from: no RLlib checkpoint"):
        train_rllib.load_config(path)


@pytest.mark.slow
@needs_rllib
def test_checkpoint_refuses_an_env_it_was_not_trained_for(trained):
    ckpt = trained / "checkpoints" / "iter_0001"
    env = flexrig_env.parallel_env(scenario="paper_in_formation", action_type="thrust_torque", perception=None)
    with pytest.raises(ValueError, match="action_type='thrust_rates', env has 'thrust_torque'"):
        rllib.RLlibPolicy.load(ckpt, "follower", env=env)
    with pytest.raises(ValueError, match="not 'wingman'"):
        rllib.RLlibPolicy.load(ckpt, "wingman")
    env.close()


@pytest.mark.slow
@needs_rllib
def test_flexrig_fly_flies_an_rllib_checkpoint(trained, tmp_path):
    from flexrig_env.cli import main

    ckpt = os.path.relpath(trained / "checkpoints" / "iter_0001")  # relative, as users type it
    out = tmp_path / "run"
    code = main(["fly", "--scenario", "paper_in_formation", "--leader", ckpt, "--follower", ckpt, "--duration",
                 "0.5", "--perception", "none", "--out", str(out), "--quiet"])
    assert code in (0, 3)  # completed, or an untrained pair crashed (reported as a crash)
    config = (out / "config.toml").read_text()
    assert ckpt in config and 'action_type = "thrust_rates"' in config  # from the checkpoint


@needs_rllib
def test_bad_rllib_config_is_refused_naming_the_key(tmp_path):
    import train_rllib

    for shipped in ("rllib_ppo_pair", "rllib_ppo_shared"):  # the shipped configs pass every check
        cfg = train_rllib.load_config(ROOT / "baselines" / "configs" / f"{shipped}.toml")
        assert cfg["policies"] == shipped.split("_")[-1].replace("pair", "per_agent")

    base = SMALL.format(policies="per_agent", runners=1)
    for change, key in ((base + "\nbatch = 3\n", "batch"), (base.replace('"per_agent"', '"each"'), "policies"),
                        (base.replace("num_env_runners = 1", "num_env_runners = -1"), "num_env_runners"),
                        (base.replace("seeds = [1000]", "seeds = []"), "seeds"),
                        (base.replace("lr = 3e-4", "lrr = 3e-4"), r"\[training\] unknown key\(s\) \['lrr'\]"),
                        (base.replace("fcnet_hiddens", "hiddens"), "hiddens"),
                        (base.replace('algorithm = "PPO"', 'algorithm = "SAC"'), "algorithm")):
        path = tmp_path / "bad.toml"
        path.write_text(change)
        with pytest.raises(ValueError, match=key):
            train_rllib.load_config(path)


# -- without RLlib ---------------------------------------------------------------------------------
def test_an_rllib_checkpoint_directory_is_a_policy_spec(tmp_path):
    assert policy_problem(str(tmp_path)) is not None  # a directory, but no RLlib checkpoint
    (tmp_path / "rllib_checkpoint.json").write_text("{}")
    assert policy_problem(str(tmp_path)) is None
    assert "RLlib checkpoint directory" in policy_problem("no/such/dir")


def test_rllib_policy_load_names_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        rllib.RLlibPolicy.load(tmp_path / "missing", "follower")
    if not HAVE_RLLIB:
        with pytest.raises(ValueError, match=r"pip install 'flexrig-env\[rllib\]'"):
            rllib.RLlibPolicy.load(tmp_path, "follower")
    else:
        with pytest.raises(ValueError, match="not an RLlib algorithm checkpoint"):
            rllib.RLlibPolicy.load(tmp_path, "follower")
