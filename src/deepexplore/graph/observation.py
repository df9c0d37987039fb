"""``GraphObs``: the observation a policy reads, and the one definition of its layout.

A graph observation is what the simulator hands a network: the informative graph (or the
rarefied graph, or the critic's ground-truth graph) as arrays.

- ``node_features`` float32 (N, F): x, y, utility, guidepost, path length from the robot,
  frontier cost-to-go (:data:`deepexplore.graph.informative.NODE_FEATURES`; a network reads
  the first ``input_dim``). The ground-truth graph has its own four.
- ``node_mask`` bool (N,): True for real nodes; real nodes come first, the rest is padding.
  None in a compact record (every node is real).
- ``neighbors`` int (N, K): each node's graph neighbours (itself included), padded with 0.
- ``neighbor_mask`` bool (N, K): True for real, collision-free neighbour slots.
- ``current``: the robot's node.
- a *critic observation* also has ``action_nodes`` int (K,) (for each action slot the node
  of the critic's graph it leads to) and ``action_mask`` bool (K,).

The three builders (``Explorer.observation``, ``SparseGraph.observation``,
``GroundTruthGraph.observation``) construct a :class:`GraphObs`; the env pads it
(:meth:`GraphObs.pad`), the replay buffer and the DAgger dataset store its compact record
(:meth:`GraphObs.compact`, :func:`compact_record`), the planner feeds it to a network
(:meth:`GraphObs.to_tensors`) and :func:`deepexplore.policy.batch.collate` batches many.
``GraphObs`` is also a mapping from those key names to arrays, so stored records
(plain dicts, as checkpoints must hold) and live observations go through the same code.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is only needed where a network runs; the simulator never loads it
    import torch

#: Keys whose first axis is the node axis (padded along it when batching).
NODE_KEYS: tuple[str, ...] = ("node_features", "node_mask", "neighbors", "neighbor_mask")
#: Node keys whose second axis is the neighbour slot (padded to the widest in a batch).
NEIGHBOUR_KEYS: frozenset[str] = frozenset({"neighbors", "neighbor_mask"})
#: Keys with one value (or one fixed-size row) per graph.
GRAPH_KEYS: tuple[str, ...] = ("current", "action_nodes", "action_mask")
OBS_KEYS: tuple[str, ...] = ("node_features", "node_mask", "neighbors", "neighbor_mask", "current")
CRITIC_KEYS: tuple[str, ...] = OBS_KEYS + ("action_nodes", "action_mask")

#: The dtype every key has once it is a tensor (the network indexes with int64).
TENSOR_DTYPES: dict[str, np.dtype] = {
    "node_features": np.dtype(np.float32),
    "node_mask": np.dtype(bool),
    "neighbors": np.dtype(np.int64),
    "neighbor_mask": np.dtype(bool),
    "current": np.dtype(np.int64),
    "action_nodes": np.dtype(np.int64),
    "action_mask": np.dtype(bool),
}


@dataclass(eq=False)
class GraphObs(Mapping):
    """One graph observation (see the module docstring for the fields)."""

    node_features: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    current: np.int64
    node_mask: np.ndarray | None = None
    action_nodes: np.ndarray | None = None
    action_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.current = np.int64(self.current)
        if self.node_mask is None:
            self.node_mask = np.ones(len(self.node_features), dtype=np.bool_)

    # ------------------------------------------------------------------ mapping view
    def __getitem__(self, key: str) -> np.ndarray:
        value = getattr(self, key, None) if key in CRITIC_KEYS else None
        if value is None:
            raise KeyError(key)
        return value

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        if key not in CRITIC_KEYS:
            raise KeyError(f"{key!r} is not a graph observation key; the keys are {', '.join(CRITIC_KEYS)}")
        setattr(self, key, value)

    def __iter__(self) -> Iterator[str]:
        return (f.name for f in fields(self) if getattr(self, f.name) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __eq__(self, other: object) -> bool:
        """Same keys and equal arrays (the mapping default compares arrays with ``==``)."""
        if not isinstance(other, Mapping):
            return NotImplemented
        return set(self) == set(other) and all(np.array_equal(self[k], other[k]) for k in self)

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value

    # ------------------------------------------------------------------ views
    @property
    def num_nodes(self) -> int:
        """Real nodes (they come first)."""
        return num_real_nodes(self)

    @property
    def is_critic(self) -> bool:
        return self.action_nodes is not None

    def as_dict(self) -> dict[str, np.ndarray]:
        return {key: self[key] for key in self}

    def pad(self, max_nodes: int) -> GraphObs:
        """The observation padded to ``max_nodes`` rows (real nodes first, padding masked)."""
        n = self.num_nodes
        if n > max_nodes:
            raise ValueError(f"graph has {n} nodes, more than the observation space's {max_nodes}")
        padded = {}
        for key in NODE_KEYS:
            a = self[key][:n]
            out = np.zeros((max_nodes,) + a.shape[1:], dtype=a.dtype)
            out[:n] = a
            padded[key] = out
        return GraphObs(current=self.current, action_nodes=self.action_nodes, action_mask=self.action_mask,
                        **padded)

    def compact(self) -> dict[str, np.ndarray]:
        """The compact stored record of this observation (see :func:`compact_record`)."""
        return compact_record(self)

    def to_tensors(self, keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """This observation as a batch of 1 (see :func:`to_tensors`)."""
        return to_tensors(self, keys)


def num_real_nodes(obs: Mapping[str, np.ndarray]) -> int:
    """Number of real nodes of an observation (they come first, so this is also the cut)."""
    mask = obs.get("node_mask")
    if mask is None:
        return int(np.shape(obs["node_features"])[0])
    return int(np.count_nonzero(mask))


def trim(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The observation without its padded nodes (views, no copies)."""
    n = num_real_nodes(obs)
    return {key: np.asarray(value)[:n] if key in NODE_KEYS else np.asarray(value) for key, value in obs.items()}


