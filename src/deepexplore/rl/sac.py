"""Discrete soft actor-critic (Christodoulou 2019) with a privileged critic (paper §IV-C).

The actor is :class:`~deepexplore.policy.network.PolicyNet` on the informative graph; the
twin critics and their targets are :class:`~deepexplore.policy.network.QNet` on the critic
observation (the ground-truth graph, or the informative graph itself for the
``--critic belief`` ablation, see :func:`belief_critic_observation`).

One update (:meth:`SAC.update`), with valid actions only (invalid slots have pi = 0):

- soft value of s': ``V(s') = sum_a pi(a|s') [min_i Qtarg_i(s', a) - alpha log pi(a|s')]``
- critic loss: ``0.5 (Q_i(s, a) - (r + gamma^n (1 - done) V(s')))^2`` for each critic, where
  n is the transition's ``steps`` (1, or more for the buffer's n-step transitions, whose
  ``r`` is then the discounted sum of n rewards),
- actor loss: ``sum_a pi(a|s) (alpha log pi(a|s) - min_i Q_i(s, a))`` (Q detached, values
  of the critics before this update's step, as in the authors' code),
- with ``anchor_kl`` = c > 0, the actor loss adds ``c KL(pi || pi_0)`` with pi_0 the actor as
  it was when the learner was built (the warm start), so the policy that minimises it is
  ``pi proportional to pi_0 exp(Q / c)`` (for alpha = 0): a soft improvement of the warm start by
  the critics' Q instead of a jump to their argmax. Why: with a few thousand CPU updates the
  critics rank actions only roughly, and without the anchor every fine-tuning of a good warm
  start so far drifted 6-20 % longer within ~300 actor updates (results/2026-12-18-history).
- temperature loss: ``-log_alpha (E_pi[log pi] + target_entropy)``, i.e. the paper's
  ``E[-alpha (log pi + H_bar)]`` taken on ``log alpha`` as the authors do, which lowers
  alpha while the entropy is above the target and raises it below.

Target critics are hard copies, refreshed every ``target_update_every`` updates.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import torch
from torch import Tensor

from deepexplore.policy.batch import belief_critic_observation, to_device
from deepexplore.policy.network import NetConfig, PolicyNet, QNet
from deepexplore.policy.precision import Precision

__all__ = ["SACConfig", "SAC", "belief_critic_observation"]


@dataclass
class SACConfig:
    """Hyper-parameters; defaults are the paper's (§IV-C) or, where it is silent, the authors'.

    - ``batch_size`` 64, ``buffer_size`` 2500 transitions, ``learning_starts`` 1000 steps in
      the buffer before the first update, ``updates_per_episode`` 8 (training runs at the
      end of each episode), ``gamma`` 1 (episodes are at most 128 decisions).
    - Adam, ``actor_lr`` = ``critic_lr`` = 1e-5, ``alpha_lr`` 1e-4.
    - ``target_update_every`` 64: hard copy of the critics every 64 updates.
    - ``target_entropy`` = ``target_entropy_scale * log(k_neighbors)`` = 0.01 log 20 (the
      paper; the authors' code used 0.05).
    - ``init_log_alpha`` -2 (authors' code).
    - ``anchor_kl`` 0: no anchor (the paper); > 0 ties the actor to its initial weights (above).
    - Gradient clipping by global L2 norm, per network: actor 100, each critic 20000 (the
      authors' values; the critics' bound is loose on purpose and only catches blow-ups).
      ``grad_clip``, when set, replaces both bounds with one value.
    - Network sizes: d 128, 8 heads, 6 layers, feed-forward 512.
    - ``precision``: "fp32" (default) or "bf16" for the big Linear layers (see
      :mod:`deepexplore.policy.precision`; bf16 pays only on CPUs with AMX), or "auto".

    The processes that run a learner should call
    :func:`deepexplore.runtime.configure_allocator` once (the CLI and training do), which
    removes the page faults of large activations.
    """

    batch_size: int = 64
    buffer_size: int = 2500
    learning_starts: int = 1000
    updates_per_episode: int = 8
    gamma: float = 1.0
    actor_lr: float = 1e-5
    critic_lr: float = 1e-5
    alpha_lr: float = 1e-4
    target_update_every: int = 64
    target_entropy_scale: float = 0.01
    k_neighbors: int = 20
    init_log_alpha: float = -2.0
    anchor_kl: float = 0.0
    actor_grad_clip: float = 100.0
    critic_grad_clip: float = 20000.0
    grad_clip: float | None = None
    embed_dim: int = 128
    n_heads: int = 8
    n_layers: int = 6
    ff_dim: int = 512
    precision: Precision = "fp32"

    @property
    def clip_norms(self) -> tuple[float, float]:
        """(actor, critic) gradient-norm bounds."""
        if self.grad_clip is not None:
            return float(self.grad_clip), float(self.grad_clip)
        return self.actor_grad_clip, self.critic_grad_clip

    @property
    def target_entropy(self) -> float:
        return self.target_entropy_scale * math.log(self.k_neighbors)

    def net_config(self) -> NetConfig:
        return NetConfig(
            embed_dim=self.embed_dim,
            n_heads=self.n_heads,
            n_layers=self.n_layers,
            ff_dim=self.ff_dim,
            precision=self.precision,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SACConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _log_policy(logits: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(probs, log-probs with 0 at invalid slots, valid mask) from logits with -inf invalid.

    Invalid slots get pi = 0 and a finite log pi = 0, so products like ``pi * log pi`` are 0
    there and their gradients are finite (0 * -inf would be NaN).
    """
    valid = torch.isfinite(logits)
    logp = torch.log_softmax(logits, dim=-1)
    probs = logp.exp()
    return probs, logp.masked_fill(~valid, 0.0), valid


class SAC:
    """Actor, twin critics, target critics, temperature and their optimisers.

    ``update(batch)`` takes a batch from :meth:`ReplayBuffer.sample
    <deepexplore.rl.buffer.ReplayBuffer.sample>`: ``obs``, ``critic_obs``, ``next_obs``,
    ``next_critic_obs`` (dicts of tensors), ``action`` (B,), ``reward`` (B,), ``done`` (B,).
    """

    def __init__(
        self,
        config: SACConfig | None = None,
        net_config: NetConfig | None = None,
        *,
        actor: PolicyNet | None = None,
        k: int | None = None,
        seed: int | None = None,
        critic_net_config: NetConfig | None = None,
        device: torch.device | str | None = None,
    ):
        """``net_config`` (default: the sizes and precision in ``config``, or ``actor.cfg``)
        is used for all networks; ``actor`` is an existing policy to train in place (e.g.
        after behaviour cloning; the caller may keep its reference); ``k`` overrides
        ``config.k_neighbors`` (the target entropy's K); ``seed`` seeds the initial weights
        without touching torch's global RNG; ``critic_net_config`` (default: ``net_config``)
        sizes the critics, whose input features differ from the actor's when they read the
        ground-truth graph; ``device`` (default: where ``actor`` lives, else the CPU) holds all
        networks and the temperature, and :meth:`update` moves each batch there."""
        config = copy.copy(config) if config is not None else SACConfig()
        if k is not None:
            config.k_neighbors = int(k)
        if net_config is None:
            net_config = actor.cfg if actor is not None else config.net_config()
        self.config = config
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self.actor = actor if actor is not None else PolicyNet(net_config)
            self.critic1 = QNet(critic_net_config or net_config)
            self.critic2 = QNet(critic_net_config or net_config)
        if device is None:
            device = next(actor.parameters()).device if actor is not None else "cpu"
        self.device = torch.device(device)
        for net in (self.actor, self.critic1, self.critic2):
            net.to(self.device)  # in place: the caller's reference to ``actor`` stays valid
        self.target1 = copy.deepcopy(self.critic1)
        self.target2 = copy.deepcopy(self.critic2)
        # The frozen warm start the actor is tied to; a checkpoint restores it (not the actor's
        # weights at resume time).
        self.anchor = copy.deepcopy(self.actor) if config.anchor_kl > 0 else None
        for net in (self.target1, self.target2, *([self.anchor] if self.anchor is not None else [])):
            net.requires_grad_(False)
        self.log_alpha = torch.tensor(float(config.init_log_alpha), device=self.device, requires_grad=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, foreach=True)
        self.critic1_opt = torch.optim.Adam(self.critic1.parameters(), lr=config.critic_lr, foreach=True)
        self.critic2_opt = torch.optim.Adam(self.critic2.parameters(), lr=config.critic_lr, foreach=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr)
        self.updates = 0

    @property
    def net_config(self) -> NetConfig:
        return self.actor.cfg

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def set_precision(self, precision: Precision) -> None:
        """Switch all five networks between fp32 and bf16 compute (weights stay fp32)."""
        for net in (self.actor, self.critic1, self.critic2, self.target1, self.target2, self.anchor):
            if net is not None:
                net.set_precision(precision)
        self.config.precision = precision

    # ----------------------------------------------------------------------------------------

    def update(self, batch: Mapping[str, Any], update_actor: bool = True) -> dict[str, float]:
        """One gradient step of both critics and, unless ``update_actor`` is False (critic
        warm-up with a frozen, e.g. behaviour-cloned, actor), of actor and temperature.
        Returns diagnostics (losses, entropy, alpha, Q means, gradient norms)."""
        cfg = self.config
        if self.device.type != "cpu":
            batch = to_device(batch, self.device)
        obs, critic_obs = batch["obs"], batch["critic_obs"]
        next_obs, next_critic_obs = batch["next_obs"], batch["next_critic_obs"]
        action = batch["action"].to(torch.int64).view(-1, 1)
        reward = batch["reward"].to(torch.float32).view(-1)
        done = batch["done"].to(torch.float32).view(-1)
        steps = batch["steps"].to(torch.float32).view(-1) if "steps" in batch else torch.ones_like(done)
        alpha = self.log_alpha.detach().exp()

        with torch.no_grad():
            next_probs, next_logp, _ = _log_policy(self.actor(next_obs))
            tq = torch.min(self.target1(next_critic_obs), self.target2(next_critic_obs))
            v_next = (next_probs * (tq - alpha * next_logp)).sum(dim=-1)
            target = reward + cfg.gamma**steps * (1.0 - done) * v_next

        # Each network's forward/backward in turn: peak memory holds one graph at a time.
        for opt in (self.actor_opt, self.critic1_opt, self.critic2_opt, self.alpha_opt):
            opt.zero_grad(set_to_none=True)
        q_all, q_taken, q_losses = [], [], []
        for critic in (self.critic1, self.critic2):
            q = critic(critic_obs)  # each packs the batch's real nodes itself (network.pack_real_nodes)
            q_a = q.gather(1, action).squeeze(1)
            loss = 0.5 * (q_a - target).pow(2).mean()
            loss.backward()
            q_all.append(q.detach())
            q_taken.append(q_a.detach())
            q_losses.append(loss.detach())
        min_q = torch.min(q_all[0], q_all[1])

        actor_clip, critic_clip = cfg.clip_norms
        c1_norm = torch.nn.utils.clip_grad_norm_(self.critic1.parameters(), critic_clip)
        c2_norm = torch.nn.utils.clip_grad_norm_(self.critic2.parameters(), critic_clip)
        self.critic1_opt.step()
        self.critic2_opt.step()

        anchor_kl = torch.zeros((), device=self.device)
        with torch.set_grad_enabled(update_actor):
            probs, logp, _ = _log_policy(self.actor(obs))
            actor_loss = (probs * (alpha * logp - min_q)).sum(dim=-1).mean()
            if self.anchor is not None:
                with torch.no_grad():
                    _, anchor_logp, _ = _log_policy(self.anchor(obs))
                anchor_kl = (probs * (logp - anchor_logp)).sum(dim=-1).mean()
                actor_loss = actor_loss + cfg.anchor_kl * anchor_kl
        neg_entropy = (probs.detach() * logp.detach()).sum(dim=-1)
        alpha_loss = -(self.log_alpha * (neg_entropy + cfg.target_entropy)).mean()
        actor_norm = torch.zeros((), device=self.device)
        if update_actor:
            actor_loss.backward()
            alpha_loss.backward()
            actor_norm = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), actor_clip)
            self.actor_opt.step()
            self.alpha_opt.step()

        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            self.update_targets()

        return {
            "critic1_loss": float(q_losses[0]),
            "critic2_loss": float(q_losses[1]),
            "actor_loss": float(actor_loss.detach()),
            "alpha_loss": float(alpha_loss.detach()),
            "alpha": float(self.log_alpha.detach().exp()),
            "entropy": float(-neg_entropy.mean()),
            "anchor_kl": float(anchor_kl.detach()),
            "q1_mean": float(q_taken[0].mean()),
            "q2_mean": float(q_taken[1].mean()),
            "target_q_mean": float(target.mean()),
            "actor_grad_norm": float(actor_norm),
            "critic1_grad_norm": float(c1_norm),
            "critic2_grad_norm": float(c2_norm),
            "updates": float(self.updates),
        }

    def update_targets(self) -> None:
        """Hard copy of the critics into the target critics."""
        self.target1.load_state_dict(self.critic1.state_dict())
        self.target2.load_state_dict(self.critic2.state_dict())

    # ----------------------------------------------------------------------------------------
    # Checkpointing

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, log_alpha and the update counter: an exact resume point.

        Only tensors, python scalars, strings and dicts/lists of them, so it can be stored in
        a checkpoint read with ``torch.load(..., weights_only=True)``.
        """
        return {
            "config": self.config.to_dict(),
            "net_config": self.net_config.to_dict(),
            "actor": self.actor.state_dict(),
            "critic1": self.critic1.state_dict(),
            "critic2": self.critic2.state_dict(),
            "target1": self.target1.state_dict(),
            "target2": self.target2.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic1_opt": self.critic1_opt.state_dict(),
            "critic2_opt": self.critic2_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "updates": int(self.updates),
            **({"anchor": self.anchor.state_dict()} if self.anchor is not None else {}),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (network sizes must match this instance's config)."""
        self.actor.load_state_dict(state["actor"])
        self.critic1.load_state_dict(state["critic1"])
        self.critic2.load_state_dict(state["critic2"])
        self.target1.load_state_dict(state["target1"])
        self.target2.load_state_dict(state["target2"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic1_opt.load_state_dict(state["critic1_opt"])
        self.critic2_opt.load_state_dict(state["critic2_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.updates = int(state["updates"])
        if self.anchor is not None:
            if "anchor" not in state:
                raise KeyError("the state has no 'anchor' weights, but this learner has anchor_kl > 0")
            self.anchor.load_state_dict(state["anchor"])

    def policy_state_dict(self) -> dict[str, Tensor]:
        """The actor's weights alone (what ships): ``PolicyNet(sac.net_config).load_state_dict``."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.actor.state_dict().items()}
