"""Batching graph observations (:mod:`deepexplore.graph.observation`) into torch tensors.

The gym env pads every graph to a fixed N_max, but batches are padded only to the largest
*real* N among their graphs: the encoder's cost is linear in the padded N, so padding to
N_max would waste most of a learner update on nodes that are masked out anyway. One
observation on its own (the planner's hot path) is ``GraphObs.to_tensors``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from deepexplore.graph.observation import (
    NEIGHBOUR_KEYS,
    NODE_KEYS,
    TENSOR_DTYPES,
    GraphObs,
    num_real_nodes,
    present_keys,
)


def belief_critic_observation(obs: Mapping[str, np.ndarray]) -> GraphObs:
    """Critic observation for the ``--critic belief`` ablation: the informative graph itself.

    The critic then sees exactly what the policy sees (standard SAC, as in ARiADNE); the
    action slots are the current node's neighbour slots, so ``action_nodes`` is
    ``neighbors[current]`` and ``action_mask`` is ``neighbor_mask[current]``. Arrays are
    shared with ``obs`` (not copied), except the two new rows.
    """
    cur = int(obs["current"])
    return GraphObs(node_features=obs["node_features"], node_mask=obs.get("node_mask"), neighbors=obs["neighbors"],
                    neighbor_mask=obs["neighbor_mask"], current=obs["current"],
                    action_nodes=np.array(obs["neighbors"][cur], dtype=np.int64),
                    action_mask=np.array(obs["neighbor_mask"][cur], dtype=bool))


def collate(
    observations: Sequence[Mapping[str, np.ndarray]],
    keys: Sequence[str] | None = None,
) -> dict[str, torch.Tensor]:
    """Stack graph observations into a batch padded to the largest real N among them.

    ``keys`` selects what to stack (default: every key of the observation contract present in
    the first observation). Node-level keys are padded with zeros / False, so padded nodes are
    masked out (``node_mask``) and have no real neighbours (``neighbor_mask``); the network's
    output for a graph does not depend on how much padding it got. Each key is built as one
    numpy array and handed to torch once (``torch.from_numpy``, no copy).
    """
    if len(observations) == 0:
        raise ValueError("collate needs at least one observation")
    keys = present_keys(observations[0], keys)
    batch = len(observations)
    sizes = np.fromiter((num_real_nodes(o) for o in observations), dtype=np.int64, count=batch)
    n_max = max(int(sizes.max()), 1)
    out: dict[str, torch.Tensor] = {}
    for key in keys:
        dtype = TENSOR_DTYPES.get(key)
        if key == "node_mask":
            arr = np.arange(n_max)[None, :] < sizes[:, None]
        elif key in NODE_KEYS:
            first = np.asarray(observations[0][key])
            dtype = dtype or first.dtype
            tail = first.shape[1:]
            if key in NEIGHBOUR_KEYS:
                # Graphs of different settings have different neighbour counts (k = 20 on the
                # small profile, the sparse graph's 10 + repairs on the large one): pad the
                # slot axis too, with masked slots, so one batch can hold both.
                tail = (max(np.shape(o[key])[1] for o in observations),)
            arr = np.zeros((batch, n_max) + tail, dtype=dtype)
            for i, o in enumerate(observations):
                n = sizes[i]
                value = np.asarray(o[key])
                if key in NEIGHBOUR_KEYS:
                    arr[i, :n, : value.shape[1]] = value[:n]
                    continue
                if value.shape[1:] != first.shape[1:]:
                    raise ValueError(
                        f"cannot batch {key} of shape (N, {', '.join(map(str, value.shape[1:]))}) with "
                        f"(N, {', '.join(map(str, first.shape[1:]))}): the observations come from different "
                        "settings or deepexplore versions (e.g. a replay buffer saved before node "
                        "features had 5 columns); resume such a run with the version that wrote it, or "
                        "start a new run")
                arr[i, :n] = value[:n]
        else:
            arr = np.stack([np.asarray(o[key]) for o in observations])
            if dtype is not None and arr.dtype != dtype:
                arr = arr.astype(dtype)
        out[key] = torch.from_numpy(arr)
    return out


def to_device(batch, device: torch.device | str):
    """``batch`` (a tensor, or dicts, lists and tuples of them, as :func:`collate` and the
    replay buffer build them) with every tensor on ``device``; other values as they are.

    Batches are built on the CPU, where the actors run; a learner on a GPU moves them once per
    update (``non_blocking``: collated tensors are fresh, so the copy may overlap compute).
    """
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def random_observation(
    rng: np.random.Generator,
    n_nodes: int,
    k: int = 20,
    n_max: int | None = None,
    critic: bool = False,
    drop_edges: float = 0.2,
) -> GraphObs:
    """A synthetic observation (for tests and benchmarks).

    Nodes are uniform in a 640 x 640 square; each node's neighbours are its k nearest
    (itself first), a fraction ``drop_edges`` of the others masked out as if blocked, padded
    to ``n_max`` nodes. With ``critic`` it is a critic observation of the belief kind.
    """
    n_max = max(n_max or n_nodes, n_nodes)
    xy = rng.uniform(0.0, 640.0, size=(n_nodes, 2))
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1)
    kk = min(k, n_nodes)
    order = np.argsort(d2, axis=1, kind="stable")[:, :kk]
    order[:, 0] = np.arange(n_nodes)  # the node itself first (ties with duplicates)
    neighbors = np.zeros((n_max, k), dtype=np.int64)
    neighbor_mask = np.zeros((n_max, k), dtype=bool)
    neighbors[:n_nodes, :kk] = order
    neighbor_mask[:n_nodes, :kk] = True
    neighbor_mask[:n_nodes, 1:kk] &= rng.random((n_nodes, kk - 1)) >= drop_edges
    neighbors[~neighbor_mask] = 0
    feats = np.zeros((n_max, 4), dtype=np.float32)
    feats[:n_nodes, :2] = xy / 640.0
    feats[:n_nodes, 2] = rng.integers(0, 50, size=n_nodes) * (rng.random(n_nodes) < 0.3) / 50.0
    feats[:n_nodes, 3] = rng.random(n_nodes) < 0.2
    node_mask = np.zeros(n_max, dtype=bool)
    node_mask[:n_nodes] = True
    obs = GraphObs(node_features=feats, node_mask=node_mask, neighbors=neighbors, neighbor_mask=neighbor_mask,
                   current=np.int64(rng.integers(0, n_nodes)))
    return belief_critic_observation(obs) if critic else obs
