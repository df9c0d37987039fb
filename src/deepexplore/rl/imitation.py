"""Warm start by imitation: DAgger (Ross et al. 2011) of a teacher planner on the informative graph.

The teacher (by default the oracle, which knows the map) labels every state the learner
visits with its own choice; the actor is trained by cross-entropy on those labels. Rolling
out the learner's own policy (with probability 1 - beta per step) is what makes DAgger work
where plain behaviour cloning drifts: the learner is taught in the states it actually reaches.

*Distillation* is the same loop with a trained policy as the teacher (``teacher="drl..."``,
see ``rl/workers.py``): a sample then also carries the teacher's action probabilities over the
slots (``(obs, label, probs)`` instead of ``(obs, label)``), and the loss is the cross-entropy
to those probabilities (the KL divergence from the teacher up to its constant entropy), which
tells the student how the teacher ranks every slot, not only which one it picks.

With ``loss="log_mse"`` the soft targets are matched in log space instead: the student's
centred logits regress on the centred log-probabilities. Where the same belief gets different
targets (a rollout teacher's, which hang on the unseen map), the cross-entropy's optimum is
their arithmetic mean, which favours a slot that is *sometimes* far better; the regression's
is their geometric mean, ``log pi0 - E[L - min L] / T`` for the rollout teacher's targets: the
slot that is better *on average*, the risk-neutral step of policy improvement.
"""

from __future__ import annotations

import math
import re
from collections import deque
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deepexplore.graph.informative import COORD_BOX, shift_range
from deepexplore.graph.observation import OBS_KEYS
from deepexplore.policy.batch import collate, to_device
from deepexplore.policy.checkpoint import SHARD_FORMAT, load_checkpoint, save_atomic
from deepexplore.policy.cnn import collate_images, is_image_record, pack_images, unpack_images
from deepexplore.rl.buffer import pack_records, unpack_records

BC_LOSSES = ("cross_entropy", "log_mse")
# log_mse floors the targets' log-probabilities here: below it a slot is "never", and how far
# below it is not worth fitting (the policy's logits span 2 * tanh_clip = 20 in all).
LOG_TARGET_FLOOR = math.log(1e-4)
_SHARD_NAME = re.compile(r"iter-(\d+)\.pt$")


def shard_files(directory: Path) -> list[tuple[int, Path]]:
    """``(iteration, path)`` of the DAgger shards in ``directory``, oldest first (none if absent)."""
    if not directory.is_dir():
        return []
    return sorted((int(m.group(1)), f) for f in directory.iterdir() if (m := _SHARD_NAME.search(f.name)))


def read_shard(path: Path) -> list[tuple]:
    """The (observation, teacher slot) samples of one shard, (observation, slot, probabilities)
    where the teacher was a policy."""
    shard = load_checkpoint(path, SHARD_FORMAT)
    # A CNN run's shards hold belief images (policy/cnn.py), an attention run's graphs.
    unpack = unpack_images if shard["graphs"].get("kind") == "images" else unpack_records
    columns = [unpack(shard["graphs"]), shard["labels"].tolist()]
    if "targets" in shard:
        columns.append(list(shard["targets"].numpy()))
    return list(zip(*columns, strict=True))


