"""``deepexplore train``: DAgger warm start (optional), then discrete SAC with a privileged critic.

Read top to bottom: set up the run, (resume), the imitation phase, the SAC phase, and the
book-keeping they share (evaluation, checkpoints, TensorBoard). Every hyper-parameter lives in
``TrainConfig`` and is saved as ``RUN_DIR/config.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from deepexplore.config import PROFILES
from deepexplore.maps import list_map_specs
from deepexplore.rl.checkpoint import POLICY_FORMAT, RUN_FORMAT, load_checkpoint, save_atomic
from deepexplore.rl.config import TrainConfig
from deepexplore.rl.mappool import MapPool

log = logging.getLogger("deepexplore.train")


# ---------------------------------------------------------------------------------- helpers
def _make_worker(index: int, cfg: TrainConfig, net_config: dict, teacher: str | None, max_steps: int,
                 generation: int = 0):
    from deepexplore.rl.rollout import RolloutWorker
    env_kwargs = {"reward_distance_scale": cfg.reward_distance_scale,
                  "reward_frontier_scale": cfg.reward_frontier_scale, "reward_finish": cfg.reward_finish}
    return RolloutWorker(MapPool(cfg.maps, cfg.holdout), PROFILES[cfg.profile], net_config, teacher,
                         # A resumed run (a later generation) must not replay the maps it already saw.
                         seed=int(np.random.SeedSequence([cfg.seed, index, generation]).generate_state(1)[0]),
                         max_steps=max_steps, env_kwargs=env_kwargs)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def _episode(spec: str, profile: str, planner):
    """One episode of ``planner`` on ``spec`` in the profile's motion (``play_episode``)."""
    from deepexplore.maps import load_map
    from deepexplore.planners import make_explorer, play_episode

    return play_episode(make_explorer(load_map(spec), PROFILES[profile]), planner)


def evaluate(actor, specs: list[str], profile: str) -> dict[str, float]:
    """Greedy episodes of ``actor`` on ``specs`` (the same DRL planner users get)."""
    from deepexplore.planners.drl import DRLPlanner

    planner = DRLPlanner.from_policy(actor)
    was_training = actor.training
    actor.eval()
    res = [_episode(s, profile, planner) for s in specs]
    actor.train(was_training)
    return {"distance": float(np.mean([r.distance for r in res])),
            "success": float(np.mean([r.success for r in res])),
            "explored": float(np.mean([r.explored for r in res])),
            "steps": float(np.mean([getattr(r, "steps", getattr(r, "replans", 0)) for r in res])),
            "per_map": [r.distance for r in res]}


def baseline_distances(specs: list[str], profile: str, planner: str = "nearest") -> list[float]:
    from deepexplore.planners import make_planner
    return [_episode(s, profile, make_planner(planner)).distance for s in specs]


@dataclasses.dataclass
class Counters:
    dagger_iterations: int = 0
    bc_updates: int = 0
    sac_episodes: int = 0
    env_steps: int = 0
    sac_updates: int = 0
    train_seconds: float = 0.0
    best_eval_distance: float = float("inf")
    evals: int = 0


# ---------------------------------------------------------------------------------- train
RESUME_OVERRIDABLE = ("max_hours", "workers", "address", "dagger_iterations", "sac_episodes", "eval_minutes",
                      "checkpoint_minutes", "learner_threads", "eval_spec", "eval_maps", "snapshots")


