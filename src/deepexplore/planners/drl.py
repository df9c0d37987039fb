"""The learned planner: the attention policy choosing the next neighbour node."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from deepexplore.graph.informative import shift_range
from deepexplore.graph.rarefaction import SparseGraph, rarefy
from deepexplore.planners.base import first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.sim.explorer import Explorer


def load_policy(checkpoint: str | os.PathLike | None = None):
    """A ``PolicyNet`` (eval mode) and its metadata from a policy or run checkpoint."""
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.checkpoint import POLICY_FORMAT, RUN_FORMAT, CheckpointError, default_policy_path, \
        load_checkpoint

    path = Path(checkpoint) if checkpoint is not None else default_policy_path()
    if checkpoint is None and not path.is_file():
        raise FileNotFoundError(f"no shipped model at {path}; train one with `deepexplore train` and pass "
                                "--checkpoint runs/NAME/policy.pt")
    ckpt = load_checkpoint(path)
    if ckpt["format"] == POLICY_FORMAT:
        state, net_cfg = ckpt["policy"], ckpt["net_config"]
    elif ckpt["format"] == RUN_FORMAT:
        state, net_cfg = ckpt["actor"], ckpt["net_config"]
    else:
        raise CheckpointError(f"checkpoint {path} has unknown format {ckpt['format']!r}")
    net = PolicyNet(NetConfig(**net_cfg))
    try:
        net.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not match the policy network: {e}") from e
    net.eval()
    return net, ckpt.get("meta", {})


def resolve_inference_precision(precision: str) -> str:
    """``"auto"`` -> ``"int8"`` where the CPU has VNNI (int8 matmuls ~3.5x fp32), else ``"fp32"``."""
    if precision == "auto":
        try:
            vnni = bool(torch.cpu._is_vnni_supported())  # type: ignore[attr-defined]
        except Exception:  # pragma: no cover - builds without the probe
            vnni = False
        return "int8" if vnni else "fp32"
    if precision not in ("int8", "fp32"):
        raise ValueError(f"DRL planner precision must be 'auto', 'int8' or 'fp32', not {precision!r} "
                         "(e.g. drl:precision=fp32)")
    return precision


def sparse_observation(sim: Explorer, keep_covered: bool = False) -> tuple[dict[str, np.ndarray], SparseGraph]:
    """The rarefied graph around the robot and the policy's observation of it, as the ``drl``
    planner builds them (training on a rarefying profile uses this too, so that it sees the
    same graphs): ``keep_covered=False`` keeps the group centres of the utility nodes only."""
    g, cfg = sim.graph, sim.config
    sg = rarefy(g, sim.belief, sim.current, cfg.sparse_radius, cfg.k_sparse, keep_covered=keep_covered)
    return sg.observation(g, cfg), sg


# The R2 low-discrepancy sequence (Roberts 2018): fractions of the offset range that cover
# it evenly for any count, and are the same for every decision, so the planner stays a pure
# function of its observation.
_R2 = 1.0 / np.array([1.32471795724474602596, 1.32471795724474602596 ** 2])


def shift_offsets(xy: np.ndarray, count: int) -> np.ndarray:
    """(count, 2) float32 translations of the feature coordinates ``xy`` (N, 2) for the shift
    ensemble: the first is 0 (the graph where it is), the others spread over
    :func:`~deepexplore.graph.informative.shift_range`."""
    if count < 1:
        raise ValueError(f"the shift ensemble needs at least 1 member, got {count}")
    low, high = shift_range(xy)
    frac = np.mod(np.arange(1, count)[:, None] * _R2[None, :], 1.0)
    return np.concatenate([np.zeros((1, 2)), low + frac * (high - low)]).astype(np.float32)


def ensemble_logits(policy, obs: dict[str, torch.Tensor], offsets: np.ndarray) -> torch.Tensor:
    """(W,) mean log-probabilities over the robot's neighbour slots of ``policy`` on copies of
    the batch-of-1 ``obs`` whose node coordinates are moved by each row of ``offsets``
    (K, 2); -inf where the slot is invalid.

    One batched forward pass. With a single zero offset this is the plain policy's
    log-softmax, whose argmax is the plain policy's.
    """
    k = len(offsets)
    batch = {key: value.expand(k, *value.shape[1:]) for key, value in obs.items()}
    feats = obs["node_features"].repeat(k, 1, 1)
    feats[:, :, :2] += torch.from_numpy(offsets)[:, None, :]
    batch["node_features"] = feats
    logits = policy(batch).float()
    valid = torch.isfinite(logits[0])
    logp = torch.log_softmax(logits, dim=-1)
    mean = torch.where(valid, logp, torch.zeros_like(logp)).mean(dim=0)
    return mean.masked_fill(~valid, float("-inf"))


class DRLPlanner:
    """Greedy (or sampled) decisions of a trained policy on the informative graph.

    **Which graph.** With ``rarefaction`` the policy reads the sparse graph of Alg. 1
    (:func:`~deepexplore.graph.rarefaction.rarefy` around the robot's node, rebuilt at every
    decision) instead of the dense one; ``None`` (the default) follows the profile's
    ``rarefaction`` flag (on in ``large``, off in ``small``), so the same model runs on both
    without retraining. A sparse neighbour can be up to ``sparse_radius`` away, so the chosen
    node is handed back as a far waypoint where the simulator routes to any node
    (``sim.far_waypoints``: the continuous sim drives there along the dense graph, i.e.
    ``SparseGraph.dense_path_to``) and as the first edge of that dense path otherwise.
    ``keep_covered`` is passed to ``rarefy``: False (the default) keeps one node per group
    of utility nodes (the centres) rather than every one of them (Alg. 1's ``V_s <- U``).
    The large profile's per-cell frontiers give many more utility nodes than the small maps
    the policy was trained on, and a policy shown every one of them wandered: on the 40-60 m
    offices office:1-2 (tuning floors, not reported ones) the centres alone gave 45 % and
    29 % shorter paths, at a third of the inference time. On office:0 (130 m x 100 m) the
    planner without this and without the commitment below drove 7.4 km and stopped at 94 %
    explored at the time cap; with both it finished in 5.1 km.

    **Guards.** Two guards keep a learned policy from wasting an episode, and the second is
    counted in ``guard_fired``: "stay" (the self-loop) is never chosen, since a second scan
    from the same spot sees nothing new; and a loop -- returning to a node with exactly the
    knowledge the robot had when it last left it, so the cycle gained nothing -- hands control
    to the nearest-frontier planner until the robot reaches the frontier node it chose (as the
    authors' ROS planner does). Walking back through visited nodes towards new frontiers does
    not trigger it: the map has grown since those nodes were last left.

    **Commitment.** The policy was trained to decide on arrival at its waypoint. The continuous
    sim asks every ``replan_period_s``, mid-edge, and a policy asked there changes its mind
    (on small offices at the large profile, office:1-2 at 40-60 m: 130 waypoint changes per
    run and the oscillation guard firing 6-13 times, against 6-11 changes and no firing with
    commitment, and 9-25 % shorter paths). So the chosen node is kept until the robot
    reaches it or, if it was chosen for its utility, until its utility is gone; asked in
    between, the planner returns it without running the network. In the discrete sim the
    dense waypoint is always reached before the next decision, so nothing changes there.

    **Shift ensemble.** ``shifts`` > 1 averages the policy's log-probabilities over that
    many copies of the observation with the node coordinates translated (the graph itself
    unchanged; ``shift_offsets``: the first copy in place, the others spread over the box the
    training floors covered) and takes the best slot of the average, in one batched forward
    pass (~6 ms per copy at 140 sparse nodes). The shipped model was trained with that
    translation as augmentation (``--augment-shift``), so each copy is a valid view of the
    same state, and where two slots are nearly tied a single view's choice hangs on small
    perturbations (on office:300-309 the same weights drove 2828 m in int8 and 3038 m in
    fp32, which take the same greedy action at ~99 % of states). Measured with the shipped model
    (docs/results.md, session 10): 8 shifts drove 2.7 % less than 1 on the validation floors
    office:300-319 but 1.3 % more on the test offices and 2.5 % more in the test forests,
    whose p95 step went from 44 to 161 ms; so the default is 1 (the policy alone).

    **Precision.** ``precision="int8"`` runs each encoder layer's q/k/v projections and
    feed-forward block in int8 (:mod:`deepexplore.policy.int8`, per-row dynamic activation
    scales): ~1.3 ms less per decision at 200-260 nodes, logits within ~1 % of fp32, the same
    greedy action at ~99 % of states. ``"auto"`` (the default) picks int8 where the CPU has VNNI int8 dot products and
    fp32 elsewhere; ``"fp32"`` forces the exact path. ``from_policy`` defaults to fp32: it
    wraps a network that training keeps using.

    After each decision ``last_sparse`` is the sparse graph it used (None on the dense graph)
    and ``last_timing`` its ``(rarefaction s, inference s)``, for benchmarks.
    """

    def __init__(self, checkpoint: str | os.PathLike | None = None, greedy: bool = True, seed: int = 0,
                 threads: int | None = 1, rarefaction: bool | None = None, keep_covered: bool = False,
                 precision: str = "auto", shifts: int = 1):
        if threads is not None:
            torch.set_num_threads(threads)
        self.policy, self.meta = load_policy(checkpoint)
        self._setup(greedy, seed, rarefaction, keep_covered, precision, shifts)

    @classmethod
    def from_policy(cls, policy, greedy: bool = True, seed: int = 0, rarefaction: bool | None = None,
                    keep_covered: bool = False, precision: str = "fp32", shifts: int = 1) -> "DRLPlanner":
        """Wrap an in-memory ``PolicyNet`` (used by training's evaluation)."""
        self = cls.__new__(cls)
        self.policy, self.meta = policy, {}
        self._setup(greedy, seed, rarefaction, keep_covered, precision, shifts)
        return self

    def _setup(self, greedy: bool, seed: int, rarefaction: bool | None, keep_covered: bool, precision: str,
               shifts: int) -> None:
        if isinstance(shifts, bool) or not isinstance(shifts, (int, np.integer)) or shifts < 1:
            raise ValueError(f"shifts must be a whole number >= 1 (1: no shift ensemble), got {shifts!r}")
        self.shifts = int(shifts)
        self.precision = resolve_inference_precision(precision)
        self.policy.inference_int8 = self.precision == "int8"
        self.greedy = greedy
        self.rng = np.random.default_rng(seed)
        self.rarefaction = rarefaction
        self.keep_covered = keep_covered
        # "drl" is the planner as the profile runs it; "drl-dense" the forced no-rarefaction
        # ablation, named apart so that both can sit in one benchmark table.
        self.name = "drl-dense" if rarefaction is False else "drl"
        self._fallback = NearestFrontierPlanner()

    def reset(self, sim: Explorer) -> None:
        self.guard_fired = 0
        self._known_when_left: dict[int, int] = {}
        self._rescue_key: int | None = None  # frontier node the fallback is driving to
        self._goal: tuple[int, bool] | None = None  # (key, chosen for utility) of the kept waypoint
        self.sparse = sim.config.rarefaction if self.rarefaction is None else bool(self.rarefaction)
        self.last_sparse: SparseGraph | None = None
        self.last_timing = (0.0, 0.0)

    def _continue_rescue(self, sim: Explorer) -> int | None:
        """The next fallback step towards the kept frontier node, or None once it is over."""
        g = sim.graph
        idx = int(g.index_of_key[self._rescue_key])
        if idx != sim.current and (g.utility[idx] > 0 or g.visible_frontiers[idx] > 0):
            dist, pred = g.shortest_paths(sim.current)
            if np.isfinite(dist[idx]):
                return first_step_towards(pred, sim.current, idx)
        self._rescue_key = None  # arrived, or nothing left to see there: the policy resumes
        return None

    def _start_rescue(self, sim: Explorer) -> int | None:
        found = self._fallback.target(sim)
        if found is None:
            return None
        target, pred = found
        self._rescue_key = int(sim.graph.keys[target])
        return first_step_towards(pred, sim.current, target)

    def _observe(self, sim: Explorer) -> tuple[dict[str, np.ndarray], SparseGraph | None]:
        """The policy's observation: the dense graph's, or the rarefied graph's around the robot."""
        if not self.sparse:
            return sim.observation(), None
        return sparse_observation(sim, self.keep_covered)

    @torch.inference_mode()
    def plan(self, sim: Explorer) -> int | None:
        if sim.exhausted and not (sim.graph.visible_frontiers[: sim.graph.n] > 0).any():
            return None
        if self._rescue_key is not None:
            step = self._continue_rescue(sim)
            if step is not None:
                return step
        kept = self._kept_goal(sim)
        if kept is not None:
            return kept
        t0 = time.perf_counter()
        obs, sg = self._observe(sim)
        t1 = time.perf_counter()
        cur = int(obs["current"])
        nbrs = obs["neighbors"][cur]
        self.last_sparse, self.last_timing = sg, (t1 - t0, 0.0)
        if not (obs["neighbor_mask"][cur] & (nbrs != cur)).any():
            # Nothing but "stay" to choose from (e.g. a sparse graph that is the robot alone:
            # no utility left, only frontiers below the threshold): the fallback finishes off.
            return self._fallback.plan(sim)
        from deepexplore.policy.batch import to_tensors
        tensors = to_tensors(obs)
        if self.shifts > 1:
            logits = ensemble_logits(self.policy, tensors, shift_offsets(obs["node_features"][:, :2], self.shifts))
        else:
            logits = self.policy(tensors)[0].float().clone()
        self.last_timing = (t1 - t0, time.perf_counter() - t1)
        logits[torch.from_numpy(nbrs == cur)] = float("-inf")
        if self.greedy:
            slot = int(torch.argmax(logits))
        else:
            p = torch.softmax(logits, -1).double().numpy()
            slot = int(self.rng.choice(len(p), p=p / p.sum()))
        if sg is None:
            target = int(nbrs[slot])
        elif sim.far_waypoints:
            target = int(sg.nodes[nbrs[slot]])
        else:
            target = int(sg.dense_path_to(int(nbrs[slot]))[1])
        goal = target if sg is None or sim.far_waypoints else int(sg.nodes[nbrs[slot]])
        self._goal = (int(sim.graph.keys[goal]), bool(sim.graph.utility[goal] > 0))
        # The loop test is on the waypoint, where the next decision will be made: in the
        # discrete sim ``target`` is only the first edge towards it, a node no decision left.
        if self._known_when_left.get(int(sim.graph.keys[goal])) == sim.known_reachable:
            self.guard_fired += 1
            self._goal = None
            fb = self._start_rescue(sim)
            if fb is None:
                # No frontier is reachable on the directed graph from here: repeating the loop
                # would gain nothing, so hand back to the simulator, which routes out of a
                # one-way region (``escape_route``) or ends the episode. Re-issuing the looping
                # waypoint instead shuttled the dense planner between two nodes 5 cells apart
                # for 5,775 decisions on office:103, until the time cap at 69 % explored.
                return None
            target = fb
        self._known_when_left[int(sim.graph.keys[sim.current])] = sim.known_reachable
        return target

    def _kept_goal(self, sim: Explorer) -> int | None:
        """The committed waypoint (or, in the discrete sim, the next step to it), if still wanted."""
        if self._goal is None:
            return None
        g = sim.graph
        key, for_utility = self._goal
        idx = int(g.index_of_key[key])
        reached = idx == sim.current and getattr(sim, "at_node", True)
        if reached or (for_utility and not g.utility[idx] > 0):
            self._goal = None
            return None
        if sim.far_waypoints:
            return idx
        dist, pred = g.shortest_paths(sim.current)
        if not np.isfinite(dist[idx]):
            self._goal = None
            return None
        return first_step_towards(pred, sim.current, idx)
