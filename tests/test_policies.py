"""Policies swap freely per agent; rollout metrics; SB3 round trip; the training script's smoke run."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import flexrig_env
from flexrig_env import checkpoint
from flexrig_env.policies import MPCPolicy, RandomPolicy, ReferenceController, SB3Policy, rollout

sb3 = pytest.importorskip("stable_baselines3", reason="the RL parts need the [rl] extra")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A PPO follower trained for a few hundred steps (behaviour is not the point: plumbing is)."""
    import gymnasium

    env = gymnasium.make("FlexRig/Follower-v0", perception=None, action_type="thrust_rates")
    model = sb3.PPO("MlpPolicy", env, n_steps=128, batch_size=64, seed=0, device="cpu")
    model.learn(256)
    path = tmp_path_factory.mktemp("ckpt") / "ppo_follower.zip"
    model.save(str(path))
    return model, path


@pytest.mark.slow
def test_sb3_policy_round_trip_acts_identically(tiny_model):
    model, path = tiny_model
    loaded = SB3Policy.load(path)
    direct = SB3Policy(model)
    env = flexrig_env.parallel_env(perception=None, action_type="thrust_rates")
    obs, infos = env.reset(seed=3)
    for _ in range(20):
        a1 = loaded.act(obs["follower"], infos["follower"])
        a2 = direct.act(obs["follower"], infos["follower"])
        np.testing.assert_array_equal(a1, a2)
        obs, *_ , infos = env.step({"leader": np.zeros(4, np.float32), "follower": a1})
        if not env.agents:
            break


def test_sb3_load_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        SB3Policy.load(tmp_path / "nope_follower.zip")
    bogus = tmp_path / "xyz_follower.zip"
    bogus.write_bytes(b"")
    with pytest.raises(ValueError, match="unknown SB3 algorithm 'XYZ'"):
        SB3Policy.load(bogus)


@pytest.mark.slow
@pytest.mark.parametrize("pairing", ["mpc+sb3", "sb3+sb3", "reference+random"])
def test_policies_swap_in_the_parallel_loop(tiny_model, pairing):
    model, _ = tiny_model
    env = flexrig_env.parallel_env(perception=None, action_type="thrust_rates", max_cycles=40)
    make = {"mpc": lambda a: MPCPolicy(env, a), "sb3": lambda a: SB3Policy(model),
            "reference": lambda a: ReferenceController(env, a), "random": lambda a: RandomPolicy(env, a)}
    lead, fol = pairing.split("+")
    results = rollout(env, {"leader": make[lead]("leader"), "follower": make[fol]("follower")}, seeds=[0])
    r = results[0]
    assert r["steps"] >= 1 and set(r["compute_ms_per_step"]) == {"leader", "follower"}
    assert all(v >= 0 for v in r["compute_ms_per_step"].values())


def test_rollout_metrics_on_a_hand_checkable_case():
    """Two reference controllers hovering in formation: nothing moves, every step is rewarded the same."""
    env = flexrig_env.parallel_env(scenario="hover", perception=None, max_cycles=150)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    res = rollout(env, pol, seeds=[0, 1])
    assert [r["seed"] for r in res] == [0, 1]
    for r in res:
        assert r["steps"] == 150 and r["truncated"] and r["termination_reason"] is None
        w = env.reward_weights
        for agent in env.possible_agents:
            terms = r["reward_terms"][agent]
            assert r["return"][agent] == pytest.approx(sum(getattr(w, k) * v for k, v in terms.items()), rel=1e-9)
            # Hovering on the spot, a few cm off the reference at most: each step's formation and attitude
            # terms are within 0.5% of their maximum 1, so each sum is within 0.5% of the 150 steps.
            assert 0.995 * 150 < terms["formation"] <= 150 and 0.995 * 150 < terms["attitude"] <= 150
            assert terms["overlap"] == 0.0 and terms["safety"] == 0.0  # no perception; 1 m apart, no failure
        assert r["baseline_rmse"] < 0.05 and r["yaw_mad"] < 0.05
    # The same episode flown by hand: rollout's sums are the sums of the steps' rewards and terms.
    obs, infos = env.reset(seed=1)
    for p in pol.values():
        p.reset(1)
    returns = dict.fromkeys(env.possible_agents, 0.0)
    sums = {a: {} for a in env.possible_agents}
    steps = 0
    while env.agents:
        obs, rewards, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        steps += 1
        for a in env.possible_agents:
            returns[a] += rewards[a]
            for k, v in infos[a]["reward_terms"].items():
                sums[a][k] = sums[a].get(k, 0.0) + v
    assert steps == res[1]["steps"]
    for a in env.possible_agents:
        assert res[1]["return"][a] == pytest.approx(returns[a], rel=1e-12)
        assert res[1]["reward_terms"][a] == pytest.approx(sums[a], rel=1e-12)
    # Different seeds perturb the start differently.
    assert res[0]["return"]["leader"] != res[1]["return"]["leader"]


