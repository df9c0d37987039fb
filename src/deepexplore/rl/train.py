"""``deepexplore train``: DAgger warm start (optional), then discrete SAC with a privileged critic.

One invocation is a :class:`TrainingRun`, whose methods are the phases, in the order
:func:`train` calls them:

1. open (``TrainingRun(...)``): the config (on ``--resume`` the saved one, with only the
   ``RESUME_OVERRIDABLE`` fields taken from the flags), seeds, the actor (new, from
   ``--init-policy`` or restored), the imitation optimiser, counters and RNG states, the
   TensorBoard writer, and the evaluation maps with the nearest-frontier baseline on them;
2. ``dagger()``: imitation iterations. Rollout workers play episodes in which the teacher labels
   every decision and its label is acted on with a decaying probability ``beta``; the actor takes
   behaviour-cloning updates on a FIFO dataset of those labels (plus rehearsal data, if any);
3. ``sac()``: discrete SAC. Workers play the current actor, episodes go into the replay buffer,
   the learner updates actor, critics and temperature (the critics read the ground-truth graph
   unless ``critic="belief"``) and the new weights go back to the workers;
4. ``evaluate()``: greedy episodes on the evaluation maps every ``eval_minutes`` and at the end
   of each phase; the shortest mean path at (nearly) full success is kept as ``best.pt``;
5. ``save()``: every ``checkpoint_minutes``, after the imitation phase and at the end.

Beside it: ``rl/resume.py`` (the resumed config and the actor's shape), ``rl/divergence.py`` (the
guard every update runs through), ``rl/outcomes.py`` (the exceptions a run ends with),
``rl/evaluation.py`` (the greedy episodes of evaluation and the nearest baseline), ``rl/command.py``
(the command line); the signals' handler is :mod:`deepexplore.signals`'s.

SIGINT, SIGTERM and SIGHUP (:class:`StopSignals`, installed by :func:`train`) stop a run within
seconds: the handler only records the signal; the loops check it between episodes and between
updates, and a section that can be dropped without harm (playing episodes, evaluating) is cut
short at once. The run then saves as at the end of a phase (``save()``: a resumable
checkpoint even before the first periodic one), the rollout workers are shut down, and
:func:`train` raises :class:`TrainingInterrupted`, which the CLI prints as one line.

Every hyper-parameter lives in ``TrainConfig``. The run directory (``--run-dir``) holds::

    config.json          the run's TrainConfig (written at every start)
    checkpoint.pt        RUN_FORMAT: all that --resume restores (actor, learner, optimiser, counters, RNG)
    buffer.pt            the SAC replay buffer, once it holds transitions
    policy.pt            POLICY_FORMAT: the latest actor (`deepexplore explore --checkpoint`)
    best.pt              POLICY_FORMAT: the actor of the shortest evaluation distance at success >= 99 %
    snapshots/           policy-UPDATES.pt at every save, with --snapshots true
    dagger_data/         the imitation dataset, one shard per iteration (iter-NNNNN.pt)
    tb/                  TensorBoard events
    eval.csv             one line per evaluation: seconds, bc updates, sac updates, distance, success, nearest
    eval_baseline.json   the evaluation maps, their motion and the nearest planner's distances on them
    init_policy.json     the --init-policy path and its meta (the lineage), written once
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import json
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from deepexplore.config import PROFILES
from deepexplore.graph.ground_truth import GROUND_TRUTH_FEATURES
from deepexplore.maps import list_map_specs
from deepexplore.policy.batch import to_device
from deepexplore.policy.checkpoint import (
    BUFFER_FORMAT,
    RUN_FORMAT,
    CheckpointError,
    build_network,
    check_finite,
    load_checkpoint,
    load_weights,
    policy_checkpoint,
    remove_stale_temporaries,
    run_checkpoint,
    save_atomic,
)
from deepexplore.policy.cnn import CNNPolicy
from deepexplore.policy.network import PolicyNet
from deepexplore.rl.buffer import ReplayBuffer
from deepexplore.rl.collector import LocalCollector, RayCollector
from deepexplore.rl.divergence import DivergenceGuard
from deepexplore.rl.evaluation import baseline_distances, evaluate
from deepexplore.rl.imitation import ImitationDataset, bc_update, load_shards
from deepexplore.rl.mappool import MapPool
from deepexplore.rl.outcomes import TrainingDiverged, TrainingInterrupted, TrainingSaveFailed
from deepexplore.rl.resume import actor_net_config, resumed_config
from deepexplore.rl.sac import SAC, SACConfig
from deepexplore.rl.train_config import TrainConfig
from deepexplore.rl.workers import RolloutWorker
from deepexplore.runtime import configure_allocator
from deepexplore.signals import StopSignals

log = logging.getLogger("deepexplore.train")


# ---------------------------------------------------------------------------------- helpers
def _make_worker(index: int, cfg: TrainConfig, net_config: dict, teacher: str | None, max_steps: int,
                 generation: int = 0, pool: MapPool | None = None) -> RolloutWorker:
    env_kwargs = {"reward_distance_scale": cfg.reward_distance_scale,
                  "reward_frontier_scale": cfg.reward_frontier_scale, "reward_finish": cfg.reward_finish}
    pool = MapPool(cfg.maps, cfg.holdout) if pool is None else pool
    return RolloutWorker(pool, PROFILES[cfg.profile], net_config, teacher,
                         # A resumed run (a later generation) must not replay the maps it already saw.
                         seed=int(np.random.SeedSequence([cfg.seed, index, generation]).generate_state(1)[0]),
                         max_steps=max_steps, env_kwargs=env_kwargs, motion=cfg.episode_motion)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or "unknown"
    except Exception:
        return "unknown"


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


# ---------------------------------------------------------------------------------- the run
def _summary_writer(log_dir: Path):
    # Imported here, not at the top: the CLI imports this module to build every command's parser
    # (`deepexplore --help`, `explore`, `benchmark`), and tensorboard adds about half a second.
    from torch.utils.tensorboard import SummaryWriter
    return SummaryWriter(str(log_dir))


class TrainingRun:
    """One invocation of ``deepexplore train``: opened by the constructor, then ``dagger()``,
    ``sac()``, ``save(final=True)`` and ``close()``. Each phase picks up where the counters
    say the run stands, so a resumed run skips what it has done."""

    def __init__(self, cfg: TrainConfig, resume: bool = False, command: str = "",
                 overrides: set[str] | None = None, stop: StopSignals | None = None) -> None:
        self.run_dir = run = Path(cfg.run_dir)
        self.ckpt_path, self.buffer_path = run / "checkpoint.pt", run / "buffer.pt"
        self.resume, self.command = resume, command
        self._shipped_pool: MapPool | None = None  # the map directory in a cluster's object store
        self.stop = stop or StopSignals()  # never fires unless train() installed it
        ckpt = load_checkpoint(self.ckpt_path, RUN_FORMAT) if resume else None
        if ckpt is not None:
            cfg = resumed_config(cfg, ckpt.get("config"), overrides, self.ckpt_path)
            for tmp in remove_stale_temporaries(run) + remove_stale_temporaries(run / "snapshots"):
                log.info("removed %s, left by a save that was killed", tmp)
        elif self.ckpt_path.exists():
            raise SystemExit(f"error: {run} already holds a run; pass --resume to continue it or choose another "
                             "--run-dir")
        self.cfg = cfg
        cfg.validate()
        # resolve(): a run directory may be a link to storage elsewhere whose target is not made yet.
        run.resolve().mkdir(parents=True, exist_ok=True)
        cfg.save(run / "config.json")
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
        torch.set_num_threads(cfg.learner_threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)

        self.net_config, init = actor_net_config(cfg, ckpt, self.ckpt_path)
        self.device = torch.device(cfg.device)
        self.actor = build_network(self.net_config.to_dict())
        self.lineage = self._start_from(init)
        self.actor.to(self.device)  # before the optimisers are built on its parameters
        self.bc_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.bc_lr)
        self.learner: SAC | None = None  # built when the SAC phase starts (it owns the actor from then on)
        self.buffer: ReplayBuffer | None = None
        self.counters = Counters()
        if ckpt is not None:
            self._restore(ckpt)

        self.writer = _summary_writer(run / "tb")
        self.writer.add_text("config", "```\n" + json.dumps(dataclasses.asdict(cfg), indent=1) + "\n```", 0)
        self.eval_specs, self.nearest_mean = [], float("nan")
        try:
            with self.stop.droppable():  # the nearest baseline can take minutes on large maps
                self.eval_specs, self.nearest_mean = self._evaluation_baseline()
        except KeyboardInterrupt:
            if not self.stop.signal:
                raise
            # the run is open all the same: train() saves it and stops

        self.started = time.time()
        self.deadline = self.started + cfg.max_hours * 3600
        self.last_ckpt = self.last_eval = time.time()
        self.version = 0  # of the weights last broadcast to the workers
        self.guard = DivergenceGuard(self)  # what a diverged run goes back to and saves
        # The counters of the last save that completed (None: none yet, or only before this invocation).
        self.saved_at: dict | None = dataclasses.asdict(self.counters) if ckpt is not None else None

    # ------------------------------------------------------------ opening
    def _start_from(self, init: dict | None) -> dict | None:
        """Load ``init`` (an --init-policy checkpoint) into the actor; the run's lineage."""
        init_file = self.run_dir / "init_policy.json"
        if init is not None:
            load_weights(self.actor, init.get("policy"), self.cfg.init_policy, "policy")
            check_finite(init["policy"], self.cfg.init_policy)  # a diverged model would train on NaN
            # Recorded once, so the lineage survives even if the file at init_policy changes later.
            init_file.write_text(json.dumps({"path": self.cfg.init_policy, "meta": init.get("meta", {})},
                                            default=str))
            log.info("actor initialised from %s", self.cfg.init_policy)
        return json.loads(init_file.read_text()) if init_file.exists() else None

    def _build_learner(self) -> None:
        cfg = self.cfg
        # Every SACConfig field that TrainConfig also names comes from the run's config.
        shared = {f.name for f in dataclasses.fields(SACConfig)} & {f.name for f in dataclasses.fields(cfg)}
        sac_cfg = SACConfig(**{name: getattr(cfg, name) for name in shared})
        # The privileged critic reads the ground-truth graph's features; the ARiADNE ablation's
        # critic reads the actor's observation, so it gets the actor's input width.
        critic_net = (self.net_config.with_(input_dim=GROUND_TRUTH_FEATURES) if cfg.critic == "ground_truth"
                      else self.net_config)
        self.learner = SAC(sac_cfg, self.net_config, actor=self.actor, k=PROFILES[cfg.profile].k_neighbors,
                           critic_net_config=critic_net, device=self.device)
        self.buffer = ReplayBuffer(cfg.buffer_size, n_step=cfg.n_step, gamma=cfg.gamma)

    def _restore(self, ckpt: dict) -> None:
        """Weights, optimisers, buffer, counters and RNG states as ``save`` left them."""
        load_weights(self.actor, ckpt.get("actor"), self.ckpt_path, "actor")
        check_finite(ckpt["actor"], self.ckpt_path)  # a run saved diverged (by an older version) trains no further
        try:
            self.bc_opt.load_state_dict(ckpt["bc_optimizer"])
            if ckpt.get("learner"):
                self._build_learner()
                self.learner.load_state_dict(ckpt["learner"])
                if self.buffer_path.exists():
                    self.buffer.load_state_dict(load_checkpoint(self.buffer_path, BUFFER_FORMAT)["buffer"])
            self.counters = Counters(**ckpt["counters"])
            self.rng.bit_generator.state = json.loads(ckpt["rng"]["numpy"])
            torch.set_rng_state(ckpt["rng"]["torch"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            if isinstance(e, CheckpointError):
                raise
            raise CheckpointError(f"checkpoint {self.ckpt_path} is damaged ({type(e).__name__}: {e}); resume from a "
                                  "copy of the run, or start a new run with --init-policy RUN/policy.pt") from e
        log.info("resumed %s at %s", self.run_dir, dataclasses.asdict(self.counters))

    def _evaluation_baseline(self) -> tuple[list[str], float]:
        """The evaluation maps and the nearest planner's mean distance on them (eval_baseline.json)."""
        cfg = self.cfg
        pool = MapPool(cfg.maps, cfg.holdout)
        eval_specs = (list_map_specs(cfg.eval_spec) if cfg.eval_spec
                      else pool.heldout_specs("validation", cfg.eval_maps))
        eval_motion = cfg.episode_motion
        base_file = self.run_dir / "eval_baseline.json"
        baseline = json.loads(base_file.read_text()) if base_file.exists() else {}
        # Recomputed when the evaluation changed: another map set, or a file from before the
        # evaluation followed the profile's motion (those were all discrete).
        if baseline.get("specs") != eval_specs or baseline.get("motion", "discrete") != eval_motion:
            if baseline:
                log.info("evaluation changed (%d maps, %s motion): new nearest baseline", len(eval_specs),
                         eval_motion)
            baseline = {"specs": eval_specs, "motion": eval_motion,
                        "nearest": baseline_distances(eval_specs, cfg.profile, motion=eval_motion)}
            base_file.write_text(json.dumps(baseline))
        return eval_specs, float(np.mean(baseline["nearest"]))

    # ------------------------------------------------------------ shared by the phases
    def elapsed(self) -> float:
        """Training seconds over all invocations of the run."""
        return self.counters.train_seconds + (time.time() - self.started)

    def _collector(self, teacher: str | None, max_steps: int, generation: int) -> LocalCollector | RayCollector:
        cfg = self.cfg
        make = functools.partial(_make_worker, cfg=cfg, net_config=self.net_config.to_dict(), teacher=teacher,
                                 max_steps=max_steps, generation=generation)
        if cfg.workers == 0:
            return LocalCollector(make)
        if cfg.address is not None and not cfg.maps.startswith("generated"):
            # A map directory on this machine only: its files go to the actors through the object
            # store (as the benchmark ships map files), once per run.
            if self._shipped_pool is None:
                from deepexplore.bench.cluster import connect  # here: in-process training never loads ray
                connect(cfg.address)
                self._shipped_pool = MapPool(cfg.maps, cfg.holdout).ship()
            make = functools.partial(make, pool=self._shipped_pool)
        collector = RayCollector(make, cfg.workers, cfg.address)
        self.stop.reclaim()
        return collector

    def _broadcast(self, collector: LocalCollector | RayCollector) -> None:
        collector.broadcast(self._actor_weights(), self.version)

    def _actor_weights(self) -> dict[str, torch.Tensor]:
        """A CPU copy of the actor's weights: what the workers act with and the files hold."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.actor.state_dict().items()}

    def _cpu_actor(self) -> PolicyNet | CNNPolicy:
        """The actor itself on a CPU learner, else a CPU copy (episodes run on the CPU)."""
        if self.device.type == "cpu":
            return self.actor
        actor = build_network(self.net_config.to_dict())
        actor.load_state_dict(self._actor_weights())
        return actor

    def _log_means(self, stats: dict[str, list[float]], step: int) -> None:
        for k, v in stats.items():
            self.writer.add_scalar(k, float(np.mean(v)), step)

    def _finite_weights(self) -> dict[str, torch.Tensor]:
        """The actor's CPU weights, refused if any is NaN or infinite (never written to a file)."""
        weights = self._actor_weights()
        check_finite(weights, self.run_dir / "policy.pt")
        return weights

    # ------------------------------------------------------------ phase 1: DAgger warm start
    def dagger(self) -> None:
        """Imitation iterations until ``dagger_iterations`` or the deadline; then evaluate and save."""
        cfg, counters = self.cfg, self.counters
        if counters.dagger_iterations >= cfg.dagger_iterations:
            return
        collector = self._collector(cfg.teacher, cfg.dagger_max_steps, generation=counters.dagger_iterations)
        dataset = ImitationDataset(cfg.dagger_dataset, self.run_dir / "dagger_data")
        if self.resume:
            log.info("DAgger dataset: %d samples restored from %s", dataset.restore(counters.dagger_iterations),
                     dataset.directory)
        rehearsal = None
        if cfg.rehearsal_data:
            rehearsal = load_shards(cfg.rehearsal_dirs(), cfg.rehearsal_samples)
            log.info("rehearsal: %d samples from %s, %.0f %% of every batch", len(rehearsal), cfg.rehearsal_data,
                     100 * cfg.rehearsal_fraction)
        bar = tqdm(total=cfg.dagger_iterations, initial=counters.dagger_iterations, desc="dagger", unit="iter")
        try:
            while (counters.dagger_iterations < cfg.dagger_iterations and time.time() < self.deadline
                   and not self.stop.signal):
                self._dagger_iteration(collector, dataset, rehearsal, bar)
                self.evaluate()
                self.maybe_checkpoint()
        finally:  # a signal leaves by StopTraining: the workers go all the same
            bar.close()
            collector.close()
        self.evaluate(force=True)
        self.save()

    def _dagger_iteration(self, collector, dataset: ImitationDataset, rehearsal, bar: tqdm) -> None:
        """Collect ``dagger_episodes`` labelled episodes, then ``dagger_updates`` BC updates."""
        cfg, counters = self.cfg, self.counters
        it = counters.dagger_iterations
        beta = cfg.dagger_beta0 * cfg.dagger_beta_decay ** it
        self._broadcast(collector)
        with self.stop.droppable():
            episodes = collector.run([("dagger_episode", (beta,))] * cfg.dagger_episodes)
        dataset.extend([s for ep in episodes for s in ep["samples"]], iteration=it)
        counters.env_steps += sum(ep["steps"] for ep in episodes)
        self.actor.train()
        stats: dict[str, list[float]] = {}
        for _ in range(cfg.dagger_updates):
            if self.stop.signal:
                # Stopped mid-iteration: bc_updates counts the updates made, and the iteration
                # stays undone, so a resume collects it again and makes all its updates.
                return
            parts = dataset.sample(cfg.bc_batch, self.rng, rehearsal, cfg.rehearsal_fraction, shift=cfg.augment_shift)
            update = self.guard.guarded("bc", functools.partial(bc_update, self.actor, self.bc_opt, parts,
                                                                cfg.bc_grad_clip, cfg.bc_loss))
            for k, v in update.items():
                stats.setdefault(k, []).append(v)
            counters.bc_updates += 1
        self.version += 1
        counters.dagger_iterations += 1
        step = counters.bc_updates
        self._log_means(stats, step)
        self.writer.add_scalar("dagger/beta", beta, step)
        self.writer.add_scalar("dagger/agreement", float(np.mean([e["agreement"] for e in episodes])), step)
        self.writer.add_scalar("dagger/dataset", len(dataset), step)
        self.writer.add_scalar("rollout/distance", float(np.mean([e["distance"] for e in episodes])), step)
        self.writer.add_scalar("rollout/success", float(np.mean([e["success"] for e in episodes])), step)
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(stats['bc/loss']):.3f}", acc=f"{np.mean(stats['bc/accuracy']):.2f}",
                        beta=f"{beta:.2f}", data=len(dataset))

    # ------------------------------------------------------------ phase 2: SAC
    def sac(self) -> None:
        """SAC episodes until ``sac_episodes`` or the deadline; then evaluate."""
        cfg, counters = self.cfg, self.counters
        if counters.sac_episodes >= cfg.sac_episodes or time.time() >= self.deadline:
            return
        if self.learner is None:
            self._build_learner()
        collector = self._collector(None, cfg.episode_steps, generation=1_000_000 + counters.sac_episodes)
        local = cfg.workers == 0
        self._broadcast(collector)
        if not local:  # every Ray worker plays one episode ahead of the learner
            for w in range(collector.num_workers):
                collector.submit("sac_episode", (cfg.critic,), worker=w)
        bar = tqdm(total=cfg.sac_episodes, initial=counters.sac_episodes, desc="sac", unit="episode")
        try:
            while counters.sac_episodes < cfg.sac_episodes and time.time() < self.deadline and not self.stop.signal:
                self._sac_episode(collector, local, bar)
                self.evaluate()
                self.maybe_checkpoint()
        finally:
            bar.close()
            collector.close()
        self.evaluate(force=True)

    def _sac_episode(self, collector, local: bool, bar: tqdm) -> None:
        """One finished episode into the buffer, then (past ``learning_starts``) the updates."""
        cfg, counters = self.cfg, self.counters
        with self.stop.droppable():  # a stop drops the episode being played, nothing else
            if local:
                worker, ep = 0, collector.run([("sac_episode", (cfg.critic,))])[0]
            else:
                worker, ep = collector.wait_one()
        self.buffer.add_episode(ep["transitions"])
        counters.sac_episodes += 1
        counters.env_steps += ep["steps"]
        stats: dict[str, list[float]] = {}
        if len(self.buffer) >= cfg.learning_starts:
            stats = self._sac_updates()
            self.version += 1
            self._broadcast(collector)
        if not local:
            collector.submit("sac_episode", (cfg.critic,), worker=worker)
        self._log_means(stats, counters.sac_updates)
        episode = counters.sac_episodes
        self.writer.add_scalar("rollout/return", ep["return"], episode)
        self.writer.add_scalar("rollout/distance", ep["distance"], episode)
        self.writer.add_scalar("rollout/success", float(ep["success"]), episode)
        self.writer.add_scalar("rollout/explored", ep["explored"], episode)
        self.writer.add_scalar("rollout/buffer", len(self.buffer), episode)
        self.writer.add_scalar("rollout/workers_replaced", collector.replaced, episode)
        bar.update(1)
        bar.set_postfix(ret=f"{ep['return']:.1f}", buf=len(self.buffer), upd=counters.sac_updates)

    def _sac_updates(self) -> dict[str, list[float]]:
        """``updates_per_episode`` learner updates (the actor frozen for ``critic_warmup_updates``)."""
        cfg, counters = self.cfg, self.counters
        stats: dict[str, list[float]] = {}
        for _ in range(cfg.updates_per_episode):
            if self.stop.signal:
                break  # sac_updates counts the updates made, so the saved state is consistent
            freeze_actor = counters.sac_updates < cfg.critic_warmup_updates
            batch = self.buffer.sample(cfg.batch_size, self.rng)
            update = self.guard.guarded("sac", functools.partial(self.learner.update, batch,
                                                                 update_actor=not freeze_actor))
            for k, v in update.items():
                stats.setdefault(k, []).append(v)
            counters.sac_updates += 1
        return stats

    # ------------------------------------------------------------ evaluation
    def evaluate(self, force: bool = False) -> None:
        """Greedy evaluation, if ``eval_minutes`` have passed since the last one (or ``force``):
        TensorBoard, eval.csv, the log, and best.pt when it is the best so far."""
        cfg, counters = self.cfg, self.counters
        if not force and time.time() - self.last_eval < cfg.eval_minutes * 60:
            return
        self.last_eval = time.time()
        with self.stop.droppable():
            res = evaluate(self._cpu_actor(), self.eval_specs, cfg.profile, cfg.episode_motion)  # the module's function
        counters.evals += 1
        step = counters.bc_updates + counters.sac_updates
        rel = res["distance"] / self.nearest_mean - 1
        for key in ("distance", "success", "explored", "steps"):
            self.writer.add_scalar(f"eval/{key}", res[key], step)
        self.writer.add_scalar("eval/vs_nearest", rel, step)
        self.writer.add_scalar("eval/distance_vs_hours", res["distance"], int(self.elapsed()))
        with open(self.run_dir / "eval.csv", "a") as f:
            f.write(f"{self.elapsed():.0f},{counters.bc_updates},{counters.sac_updates},{res['distance']:.1f},"
                    f"{res['success']:.3f},{self.nearest_mean:.1f}\n")
        log.info("eval: distance %.1f (nearest %.1f, %+.1f %%), success %.0f %%", res["distance"], self.nearest_mean,
                 100 * rel, 100 * res["success"])
        if res["success"] >= 0.99 and res["distance"] < counters.best_eval_distance:
            counters.best_eval_distance = res["distance"]
            meta = {"eval_distance": res["distance"], "eval_vs_nearest": rel, "training_seconds": self.elapsed(),
                    "counters": dataclasses.asdict(counters), "command": self.command, "data": cfg.maps,
                    "git_revision": git_revision()}
            save_atomic(policy_checkpoint(self.net_config.to_dict(), self._finite_weights(), meta),
                        self.run_dir / "best.pt")

    # ------------------------------------------------------------ checkpoints
    def maybe_checkpoint(self) -> None:
        """``save()`` if ``checkpoint_minutes`` have passed since the last one."""
        if time.time() - self.last_ckpt >= self.cfg.checkpoint_minutes * 60:
            self.save()
            self.last_ckpt = time.time()

    def save(self, final: bool = False) -> None:
        """checkpoint.pt, buffer.pt (if it holds anything), policy.pt and, with ``snapshots``, a
        snapshot. ``final`` marks the end-of-run save in :func:`train`; it writes the same files."""
        cfg, counters = self.cfg, self.counters
        now = self.elapsed()
        weights = self._finite_weights()  # a NaN network is never saved as the run's state or policy
        meta = {"command": self.command, "data": cfg.maps, "init_policy": self.lineage, "profile": cfg.profile,
                "critic": cfg.critic, "teacher": cfg.teacher if cfg.dagger_iterations else None,
                "training_seconds": now, "git_revision": git_revision(), "counters": dataclasses.asdict(counters)}
        state = run_checkpoint(
            config=dataclasses.asdict(cfg), net_config=self.net_config.to_dict(), actor=weights,
            learner=to_device(self.learner.state_dict(), "cpu") if self.learner is not None else {},
            bc_optimizer=to_device(self.bc_opt.state_dict(), "cpu"),
            counters={**dataclasses.asdict(counters), "train_seconds": now},
            rng={"numpy": json.dumps(self.rng.bit_generator.state), "torch": torch.get_rng_state()}, meta=meta)
        policy = policy_checkpoint(self.net_config.to_dict(), weights, meta)
        try:
            save_atomic(state, self.ckpt_path)
            if self.buffer is not None and len(self.buffer):
                save_atomic({"format": BUFFER_FORMAT, "buffer": self.buffer.state_dict()}, self.buffer_path)
            save_atomic(policy, self.run_dir / "policy.pt")
            if cfg.snapshots:
                updates = counters.bc_updates + counters.sac_updates
                save_atomic(policy, self.run_dir / "snapshots" / f"policy-{updates:07d}.pt")
        except OSError as e:
            raise TrainingSaveFailed(self._save_failure(e, policy)) from e
        self.saved_at = dict(dataclasses.asdict(counters))

    def _save_failure(self, error: OSError, policy: dict) -> str:
        """The message of a save that failed: what is intact (every write is atomic, so the last
        complete checkpoint is), and a copy of the current policy outside the run directory."""
        reason = error.strerror or str(error)
        if error.errno == errno.ENOSPC:
            reason = f"no space left on the disk holding {self.run_dir}"
        fallback = Path(tempfile.gettempdir()) / f"deepexplore-{self.run_dir.resolve().name}-policy.pt"
        try:
            save_atomic(policy, fallback)
            copied = f"the current policy was written to {fallback} instead"
        except OSError as e2:
            copied = f"the current policy could not be written elsewhere either ({fallback}: {e2.strerror or e2})"
        if self.saved_at is not None:
            intact = (f"the last complete checkpoint ({self.ckpt_path}: DAgger iterations "
                      f"{self.saved_at['dagger_iterations']}, SAC episodes {self.saved_at['sac_episodes']}) is intact")
        else:
            intact = "no checkpoint of this run had been written yet"
        return (f"could not save the run ({reason}; {error}); {intact}, and {copied}. Free space (or fix the cause) "
                f"and continue with: deepexplore train --run-dir {self.run_dir} --resume")

    def close(self) -> None:
        """Flush TensorBoard and log the totals."""
        self.writer.close()
        log.info("run %s saved after %.0f s of training: %s", self.run_dir, self.elapsed(),
                 {k: v for k, v in dataclasses.asdict(self.counters).items() if k != "train_seconds"})