def train(cfg: TrainConfig, resume: bool = False, command: str = "", overrides: set[str] | None = None) -> Path:
    """Run (or, with ``resume``, continue) training as configured; returns the run directory.

    On resume the saved config is used; only the fields named in ``overrides`` (default: all
    of ``RESUME_OVERRIDABLE``) are taken from ``cfg``, so budgets can be extended while
    everything that shapes learning stays as it was.
    """
    from torch.utils.tensorboard import SummaryWriter

    from deepexplore.graph.ground_truth import GROUND_TRUTH_FEATURES
    from deepexplore.policy.network import NetConfig, PolicyNet, widen_input
    from deepexplore.rl.collector import LocalCollector, RayCollector
    from deepexplore.rl.imitation import ImitationDataset, bc_update, load_shards

    run = Path(cfg.run_dir)
    ckpt_path, buffer_path = run / "checkpoint.pt", run / "buffer.pt"
    if resume:
        ckpt = load_checkpoint(ckpt_path, RUN_FORMAT)
        saved = TrainConfig(**ckpt["config"])
        names = RESUME_OVERRIDABLE if overrides is None else [n for n in RESUME_OVERRIDABLE if n in overrides]
        for name in names:
            setattr(saved, name, getattr(cfg, name))
        cfg = saved
    elif ckpt_path.exists():
        raise SystemExit(f"error: {run} already holds a run; pass --resume to continue it or choose another --run-dir")
    cfg.validate()
    run.mkdir(parents=True, exist_ok=True)
    cfg.save(run / "config.json")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(cfg.learner_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    if resume:
        # The shape the run was built with (from its --init-policy, possibly widened), not the
        # flags': a run started from a 5-feature model has no "net" settings of its own.
        net_config = NetConfig(**{**ckpt["net_config"], "precision": cfg.precision})
    else:
        net_config = NetConfig(precision=cfg.precision, **cfg.net)
    init = None
    if cfg.init_policy and not resume:
        init = load_checkpoint(cfg.init_policy, POLICY_FORMAT)
        # The network's shape comes from the checkpoint; only the run's precision is kept, and
        # --net '{"input_dim": 5}' may widen its input (new features start with zero weight).
        init_dim = init["net_config"]["input_dim"]
        input_dim = int(cfg.net.get("input_dim", init_dim))
        net_config = NetConfig(**{**init["net_config"], "precision": cfg.precision, "input_dim": input_dim})
        if input_dim != init_dim:
            init["policy"] = widen_input(init["policy"], input_dim)  # narrowing is refused there
            log.info("node embedding widened from %d to %d input features", init_dim, input_dim)
    actor = PolicyNet(net_config)
    init_file = run / "init_policy.json"
    if init is not None:
        actor.load_state_dict(init["policy"])
        # Recorded once, so the lineage survives even if the file at init_policy changes later.
        init_file.write_text(json.dumps({"path": cfg.init_policy, "meta": init.get("meta", {})}, default=str))
        log.info("actor initialised from %s", cfg.init_policy)
    lineage = json.loads(init_file.read_text()) if init_file.exists() else None
    bc_opt = torch.optim.Adam(actor.parameters(), lr=cfg.bc_lr)
    learner = buffer = None  # built when the SAC phase starts (it owns the actor from then on)
    counters = Counters()

    def make_learner():
        from deepexplore.rl.buffer import ReplayBuffer
        from deepexplore.rl.sac import SAC, SACConfig
        # Every SACConfig field that TrainConfig also names comes from the run's config.
        shared = {f.name for f in dataclasses.fields(SACConfig)} & {f.name for f in dataclasses.fields(cfg)}
        sac_cfg = SACConfig(**{name: getattr(cfg, name) for name in shared})
        # The privileged critic reads the ground-truth graph's features; the ARiADNE ablation's
        # critic reads the actor's observation, so it gets the actor's input width.
        critic_net = (net_config.with_(input_dim=GROUND_TRUTH_FEATURES) if cfg.critic == "ground_truth"
                      else net_config)
        sac = SAC(sac_cfg, net_config, actor=actor, k=PROFILES[cfg.profile].k_neighbors,
                  critic_net_config=critic_net)
        return sac, ReplayBuffer(cfg.buffer_size, n_step=cfg.n_step, gamma=cfg.gamma)

    if resume:
        actor.load_state_dict(ckpt["actor"])
        bc_opt.load_state_dict(ckpt["bc_optimizer"])
        if ckpt.get("learner"):
            learner, buffer = make_learner()
            learner.load_state_dict(ckpt["learner"])
            if buffer_path.exists():
                buffer.load_state_dict(load_checkpoint(buffer_path)["buffer"])
        counters = Counters(**ckpt["counters"])
        rng.bit_generator.state = json.loads(ckpt["rng"]["numpy"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        log.info("resumed %s at %s", run, dataclasses.asdict(counters))

    writer = SummaryWriter(str(run / "tb"))
    writer.add_text("config", "```\n" + json.dumps(dataclasses.asdict(cfg), indent=1) + "\n```", 0)
    pool = MapPool(cfg.maps, cfg.holdout)
    eval_specs = (list_map_specs(cfg.eval_spec) if cfg.eval_spec
                  else pool.heldout_specs("validation", cfg.eval_maps))
    eval_motion = PROFILES[cfg.profile].motion
    base_file = run / "eval_baseline.json"
    baseline = json.loads(base_file.read_text()) if base_file.exists() else {}
    # Recomputed when the evaluation changed: another map set, or a file from before the
    # evaluation followed the profile's motion (those were all discrete).
    if baseline.get("specs") != eval_specs or baseline.get("motion", "discrete") != eval_motion:
        if baseline:
            log.info("evaluation changed (%d maps, %s motion): new nearest baseline", len(eval_specs), eval_motion)
        baseline = {"specs": eval_specs, "motion": eval_motion,
                    "nearest": baseline_distances(eval_specs, cfg.profile)}
        base_file.write_text(json.dumps(baseline))
    nearest_mean = float(np.mean(baseline["nearest"]))

    started = time.time()
    deadline = started + cfg.max_hours * 3600
    last_ckpt = last_eval = time.time()
    version = 0

    def elapsed() -> float:
        return counters.train_seconds + (time.time() - started)

    def save(final: bool = False) -> None:
        now = elapsed()
        meta = {"command": command, "data": cfg.maps, "init_policy": lineage, "profile": cfg.profile, "critic": cfg.critic,
                "teacher": cfg.teacher if cfg.dagger_iterations else None, "training_seconds": now,
                "git_revision": git_revision(), "counters": dataclasses.asdict(counters)}
        state = {"format": RUN_FORMAT, "config": dataclasses.asdict(cfg), "net_config": net_config.to_dict(),
                 "actor": actor.state_dict(), "learner": learner.state_dict() if learner is not None else {},
                 "bc_optimizer": bc_opt.state_dict(),
                 "counters": {**dataclasses.asdict(counters), "train_seconds": now},
                 "rng": {"numpy": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state()},
                 "meta": meta}
        save_atomic(state, ckpt_path)
        if buffer is not None and len(buffer):
            save_atomic({"format": "deepexplore-buffer-v1", "buffer": buffer.state_dict()}, buffer_path)
        policy = {"format": POLICY_FORMAT, "net_config": net_config.to_dict(), "policy": actor.state_dict(),
                  "meta": meta}
        save_atomic(policy, run / "policy.pt")
        if cfg.snapshots:
            save_atomic(policy, run / "snapshots" / f"policy-{counters.bc_updates + counters.sac_updates:07d}.pt")

    def maybe_eval(force: bool = False) -> None:
        nonlocal last_eval
        if not force and time.time() - last_eval < cfg.eval_minutes * 60:
            return
        last_eval = time.time()
        res = evaluate(actor, eval_specs, cfg.profile)
        counters.evals += 1
        step = counters.bc_updates + counters.sac_updates
        rel = res["distance"] / nearest_mean - 1
        for key in ("distance", "success", "explored", "steps"):
            writer.add_scalar(f"eval/{key}", res[key], step)
        writer.add_scalar("eval/vs_nearest", rel, step)
        writer.add_scalar("eval/distance_vs_hours", res["distance"], int(elapsed()))
        with open(run / "eval.csv", "a") as f:
            f.write(f"{elapsed():.0f},{counters.bc_updates},{counters.sac_updates},{res['distance']:.1f},"
                    f"{res['success']:.3f},{nearest_mean:.1f}\n")
        log.info("eval: distance %.1f (nearest %.1f, %+.1f %%), success %.0f %%", res["distance"], nearest_mean,
                 100 * rel, 100 * res["success"])
        if res["success"] >= 0.99 and res["distance"] < counters.best_eval_distance:
            counters.best_eval_distance = res["distance"]
            save_atomic({"format": POLICY_FORMAT, "net_config": net_config.to_dict(), "policy": actor.state_dict(),
                         "meta": {"eval_distance": res["distance"], "eval_vs_nearest": rel,
                                  "training_seconds": elapsed(), "counters": dataclasses.asdict(counters),
                                  "command": command, "data": cfg.maps, "git_revision": git_revision()}},
                        run / "best.pt")

    def maybe_checkpoint() -> None:
        nonlocal last_ckpt
        if time.time() - last_ckpt >= cfg.checkpoint_minutes * 60:
            save()
            last_ckpt = time.time()

    # ------------------------------------------------------------ phase 1: DAgger warm start
    if counters.dagger_iterations < cfg.dagger_iterations:
        make = functools.partial(_make_worker, cfg=cfg, net_config=net_config.to_dict(), teacher=cfg.teacher,
                                 max_steps=cfg.dagger_max_steps, generation=counters.dagger_iterations)
        collector = LocalCollector(make) if cfg.workers == 0 else RayCollector(make, cfg.workers, cfg.address)
        dataset = ImitationDataset(cfg.dagger_dataset, run / "dagger_data")
        if resume:
            log.info("DAgger dataset: %d samples restored from %s", dataset.restore(counters.dagger_iterations),
                     dataset.directory)
        rehearsal = None
        if cfg.rehearsal_data:
            rehearsal = load_shards(cfg.rehearsal_dirs(), cfg.rehearsal_samples)
            log.info("rehearsal: %d samples from %s, %.0f %% of every batch", len(rehearsal), cfg.rehearsal_data,
                     100 * cfg.rehearsal_fraction)
        bar = tqdm(total=cfg.dagger_iterations, initial=counters.dagger_iterations, desc="dagger", unit="iter")
        while counters.dagger_iterations < cfg.dagger_iterations and time.time() < deadline:
            it = counters.dagger_iterations
            beta = cfg.dagger_beta0 * cfg.dagger_beta_decay ** it
            collector.broadcast({k: v.clone() for k, v in actor.state_dict().items()}, version)
            episodes = collector.run([("dagger_episode", (beta,))] * cfg.dagger_episodes)
            dataset.extend([s for ep in episodes for s in ep["samples"]], iteration=it)
            counters.env_steps += sum(ep["steps"] for ep in episodes)
            actor.train()
            stats: dict[str, list[float]] = {}
            for _ in range(cfg.dagger_updates):
                parts = dataset.sample(cfg.bc_batch, rng, rehearsal, cfg.rehearsal_fraction, shift=cfg.augment_shift)
                for k, v in bc_update(actor, bc_opt, parts, cfg.bc_grad_clip).items():
                    stats.setdefault(k, []).append(v)
                counters.bc_updates += 1
            version += 1
            counters.dagger_iterations += 1
            step = counters.bc_updates
            for k, v in stats.items():
                writer.add_scalar(k, float(np.mean(v)), step)
            writer.add_scalar("dagger/beta", beta, step)
            writer.add_scalar("dagger/agreement", float(np.mean([e["agreement"] for e in episodes])), step)
            writer.add_scalar("dagger/dataset", len(dataset), step)
            writer.add_scalar("rollout/distance", float(np.mean([e["distance"] for e in episodes])), step)
            writer.add_scalar("rollout/success", float(np.mean([e["success"] for e in episodes])), step)
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(stats['bc/loss']):.3f}", acc=f"{np.mean(stats['bc/accuracy']):.2f}",
                            beta=f"{beta:.2f}", data=len(dataset))
            maybe_eval()
            maybe_checkpoint()
        bar.close()
        collector.close()
        maybe_eval(force=True)
        save()

    # ------------------------------------------------------------ phase 2: SAC
    if counters.sac_episodes < cfg.sac_episodes and time.time() < deadline:
        if learner is None:
            learner, buffer = make_learner()
        make = functools.partial(_make_worker, cfg=cfg, net_config=net_config.to_dict(), teacher=None,
                                 max_steps=cfg.episode_steps, generation=1_000_000 + counters.sac_episodes)
        local = cfg.workers == 0
        collector = LocalCollector(make) if local else RayCollector(make, cfg.workers, cfg.address)
        collector.broadcast({k: v.clone() for k, v in actor.state_dict().items()}, version)
        if not local:
            for w in range(collector.num_workers):
                collector.submit("sac_episode", (cfg.critic,), worker=w)
        bar = tqdm(total=cfg.sac_episodes, initial=counters.sac_episodes, desc="sac", unit="episode")
        while counters.sac_episodes < cfg.sac_episodes and time.time() < deadline:
            if local:
                worker, ep = 0, collector.run([("sac_episode", (cfg.critic,))])[0]
            else:
                worker, ep = collector.wait_one()
            buffer.add_episode(ep["transitions"])
            counters.sac_episodes += 1
            counters.env_steps += ep["steps"]
            stats = {}
            if len(buffer) >= cfg.learning_starts:
                for _ in range(cfg.updates_per_episode):
                    freeze_actor = counters.sac_updates < cfg.critic_warmup_updates
                    batch = buffer.sample(cfg.batch_size, rng)
                    for k, v in learner.update(batch, update_actor=not freeze_actor).items():
                        stats.setdefault(k, []).append(v)
                    counters.sac_updates += 1
                version += 1
                collector.broadcast({k: v.clone() for k, v in actor.state_dict().items()}, version)
            if not local:
                collector.submit("sac_episode", (cfg.critic,), worker=worker)
            step = counters.sac_updates
            for k, v in stats.items():
                writer.add_scalar(k, float(np.mean(v)), step)
            writer.add_scalar("rollout/return", ep["return"], counters.sac_episodes)
            writer.add_scalar("rollout/distance", ep["distance"], counters.sac_episodes)
            writer.add_scalar("rollout/success", float(ep["success"]), counters.sac_episodes)
            writer.add_scalar("rollout/explored", ep["explored"], counters.sac_episodes)
            writer.add_scalar("rollout/buffer", len(buffer), counters.sac_episodes)
            writer.add_scalar("rollout/workers_replaced", collector.replaced, counters.sac_episodes)
            bar.update(1)
            bar.set_postfix(ret=f"{ep['return']:.1f}", buf=len(buffer), upd=counters.sac_updates)
            maybe_eval()
            maybe_checkpoint()
        bar.close()
        collector.close()
        maybe_eval(force=True)
    save(final=True)
    writer.close()
    log.info("run %s saved after %.0f s of training: %s", run, elapsed(),
             {k: v for k, v in dataclasses.asdict(counters).items() if k != "train_seconds"})
    return run


# ---------------------------------------------------------------------------------- CLI
def _flag_value(text: str) -> bool:
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="a config JSON (e.g. a run's config.json); flags override it")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
    for f in dataclasses.fields(TrainConfig):
        if f.name == "net":
            continue
        flag = "--" + f.name.replace("_", "-")
        kind = {"int": int, "float": float, "str": str, "str | None": str,
                "float | None": float, "bool": _flag_value}.get(str(f.type), str)
        p.add_argument(flag, type=kind, default=None, help=f"(default: {f.default})")
    p.add_argument("--net", default=None, help='NetConfig overrides as JSON, e.g. \'{"n_layers": 4}\'')


def config_from_args(args) -> tuple[TrainConfig, set[str]]:
    """The config from --config and flags, and the names of the flags actually given."""
    cfg = TrainConfig.load(args.config) if args.config else TrainConfig()
    given = set()
    for f in dataclasses.fields(TrainConfig):
        value = getattr(args, f.name, None)
        if value is not None:
            setattr(cfg, f.name, json.loads(value) if f.name == "net" else value)
            given.add(f.name)
    return cfg, given


def main(args) -> int:
    cfg, given = config_from_args(args)
    command = "deepexplore train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "deepexplore train"
    try:
        train(cfg, resume=args.resume, command=command, overrides=given)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