def index_dtype(n_nodes: int) -> type:
    return np.int16 if n_nodes < 2**15 else np.int32


def compact_record(
    obs: Mapping[str, np.ndarray],
    like: tuple[Mapping[str, np.ndarray], dict[str, np.ndarray]] | None = None,
) -> dict[str, np.ndarray]:
    """A trimmed, compact copy of a graph observation, as the replay buffer and the DAgger
    dataset store it: no ``node_mask`` (every stored node is real), neighbour indices as int16
    below 32768 nodes, a plain dict of numpy arrays.

    ``like = (other_obs, other_record)``: node arrays that are the very same objects in
    ``obs`` and ``other_obs`` (a belief critic observation shares them with the policy's) are
    taken from ``other_record`` instead of being copied again.
    """
    n = num_real_nodes(obs)
    itype = index_dtype(n)
    dtypes = {"node_features": np.float32, "neighbors": itype, "neighbor_mask": bool}
    rec: dict[str, np.ndarray] = {}
    for key, dtype in dtypes.items():
        if like is not None and obs[key] is like[0].get(key) and key in like[1]:
            rec[key] = like[1][key]
        else:
            rec[key] = np.array(np.asarray(obs[key])[:n], dtype=dtype)
    rec["current"] = np.asarray(obs["current"], dtype=np.int64).reshape(())
    if obs.get("action_nodes") is not None:
        rec["action_nodes"] = np.array(obs["action_nodes"], dtype=itype)
        rec["action_mask"] = np.array(obs["action_mask"], dtype=bool)
    return rec


def present_keys(obs: Mapping[str, np.ndarray], keys: Sequence[str] | None = None) -> tuple[str, ...]:
    """``keys``, or every key of the observation layout that ``obs`` has."""
    if keys is not None:
        return tuple(keys)
    return tuple(k for k in CRITIC_KEYS if obs.get(k) is not None)


def to_tensors(obs: Mapping[str, np.ndarray], keys: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
    """One observation as a batch of 1, trimmed to its real nodes (the planner's hot path).

    Avoids the copies of :func:`~deepexplore.policy.batch.collate`: trimmed arrays are views,
    and a copy happens only where a dtype has to change (e.g. int32 neighbour indices to int64).
    """
    import torch  # here, not at the top: building observations must not load torch

    keys = present_keys(obs, keys)
    n = num_real_nodes(obs)
    out: dict[str, torch.Tensor] = {}
    for key in keys:
        value = np.asarray(obs[key])
        if key in NODE_KEYS:
            value = value[:n]
        dtype = TENSOR_DTYPES.get(key)
        if dtype is not None and value.dtype != dtype:
            value = value.astype(dtype)
        if value.ndim and not value.flags.c_contiguous:
            value = np.ascontiguousarray(value)
        out[key] = torch.from_numpy(value).unsqueeze(0)
    return out
