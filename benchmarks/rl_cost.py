"""What learning from images costs: the state-based and the image-based follower configs side by side.

For each config (``baselines/configs/ppo_follower.toml``: MLP on the state;
``ppo_follower_rgb.toml``: CNN on the 64x48 onboard image beside the state) it measures, on one
core: env steps/s of ``FlexRig/Follower-v0`` under random actions; PPO training throughput
(environment steps/s, including the updates) over a short run; the rollout buffer's size; peak
memory; and the wall time the config's ``total_timesteps`` would take at that rate.

    python benchmarks/rl_cost.py [--train-steps 16384] [--out benchmarks/results/rl_cost.json]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "baselines"))

from _common import machine, pin_to_one_core, write_json  # noqa: E402
from train import env_kwargs, load_config  # noqa: E402

CONFIGS = ("ppo_follower", "ppo_follower_rgb")


def env_rate(cfg: dict, steps: int) -> float:
    import gymnasium

    env = gymnasium.make(cfg["env_id"], **env_kwargs(cfg))
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def train_rate(cfg: dict, steps: int) -> dict:
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(cfg["env_id"], n_envs=int(cfg.get("n_envs", 1)), seed=0, env_kwargs=env_kwargs(cfg))
    algo = getattr(sb3, cfg["algorithm"].upper())
    model = algo(cfg.get("policy", "MlpPolicy"), venv, seed=0, device="cpu", verbose=0,
                 **cfg.get("algorithm_kwargs", {}))
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    buffer = getattr(model, "rollout_buffer", None)
    obs = getattr(buffer, "observations", None)
    nbytes = sum(v.nbytes for v in obs.values()) if isinstance(obs, dict) else getattr(obs, "nbytes", 0)
    params = sum(p.numel() for p in model.policy.parameters())
    venv.close()
    return {"steps": int(model.num_timesteps), "wall_s": wall, "steps_per_s": model.num_timesteps / wall,
            "rollout_buffer_observation_mb": nbytes / 2**20, "policy_parameters": int(params)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env-steps", type=int, default=2000)
    parser.add_argument("--train-steps", type=int, default=16384)
    parser.add_argument("--out", default=str(HERE / "results" / "rl_cost.json"))
    args = parser.parse_args()
    core = pin_to_one_core()
    import torch

    torch.set_num_threads(1)
    results = {}
    for name in CONFIGS:
        cfg = load_config(HERE.parent / "baselines" / "configs" / f"{name}.toml")
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        row = {"config": f"baselines/configs/{name}.toml", "policy": cfg.get("policy", "MlpPolicy"),
               "obs_type": cfg.get("env", {}).get("obs_type", "state"),
               "env_steps_per_s": env_rate(cfg, args.env_steps), **train_rate(cfg, args.train_steps)}
        row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        row["peak_rss_growth_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        row["total_timesteps"] = int(cfg["total_timesteps"])
        row["projected_hours"] = cfg["total_timesteps"] / row["steps_per_s"] / 3600
        results[name] = row
        print(f"{name:18s} env {row['env_steps_per_s']:8.0f} steps/s  PPO {row['steps_per_s']:7.0f} steps/s  "
              f"buffer {row['rollout_buffer_observation_mb']:6.1f} MB  params {row['policy_parameters']:,}  "
              f"{row['total_timesteps']:,} steps in {row['projected_hours']:.2f} h")
    state, rgb = results["ppo_follower"], results["ppo_follower_rgb"]
    payload = {"benchmark": "rl_cost", "machine": machine(), "pinned_core": core, "torch_threads": 1,
               "results": results,
               "ratios": {"env_slowdown": state["env_steps_per_s"] / rgb["env_steps_per_s"],
                          "training_slowdown": state["steps_per_s"] / rgb["steps_per_s"]},
               "note": "image frames at 64x48 rendered by llvmpipe (MUJOCO_GL=" + str(os.environ.get("MUJOCO_GL"))
                       + ") at the 20 Hz camera rate and held between camera ticks"}
    print(f"image-based: env {payload['ratios']['env_slowdown']:.1f}x slower, "
          f"training {payload['ratios']['training_slowdown']:.1f}x slower")
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
