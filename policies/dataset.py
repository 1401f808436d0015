"""Training samples from demonstration episodes: the perturb -> truncate -> keyframe -> token
pipeline of the Adaptor paper (§IV-A), applied afresh to every sample.

A sample is one control step ``t`` of one episode. Its intent is the operator's part of the
demonstration, the prefix of the episode's action trajectory ξ* (the teleoperation commands)
up to ``t``: perturbed with the Gaussian tube, cropped at the end (temporal truncation, so the
policy learns to take over from an interrupted demonstration), reduced to keyframes and turned
into tokens. The target is the expert's action chunk ``A_t = (a_t, ..., a_{t+H-1})``, padded
with its last action (and masked) past the episode's end.

Everything the model sees is normalised with the dataset's statistics (mean / std per
dimension of states and actions), which are stored with each checkpoint; intent keyframes are
normalised like actions. Each sample's randomness comes from ``(seed, epoch, index)``, so a run
is reproducible and every epoch draws new perturbations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import Field

from drivers import ConfigModel
from drivers.episode import Episode

from .intent_tokens import IntentTokenConfig, IntentTokenizer, IntentTokens
from .keyframes import BIMANUAL_JOINT_TYPES, KeyframeConfig, extract_keyframes
from .perturbation import GaussianTube, PerturbationConfig
from .truncation import TemporalTruncation, TruncationConfig

__all__ = ["DatasetConfig", "IntentDataset", "Normalizer", "intent_tokens_for"]


class DatasetConfig(ConfigModel):
    """How episodes become training samples."""

    horizon: int = Field(50, ge=1)
    """Action chunk length H."""
    keyframes: KeyframeConfig = KeyframeConfig(eta=2.0)
    perturbation: PerturbationConfig = PerturbationConfig(dimension_types=BIMANUAL_JOINT_TYPES)
    truncation: TruncationConfig = TruncationConfig()
    tokens: IntentTokenConfig = IntentTokenConfig()
    settle_probability: float = Field(0.0, ge=0.0, le=1.0, allow_inf_nan=False)
    """Chance that a sample's state is replaced by where the arms settle when they hold the
    previous action (joints at it; a gripper at the larger of measured and commanded: it
    reaches an opening command, but an object may stop a closing one). A lock-step episode's
    state trails its commands by the servos' lag, but a hand-over through the service pauses
    first (the task is claimed, the first chunk inferred) and the arms come to rest on the
    operator's last command: without such samples the policy sees a state it never trained
    on. 0: off (the shipped policy's first run; its fine-tune used 0.5)."""


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension mean and std of states and actions (std floored so constants stay finite)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def fit(cls, episodes: Sequence[Episode], min_std: float = 1e-3) -> Normalizer:
        states = np.concatenate([e.qpos for e in episodes])
        actions = np.concatenate([e.action for e in episodes])
        return cls(states.mean(0), np.maximum(states.std(0), min_std), actions.mean(0),
                   np.maximum(actions.std(0), min_std))  # fmt: skip

    def state(self, q: np.ndarray) -> np.ndarray:
        return (q - self.state_mean) / self.state_std

    def action(self, a: np.ndarray) -> np.ndarray:
        return (a - self.action_mean) / self.action_std

    def unaction(self, a: np.ndarray) -> np.ndarray:
        return a * self.action_std + self.action_mean

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> Normalizer:
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in ("state_mean", "state_std", "action_mean", "action_std")))


def intent_tokens_for(
    intent: np.ndarray, times_s: np.ndarray, config: DatasetConfig, normalizer: Normalizer, tokenizer: IntentTokenizer
) -> IntentTokens:
    """Keyframes of a (raw-unit) intent trajectory, normalised and tokenised: what training and
    inference both feed the Intention Expert."""
    keys = extract_keyframes(intent, config.keyframes, times_s)
    return tokenizer.tokenize(normalizer.action(intent[keys]), times_s[keys], start_s=float(times_s[0]))


class IntentDataset(torch.utils.data.Dataset):
    """One sample per (episode, step).

    Args:
        episodes: the demonstrations (14-D ALOHA layout).
        config: the pipeline.
        normalizer: statistics (default: fitted on ``episodes``).
        seed: base seed of every sample's randomness.
    """

    def __init__(
        self, episodes: Sequence[Episode], config: DatasetConfig | None = None, normalizer: Normalizer | None = None,
        seed: int = 0,
    ) -> None:  # fmt: skip
        if not episodes:
            raise ValueError("no episodes")
        self.episodes = list(episodes)
        self.config = config or DatasetConfig()
        self.normalizer = normalizer or Normalizer.fit(self.episodes)
        self.seed = seed
        self.epoch = 0
        self.tube = GaussianTube(self.config.perturbation)
        self.truncation = TemporalTruncation(self.config.truncation)
        self.tokenizer = IntentTokenizer(self.config.tokens, self.episodes[0].action.shape[1])
        self._index = [(e, t) for e, ep in enumerate(self.episodes) for t in range(ep.n_steps)]
        self._gripper_dims = np.zeros(self.episodes[0].qpos.shape[1], dtype=bool)
        self._gripper_dims[self.config.keyframes.gripper_dims()] = True

    @property
    def intent_dim(self) -> int:
        """Feature width of one intent token (the model's ``intent_dim``)."""
        return self.tokenizer.feature_dim

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = self._index[i]
        ep = self.episodes[e]
        rng = np.random.default_rng((self.seed, self.epoch, i))
        h = self.config.horizon
        times = np.arange(ep.n_steps) * ep.dt_s
        prefix = self.tube.sample(ep.action[: t + 1], rng)
        cut = self.truncation.truncate(prefix, rng, times[: t + 1])
        tokens = intent_tokens_for(cut.intent, cut.times_s, self.config, self.normalizer, self.tokenizer)
        chunk = ep.action[t : t + h]
        valid = chunk.shape[0]
        if valid < h:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], h - valid, axis=0)])
        mask = np.zeros(h, dtype=bool)
        mask[:valid] = True
        state = ep.qpos[t]
        if self.config.settle_probability > 0.0 and t > 0 and rng.random() < self.config.settle_probability:
            # at rest on the last command; a gripper reaches an opening command, but a closing one
            # may be stopped by what it holds, so it keeps the larger of measured and commanded
            settled = ep.action[t - 1]
            state = np.where(self._gripper_dims, np.maximum(state, settled), settled)
        return {
            "state": torch.as_tensor(self.normalizer.state(state), dtype=torch.float32),
            "actions": torch.as_tensor(self.normalizer.action(chunk), dtype=torch.float32),
            "action_mask": torch.as_tensor(mask),
            "intent": torch.as_tensor(np.array(tokens.values), dtype=torch.float32),
            "intent_mask": torch.as_tensor(np.array(tokens.mask)),
        }
