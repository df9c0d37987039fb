"""Turning numpy graph observations into (batched) torch tensors.

A graph observation (the contract with the simulator) is a dict of numpy arrays:

- ``node_features`` float32 (N, F): x, y, utility, guidepost, path length from the robot
  (``deepexplore.graph.informative.NODE_FEATURES``; a network reads the first ``input_dim``).
- ``node_mask`` bool (N,): True for real nodes; real nodes come first, the rest is padding.
- ``neighbors`` int (N, K): indices of each node's graph neighbours, padded with 0.
- ``neighbor_mask`` bool (N, K): True for real neighbours.
- ``current`` int scalar: index of the robot's node.

A *critic observation* has the same keys plus ``action_nodes`` int (K,) (for each action
slot the node of the critic's graph it leads to) and ``action_mask`` bool (K,).

The gym env pads every graph to a fixed N_max, but batches are padded only to the largest
*real* N among their graphs: the encoder's cost is linear in the padded N, so padding to
N_max would waste most of a learner update on nodes that are masked out anyway.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

#: Keys whose first axis is the node axis (padded along it when batching).
NODE_KEYS: tuple[str, ...] = ("node_features", "node_mask", "neighbors", "neighbor_mask")
#: Node keys whose second axis is the neighbour slot (padded to the widest in a batch).
NEIGHBOUR_KEYS: frozenset[str] = frozenset({"neighbors", "neighbor_mask"})
#: Keys with one value (or one fixed-size row) per graph.
GRAPH_KEYS: tuple[str, ...] = ("current", "action_nodes", "action_mask")
OBS_KEYS: tuple[str, ...] = ("node_features", "node_mask", "neighbors", "neighbor_mask", "current")
CRITIC_KEYS: tuple[str, ...] = OBS_KEYS + ("action_nodes", "action_mask")

# The dtype every key has once it is a tensor (the network indexes with int64).
_DTYPES: dict[str, np.dtype] = {
    "node_features": np.dtype(np.float32),
    "node_mask": np.dtype(bool),
    "neighbors": np.dtype(np.int64),
    "neighbor_mask": np.dtype(bool),
    "current": np.dtype(np.int64),
    "action_nodes": np.dtype(np.int64),
    "action_mask": np.dtype(bool),
}


def num_real_nodes(obs: Mapping[str, np.ndarray]) -> int:
    """Number of real nodes of an observation (they come first, so this is also the cut)."""
    mask = obs.get("node_mask")
    if mask is None:
        return int(np.shape(obs["node_features"])[0])
    return int(np.count_nonzero(mask))


def trim(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The observation without its padded nodes (views, no copies)."""
    n = num_real_nodes(obs)
    out: dict[str, np.ndarray] = {}
    for key, value in obs.items():
        value = np.asarray(value)
        out[key] = value[:n] if key in NODE_KEYS else value
    return out


def belief_critic_observation(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Critic observation for the ``--critic belief`` ablation: the informative graph itself.

    The critic then sees exactly what the policy sees (standard SAC, as in ARiADNE); the
    action slots are the current node's neighbour slots, so ``action_nodes`` is
    ``neighbors[current]`` and ``action_mask`` is ``neighbor_mask[current]``. Arrays are
    shared with ``obs`` (not copied), except the two new rows.
    """
    cur = int(obs["current"])
    out = dict(obs)
    out["action_nodes"] = np.array(obs["neighbors"][cur], dtype=np.int64)
    out["action_mask"] = np.array(obs["neighbor_mask"][cur], dtype=bool)
    return out


def _present_keys(first: Mapping[str, np.ndarray], keys: Sequence[str] | None) -> tuple[str, ...]:
    if keys is not None:
        return tuple(keys)
    return tuple(k for k in CRITIC_KEYS if k in first)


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
    keys = _present_keys(observations[0], keys)
    batch = len(observations)
    sizes = np.fromiter((num_real_nodes(o) for o in observations), dtype=np.int64, count=batch)
    n_max = max(int(sizes.max()), 1)
    out: dict[str, torch.Tensor] = {}
    for key in keys:
        dtype = _DTYPES.get(key)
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


def to_tensors(
    obs: Mapping[str, np.ndarray], keys: Sequence[str] | None = None
) -> dict[str, torch.Tensor]:
    """One observation as a batch of 1, trimmed to its real nodes (the planner's hot path).

    Avoids the copies of :func:`collate`: trimmed arrays are views, and a copy happens only
    where a dtype has to change (e.g. int32 neighbour indices to int64).
    """
    keys = _present_keys(obs, keys)
    n = num_real_nodes(obs)
    out: dict[str, torch.Tensor] = {}
    for key in keys:
        value = np.asarray(obs[key])
        if key in NODE_KEYS:
            value = value[:n]
        dtype = _DTYPES.get(key)
        if dtype is not None and value.dtype != dtype:
            value = value.astype(dtype)
        if value.ndim and not value.flags.c_contiguous:
            value = np.ascontiguousarray(value)
        out[key] = torch.from_numpy(value).unsqueeze(0)
    return out


def random_observation(
    rng: np.random.Generator,
    n_nodes: int,
    k: int = 20,
    n_max: int | None = None,
    critic: bool = False,
    drop_edges: float = 0.2,
) -> dict[str, np.ndarray]:
    """A synthetic observation with the contract's layout (for tests and benchmarks).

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
    obs = {
        "node_features": feats,
        "node_mask": node_mask,
        "neighbors": neighbors,
        "neighbor_mask": neighbor_mask,
        "current": np.int64(rng.integers(0, n_nodes)),
    }
    return belief_critic_observation(obs) if critic else obs
