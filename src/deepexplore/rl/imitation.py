"""Warm start by imitation: DAgger (Ross et al. 2011) of a teacher planner on the informative graph.

The teacher (by default the oracle, which knows the map) labels every state the learner
visits with its own choice; the actor is trained by cross-entropy on those labels. Rolling
out the learner's own policy (with probability 1 - beta per step) is what makes DAgger work
where plain behaviour cloning drifts: the learner is taught in the states it actually reaches.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F

from deepexplore.policy.batch import OBS_KEYS, collate


class ImitationDataset:
    """FIFO of (observation, teacher slot) pairs."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.items: deque = deque(maxlen=self.capacity)

    def __len__(self) -> int:
        return len(self.items)

    def extend(self, samples) -> None:
        self.items.extend(samples)

    def sample(self, batch_size: int, rng: np.random.Generator):
        idx = rng.integers(0, len(self.items), size=batch_size)
        obs = [self.items[i][0] for i in idx]
        labels = torch.tensor([self.items[i][1] for i in idx], dtype=torch.int64)
        return collate(obs, OBS_KEYS), labels


def bc_update(policy, optimizer, batch: dict, labels: torch.Tensor, grad_clip: float) -> dict[str, float]:
    """One cross-entropy step of the actor towards the teacher's slots."""
    logits = policy(batch)
    loss = F.cross_entropy(logits.float(), labels)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    optimizer.step()
    with torch.no_grad():
        acc = (logits.argmax(-1) == labels).float().mean()
        p = torch.softmax(logits.float(), -1)
        entropy = -(p * torch.log(p.clamp_min(1e-12))).sum(-1).mean()
    return {"bc/loss": float(loss.detach()), "bc/accuracy": float(acc), "bc/entropy": float(entropy),
            "bc/grad_norm": float(norm)}
