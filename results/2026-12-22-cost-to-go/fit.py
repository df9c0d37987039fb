"""Fits a cost-to-go critic on collect.py's Monte-Carlo labels and asks whether it ranks the
slots on held-out maps: a QNet regressed on the centred rollout lengths of each state's slots.

    python results/2026-12-22-cost-to-go/fit.py DATA.pt [DATA.pt ...] --view critic|belief \
        [--init SAC_CHECKPOINT.pt] [--updates N] [--holdout 0.15] [--out FIT.json]

``--view critic`` reads the ground-truth graph (the privileged critic's input), ``belief`` the
actor's observation (a cost-to-go a deployed planner could use). Maps are split, not states:
the last ``holdout`` share of the maps is never trained on. Each evaluation reports, on the
held-out states, the Spearman correlation of the fitted Q with the negated lengths, how often
its best slot is the rollouts' best, and the path that acting on it saves against the policy's
own choice (slot 0); the compact policy's logits are scored the same way, for scale.
"""
import argparse
import json
import time

import numpy as np
import torch
from scipy.stats import spearmanr

from deepexplore.graph.observation import CRITIC_KEYS, OBS_KEYS
from deepexplore.policy.batch import collate
from deepexplore.policy.checkpoint import load_checkpoint, load_policy
from deepexplore.policy.network import NetConfig, QNet
from deepexplore.rl.buffer import unpack_records

SCALE = 30.0  # cells: about the spread of a state's 4 lengths, so the targets are O(1)


def load(paths: list[str], view: str):
    obs, graphs, slots, lengths, maps = [], [], [], [], []
    for path in paths:
        d = load_checkpoint(path, "deepexplore-cost-to-go-v1")
        obs += unpack_records(d["obs"])
        graphs += unpack_records(d["critic_obs" if view == "critic" else "belief_obs"])
        slots.append(d["slots"])
        lengths.append(d["lengths"])
        maps.append(d["map"])
    return obs, graphs, torch.cat(slots), torch.cat(lengths).float(), torch.cat(maps)


def scores(values: np.ndarray, slots: torch.Tensor, lengths: torch.Tensor) -> dict[str, float]:
    """Ranking quality of per-slot ``values`` (B, K; higher is better) against the lengths."""
    rank, agree, saved = [], [], []
    for v, s, length in zip(values, slots.numpy(), lengths.numpy(), strict=True):
        ok = s >= 0
        vs, ls = v[s[ok]], length[ok]
        if np.ptp(ls) > 0 and np.ptp(vs) > 0:
            rank.append(spearmanr(vs, -ls)[0])
        agree.append(float(np.argmax(vs) == np.argmin(ls)))
        saved.append(float(ls[0] - ls[np.argmax(vs)]))
    return {"spearman": float(np.nanmean(rank)), "best_agrees": float(np.mean(agree)),
            "saved_px": float(np.mean(saved)), "states": len(saved)}


def centred(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``x`` (B, K) minus its mean over each row's valid slots ``ok``; 0 at the others."""
    return (x - (x * ok).sum(1, keepdim=True) / ok.sum(1, keepdim=True)) * ok


def predict(net, graphs, idx, batch=256) -> np.ndarray:
    out = []
    with torch.no_grad():
        for i in range(0, len(idx), batch):
            out.append(net(collate([graphs[j] for j in idx[i:i + batch]], CRITIC_KEYS)).numpy())
    width = max(o.shape[1] for o in out)
    return np.concatenate([np.pad(o, ((0, 0), (0, width - o.shape[1]))) for o in out])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", nargs="+")
    p.add_argument("--view", choices=("critic", "belief"), required=True)
    p.add_argument("--init", help="a SAC run checkpoint whose critic1 starts the fit (default: random)")
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--holdout", type=float, default=0.15)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="the evaluations as JSON")
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # one core per fit: two fits run side by side on this machine
    rng = np.random.default_rng(args.seed)
    obs, graphs, slots, lengths, maps = load(args.data, args.view)
    names = np.unique(maps.numpy())
    held = set(names[int(len(names) * (1 - args.holdout)):].tolist())
    test = np.array([i for i, m in enumerate(maps.tolist()) if m in held])
    train = np.array([i for i, m in enumerate(maps.tolist()) if m not in held])
    print(f"{len(obs)} states on {len(names)} maps; {len(train)} train, {len(test)} held out ({len(held)} maps)")

    policy, _ = load_policy("compact")
    with torch.no_grad():
        logits = np.concatenate([policy(collate([obs[j] for j in test[i:i + 256]], OBS_KEYS)).numpy()
                                 for i in range(0, len(test), 256)])
    report = {"args": vars(args), "policy": scores(logits, slots[test], lengths[test]), "evals": []}
    print("compact policy logits:", report["policy"])

    width = graphs[0]["node_features"].shape[1]
    net = QNet(NetConfig(**{**policy.cfg.to_dict(), "input_dim": width}))
    if args.init:
        net.load_state_dict(load_checkpoint(args.init)["learner"]["critic1"])
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    t0 = time.time()
    for update in range(args.updates + 1):
        if update % args.eval_every == 0:
            net.eval()
            ev = {"updates": update, "seconds": round(time.time() - t0, 1),
                  **scores(predict(net, graphs, test), slots[test], lengths[test])}
            report["evals"].append(ev)
            print(ev, flush=True)
            net.train()
        if update == args.updates:
            break
        idx = rng.choice(train, size=args.batch, replace=False)
        q = net(collate([graphs[j] for j in idx], CRITIC_KEYS))
        s, length = slots[idx], lengths[idx]
        ok = s >= 0
        q_s = q.gather(1, s.clamp(min=0))
        target = centred(-torch.nan_to_num(length) / SCALE, ok)
        loss = (centred(q_s, ok) - target).pow(2).sum() / ok.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
