"""The learned planner: the attention policy choosing the next waypoint, and its acting rules.

:class:`DRLPlanner` is the one place where the trained policy acts. The benchmark, ``explore``,
training's evaluation, its DAgger rollouts and its SAC rollouts all run
:meth:`DRLPlanner.plan`; training only swaps the choice of slot (:class:`Decision`,
``chooser``), never the rules around it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from deepexplore.graph.informative import shift_range
from deepexplore.graph.observation import GraphObs
from deepexplore.graph.rarefaction import SparseGraph, rarefy
from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.policy import native
from deepexplore.policy.checkpoint import load_policy
from deepexplore.policy.precision import resolve_precision


def sparse_observation(sim: PlannerView, keep_covered: bool = False) -> tuple[GraphObs, SparseGraph]:
    """The rarefied graph around the robot and the policy's observation of it, as the ``drl``
    planner builds them: ``keep_covered=False`` keeps the group centres of the utility nodes only."""
    g, cfg = sim.graph, sim.config
    sg = rarefy(g, sim.belief, sim.current, cfg.sparse_radius, cfg.k_sparse, keep_covered=keep_covered)
    return sg.observation(g, cfg), sg


# The R2 low-discrepancy sequence (Roberts 2018): fractions of the offset range that cover
# it evenly for any count, and are the same for every decision, so the planner stays a pure
# function of its observation.
_R2 = 1.0 / np.array([1.32471795724474602596, 1.32471795724474602596 ** 2])

# The shift ensemble runs one forward pass over this many copies of the observation, so its
# memory grows with it (100,000 copies needed more than 6 GB); beyond a few dozen copies
# the average no longer changes.
MAX_SHIFTS = 64
# torch threads of the forward pass: 100,000 made torch fail inside the checkpoint load (read
# as a corrupted file) or crash; far above any CPU's cores.
MAX_THREADS = 1024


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


@dataclass
class Decision:
    """One run of the policy at one state: what it saw, its scores and the slot acted on.

    ``logits`` (K,) are the policy's scores over the robot's neighbour slots with the
    invalid slots and "stay" at -inf; ``slot`` is the greedy (or sampled) slot, or the one a
    ``chooser`` picked instead (a DAgger teacher's label, say).
    """

    obs: GraphObs
    sparse: SparseGraph | None
    logits: torch.Tensor
    greedy_slot: int
    slot: int

    def node(self, slot: int | None = None) -> int:
        """The node of the policy's graph that ``slot`` (default: the chosen one) leads to."""
        return int(self.obs.neighbors[int(self.obs.current), self.slot if slot is None else slot])

    def record(self) -> dict:
        """What a DAgger shard stores of this state (the observation's compact record)."""
        return self.obs.compact()


class Chooser(Protocol):
    """Training's hook: ``chooser(sim, decision) -> slot`` replaces the policy's choice at
    every fresh decision; ``reset(sim)`` is called with the planner's."""

    def reset(self, sim: PlannerView) -> None: ...

    def __call__(self, sim: PlannerView, decision: Decision) -> int: ...


class DRLPlanner:
    """Greedy (or sampled) decisions of a trained policy on the informative graph.

    **Which graph.** With ``rarefaction`` the policy reads the sparse graph of Alg. 1
    (:func:`~deepexplore.graph.rarefaction.rarefy` around the robot's node, rebuilt at every
    decision) instead of the dense one; ``None`` (the default) follows the profile's
    ``rarefaction`` flag (on in ``large``, off in ``small``), so the same model runs on both
    without retraining. A sparse neighbour can be up to ``sparse_radius`` away, so the chosen
    node is handed back as a far waypoint where the simulator routes to any node
    (``sim.far_waypoints``: the continuous sim drives there along the dense graph) and as the
    first edge of that dense path otherwise. ``keep_covered`` is passed to ``rarefy``: False
    (the default) keeps one node per group of utility nodes (the centres) rather than every
    one of them (Alg. 1's ``V_s <- U``): the large profile's per-cell frontiers give many more
    utility nodes than the small maps the policy was trained on, and a policy shown every one
    of them wanders between them.

    **Acting rules** (:meth:`plan`, in order):

    1. *Done*: no node has utility and none sees a frontier -> None.
    2. *Rescue*: while the nearest-frontier fallback drives to the node it chose, it keeps
       control until the robot gets there or that node has nothing left to see.
    3. *Commitment*: the policy was trained to decide on arrival at its waypoint, but the
       continuous sim asks every ``replan_period_s``, mid-edge, and a policy asked there
       changes its mind. So the chosen node is kept until the robot reaches it or, if it was
       chosen for its utility, until its utility is gone; asked in between, the planner returns
       it without running the network. In the discrete sim a dense waypoint is always reached
       before the next decision, so this changes nothing there.
    4. *Decide* (:meth:`decide`): the network scores the robot's neighbour slots; "stay" (the
       self-loop) is never chosen, since a second scan from the same spot sees nothing new.
       Where "stay" is the only slot the fallback planner moves instead.
    5. *Loop guard* (counted in ``guard_fired``): returning to a node with exactly the
       knowledge the robot had when it last left it -- the cycle gained nothing -- hands
       control to the nearest-frontier planner (rule 2), as the authors' ROS planner does.
       Walking back through visited nodes towards new frontiers does not trigger it: the map
       has grown since those nodes were last left. With no reachable frontier on the directed
       graph it returns None, so that the simulator can route out of a one-way region.

    **Shift ensemble.** ``shifts`` > 1 averages the policy's log-probabilities over that
    many copies of the observation with the node coordinates translated (the graph itself
    unchanged; ``shift_offsets``: the first copy in place, the others spread over the box the
    training floors covered) and takes the best slot of the average, in one batched forward
    pass. A model trained with that translation as augmentation (``--augment-shift``) sees each
    copy as a valid view of the same state; where two slots are nearly tied, a single view's
    choice hangs on small perturbations, which the average smooths. The default is 1 (the
    policy alone), the most ``MAX_SHIFTS``: docs/results.md has what it measured.

    **Precision.** ``precision="int8"`` runs each encoder layer's q/k/v projections and
    feed-forward block in int8 (:mod:`deepexplore.policy.int8`, per-row dynamic activation
    scales; logits within ~1 % of fp32, the same greedy action at ~99 % of states);
    ``"auto"`` is :func:`~deepexplore.policy.precision.resolve_precision`'s choice for
    inference on this CPU (int8 where it has VNNI); ``"fp32"``, the default, is the exact path.
    The default is fp32 because the frontier cost-to-go feature ranks neighbours by small
    differences that int8's per-row scales blur: with the default model, int8 drove 3 % more
    on the validation offices at a 1.2x faster forward pass. ``from_policy`` is fp32 too.

    **Backend.** ``backend="torch"`` (the default) runs the network's packed path at that
    precision; ``"onnx"`` / ``"openvino"`` run an fp32 export of the same network on ONNX
    Runtime / OpenVINO (:mod:`deepexplore.policy.export`, the optional ``fast`` extra), with
    ``precision`` then "auto" or "fp32". ``inference_path`` names what runs (e.g.
    ``"torch-fp32+native"``, ``"onnx-1.31.1-slots"``) for benchmark records; docs/results.md
    has which is fastest where.

    **Training's hook.** ``chooser(sim, decision) -> slot``, if given, picks the slot acted on
    at every fresh decision (rule 4) instead of the policy; every other rule stays, so a
    DAgger rollout acts as the shipped planner does wherever the teacher is not asked.

    After each decision ``last_sparse`` is the sparse graph it used (None on the dense graph)
    and ``last_timing`` its ``(rarefaction s, inference s)``, for benchmarks.
    """

    def __init__(self, checkpoint: str | os.PathLike | None = None, greedy: bool = True, seed: int = 0,
                 threads: int | None = 1, rarefaction: bool | None = None, keep_covered: bool = False,
                 precision: str = "fp32", shifts: int = 1, backend: str = "torch"):
        if threads is not None:
            if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
                raise ValueError(f"threads must be a whole number >= 1 (or None: leave torch's setting), "
                                 f"got {threads!r}")
            if threads > MAX_THREADS:
                raise ValueError(f"threads must be at most MAX_THREADS = {MAX_THREADS} (torch threads of the "
                                 f"forward pass; this machine has {os.cpu_count()} CPUs), got {threads!r}")
            torch.set_num_threads(int(threads))
        self.policy, self.meta = load_policy(checkpoint)
        if backend != "torch" and precision == "auto":
            precision = "fp32"  # the exported runtimes run fp32 only; "auto" must not pick int8 for them
        self._setup(greedy, seed, rarefaction, keep_covered, precision, shifts, None)
        self._set_backend(backend, threads or 1)

    @classmethod
    def from_policy(cls, policy, greedy: bool = True, seed: int = 0, rarefaction: bool | None = None,
                    keep_covered: bool = False, precision: str = "fp32", shifts: int = 1,
                    chooser: Chooser | None = None) -> "DRLPlanner":
        """Wrap an in-memory ``PolicyNet`` (training's evaluation and rollouts)."""
        self = cls.__new__(cls)
        self.policy, self.meta = policy, {}
        self._setup(greedy, seed, rarefaction, keep_covered, precision, shifts, chooser)
        self._set_backend("torch", 1)
        return self

    def _set_backend(self, backend: str, threads: int) -> None:
        """Where the forward pass runs (class docstring, **Backend**)."""
        from deepexplore.policy.export import make_runner  # the runtimes load only when asked for

        if backend != "torch" and self.precision != "fp32":
            raise ValueError(f"DRL planner backend {backend!r} runs fp32, not {self.precision} "
                             f"(drl:backend={backend},precision=fp32)")
        self.backend = backend
        self._forward = make_runner(self.policy, backend, threads=threads)  # the policy itself for torch

    @property
    def inference_path(self) -> str:
        """What runs the forward pass, for benchmark records: ``torch-fp32``, ``torch-int8`` (with
        ``+native`` where the compiled CPU kernels of ``policy.native`` run in it) or
        ``<runtime>-<version>-<attention>`` (e.g. ``onnx-1.31.1-slots``)."""
        if self.backend != "torch":
            runner = self._forward
            return f"{runner.backend}-{runner.version}-{runner.attention}"
        cfg = self.policy.cfg
        compiled = (self.policy.compiled_kernels and next(self.policy.parameters()).device.type == "cpu"
                    and native.supports(cfg.n_heads, cfg.embed_dim // cfg.n_heads))
        return f"torch-{self.precision}" + ("+native" if compiled else "")

    def _setup(self, greedy: bool, seed: int, rarefaction: bool | None, keep_covered: bool, precision: str,
               shifts: int, chooser: Chooser | None) -> None:
        if isinstance(shifts, bool) or not isinstance(shifts, (int, np.integer)) or not 1 <= shifts <= MAX_SHIFTS:
            raise ValueError(f"shifts must be a whole number >= 1 and at most {MAX_SHIFTS} (1: no shift "
                             f"ensemble), got {shifts!r}")
        self.shifts = int(shifts)
        for key, value in (("rarefaction", rarefaction), ("keep_covered", keep_covered), ("greedy", greedy)):
            if not (isinstance(value, (bool, np.bool_)) or (key == "rarefaction" and value is None)):
                unset = " (or None: the profile decides)" if key == "rarefaction" else ""
                raise ValueError(f"{key} must be true or false{unset}, got {value!r}")
        self.precision = resolve_precision(precision, inference=True)
        self.policy.inference_int8 = self.precision == "int8"
        self.greedy = greedy
        self.rng = np.random.default_rng(seed)
        self.rarefaction = rarefaction
        self.keep_covered = keep_covered
        self.chooser = chooser
        # "drl" is the planner as the profile runs it; "drl-dense" the forced no-rarefaction
        # ablation, named apart so that both can sit in one benchmark table.
        self.name = "drl-dense" if rarefaction is False else "drl"
        self._fallback = NearestFrontierPlanner()

    def reset(self, sim: PlannerView) -> None:
        self.guard_fired = 0
        self._known_when_left: dict[int, int] = {}
        self._rescue_key: int | None = None  # frontier node the fallback is driving to
        self._goal: tuple[int, bool] | None = None  # (key, chosen for utility) of the kept waypoint
        self.sparse = sim.config.rarefaction if self.rarefaction is None else bool(self.rarefaction)
        self.last_sparse: SparseGraph | None = None
        self.last_timing = (0.0, 0.0)
        if self.chooser is not None:
            self.chooser.reset(sim)

    # ------------------------------------------------------------------ acting rules
    @torch.inference_mode()
    def plan(self, sim: PlannerView) -> int | None:
        """The next waypoint by the acting rules (class docstring), or None when done."""
        if sim.exhausted and not (sim.graph.visible_frontiers[: sim.graph.n] > 0).any():
            return None
        if self._rescue_key is not None:
            step = self._continue_rescue(sim)
            if step is not None:
                return step
        kept = self._kept_goal(sim)
        if kept is not None:
            return kept
        decision = self.decide(sim)
        if decision is None:
            # Nothing but "stay" to choose from (e.g. a sparse graph that is the robot alone:
            # no utility left, only frontiers below the threshold): the fallback finishes off.
            return self._fallback.plan(sim)
        target, goal = self._waypoint(sim, decision)
        self._goal = (int(sim.graph.keys[goal]), bool(sim.graph.utility[goal] > 0))
        # The loop test is on the waypoint, where the next decision will be made: in the
        # discrete sim ``target`` is only the first edge towards it, a node no decision left.
        if self._known_when_left.get(int(sim.graph.keys[goal])) == sim.known_reachable:
            self.guard_fired += 1
            self._goal = None
            target = self._start_rescue(sim)
            if target is None:
                # No frontier is reachable on the directed graph from here: repeating the loop
                # would gain nothing, so hand back to the simulator, which routes out of a
                # one-way region (``escape_route``) or ends the episode.
                return None
        self._known_when_left[int(sim.graph.keys[sim.current])] = sim.known_reachable
        return target

    def release(self) -> None:
        """Drop the kept waypoint and any rescue, so that the next :meth:`plan` decides afresh
        (rules 2-3 skipped once): for a teacher asked at the states of another planner's
        trajectory, whose earlier plan the robot need not have followed."""
        self._goal = None
        self._rescue_key = None

    def goal_node(self, sim: PlannerView) -> int | None:
        """The dense node the planner is committed to, or None."""
        return None if self._goal is None else int(sim.graph.index_of_key[self._goal[0]])

    @staticmethod
    def _waypoint(sim: PlannerView, decision: Decision) -> tuple[int, int]:
        """(node to hand back, dense node the decision heads for) for a decision."""
        chosen = decision.node()
        sg = decision.sparse
        if sg is None:
            return chosen, chosen
        goal = int(sg.nodes[chosen])
        return (goal if sim.far_waypoints else int(sg.dense_path_to(chosen)[1])), goal

    def _continue_rescue(self, sim: PlannerView) -> int | None:
        """The next fallback step towards the kept frontier node, or None once it is over."""
        g = sim.graph
        idx = int(g.index_of_key[self._rescue_key])
        if idx != sim.current and (g.utility[idx] > 0 or g.visible_frontiers[idx] > 0):
            dist, pred = g.shortest_paths(sim.current)
            if np.isfinite(dist[idx]):
                return first_step_towards(pred, sim.current, idx)
        self._rescue_key = None  # arrived, or nothing left to see there: the policy resumes
        return None

    def _start_rescue(self, sim: PlannerView) -> int | None:
        found = self._fallback.target(sim)
        if found is None:
            return None
        target, pred = found
        self._rescue_key = int(sim.graph.keys[target])
        return first_step_towards(pred, sim.current, target)

    def _kept_goal(self, sim: PlannerView) -> int | None:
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

    # ------------------------------------------------------------------ the network's part
    def observe(self, sim: PlannerView) -> tuple[GraphObs, SparseGraph | None]:
        """The policy's observation: the dense graph's, or the rarefied graph's around the robot."""
        if not self.sparse:
            return sim.observation(), None
        return sparse_observation(sim, self.keep_covered)

    @torch.inference_mode()
    def slot_logits(self, obs: GraphObs) -> torch.Tensor:
        """(K,) the policy's scores (or the shift ensemble's mean log-probabilities) over the
        robot's neighbour slots of ``obs``, with "stay" and the invalid slots at -inf."""
        tensors = obs.to_tensors()
        forward = self.policy if self.backend == "torch" else self._forward
        if self.shifts > 1:
            logits = ensemble_logits(forward, tensors, shift_offsets(obs.node_features[:, :2], self.shifts))
        else:
            logits = forward(tensors)[0].float().clone()
        cur = int(obs.current)
        logits[torch.from_numpy(obs.neighbors[cur] == cur)] = float("-inf")
        return logits

    @torch.inference_mode()
    def decide(self, sim: PlannerView) -> Decision | None:
        """Run the policy on the current state (rule 4); None when "stay" is the only slot."""
        t0 = time.perf_counter()
        obs, sg = self.observe(sim)
        t1 = time.perf_counter()
        cur = int(obs.current)
        nbrs = obs.neighbors[cur]
        self.last_sparse, self.last_timing = sg, (t1 - t0, 0.0)
        if not (obs.neighbor_mask[cur] & (nbrs != cur)).any():
            return None
        logits = self.slot_logits(obs)
        self.last_timing = (t1 - t0, time.perf_counter() - t1)
        greedy = int(torch.argmax(logits))
        if self.greedy:
            slot = greedy
        else:
            p = torch.softmax(logits, -1).double().numpy()
            slot = int(self.rng.choice(len(p), p=p / p.sum()))
        decision = Decision(obs, sg, logits, greedy, slot)
        if self.chooser is not None:
            decision.slot = int(self.chooser(sim, decision))
        return decision
