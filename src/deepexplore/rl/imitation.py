"""Warm start by imitation: DAgger (Ross et al. 2011) of a teacher planner on the informative graph.

The teacher (by default the oracle, which knows the map) labels every state the learner
visits with its own choice; the actor is trained by cross-entropy on those labels. Rolling
out the learner's own policy (with probability 1 - beta per step) is what makes DAgger work
where plain behaviour cloning drifts: the learner is taught in the states it actually reaches.
"""

from __future__ import annotations

import re
from collections import deque
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deepexplore.graph.informative import COORD_BOX, shift_range
from deepexplore.graph.observation import OBS_KEYS
from deepexplore.policy.batch import collate
from deepexplore.policy.checkpoint import load_checkpoint, save_atomic
from deepexplore.rl.buffer import pack_records, unpack_records

SHARD_FORMAT = "deepexplore-dagger-shard-v1"
_SHARD_NAME = re.compile(r"iter-(\d+)\.pt$")


def shard_files(directory: Path) -> list[tuple[int, Path]]:
    """``(iteration, path)`` of the DAgger shards in ``directory``, oldest first (none if absent)."""
    if not directory.is_dir():
        return []
    return sorted((int(m.group(1)), f) for f in directory.iterdir() if (m := _SHARD_NAME.search(f.name)))


def read_shard(path: Path) -> list[tuple[dict, int]]:
    """The (observation, teacher slot) samples of one shard."""
    shard = load_checkpoint(path, SHARD_FORMAT)
    return list(zip(unpack_records(shard["graphs"]), shard["labels"].tolist(), strict=True))


class ImitationDataset:
    """FIFO of (observation, teacher slot) pairs.

    With a ``directory``, each iteration's samples are also written there as one shard
    (``iter-NNNNN.pt``), so that ``--resume`` gets the dataset back: with an expensive teacher
    (the rollout planner labels ~5 states/s) a refilled dataset would cost hours, and training
    on the few samples of the first iterations after a resume overfits them. Shards are
    append-only (one write per iteration, not the whole dataset per checkpoint); those that
    have dropped out of the FIFO are deleted.
    """

    def __init__(self, capacity: int, directory: str | Path | None = None):
        self.capacity = int(capacity)
        self.items: deque = deque(maxlen=self.capacity)
        self.directory = Path(directory) if directory is not None else None
        self._shards: list[tuple[Path, int]] = []  # (file, samples), oldest first

    def __len__(self) -> int:
        return len(self.items)

    def extend(self, samples, iteration: int | None = None) -> None:
        """Append samples; with a directory and an ``iteration``, write them as its shard."""
        samples = list(samples)
        self.items.extend(samples)
        if self.directory is None or iteration is None or not samples:
            return
        path = self.directory / f"iter-{iteration:05d}.pt"
        save_atomic({"format": SHARD_FORMAT, "iteration": iteration, "graphs": pack_records([o for o, _ in samples]),
                     "labels": torch.tensor([label for _, label in samples], dtype=torch.int64)}, path)
        self._shards = [(f, n) for f, n in self._shards if f != path] + [(path, len(samples))]
        self._prune()

    def restore(self, iterations: int) -> int:
        """Reload the shards of iterations ``< iterations`` (the checkpointed ones); returns the
        number of samples restored. Shards of later iterations (written after the last
        checkpoint, so about to be collected again) are deleted."""
        if self.directory is None or not self.directory.is_dir():
            return 0
        shards = []
        for it, f in shard_files(self.directory):
            if it >= iterations:
                f.unlink()
            else:
                shards.append((it, f))
        kept, total = [], 0
        for _, f in reversed(shards):  # newest first (shard_files sorts), until the FIFO is full
            if total >= self.capacity:
                f.unlink()  # older than everything the FIFO keeps
                continue
            samples = read_shard(f)
            kept.append((f, samples))
            total += len(samples)
        self.items.clear()
        self._shards = []
        for f, samples in reversed(kept):
            self.items.extend(samples)
            self._shards.append((f, len(samples)))
        self._prune()
        return len(self.items)

    def _prune(self) -> None:
        """Delete the oldest shards once the newer ones alone fill the FIFO."""
        newer = 0
        for i in range(len(self._shards) - 1, -1, -1):
            if newer >= self.capacity:
                for f, _ in self._shards[: i + 1]:
                    f.unlink(missing_ok=True)
                self._shards = self._shards[i + 1 :]
                return
            newer += self._shards[i][1]

    def draw(self, n: int, rng: np.random.Generator) -> tuple[list, list[int]]:
        """``n`` samples drawn uniformly with replacement: (observations, labels)."""
        idx = rng.integers(0, len(self.items), size=n)
        return [self.items[i][0] for i in idx], [self.items[i][1] for i in idx]

    def sample(self, batch_size: int, rng: np.random.Generator, rehearsal: "ImitationDataset | None" = None,
               rehearsal_fraction: float = 0.0, shift: bool = False) -> list[tuple[dict, torch.Tensor]]:
        """A batch as ``[(collated graphs, labels), ...]``: this dataset's part, then, with
        ``rehearsal``, that share of ``batch_size`` drawn from there; with ``shift``, every
        graph is translated at random (``shifted``).

        The parts are collated apart because a batch is padded to its largest graph: a
        large-profile sparse graph has ~20 nodes, a rehearsed small-map graph ~250, and one
        mixed batch would pay the attention cost of 250 nodes for all of them.
        """
        n_old = int(round(batch_size * rehearsal_fraction)) if rehearsal is not None and len(rehearsal) else 0
        parts = []
        for source, n in ((self, batch_size - n_old), (rehearsal, n_old)):
            if n == 0:
                continue
            obs, labels = source.draw(n, rng)
            if shift:
                obs = [shifted(o, rng) for o in obs]
            parts.append((collate(obs, OBS_KEYS), torch.tensor(labels, dtype=torch.int64)))
        return parts


