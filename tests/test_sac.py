"""Discrete SAC and the replay buffer: learning, losses, checkpoint round trips."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from deepexplore.policy.batch import belief_critic_observation, random_observation
from deepexplore.policy.network import PolicyNet
from deepexplore.rl.buffer import ReplayBuffer
from deepexplore.rl.sac import SAC, SACConfig

pytestmark = [pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta"),
              pytest.mark.usefixtures("one_thread")]  # tests/conftest.py


def tiny_config(**changes) -> SACConfig:
    base = dict(
        embed_dim=32, n_heads=4, n_layers=2, ff_dim=64, k_neighbors=4, batch_size=32,
        actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, target_update_every=16, learning_starts=64,
    )
    base.update(changes)
    return SACConfig(**base)


class PickTask:
    """A tiny deterministic-given-seed graph task with a unique best action per step.

    8 random nodes, K = 4 slots (the node itself + its 3 nearest). At each step exactly one
    non-self neighbour of the robot's node has utility 1 (node feature 2); moving there pays
    +1, anything else 0. The robot moves to the chosen node; 3 decisions per episode, so the
    best return is 3 and a policy that ignores the utility gets about 0.75.
    """

    N, K, T = 8, 4, 3

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.xy = rng.uniform(0.0, 1.0, (self.N, 2))
        d2 = ((self.xy[:, None] - self.xy[None]) ** 2).sum(-1)
        self.nb = np.argsort(d2, axis=1, kind="stable")[:, : self.K]
        self.nb[:, 0] = np.arange(self.N)
        self.cur = int(rng.integers(self.N))
        self.t = 0
        self.goal = int(rng.integers(1, self.K))

    def obs(self) -> dict:
        f = np.zeros((self.N, 4), np.float32)
        f[:, :2] = self.xy
        f[self.nb[self.cur, self.goal], 2] = 1.0
        f[self.cur, 3] = 1.0
        return {
            "node_features": f,
            "node_mask": np.ones(self.N, bool),
            "neighbors": self.nb.astype(np.int64),
            "neighbor_mask": np.ones((self.N, self.K), bool),
            "current": np.int64(self.cur),
        }

    def step(self, action: int) -> tuple[float, bool]:
        reward = 1.0 if action == self.goal else 0.0
        self.cur = int(self.nb[self.cur, action])
        self.t += 1
        self.goal = int(self.rng.integers(1, self.K))
        return reward, self.t >= self.T


def run_episode(actor: PolicyNet, rng, greedy: bool, generator=None) -> tuple[float, list[dict]]:
    env = PickTask(rng)
    obs, ret, transitions = env.obs(), 0.0, []
    while True:
        action = actor.act(obs, greedy=greedy, generator=generator)
        reward, done = env.step(action)
        nxt = env.obs()
        ret += reward
        transitions.append(
            dict(obs=obs, critic_obs=belief_critic_observation(obs), action=action, reward=reward,
                 next_obs=nxt, next_critic_obs=belief_critic_observation(nxt), done=done)
        )
        obs = nxt
        if done:
            return ret, transitions


def greedy_return(actor: PolicyNet, episodes: int = 30) -> float:
    rng = np.random.default_rng(12345)  # the same evaluation episodes every time
    return float(np.mean([run_episode(actor, rng, greedy=True)[0] for _ in range(episodes)]))


def train(sac: SAC, episodes: int, seed: int = 0) -> tuple[ReplayBuffer, list[dict]]:
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    buf = ReplayBuffer(1000)
    infos = []
    for _ in range(episodes):
        buf.add_episode(run_episode(sac.actor, rng, greedy=False, generator=gen)[1])
        if len(buf) >= sac.config.learning_starts:
            for _ in range(2):
                infos.append(sac.update(buf.sample(sac.config.batch_size, rng)))
    return buf, infos


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_sac_improves_greedy_return_on_pick_task(precision: str) -> None:
    torch.manual_seed(0)
    sac = SAC(tiny_config(precision=precision), seed=0)
    before = greedy_return(sac.actor)
    _, infos = train(sac, episodes=60)
    after = greedy_return(sac.actor)
    assert all(math.isfinite(v) for info in infos for v in info.values())
    assert after >= 2.7, (before, after)
    assert after > before + 1.0


def test_update_reports_and_target_schedule() -> None:
    sac = SAC(tiny_config(target_update_every=4), seed=1)
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(200)
    for _ in range(20):
        buf.add_episode(run_episode(sac.actor, rng, greedy=False)[1])
    keys = {"critic1_loss", "critic2_loss", "actor_loss", "alpha_loss", "alpha", "entropy",
            "q1_mean", "q2_mean", "target_q_mean", "actor_grad_norm", "updates"}
    for i in range(1, 5):
        info = sac.update(buf.sample(16, rng))
        assert keys <= set(info)
        same = all(torch.equal(a, b) for a, b in zip(sac.critic1.parameters(), sac.target1.parameters(), strict=True))
        assert same == (i == 4), i  # hard copy exactly every 4 updates
    assert sac.updates == 4
    assert 0.0 <= info["entropy"] <= math.log(4) + 1e-6
    assert math.isclose(SACConfig().target_entropy, 0.01 * math.log(20))


def test_soft_value_uses_valid_actions_only() -> None:
    """Blocked slots must not enter V(s'), the actor loss or the entropy (no NaN either)."""
    sac = SAC(tiny_config(), seed=2)
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(100)
    for _ in range(12):
        eps = run_episode(sac.actor, rng, greedy=False)[1]
        for t in eps:  # block slot 3 of every node
            for key in ("obs", "next_obs"):
                o = t[key]
                o["neighbor_mask"] = o["neighbor_mask"].copy()
                o["neighbor_mask"][:, 3] = False
            t["critic_obs"] = belief_critic_observation(t["obs"])
            t["next_critic_obs"] = belief_critic_observation(t["next_obs"])
            t["action"] = min(t["action"], 2)
        buf.add_episode(eps)
    batch = buf.sample(16, rng)
    with torch.no_grad():
        logits = sac.actor(batch["next_obs"])
    assert torch.isneginf(logits[:, 3]).all()
    info = sac.update(batch)
    assert all(math.isfinite(v) for v in info.values())
    assert info["entropy"] <= math.log(3) + 1e-6  # at most 3 valid actions
    for p in sac.actor.parameters():
        assert p.grad is None or torch.isfinite(p.grad).all()


def _roundtrip(obj):
    f = io.BytesIO()
    torch.save(obj, f)
    f.seek(0)
    return torch.load(f, weights_only=True)


def test_state_dict_roundtrip_resumes_exactly() -> None:
    sac = SAC(tiny_config(target_update_every=5), seed=3)
    buf, _ = train(sac, episodes=25, seed=3)
    assert sac.updates > 0
    state = _roundtrip({"sac": sac.state_dict(), "buffer": buf.state_dict(), "policy": sac.policy_state_dict()})

    sac2 = SAC(SACConfig.from_dict(state["sac"]["config"]), seed=99)
    sac2.load_state_dict(state["sac"])
    buf2 = ReplayBuffer(1)
    buf2.load_state_dict(state["buffer"])
    assert sac2.updates == sac.updates and len(buf2) == len(buf) and buf2.capacity == buf.capacity
    for a, b in zip(sac.actor.parameters(), sac2.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    policy = PolicyNet(sac.net_config)
    policy.load_state_dict(state["policy"])
    for a, b in zip(policy.state_dict().values(), sac2.actor.state_dict().values(), strict=True):
        assert torch.equal(a, b)

    # Same samples from both buffers, same update results: an exact resume.
    b1 = buf.sample(16, np.random.default_rng(7))
    b2 = buf2.sample(16, np.random.default_rng(7))
    for f in ("obs", "critic_obs", "next_obs", "next_critic_obs"):
        for k in b1[f]:
            assert torch.equal(b1[f][k], b2[f][k]), (f, k)
    for k in ("action", "reward", "done"):
        assert torch.equal(b1[k], b2[k])
    for _ in range(6):  # crosses a target refresh
        i1, i2 = sac.update(b1), sac2.update(b2)
        assert i1 == i2
    for a, b in zip(sac.target2.parameters(), sac2.target2.parameters(), strict=True):
        assert torch.equal(a, b)


def test_buffer_fifo_compact_and_shared() -> None:
    rng = np.random.default_rng(4)
    buf = ReplayBuffer(capacity=10)
    episode = []
    obs = random_observation(rng, 30, 20, n_max=100)
    for t in range(6):
        nxt = random_observation(rng, 31 + t, 20, n_max=100)
        episode.append(dict(obs=obs, critic_obs=belief_critic_observation(obs), action=t % 3,
                            reward=float(t), next_obs=nxt, next_critic_obs=belief_critic_observation(nxt),
                            done=t == 5))
        obs = nxt
    buf.add_episode(episode)
    items = list(buf._items)
    assert items[1].obs is items[0].next_obs  # consecutive graphs stored once
    assert items[0].obs["node_features"].shape == (30, 4)  # trimmed from N_max = 100
    assert items[0].obs["neighbors"].dtype == np.int16
    assert items[0].critic_obs["node_features"] is items[0].obs["node_features"]  # belief critic: shared
    buf.add_episode(episode)
    assert len(buf) == 10
    assert [t.reward for t in buf._items][:2] == [2.0, 3.0]  # the oldest two fell out
    batch = buf.sample(4, np.random.default_rng(0))
    assert batch["obs"]["node_features"].shape[0] == 4
    assert batch["obs"]["node_features"].shape[1] == int(batch["obs"]["node_mask"].sum(1).max())
    assert batch["critic_obs"]["action_nodes"].dtype == torch.int64
    with pytest.raises(ValueError):
        buf.sample(11)

    state = _roundtrip(buf.state_dict())
    buf2 = ReplayBuffer(1)
    buf2.load_state_dict(state)
    items2 = list(buf2._items)
    assert items2[1].obs is items2[0].next_obs  # sharing survives the round trip
    for t1, t2 in zip(buf._items, buf2._items, strict=True):
        for f in ("obs", "critic_obs", "next_obs", "next_critic_obs"):
            r1, r2 = getattr(t1, f), getattr(t2, f)
            assert r1.keys() == r2.keys()
            for k in r1:
                assert r1[k].dtype == r2[k].dtype and np.array_equal(r1[k], r2[k])
        assert (t1.action, t1.reward, t1.done) == (t2.action, t2.reward, t2.done)


def _chain_episode(rng, length: int, rewards) -> list[dict]:
    episode, obs = [], random_observation(rng, 20, 20, n_max=40)
    for t in range(length):
        nxt = random_observation(rng, 21 + t, 20, n_max=40)
        episode.append(dict(obs=obs, critic_obs=belief_critic_observation(obs), action=t % 3, reward=rewards[t],
                            next_obs=nxt, next_critic_obs=belief_critic_observation(nxt), done=t == length - 1))
        obs = nxt
    return episode


def test_n_step_transitions_sum_rewards_and_share_graphs() -> None:
    rng = np.random.default_rng(8)
    one, three = ReplayBuffer(20), ReplayBuffer(20, n_step=3, gamma=0.5)
    episode = _chain_episode(rng, 5, [1.0, 2.0, 3.0, 4.0, 5.0])
    one.add_episode(episode)
    three.add_episode(episode)
    items, singles = list(three._items), list(one._items)
    assert [t.reward for t in items] == [1 + 1 + 0.75, 2 + 1.5 + 1, 3 + 2 + 1.25, 4 + 2.5, 5.0]
    assert [t.steps for t in items] == [3, 3, 3, 2, 1]
    assert [t.done for t in items] == [False, False, True, True, True]  # windows reaching the end
    for i, t in enumerate(items):
        end = min(i + 3, 5) - 1
        assert np.array_equal(t.next_obs["node_features"], singles[end].next_obs["node_features"])
        assert (t.action, t.obs["node_features"].shape) == (singles[i].action, singles[i].obs["node_features"].shape)
    assert items[0].next_obs is items[3].obs  # graphs stay stored once
    batch = three.sample(5, np.random.default_rng(0))
    assert sorted(batch["steps"].tolist()) == [1, 2, 3, 3, 3]
    back = ReplayBuffer(1)
    back.load_state_dict(_roundtrip(three.state_dict()))
    assert [(t.reward, t.steps, t.done) for t in back._items] == [(t.reward, t.steps, t.done) for t in items]
    assert (back.n_step, back.gamma) == (3, 0.5)
    assert back._items[0].next_obs is back._items[3].obs
    with pytest.raises(ValueError, match="after done"):
        ReplayBuffer(20).add_episode(episode + episode)
    with pytest.raises(ValueError, match="n_step"):
        ReplayBuffer(20, n_step=0)


def test_critic_target_bootstraps_with_gamma_to_the_steps() -> None:
    """A 3-step transition with gamma 0.5 bootstraps with 0.125 V(s'): the target changes by
    exactly (0.125 - 0.5) V(s') against the same transition marked as 1 step."""
    sac = SAC(tiny_config(gamma=0.5), seed=5)
    rng = np.random.default_rng(5)
    buf = ReplayBuffer(50)
    episode = run_episode(sac.actor, rng, greedy=False)[1]
    for t in episode:
        t["done"] = False
    buf.add_episode(episode)
    batch = buf.sample(3, np.random.default_rng(1))
    targets = []
    for steps in (1.0, 3.0):
        clone = SAC(tiny_config(gamma=0.5), seed=5)
        targets.append(clone.update({**batch, "steps": torch.full((3,), steps)})["target_q_mean"])
    with torch.no_grad():
        probs = torch.softmax(sac.actor(batch["next_obs"]), -1)
        from deepexplore.policy.attention import NeighbourIndex
        idx = NeighbourIndex.from_obs(batch["next_critic_obs"], sac.net_config.n_heads)
        tq = torch.min(sac.target1(batch["next_critic_obs"], idx), sac.target2(batch["next_critic_obs"], idx))
        logp = torch.log(probs.clamp_min(1e-30))
        v = (probs * (tq - sac.alpha * logp)).sum(-1).mean()
    assert targets[1] - targets[0] == pytest.approx(float((0.125 - 0.5) * v), abs=1e-5)


def test_update_with_privileged_critic_graphs_of_other_sizes() -> None:
    """Critic graphs (ground truth) differ from the policy's: more nodes, own indices."""
    rng = np.random.default_rng(6)
    sac = SAC(tiny_config(k_neighbors=6), seed=6)
    buf = ReplayBuffer(50)

    def critic_of(obs: dict) -> dict:
        gt = random_observation(rng, 25 + int(rng.integers(0, 10)), 6, n_max=64)
        cur = int(obs["current"])
        gt["action_mask"] = obs["neighbor_mask"][cur].copy()
        gt["action_nodes"] = np.where(gt["action_mask"], rng.integers(0, 25, size=6), 0)
        return gt

    obs = random_observation(rng, 10, 6, n_max=40)
    for t in range(20):
        nxt = random_observation(rng, 8 + t % 5, 6, n_max=40)
        valid = np.flatnonzero(obs["neighbor_mask"][int(obs["current"])])
        buf.add(dict(obs=obs, critic_obs=critic_of(obs), action=int(rng.choice(valid)), reward=float(t % 2),
                     next_obs=nxt, next_critic_obs=critic_of(nxt), done=t % 7 == 6))
        obs = nxt
    batch = buf.sample(12, rng)
    assert batch["critic_obs"]["node_features"].shape[1] > batch["obs"]["node_features"].shape[1]
    for _ in range(3):
        info = sac.update(batch)
    assert all(math.isfinite(v) for v in info.values())


def test_frozen_actor_warmup_and_external_actor() -> None:
    """``update(update_actor=False)`` trains the critics only; an external actor is trained in place."""
    torch.manual_seed(8)
    actor = PolicyNet(tiny_config().net_config())
    sac = SAC(tiny_config(grad_clip=10.0), actor.cfg, actor=actor, k=4, seed=8)
    assert sac.actor is actor and sac.config.clip_norms == (10.0, 10.0)
    rng = np.random.default_rng(8)
    buf = ReplayBuffer(100)
    for _ in range(12):
        buf.add_episode(run_episode(actor, rng, greedy=False)[1])
    batch = buf.sample(16, rng)
    before = [p.detach().clone() for p in actor.parameters()]
    critic_before = [p.detach().clone() for p in sac.critic1.parameters()]
    alpha = sac.alpha
    info = sac.update(batch, update_actor=False)
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters(), strict=True))
    assert sac.alpha == alpha and info["actor_grad_norm"] == 0.0
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, sac.critic1.parameters(), strict=True))
    sac.update(batch)
    assert not all(torch.equal(a, b) for a, b in zip(before, actor.parameters(), strict=True))
    assert sac.alpha != alpha


