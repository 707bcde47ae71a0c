"""A learner connector that makes RLlib's training with remote env runners reproducible from its seed.

RLlib gathers the env runners' episodes in the order they finish (``ray.wait``), which changes from
run to run; the learner then cuts its minibatches from that order, so two runs of one seed diverge
after the first update. :class:`OrderEpisodes`, first in the learner's connector pipeline, sorts
the episodes by their content, an order that depends on the sampled data alone.
:class:`OrderedPPOTorchLearner` puts it first, before PPO's own first piece
(``AddOneTsToEpisodesAndTruncate``), which writes the loss mask and the episode-end flags into the
batch in the episodes' order: sorted after that piece, the observations and rewards would land in
another order than their mask and flags. Imports RLlib: only the training script loads it.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.connectors.connector_v2 import ConnectorV2


def episode_key(episode: Any) -> tuple[int, str]:
    """A multi-agent episode's length and a digest of every agent's observations and rewards."""
    digest = hashlib.sha1()
    for agent in sorted(episode.agent_episodes):
        single = episode.agent_episodes[agent]
        digest.update(str(agent).encode())
        digest.update(np.ascontiguousarray(single.get_observations(), dtype=np.float64).tobytes())
        digest.update(np.ascontiguousarray(single.get_rewards(), dtype=np.float64).tobytes())
    return episode.env_steps(), digest.hexdigest()


class OrderEpisodes(ConnectorV2):
    """Sorts the learner's episodes in place by :func:`episode_key`; the batch passes unchanged."""

    def __call__(self, *, rl_module: Any, batch: Any, episodes: list, explore: bool | None = None,
                 shared_data: dict | None = None, **kwargs: Any) -> Any:
        episodes.sort(key=episode_key)
        return batch


class OrderedPPOTorchLearner(PPOTorchLearner):
    """RLlib's PPO torch learner with :class:`OrderEpisodes` at the head of its connector pipeline
    (a custom ``learner_connector`` would come after PPO's ``AddOneTsToEpisodesAndTruncate``)."""

    def build(self) -> None:
        super().build()
        self._learner_connector.prepend(OrderEpisodes())
