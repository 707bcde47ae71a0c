"""What a trained checkpoint knows about the env it was trained for, and the check against another env.

``baselines/train.py`` writes the description of the training env into every SB3 checkpoint it
saves, as ``flexrig_env.json`` inside the zip (SB3 loads only its own entries, so the file still
loads as before, and the description cannot be separated from the weights):

- the interface, checked when the checkpoint is loaded into an env (:func:`problems`): the agent it
  flies, the action type, the observation type and state layout (field names and slices), whether
  the baseline is an action, the control rate, and the spaces (types, shapes, dtypes, and the
  action bounds; not the state's bounds, which follow the scenario's flight volume);
- the provenance, recorded and not checked: the env id, the scenario (its name and its whole
  table), the reward weights, the perception, the algorithm and the package version. Flying a
  follower in another scenario or scoring it with other weights is an experiment, not an error.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

MEMBER = "flexrig_env.json"  # the description's name inside the SB3 zip
FORMAT = 1
CHECKED = ("agent", "action_type", "obs_type", "observation_layout", "baseline_control", "control_rate")


def space_summary(space: Any, bounds: bool = True) -> dict[str, Any]:
    """A gymnasium space as plain data: its type, shape, dtype and (for a Box, with ``bounds``) its
    bounds; a Dict's by key."""
    kind = type(space).__name__
    if kind == "Dict":
        return {"type": "Dict", "spaces": {k: space_summary(s, bounds) for k, s in space.spaces.items()}}
    out: dict[str, Any] = {"type": kind, "shape": list(space.shape or ()), "dtype": str(space.dtype)}
    if kind == "Box" and bounds:
        out["low"], out["high"] = np.asarray(space.low).tolist(), np.asarray(space.high).tolist()
    return out


def describe(env: Any, agent: str, *, env_id: str, algorithm: str) -> dict[str, Any]:
    """The description of a policy for ``agent`` trained in ``env``: a flexrig Gymnasium view (its
    spaces are the learner's) or the parallel env (``agent``'s spaces; ``agent="both"`` for one
    policy that flies every drone)."""
    import flexrig_env

    env = getattr(env, "unwrapped", env)  # a gymnasium.make wrapper: the view inside
    par = getattr(env, "parallel_env", env)
    if hasattr(env, "parallel_env"):
        obs_space, act_space = env.observation_space, env.action_space
    else:
        probe = par.possible_agents[-1] if agent == "both" else agent
        obs_space, act_space = par.observation_space(probe), par.action_space(probe)
    cfg = par.config
    layout = [[name, s.start, s.stop] for name, s in par.obs_layout.items()] if cfg.obs_type != "rgb" else None
    return {
        "format": FORMAT, "package": "flexrig_env", "version": flexrig_env.__version__,
        "env_id": env_id, "algorithm": algorithm.upper(), "agent": agent,
        "action_type": cfg.action_type, "obs_type": cfg.obs_type, "observation_layout": layout,
        "baseline_control": cfg.baseline_control, "control_rate": cfg.control_rate,
        "perception": cfg.perception, "scenario_name": par.scenario.name, "scenario": par.scenario.to_dict(),
        "reward_weights": dataclasses.asdict(cfg.reward_weights),
        "observation_space": space_summary(obs_space), "action_space": space_summary(act_space),
    }


def write(path: str | Path, description: dict[str, Any]) -> None:
    """Put ``description`` into the SB3 zip at ``path`` (replacing one there): written beside the
    file and moved over it (its permissions kept), so a failure leaves the checkpoint as it was and
    nothing beside it."""
    path = Path(path)
    text = json.dumps(description, indent=1, sort_keys=True)  # fails here, before any file, if it cannot
    tmp = path.with_name(f".{path.name}.describing")
    try:
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for item in src.infolist():
                if item.filename != MEMBER:
                    dst.writestr(item, src.read(item.filename))
            member = zipfile.ZipInfo(MEMBER, date_time=(1980, 1, 1, 0, 0, 0))  # the same bytes every time
            member.compress_type = zipfile.ZIP_DEFLATED
            dst.writestr(member, text)
        tmp.chmod(path.stat().st_mode & 0o7777)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read(path: str | Path) -> dict[str, Any] | None:
    """The description inside the SB3 zip at ``path``; None for a checkpoint saved without one.
    Raises ``ValueError`` naming the file when it is no zip or its description is unreadable."""
    try:
        with zipfile.ZipFile(path) as archive:
            if MEMBER not in archive.namelist():
                return None
            description = json.loads(archive.read(MEMBER))
    except zipfile.BadZipFile:
        raise ValueError(f"{str(path)!r} is not an SB3 checkpoint (not a zip file)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{str(path)!r}: its {MEMBER} is not readable JSON ({exc})") from None
    if not isinstance(description, dict):
        raise ValueError(f"{str(path)!r}: its {MEMBER} holds {type(description).__name__}, not a description")
    return description


