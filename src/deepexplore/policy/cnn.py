"""The CNN baseline's network: belief images in, one score per candidate waypoint out.

A small convolutional trunk per image (the local window around the robot and the whole belief,
:mod:`deepexplore.graph.belief_image`) turns each into a feature map; every candidate reads the
two maps at its own position (bilinear, ``grid_sample``) and both images' pooled context, adds
its own scalars (path length, utility, ...), and an MLP scores it. The softmax over the
candidates is the policy. This is the design of the CNN planners the paper compares against
(a CNN over the belief choosing among candidate locations), sized for a CPU: about 0.1 M
parameters, a few milliseconds a decision.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deepexplore.graph.belief_image import CANDIDATE_FEATURES, IMAGE_CHANNELS, IMAGE_KEYS

#: The value of ``net_config["architecture"]`` that marks a CNN checkpoint (an attention
#: model's net_config has no such key).
CNN_ARCHITECTURE = "cnn"
# Limits on a checkpoint's sizes, checked before anything is allocated (as for the attention
# network): far above the shipped model (32 channels, 128 hidden).
MAX_CNN_SIZES = {"channels": 512, "hidden": 4096}


@dataclass(frozen=True)
class CNNConfig:
    channels: int = 32  # feature maps of the trunk's widest layer
    hidden: int = 128  # width of the candidate scorer
    architecture: str = CNN_ARCHITECTURE

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def with_(self, **changes) -> "CNNConfig":
        changes.pop("precision", None)  # the CNN runs in fp32 (it costs a few ms as it is)
        return dataclasses.replace(self, **changes)


def cnn_config_problems(raw: Mapping) -> list[str]:
    """What is wrong with ``raw`` as CNNConfig keyword arguments; empty when it may be built."""
    known = [f.name for f in dataclasses.fields(CNNConfig)]
    unknown = sorted(str(k) for k in set(raw) - set(known))
    if unknown:
        return [f"unknown keys {unknown}; known: {', '.join(known)}"]
    problems = []
    if raw.get("architecture", CNN_ARCHITECTURE) != CNN_ARCHITECTURE:
        problems.append(f"architecture={raw['architecture']!r} is not {CNN_ARCHITECTURE!r}")
    for key, limit in MAX_CNN_SIZES.items():
        value = raw.get(key, getattr(CNNConfig, key))
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= limit:
            problems.append(f"{key}={value!r} is not a whole number in [1, {limit}] (MAX_CNN_SIZES)")
    return problems


def is_cnn_config(raw) -> bool:
    return isinstance(raw, Mapping) and raw.get("architecture") == CNN_ARCHITECTURE


def _trunk(channels: int) -> nn.Sequential:
    """(B, 5, S, S) -> (B, c, S/4, S/4): three 3 × 3 convolutions, two of them strided."""
    half = max(1, channels // 2)
    return nn.Sequential(nn.Conv2d(len(IMAGE_CHANNELS) + 1, half, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(half, channels, 3, stride=2, padding=1), nn.ReLU(),
                         nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.ReLU())


def _channels(images: Tensor) -> Tensor:
    """uint8 (B, 4, S, S) -> float (B, 5, S, S): free, occupied, unknown, visited, robot in [0, 1]."""
    x = images.float() / 255.0
    unknown = (1.0 - x[:, 0:1] - x[:, 1:2]).clamp_min(0.0)
    return torch.cat([x[:, 0:2], unknown, x[:, 2:]], dim=1)


class CNNPolicy(nn.Module):
    """Logits (B, M) over the candidate slots of a batch of belief-image observations, -inf
    where the slot holds no candidate."""

    def __init__(self, cfg: CNNConfig | None = None, **overrides):
        super().__init__()
        self.cfg = cfg = dataclasses.replace(cfg or CNNConfig(), **overrides)
        c = cfg.channels
        self.local_trunk, self.global_trunk = _trunk(c), _trunk(c)
        # The images' context: one more strided layer each, then the mean over the map.
        self.local_context = nn.Sequential(nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.ReLU())
        self.global_context = nn.Sequential(nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.ReLU())
        n_in = 2 * c + 4 * c + len(CANDIDATE_FEATURES) + 1  # + inside the local window
        self.score = nn.Sequential(nn.Linear(n_in, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden),
                                   nn.ReLU(), nn.Linear(cfg.hidden, 1))

    @staticmethod
    def _at(features: Tensor, xy: Tensor) -> Tensor:
        """(B, c, h, w) sampled at (B, M, 2) grid coordinates -> (B, M, c); zero outside."""
        return F.grid_sample(features, xy.unsqueeze(2), align_corners=False).squeeze(-1).transpose(1, 2)

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        local = self.local_trunk(_channels(obs["local"]))
        glob = self.global_trunk(_channels(obs["global"]))
        context = torch.cat([self.local_context(local).mean(dim=(2, 3)), self.global_context(glob).mean(dim=(2, 3))],
                            dim=1)
        cand_local, feats, mask = obs["cand_local"], obs["cand_features"], obs["cand_mask"]
        inside = (cand_local.abs() <= 1.0).all(dim=-1, keepdim=True).float()
        m = feats.shape[1]
        x = torch.cat([self._at(local, cand_local), self._at(glob, obs["cand_global"]),
                       context.unsqueeze(1).expand(-1, m, -1), feats, inside], dim=-1)
        logits = self.score(x).squeeze(-1)
        return logits.masked_fill(~mask, float("-inf"))


def collate_images(records: Sequence[Mapping[str, np.ndarray]]) -> dict[str, Tensor]:
    """A batch of belief-image observations (every key has one shape: stacked as they are)."""
    return {key: torch.from_numpy(np.stack([r[key] for r in records])) for key in IMAGE_KEYS}


def pack_images(records: Sequence[Mapping[str, np.ndarray]]) -> dict:
    """Observations as one pool of tensors for a shard (``weights_only``-loadable)."""
    return {"kind": "images", **collate_images(records)}


def unpack_images(pool: Mapping) -> list[dict[str, np.ndarray]]:
    arrays = {key: pool[key].numpy() for key in IMAGE_KEYS}
    return [{key: arrays[key][i] for key in IMAGE_KEYS} for i in range(len(arrays["cand_mask"]))]


def is_image_record(record: Mapping) -> bool:
    return "cand_mask" in record