def test_rollout_needs_every_agent():
    env = flexrig_env.parallel_env(perception=None)
    with pytest.raises(ValueError, match="no policy for agent"):
        rollout(env, {"leader": ReferenceController(env, "leader")}, seeds=[0])


@pytest.mark.slow
@pytest.mark.parametrize("config", ["ppo_follower.toml", "sac_follower.toml", "ppo_shared.toml", "sac_shared.toml",
                                    "ppo_follower_rgb.toml", "ppo_rig_follower.toml"])
def test_training_script_smoke(tmp_path, config):
    out = tmp_path / "train"
    proc = subprocess.run([sys.executable, str(ROOT / "baselines" / "train.py"), "--config",
                           str(ROOT / "baselines" / "configs" / config), "--timesteps", "300", "--out", str(out),
                           "--eval-episodes", "1"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    model = config.replace(".toml", ".zip")
    for name in (model, "config.toml", "progress.csv", "evaluation.json"):
        assert (out / name).exists(), name
    sys.path.insert(0, str(ROOT / "baselines"))
    from train import env_kwargs, load_config

    cfg = load_config(ROOT / "baselines" / "configs" / config)
    env = flexrig_env.parallel_env(**{k: v for k, v in env_kwargs(cfg).items() if k != "agent"})  # the view's
    obs, infos = env.reset(seed=0)
    # every checkpoint written, the periodic ones too, knows its env
    periodic = sorted((out / "checkpoints").glob("*.zip"))
    assert periodic and all(checkpoint.read(p)["action_type"] == cfg["env"]["action_type"] for p in periodic)
    description = checkpoint.read(out / model)
    learner = cfg["env"].get("agent", "follower")  # a rig's config names its follower
    assert description["agent"] == ("both" if cfg.get("shared_policy") else learner)
    assert description["scenario_name"] == cfg["env"]["scenario"] and description["algorithm"] == cfg["algorithm"]
    policy = SB3Policy.load(out / model, env=env, agent=learner)  # checked against the env: it fits
    for agent in (env.possible_agents if cfg.get("shared_policy") else [learner]):  # the shared one flies either
        action = policy.act(obs[agent], infos[agent])
        assert action.shape == (4,) and np.isfinite(action).all()
    evaluation = __import__("json").loads((out / "evaluation.json").read_text())
    assert evaluation["episodes"][0]["steps"] > 1 and set(evaluation["episodes"][0]["return"]) == set(env.agents)


@pytest.mark.slow
def test_the_takeoff_followers_stages_chain_from_one_another(tmp_path):
    """The take-off follower's five stage configs and the robust one, each a few hundred steps:
    every stage starts from the one before (``init_from`` under ``runs/train/``, found from the
    working directory), and the last is judged where its ``[evaluation]`` table says."""
    import json

    def train(config: str) -> None:
        proc = subprocess.run([sys.executable, str(ROOT / "baselines" / "train.py"), "--config",
                               str(ROOT / "baselines" / "configs" / f"{config}.toml"), "--timesteps", "300",
                               "--out", f"runs/train/{config}", "--eval-episodes", "1"],
                              capture_output=True, text=True, timeout=600, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]

    for config in ("ppo_follower_takeoff_stage1", "ppo_follower_takeoff_stage2", "ppo_follower_takeoff_stage3",
                   "ppo_follower_takeoff_stage4", "ppo_follower_takeoff", "ppo_follower_robust"):
        train(config)
        assert checkpoint.read(tmp_path / "runs" / "train" / config / f"{config}.zip")["scenario_name"] == \
            "paper_sinusoid"
    evaluation = json.loads((tmp_path / "runs" / "train" / "ppo_follower_takeoff" / "evaluation.json").read_text())
    assert evaluation["scenario"] == "paper_sinusoid" and evaluation["leader"] == "mpc"
    assert [e["seed"] for e in evaluation["episodes"]] == [5000]


@pytest.mark.slow
def test_stop_at_gives_the_longer_runs_checkpoint_bit_for_bit(tmp_path):
    """A run stopped at ``stop_at`` (its decaying rate still spanning ``total_timesteps``) ends with
    the weights of the periodic checkpoint that the whole run writes at that step."""
    import torch

    base = (ROOT / "baselines" / "configs" / "ppo_follower.toml").read_text()
    base = base.replace("total_timesteps = 2_000_000", "total_timesteps = 60").replace("n_envs = 4", "n_envs = 1")
    base = base.replace("learning_rate = 3e-4", 'learning_rate = "lin_1e-3"').replace("n_steps = 1024", "n_steps = 8")
    base = base.replace("batch_size = 256", "batch_size = 8")
    (tmp_path / "whole.toml").write_text(base)
    (tmp_path / "stopped.toml").write_text(base.replace("n_envs = 1", "n_envs = 1\nstop_at = 24"))
    for name in ("whole", "stopped"):
        proc = subprocess.run([sys.executable, str(ROOT / "baselines" / "train.py"), "--config",
                               str(tmp_path / f"{name}.toml"), "--out", str(tmp_path / name), "--eval-episodes", "1"],
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
    stopped = sb3.PPO.load(tmp_path / "stopped" / "stopped.zip", device="cpu")
    at_24 = sb3.PPO.load(tmp_path / "whole" / "checkpoints" / "whole_24_steps.zip", device="cpu")
    whole = sb3.PPO.load(tmp_path / "whole" / "whole.zip", device="cpu")
    same = [torch.equal(a, b) for a, b in zip(stopped.policy.state_dict().values(), at_24.policy.state_dict().values())]
    assert all(same)
    assert not all(torch.equal(a, b) for a, b in zip(stopped.policy.state_dict().values(),
                                                     whole.policy.state_dict().values()))
    assert stopped.num_timesteps == 24


def test_a_linearly_decaying_learning_rate_is_spelled_as_in_rl_zoo():
    sys.path.insert(0, str(ROOT / "baselines"))
    from train_options import algorithm_kwargs

    rate = algorithm_kwargs({"algorithm_kwargs": {"learning_rate": "lin_3e-4", "gamma": 0.9}})
    assert rate["gamma"] == 0.9
    assert rate["learning_rate"](1.0) == pytest.approx(3e-4) and rate["learning_rate"](0.25) == pytest.approx(7.5e-5)
    assert algorithm_kwargs({"algorithm_kwargs": {"learning_rate": 1e-3}})["learning_rate"] == 1e-3
    for bad in ("fast", "lin_", "lin_-1e-4", "lin_x"):
        with pytest.raises(ValueError, match=r"algorithm_kwargs\.learning_rate"):
            algorithm_kwargs({"algorithm_kwargs": {"learning_rate": bad}})


def test_warm_start_copies_the_weights_and_widens_the_exploration():
    """``init_from``: the new model acts as the checkpoint does; ``init_log_std`` resets its spread;
    a missing checkpoint is refused by name."""
    import gymnasium
    import torch

    sys.path.insert(0, str(ROOT / "baselines"))
    from train_options import warm_start

    env = gymnasium.make("FlexRig/Follower-v0", scenario="paper_sinusoid", action_type="thrust_rates", perception=None)
    model = sb3.PPO("MlpPolicy", env, policy_kwargs={"net_arch": [128, 128]}, device="cpu", seed=3)
    source = sb3.PPO.load(ROOT / "baselines" / "checkpoints" / "ppo_follower.zip", device="cpu")
    obs, _ = env.reset(seed=0)
    assert not np.array_equal(model.predict(obs, deterministic=True)[0], source.predict(obs, deterministic=True)[0])
    warm_start(model, sb3.PPO, {"init_from": "baselines/checkpoints/ppo_follower.zip", "init_log_std": -1.0})
    for _ in range(5):
        assert np.array_equal(model.predict(obs, deterministic=True)[0], source.predict(obs, deterministic=True)[0])
        obs, *_ = env.step(env.action_space.sample())
    assert torch.all(model.policy.log_std == -1.0)
    with pytest.raises(ValueError, match=r"init_from: no checkpoint at 'nowhere\.zip'"):
        warm_start(model, sb3.PPO, {"init_from": "nowhere.zip"})


@pytest.mark.slow
def test_benchmark_script_writes_table_json_and_plots(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "baselines" / "benchmark.py"), "--episodes", "1",
                           "--duration", "3", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    md = (tmp_path / "benchmark.md").read_text()
    assert md.startswith("The paper's experiment") and "| mpc |" in md and "| random |" in md
    assert "time to formation" in md and "wind 3 m/s" in md and "rotor at 80%" in md
    import json

    result = json.loads((tmp_path / "benchmark.json").read_text())
    summary = result["summary"]
    assert summary["mpc"]["crashes"] == 0 and summary["mpc"]["episodes"] == 1
    paper = result["paper_experiment"]
    assert set(paper) == {"still air", "wind 3 m/s + turbulence 1 m/s", "follower rotor at 80%"}
    still = paper["still air"]["episodes"]
    assert still["mpc"][0]["outcome"] == "completed" and still["random"][0]["outcome"] == "crashed"
    assert 0 < still["mpc"][0]["map_aligned_median"] < 0.2  # the SfM map of the take-off, scored on the truth
    # the map's flight (rendered, again) flew as the one scored: cameras do not act on the physics
    assert still["mpc"][0]["map_flight"] == {"outcome": "completed", "steps": still["mpc"][0]["steps"]}
    assert result["paper_seeds"] == [5000]
    assert (tmp_path / "benchmark.png").stat().st_size > 0


def fly_shipped(name: str) -> list[dict]:
    """A shipped follower checkpoint beside the reference leader on two held-out seeds (15 s)."""
    ckpt = ROOT / "baselines" / "checkpoints" / f"{name}.zip"
    sc = flexrig_env.builtin_scenario("paper_in_formation").replace(duration=15.0)
    env = flexrig_env.parallel_env(scenario=sc, action_type="thrust_rates", perception=None)
    return rollout(env, {"leader": ReferenceController(env, "leader"),
                         "follower": SB3Policy.load(ckpt, env=env, agent="follower")},
                   seeds=[2000, 2001])


@pytest.mark.slow
def test_shipped_ppo_follower_holds_the_formation_on_held_out_seeds():
    """The issue's targets for the learned follower, on seeds it was not trained on (shortened flights)."""
    for r in fly_shipped("ppo_follower"):
        assert r["termination_reason"] is None and r["steps"] == 1500
        assert r["baseline_rmse"] <= 0.05
        assert max(r["roll_mad"], r["pitch_mad"], r["yaw_mad"]) <= 0.05


@pytest.mark.slow
def test_shipped_sac_follower_flies_without_crashing():
    """The shipped SAC follower as the README reports it: it does not meet the follower targets
    (outside the 5 cm formation tolerance for the first 27 s of each flight), but it never crashes
    on held-out seeds, which random actions do within a second."""
    for r in fly_shipped("sac_follower"):
        assert r["termination_reason"] is None and r["steps"] == 1500

