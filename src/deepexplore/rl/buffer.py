"""FIFO replay buffer of graph transitions, stored compactly as numpy.

A transition is a mapping with keys ``obs``, ``critic_obs``, ``action`` (int slot),
``reward`` (float), ``next_obs``, ``next_critic_obs``, ``done`` (bool); the four graphs
are :class:`~deepexplore.graph.observation.GraphObs` (or their stored records).

With ``n_step > 1``, :meth:`ReplayBuffer.add_episode` stores n-step transitions instead: the
reward is the discounted sum of the next n rewards (fewer at the episode's end), the next
graphs are those n decisions later, and ``steps`` records n so that the critic target
bootstraps with gamma**n. Why: with the paper's gamma = 1 and episodes of up to 128
decisions, a 1-step target moves the finishing reward back one decision per target-critic
refresh, which a CPU budget of a few hundred updates never completes (measured: critics
under-estimated Monte-Carlo returns by ~30 % after 864 updates).

Compactness (the paper's buffer holds 2500 transitions, each with up to four graphs):

- graphs are trimmed to their real nodes (the env pads them to N_max),
- ``node_mask`` is not stored (all True once trimmed; collation rebuilds it),
- neighbour indices are stored as int16 when the graph has < 32768 nodes (int32 otherwise),
- a graph is stored once when it is both the ``next_obs`` of one transition and the ``obs``
  of the next (always so in an episode): the record is shared, not copied.

:meth:`ReplayBuffer.state_dict` is made of torch tensors, python scalars, strings, lists and
dicts only, so a checkpoint holding it loads with ``torch.load(..., weights_only=True)``
(numpy arrays are not allowed there).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch

from deepexplore.graph.observation import (
    CRITIC_KEYS,
    NEIGHBOUR_KEYS,
    NODE_KEYS,
    OBS_KEYS,
    compact_record,
    index_dtype,
    num_real_nodes,
)
from deepexplore.policy.batch import collate

GRAPH_FIELDS: tuple[str, ...] = ("obs", "critic_obs", "next_obs", "next_critic_obs")
# Keys of a stored record (node_mask is implied by the record's length).
_RECORD_KEYS: tuple[str, ...] = (
    "node_features", "neighbors", "neighbor_mask", "current", "action_nodes", "action_mask",
)
_STATE_VERSION = 2  # 2 added ``steps`` (n-step transitions); version 1 states load as 1-step


def _same_graph(rec: dict[str, np.ndarray], obs: Mapping[str, np.ndarray]) -> bool:
    """Whether ``obs`` is the graph stored in ``rec`` (content check, cheap next to a copy)."""
    n = rec["node_features"].shape[0]
    if num_real_nodes(obs) != n or ("action_nodes" in obs) != ("action_nodes" in rec):
        return False
    for key in rec:
        value = np.asarray(obs[key])
        if key in NODE_KEYS:
            value = value[:n]
        if value.shape != rec[key].shape or not np.array_equal(value, rec[key]):
            return False
    return True


class _Transition(NamedTuple):
    obs: dict
    critic_obs: dict
    action: int
    reward: float
    next_obs: dict
    next_critic_obs: dict
    done: bool
    steps: int = 1  # decisions between obs and next_obs (the target bootstraps with gamma**steps)


class ReplayBuffer:
    """FIFO buffer of at most ``capacity`` transitions; oldest are dropped first.

    ``n_step`` and ``gamma`` shape what :meth:`add_episode` stores (see the module docstring);
    :meth:`add` always stores the 1-step transition it is given.
    """

    def __init__(self, capacity: int, n_step: int = 1, gamma: float = 1.0):
        if capacity <= 0:
            raise ValueError("capacity must be positive")
        if n_step < 1:
            raise ValueError(f"n_step must be >= 1, got {n_step}")
        self.capacity = int(capacity)
        self.n_step = int(n_step)
        self.gamma = float(gamma)
        self._items: deque[_Transition] = deque(maxlen=self.capacity)
        # The previous transition's next graphs and the objects they were made from, to share
        # them with the next transition's obs / critic_obs.
        self._prev: dict[str, tuple[Any, dict]] = {}

    def __len__(self) -> int:
        return len(self._items)

    def _record(self, field: str, obs: Mapping[str, np.ndarray], like=None) -> dict:
        prev_field = {"obs": "next_obs", "critic_obs": "next_critic_obs"}.get(field)
        if prev_field is not None and prev_field in self._prev:
            source, rec = self._prev[prev_field]
            if obs is source or _same_graph(rec, obs):
                return rec
        return compact_record(obs, like)

    def _compact(self, transition: Mapping[str, Any]) -> _Transition:
        """The stored form of a 1-step transition (graphs compacted, shared with the previous one's)."""
        obs, nxt = transition["obs"], transition["next_obs"]
        recs = {"obs": self._record("obs", obs)}
        recs["critic_obs"] = self._record("critic_obs", transition["critic_obs"], (obs, recs["obs"]))
        recs["next_obs"] = compact_record(nxt)
        recs["next_critic_obs"] = compact_record(transition["next_critic_obs"], (nxt, recs["next_obs"]))
        self._prev = {
            "next_obs": (transition["next_obs"], recs["next_obs"]),
            "next_critic_obs": (transition["next_critic_obs"], recs["next_critic_obs"]),
        }
        return _Transition(recs["obs"], recs["critic_obs"], int(transition["action"]), float(transition["reward"]),
                           recs["next_obs"], recs["next_critic_obs"], bool(transition["done"]))

    def add(self, transition: Mapping[str, Any]) -> None:
        """Append one transition (graphs are compacted; the oldest falls out when full)."""
        self._items.append(self._compact(transition))

    def add_episode(self, transitions: Iterable[Mapping[str, Any]]) -> None:
        """Append an episode's transitions in order (consecutive graphs are shared), as
        n-step transitions when ``n_step > 1``."""
        steps = [self._compact(t) for t in transitions]
        self._prev = {}
        if any(t.done for t in steps[:-1]):
            raise ValueError("an episode's transitions continue after done=True; add them as separate episodes")
        for i, first in enumerate(steps):
            window = steps[i : i + self.n_step]
            last = window[-1]
            reward = sum(self.gamma**j * w.reward for j, w in enumerate(window))
            self._items.append(first._replace(reward=reward, next_obs=last.next_obs,
                                              next_critic_obs=last.next_critic_obs, done=last.done,
                                              steps=len(window)))

    def sample(self, batch_size: int, rng: np.random.Generator | None = None) -> dict[str, Any]:
        """A uniform batch without replacement, collated to tensors.

        Returns ``{"obs", "critic_obs", "next_obs", "next_critic_obs"}`` (dicts of tensors,
        each padded to its own largest graph) and ``action`` int64 (B,), ``reward`` float32
        (B,), ``done`` float32 (B,), ``steps`` float32 (B,) (decisions to the next graphs).
        """
        n = len(self._items)
        if batch_size > n:
            raise ValueError(f"cannot sample {batch_size} transitions from {n}")
        rng = rng if rng is not None else np.random.default_rng()
        idx = rng.choice(n, size=batch_size, replace=False)
        items = [self._items[i] for i in idx]
        batch: dict[str, Any] = {}
        for f in GRAPH_FIELDS:
            graphs = [getattr(t, f) for t in items]
            keys = CRITIC_KEYS if "action_nodes" in graphs[0] else OBS_KEYS
            batch[f] = collate(graphs, keys)
        batch["action"] = torch.tensor([t.action for t in items], dtype=torch.int64)
        batch["reward"] = torch.tensor([t.reward for t in items], dtype=torch.float32)
        batch["done"] = torch.tensor([t.done for t in items], dtype=torch.float32)
        batch["steps"] = torch.tensor([t.steps for t in items], dtype=torch.float32)
        return batch

    # ----------------------------------------------------------------------------------------
    # Checkpointing

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the buffer, as tensors / python scalars only.

        Records are deduplicated (shared ones saved once) and grouped in pools of graphs with
        the same keys; node-level arrays of a pool are concatenated with a per-record
        ``n_nodes`` tensor to split them again.
        """
        ids: dict[int, tuple[int, int]] = {}
        pool_of_keys: dict[tuple[str, ...], int] = {}
        pool_recs: list[list[dict]] = []
        refs = np.zeros((len(self._items), len(GRAPH_FIELDS), 2), dtype=np.int64)
        for t_i, t in enumerate(self._items):
            for f_i, f in enumerate(GRAPH_FIELDS):
                rec = getattr(t, f)
                key = id(rec)
                if key not in ids:
                    sig = tuple(k for k in _RECORD_KEYS if k in rec)
                    if sig not in pool_of_keys:
                        pool_of_keys[sig] = len(pool_recs)
                        pool_recs.append([])
                    p = pool_of_keys[sig]
                    ids[key] = (p, len(pool_recs[p]))
                    pool_recs[p].append(rec)
                refs[t_i, f_i] = ids[key]
        pools = [pack_records(pool_recs[p]) for _, p in sorted(pool_of_keys.items(), key=lambda kv: kv[1])]
        items = list(self._items)
        return {
            "version": _STATE_VERSION,
            "capacity": self.capacity,
            "pools": pools,
            "refs": torch.from_numpy(refs),
            "action": torch.tensor([t.action for t in items], dtype=torch.int64),
            "reward": torch.tensor([t.reward for t in items], dtype=torch.float64),
            "done": torch.tensor([t.done for t in items], dtype=torch.bool),
            "steps": torch.tensor([t.steps for t in items], dtype=torch.int64),
            "n_step": self.n_step,
            "gamma": self.gamma,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` (records shared as they were when saved)."""
        if int(state.get("version", 0)) not in (1, _STATE_VERSION):
            raise ValueError(f"unsupported replay buffer state version {state.get('version')!r}")
        self.capacity = int(state["capacity"])
        self.n_step = int(state.get("n_step", 1))
        self.gamma = float(state.get("gamma", self.gamma))
        pools = [unpack_records(pool) for pool in state["pools"]]
        refs = state["refs"].numpy()
        actions = state["action"].tolist()
        rewards = state["reward"].tolist()
        dones = state["done"].tolist()
        steps = state["steps"].tolist() if "steps" in state else [1] * len(dones)
        self._items = deque(maxlen=self.capacity)
        for t_i in range(refs.shape[0]):
            g = [pools[p][i] for p, i in refs[t_i]]
            self._items.append(_Transition(g[0], g[1], actions[t_i], rewards[t_i], g[2], g[3], dones[t_i],
                                           steps[t_i]))
        self._prev = {}


def pack_records(recs: list[dict]) -> dict[str, Any]:
    """Graph records with the same keys as one pool of tensors (``weights_only``-loadable).

    Node-level arrays are concatenated, with a per-record ``n_nodes`` tensor to split them
    again; :func:`unpack_records` is the inverse.
    """
    keys = [k for k in _RECORD_KEYS if k in recs[0]]
    if any(sorted(r) != sorted(keys) for r in recs):
        raise ValueError("pack_records needs records with the same keys")
    pool: dict[str, Any] = {
        "keys": keys,
        "n_nodes": torch.tensor([r["node_features"].shape[0] for r in recs], dtype=torch.int64),
    }
    for k in keys:
        dtype = _widest(recs, k)  # found once per key: once per record would be quadratic in the pool size
        if k in NEIGHBOUR_KEYS:
            # Sparse graphs differ in neighbour width from graph to graph: pad with masked slots.
            width = max(r[k].shape[1] for r in recs)
            arr = np.concatenate([_pad_slots(r[k].astype(dtype, copy=False), width) for r in recs], axis=0)
        elif k in NODE_KEYS:
            arr = np.concatenate([r[k].astype(dtype, copy=False) for r in recs], axis=0)
        else:
            arr = np.stack([r[k].astype(dtype, copy=False) for r in recs])
        pool[k] = torch.from_numpy(np.ascontiguousarray(arr))
    return pool


def unpack_records(pool: Mapping[str, Any]) -> list[dict]:
    """The records of a :func:`pack_records` pool, with their compact dtypes restored."""
    sizes = pool["n_nodes"].numpy()
    starts = np.concatenate([[0], np.cumsum(sizes)])
    arrays = {k: pool[k].numpy() for k in pool["keys"]}
    recs = []
    for i, n in enumerate(sizes):
        itype = index_dtype(int(n))
        rec = {}
        for k, arr in arrays.items():
            v = arr[starts[i] : starts[i + 1]] if k in NODE_KEYS else arr[i]
            if k in ("neighbors", "action_nodes"):
                v = v.astype(itype)
            elif k == "current":
                v = np.asarray(v, dtype=np.int64).reshape(())
            else:
                v = np.array(v)
            rec[k] = v
        recs.append(rec)
    return recs


def _pad_slots(arr: np.ndarray, width: int) -> np.ndarray:
    """(N, W) neighbour slots padded with zeros (False: masked) to (N, width)."""
    if arr.shape[1] == width:
        return arr
    out = np.zeros((arr.shape[0], width), dtype=arr.dtype)
    out[:, : arr.shape[1]] = arr
    return out


def _widest(recs: list[dict], key: str) -> np.dtype:
    """Common dtype of a key across records (int16 and int32 neighbour indices mix)."""
    return np.result_type(*{r[key].dtype for r in recs})