def _stack_targets(samples: list[tuple]) -> torch.Tensor | None:
    """The samples' teacher probabilities as one (n, K_max) tensor (zero-padded slots), None
    where no sample has any; a shard is all of one kind (one run has one teacher)."""
    soft = [len(sample) > 2 for sample in samples]
    if not any(soft):
        return None
    if not all(soft):
        raise ValueError("a DAgger shard mixes samples with and without teacher probabilities")
    width = max(len(sample[2]) for sample in samples)
    out = torch.zeros(len(samples), width, dtype=torch.float32)
    for i, sample in enumerate(samples):
        # A copy: the probabilities may be a read-only view (from the Ray object store).
        out[i, : len(sample[2])] = torch.from_numpy(np.array(sample[2], dtype=np.float32))
    return out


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
        records = [s[0] for s in samples]
        pack = pack_images if is_image_record(records[0]) else pack_records
        shard = {"format": SHARD_FORMAT, "iteration": iteration, "graphs": pack(records),
                 "labels": torch.tensor([s[1] for s in samples], dtype=torch.int64)}
        targets = _stack_targets(samples)
        if targets is not None:
            shard["targets"] = targets
        save_atomic(shard, path)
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

    def draw(self, n: int, rng: np.random.Generator) -> tuple[list, list[int], list]:
        """``n`` samples drawn uniformly with replacement: (observations, labels, teacher
        probabilities or None each)."""
        idx = rng.integers(0, len(self.items), size=n)
        picked = [self.items[i] for i in idx]
        return [s[0] for s in picked], [s[1] for s in picked], [s[2] if len(s) > 2 else None for s in picked]

    def sample(self, batch_size: int, rng: np.random.Generator, rehearsal: "ImitationDataset | None" = None,
               rehearsal_fraction: float = 0.0, shift: bool = False) -> list[tuple]:
        """A batch as ``[(collated graphs, labels), ...]``: this dataset's part, then, with
        ``rehearsal``, that share of ``batch_size`` drawn from there; with ``shift``, every
        graph is translated at random (``shifted``). A part with teacher probabilities is
        ``(graphs, labels, targets (n, K))``, a sample without them one-hot at its label.

        The parts are collated apart because a batch is padded to its largest graph: a
        large-profile sparse graph has ~20 nodes, a rehearsed small-map graph ~250, and one
        mixed batch would pay the attention cost of 250 nodes for all of them.
        """
        n_old = int(round(batch_size * rehearsal_fraction)) if rehearsal is not None and len(rehearsal) else 0
        parts = []
        for source, n in ((self, batch_size - n_old), (rehearsal, n_old)):
            if n == 0:
                continue
            obs, labels, probs = source.draw(n, rng)
            images = is_image_record(obs[0])  # the CNN's belief images, else graphs
            if shift and not images:
                obs = [shifted(o, rng) for o in obs]
            batch = collate_images(obs) if images else collate(obs, OBS_KEYS)
            label_tensor = torch.tensor(labels, dtype=torch.int64)
            if all(p is None for p in probs):
                parts.append((batch, label_tensor))
                continue
            width = batch["cand_mask"].shape[1] if images else batch["neighbors"].shape[2]
            targets = torch.zeros(n, width, dtype=torch.float32)
            for i, p in enumerate(probs):
                if p is None:
                    targets[i, labels[i]] = 1.0
                else:
                    targets[i, : len(p)] = torch.as_tensor(p, dtype=torch.float32)
            parts.append((batch, label_tensor, targets))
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


def soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Summed ``-sum_j t_j log softmax(logits)_j`` over a batch; slots with ``t_j = 0`` (the
    invalid ones among them, at -inf) add nothing. Equals ``cross_entropy`` for one-hot targets."""
    logp = torch.log_softmax(logits, dim=-1)
    return -torch.where(targets > 0, targets * logp, torch.zeros_like(logp)).sum()


def log_mse(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Summed over a batch: the mean squared error, over each sample's valid slots (finite
    logits), between the centred logits and the centred log-targets (floored at
    ``LOG_TARGET_FLOOR`` below the sample's largest). Centring makes it blind to the constant
    that softmax ignores."""
    valid = torch.isfinite(logits)
    n_valid = valid.sum(-1).clamp_min(1)
    log_t = torch.log(targets.clamp_min(1e-30))
    log_t = log_t - log_t.masked_fill(~valid, float("-inf")).amax(-1, keepdim=True)
    log_t = log_t.clamp_min(LOG_TARGET_FLOOR)

    def centred(x: torch.Tensor) -> torch.Tensor:
        x = torch.where(valid, x, torch.zeros_like(x))
        return torch.where(valid, x - (x.sum(-1, keepdim=True) / n_valid.unsqueeze(-1)), torch.zeros_like(x))

    err = centred(logits) - centred(log_t)
    return ((err * err).sum(-1) / n_valid).sum()


def bc_update(policy, optimizer, parts: list[tuple], grad_clip: float,
              loss_kind: str = "cross_entropy") -> dict[str, float]:
    """One step of the actor towards the teacher, over a batch given as separately collated parts
    (``ImitationDataset.sample``): the loss is the mean over all samples, exactly as if they had
    been one batch. A part ``(graphs, labels)`` is taught the teacher's slots by cross-entropy, a
    part ``(graphs, labels, targets)`` the teacher's probabilities (distillation), by
    cross-entropy or, with ``loss_kind="log_mse"``, by :func:`log_mse`; accuracy is agreement
    with ``labels`` either way."""
    if loss_kind not in BC_LOSSES:
        raise ValueError(f"imitation loss {loss_kind!r} is not one of {', '.join(BC_LOSSES)}")
    total = sum(len(part[1]) for part in parts)
    device = next(policy.parameters()).device
    if device.type != "cpu":  # a learner on a GPU; the parts were collated on the CPU
        parts = to_device(parts, device)
    loss = torch.zeros((), device=device)
    correct = entropy = 0.0
    for batch, labels, *soft in parts:
        logits = policy(batch).float()
        if soft and loss_kind == "log_mse":
            loss = loss + log_mse(logits, soft[0]) / total
        elif soft:
            loss = loss + soft_cross_entropy(logits, soft[0]) / total
        elif loss_kind == "log_mse":
            raise ValueError("the log_mse imitation loss needs a teacher with probabilities over the slots "
                             "(a policy or a policy-based rollout teacher); use --bc-loss cross_entropy")
        else:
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
