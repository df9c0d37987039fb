"""The divergence guard of a training run: every BC and SAC update runs through
:meth:`DivergenceGuard.guarded`, which keeps a copy of what the update changes (networks, optimiser
states, the update counters), and at the first non-finite loss, gradient norm or weight puts the
last finite state back and raises :class:`~deepexplore.rl.outcomes.TrainingDiverged`, so that no NaN
network is evaluated, saved or shipped. The :class:`~deepexplore.rl.train.TrainingRun` owns one
guard; the guard reads the run's actor, optimisers, learner and counters at each update."""

from __future__ import annotations

import numpy as np
import torch

from deepexplore.rl.outcomes import TrainingDiverged


def _non_finite(stats: dict[str, float]) -> list[str]:
    """The diagnostics of one update that are NaN or infinite (losses, gradient norms)."""
    return [f"{k}={v}" for k, v in stats.items() if isinstance(v, float) and not np.isfinite(v)]


def _copy_into(buffers: list[torch.Tensor] | None, tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    """``tensors`` copied into ``buffers`` where those fit them one for one, else fresh clones."""
    if buffers is None or len(buffers) != len(tensors) or any(
            (b.shape, b.dtype, b.device) != (t.shape, t.dtype, t.device)
            for b, t in zip(buffers, tensors, strict=True)):
        return [t.detach().clone() for t in tensors]
    for b, t in zip(buffers, tensors, strict=True):
        b.copy_(t)
    return buffers


def _non_finite_weights(module: torch.nn.Module) -> list[str]:
    return [name for name, p in module.named_parameters() if not bool(torch.isfinite(p).all())]


class DivergenceGuard:
    """The last finite states of one run's updates, and the update wrapper that goes back to them.

    ``run`` is the :class:`~deepexplore.rl.train.TrainingRun`; its ``actor``, ``bc_opt``,
    ``learner`` and ``counters`` are read at each update (the learner is built, and the counters
    restored, after the guard is made), its ``ckpt_path`` and ``run_dir`` name the saved files in
    the message."""

    def __init__(self, run) -> None:
        self.run = run
        # The last state whose update gave a finite loss (see guarded): what a diverged run keeps.
        self._verified: dict | None = None
        self._spare: dict | None = None

    def _updated(self, kind: str) -> tuple[list[torch.nn.Module], list[torch.optim.Optimizer], list[torch.Tensor]]:
        """What one update of ``kind`` changes: networks, optimisers and other tensors."""
        if kind == "bc":
            return [self.run.actor], [self.run.bc_opt], []
        sac = self.run.learner
        return ([sac.actor, sac.critic1, sac.critic2, sac.target1, sac.target2],
                [sac.actor_opt, sac.critic1_opt, sac.critic2_opt, sac.alpha_opt], [sac.log_alpha])

    def _live(self, kind: str) -> tuple[list[torch.Tensor], list[list[torch.Tensor]]]:
        """The tensors of :meth:`_updated`: the networks' (and log_alpha), and each optimiser's state."""
        nets, opts, extra = self._updated(kind)
        fixed = [t for net in nets for t in net.state_dict(keep_vars=True).values()] + extra
        states = [[v for group in opt.param_groups for p in group["params"] for v in opt.state.get(p, {}).values()
                   if isinstance(v, torch.Tensor)] for opt in opts]
        return fixed, states

    def _state(self, kind: str) -> dict:
        """A copy of what one update of ``kind`` changes (weights, optimiser states, counters),
        written into the spare copy's tensors where their shapes still fit (no allocation: a SAC
        learner is five networks and four optimisers)."""
        fixed, states = self._live(kind)
        spare = self._spare if self._spare is not None and self._spare["kind"] == kind else None
        with torch.no_grad():
            copy_fixed = _copy_into(spare["fixed"] if spare else None, fixed)
            copy_states = [_copy_into(spare["states"][i] if spare else None, live) for i, live in enumerate(states)]
        counters = self.run.counters
        return {"kind": kind, "fixed": copy_fixed, "states": copy_states,
                "updates": counters.bc_updates if kind == "bc" else counters.sac_updates,
                "learner_updates": self.run.learner.updates if kind == "sac" else None}

    def _load_state(self, state: dict) -> None:
        kind = state["kind"]
        fixed, states = self._live(kind)
        _, opts, _ = self._updated(kind)
        with torch.no_grad():
            for dst, src in zip(fixed, state["fixed"], strict=True):
                dst.copy_(src)
            for opt, live, saved in zip(opts, states, state["states"], strict=True):
                if not saved:  # copied before this optimiser's first step: it starts afresh
                    opt.state.clear()
                    continue
                for dst, src in zip(live, saved, strict=True):
                    dst.copy_(src)
        if kind == "bc":
            self.run.counters.bc_updates = state["updates"]
        else:
            self.run.counters.sac_updates = state["updates"]
            self.run.learner.updates = state["learner_updates"]

    def guarded(self, kind: str, update) -> dict[str, float]:
        """``update()`` (one BC or SAC update), stopped at the first non-finite loss, gradient norm or
        weight: the run goes back to the last state whose own update gave finite numbers (the
        state before this update if the numbers were finite and only the step broke a weight) and
        :class:`TrainingDiverged` is raised, so that no NaN network is evaluated, saved or shipped."""
        run = self.run
        before = self._state(kind)
        stats = update()
        bad = _non_finite(stats)
        nets = [run.actor] if kind == "bc" else [run.learner.actor, run.learner.critic1, run.learner.critic2]
        weights = [name for net in nets for name in _non_finite_weights(net)]
        if bad or weights:
            # Non-finite numbers mean the weights they came from are already broken: go back one
            # more update, to the last state whose loss was finite (never to another phase's).
            verified = self._verified if self._verified and self._verified["kind"] == kind else None
            keep = verified if bad and verified is not None else before
            self._load_state(keep)
            more = ", ..." if len(weights) > 3 else ""
            what = (f"non-finite {', '.join(bad)}" if bad else
                    f"non-finite weights after the step ({', '.join(weights[:3])}{more})")
            lrs = "--bc-lr or --bc-grad-clip" if kind == "bc" else "--actor-lr, --critic-lr or --grad-clip"
            label = "behaviour-cloning" if kind == "bc" else "SAC"
            raise TrainingDiverged(
                f"training diverged at {label} update {before['updates'] + 1} ({what}); stopped at the last "
                f"finite state ({label} update {keep['updates']}), saved in "
                f"{run.ckpt_path} and {run.run_dir / 'policy.pt'}. Lower {lrs} and start a new run from it "
                f"with --init-policy {run.run_dir / 'policy.pt'}")
        self._spare, self._verified = self._verified, before  # the older copy's tensors are reused next
        return stats