def problems(description: dict[str, Any] | None, model: Any, env: Any, agent: str) -> list[str]:
    """What makes the checkpoint (its ``description``, None for an old file, and the loaded SB3
    ``model``) unfit to fly ``agent`` of ``env`` (the parallel env or a Gymnasium view): each
    mismatched interface field as ``checkpoint expects action_type='thrust_rates', env has
    'thrust_torque'``, then the spaces. Empty when it fits."""
    env = getattr(env, "unwrapped", env)  # a gymnasium.make wrapper: the view inside
    par = getattr(env, "parallel_env", env)
    if hasattr(env, "parallel_env"):
        obs_space, act_space = env.observation_space, env.action_space
    else:
        par.description.check_agent(agent)
        obs_space, act_space = par.observation_space(agent), par.action_space(agent)
    out = []
    if description is not None:
        cfg = par.config
        layout = [[name, s.start, s.stop] for name, s in par.obs_layout.items()] if cfg.obs_type != "rgb" else None
        here = {"action_type": cfg.action_type, "obs_type": cfg.obs_type, "observation_layout": layout,
                "baseline_control": cfg.baseline_control, "control_rate": cfg.control_rate}
        trained = description.get("agent")
        flown = getattr(env, "agent", None) if hasattr(env, "parallel_env") else agent  # a follower's view names it
        if flown is not None and trained not in ("both", flown):
            out.append(f"checkpoint flies {trained!r}, asked to fly {flown!r}")
        for key, value in here.items():
            if key not in description or description[key] == value:
                continue
            if key == "observation_layout":
                sizes = [(v[-1][2] if v else None) for v in (description[key], value)]
                out.append(f"checkpoint expects another state layout ({sizes[0]} floats; env has {sizes[1]})")
            else:
                out.append(f"checkpoint expects {key}={description[key]!r}, env has {value!r}")
    # Types, shapes and dtypes must agree, and the action bounds (what an action means); the state's
    # bounds follow the scenario's flight volume, which a policy may be flown outside of.
    for name, theirs, ours, bounds in (("observation space", model.observation_space, obs_space, False),
                                       ("action space", model.action_space, act_space, True)):
        fits = (space_summary(ours, bounds), space_summary(_channels_first(ours), bounds))
        if space_summary(theirs, bounds) not in fits:
            out.append(f"checkpoint's {name} {_short(theirs)} differs from the env's {_short(ours)}")
    return out


def _channels_first(space: Any) -> Any:
    """``space`` as SB3 trains on it: images (H, W, C) transposed to (C, H, W), in a Dict too
    (SB3's ``VecTransposeImage``; its ``predict`` transposes the env's images back)."""
    from gymnasium import spaces

    try:
        from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
        from stable_baselines3.common.vec_env import VecTransposeImage
    except ImportError:  # no SB3 here (an RLlib checkpoint): nothing transposes images
        return space

    if isinstance(space, spaces.Dict):
        return spaces.Dict({k: _channels_first(s) for k, s in space.spaces.items()})
    if is_image_space(space, check_channels=True) and not is_image_space_channels_first(space):
        return VecTransposeImage.transpose_space(space)
    return space


def _short(space: Any) -> str:
    shape = getattr(space, "shape", None)
    return f"{type(space).__name__}{tuple(shape) if shape else ''}"