def _mean_kl_to(policy: PolicyNet, reference: PolicyNet, obs: dict) -> float:
    """Mean KL(policy || reference) over the batch's valid actions."""
    with torch.no_grad():
        lp, lr = torch.log_softmax(policy(obs), -1), torch.log_softmax(reference(obs), -1)
    valid = torch.isfinite(lp)
    terms = torch.where(valid, lp.exp() * (lp - lr), torch.zeros_like(lp))
    return float(terms.sum(-1).mean())


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_anchor_kl_keeps_the_actor_near_its_warm_start_and_resumes_with_it() -> None:
    """The anchored actor moves less from its initial weights than the unanchored one on the same
    data; the anchor is the initial actor, and a checkpoint restores it (not the resumed actor)."""
    rng = np.random.default_rng(5)
    warm = SAC(tiny_config(), seed=5).actor
    buf = ReplayBuffer(400)
    for _ in range(40):
        buf.add_episode(run_episode(warm, rng, greedy=False)[1])
    batches = [buf.sample(32, np.random.default_rng(i)) for i in range(30)]

    drift = {}
    for coef in (0.0, 5.0):
        torch.manual_seed(0)
        actor = PolicyNet(warm.cfg)
        actor.load_state_dict(warm.state_dict())
        sac = SAC(tiny_config(anchor_kl=coef, init_log_alpha=-9.0), actor=actor, seed=6)
        assert (sac.anchor is None) == (coef == 0.0)
        for b in batches:
            info = sac.update(b)
        assert math.isfinite(info["anchor_kl"]) and (info["anchor_kl"] > 0) == (coef > 0)
        drift[coef] = _mean_kl_to(sac.actor, warm, batches[0]["obs"])
    assert drift[5.0] < 0.5 * drift[0.0], drift

    # The anchor is the warm start, and survives a round trip through a checkpoint.
    for a, b in zip(sac.anchor.parameters(), warm.parameters(), strict=True):
        assert torch.equal(a, b)
    state = _roundtrip({"sac": sac.state_dict()})
    actor2 = PolicyNet(warm.cfg)
    actor2.load_state_dict(sac.actor.state_dict())  # a resumed run's actor has moved on
    sac2 = SAC(SACConfig.from_dict(state["sac"]["config"]), actor=actor2, seed=99)
    sac2.load_state_dict(state["sac"])
    for a, b in zip(sac2.anchor.parameters(), warm.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(KeyError, match="anchor"):
        SAC(SACConfig.from_dict(state["sac"]["config"]), seed=1).load_state_dict(
            {k: v for k, v in state["sac"].items() if k != "anchor"})


def test_learner_on_another_device_holds_every_network_there() -> None:
    """``device`` moves actor, critics, targets, anchor and temperature, and batches follow.

    The meta device stands in for a GPU (none on the CI machines): what is tested is that no
    tensor is left behind on the CPU, which is how a CUDA learner fails."""
    actor = SAC(tiny_config(), seed=0).actor
    sac = SAC(tiny_config(anchor_kl=1.0), actor=actor, seed=0, device="meta")
    assert sac.actor is actor and sac.device == torch.device("meta")
    for net in (sac.actor, sac.critic1, sac.critic2, sac.target1, sac.target2, sac.anchor):
        assert all(p.device.type == "meta" for p in net.parameters())
    assert sac.log_alpha.device.type == "meta"
    assert SAC(tiny_config(), actor=actor, seed=0).device.type == "meta"  # follows the actor by default

    from deepexplore.policy.batch import to_device
    batch = {"obs": {"x": torch.ones(2)}, "parts": [(torch.zeros(1), torch.ones(1))], "steps": 3}
    moved = to_device(batch, "meta")
    assert moved["obs"]["x"].device.type == "meta" and moved["steps"] == 3
    assert isinstance(moved["parts"][0], tuple) and all(t.device.type == "meta" for t in moved["parts"][0])
    assert batch["obs"]["x"].device.type == "cpu"  # the caller's batch is left as it was