def _stopped(run: TrainingRun) -> str:
    """The one line printed when a signal stopped the run: what was saved, how to go on."""
    c = run.counters
    return (f"stopped by {run.stop.signal}: saved {run.ckpt_path} and policy.pt (DAgger iterations "
            f"{c.dagger_iterations}, BC updates {c.bc_updates}, SAC episodes {c.sac_episodes}, SAC updates "
            f"{c.sac_updates}); continue with: deepexplore train --run-dir {run.run_dir} --resume")


def _shutdown_ray() -> None:
    """End this process's Ray workers and, if it started one, its local Ray instance."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def train(cfg: TrainConfig, resume: bool = False, command: str = "", overrides: set[str] | None = None) -> Path:
    """Run (or, with ``resume``, continue) training as configured; returns the run directory.

    On resume the saved config is used; only the fields named in ``overrides`` (default: all
    of ``RESUME_OVERRIDABLE``) are taken from ``cfg``, so budgets can be extended while
    everything that shapes learning stays as it was.

    SIGINT or SIGTERM stops the run within seconds (see :class:`StopSignals`): it is saved,
    its workers are shut down, and :class:`TrainingInterrupted` is raised with a message
    saying what was saved.
    """
    configure_allocator()  # the learner's activations reuse warm memory (see deepexplore.runtime)
    with StopSignals().installed() as stop:
        run = TrainingRun(cfg, resume=resume, command=command, overrides=overrides, stop=stop)
        try:
            if not stop.signal:
                run.dagger()
            if not stop.signal:
                run.sac()
        except KeyboardInterrupt:  # StopTraining, or what Ray made of it
            if not stop.signal:
                raise
            # left a droppable section; the state is that of the last finished step
        except TrainingDiverged:
            run.save()  # the last finite state (the guard went back to it); no evaluation of NaN
            run.close()
            _shutdown_ray()
            raise
        except TrainingSaveFailed:
            _shutdown_ray()
            raise
        # Further signals only set the flag now: the save below must not be cut short.
        run.save(final=not stop.signal)
        run.close()
        if stop.signal:
            _shutdown_ray()
            raise TrainingInterrupted(stop.signal, _stopped(run))
    return run.run_dir