def shifted(obs: dict, rng: np.random.Generator, box: tuple[float, float] = COORD_BOX) -> dict:
    """``obs`` with its node coordinates (features 0, 1) moved by one random offset that keeps
    them inside ``box`` (a graph already spanning the box stays put). Labels stay valid: only
    positions move, not the graph, the utilities or the path lengths."""
    feats = obs["node_features"]
    offset = rng.uniform(*shift_range(feats[:, :2], box)).astype(np.float32)
    out = dict(obs)
    out["node_features"] = feats.copy()
    out["node_features"][:, :2] += offset
    return out


def load_shards(directories, max_samples: int) -> ImitationDataset:
    """The newest ``max_samples`` labelled samples of each of other runs' ``dagger_data``
    shard directories (one path or several), as a read-only dataset (nothing is written or
    deleted there).

    Used for *rehearsal*: a stage that trains on new maps or a new profile keeps drawing part
    of each batch from earlier stages' labels, so the one model keeps the old skill too.
    """
    dirs = [Path(directories)] if isinstance(directories, (str, Path)) else [Path(d) for d in directories]
    out = ImitationDataset(max_samples * len(dirs))
    for directory in dirs:
        found = shard_files(directory)
        if not found:
            raise FileNotFoundError(f"no DAgger shards (iter-NNNNN.pt) in {directory}; point --rehearsal-data "
                                    "at runs' dagger_data directories")
        chunks, total = [], 0
        for _, f in reversed(found):  # newest first, until full
            chunks.append(read_shard(f))
            total += len(chunks[-1])
            if total >= max_samples:
                break
        for chunk in reversed(chunks):
            out.items.extend(chunk)
    return out


def bc_update(policy, optimizer, parts: list[tuple[dict, torch.Tensor]], grad_clip: float) -> dict[str, float]:
    """One cross-entropy step of the actor towards the teacher's slots, over a batch given as
    separately collated parts (``ImitationDataset.sample``): the loss is the mean over all
    samples, exactly as if they had been one batch."""
    total = sum(len(labels) for _, labels in parts)
    loss = torch.zeros(())
    correct = entropy = 0.0
    for batch, labels in parts:
        logits = policy(batch).float()
        loss = loss + F.cross_entropy(logits, labels, reduction="sum") / total
        with torch.no_grad():
            correct += float((logits.argmax(-1) == labels).sum())
            p = torch.softmax(logits, -1)
            entropy += float(-(p * torch.log(p.clamp_min(1e-12))).sum())
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    optimizer.step()
    return {"bc/loss": float(loss.detach()), "bc/accuracy": correct / total, "bc/entropy": entropy / total,
            "bc/grad_norm": float(norm)}
