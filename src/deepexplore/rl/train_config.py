"""Every hyper-parameter of a training run, named once, saved with the run, logged.

What a training run runs with (``TrainConfig``: data, DAgger, SAC, network, evaluation); the
episode's own settings (``SimConfig``, profiles, motion) are :mod:`deepexplore.config`."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from deepexplore.config import ENGINE_MOTION, MOTIONS, PROFILES, default_motion
from deepexplore.maps import MapError, list_map_specs
from deepexplore.planners import check_planner_motion, make_planner, parse_planner_spec
from deepexplore.policy.checkpoint import net_config_problems
from deepexplore.policy.cnn import CNN_ARCHITECTURE, cnn_config_problems
from deepexplore.rl.imitation import BC_LOSSES
from deepexplore.rl.sac import SACConfig

# The SAC defaults (the paper's §IV-C values) are defined once, in SACConfig.
_SAC = SACConfig()


def check_device(device: str) -> torch.device:
    """``device`` as a torch device, or a ValueError saying why this machine cannot use it."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"--device {device!r} is not a torch device ({e}); use cpu, cuda or cuda:N") from e
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device!r}: no CUDA GPU is usable here (torch {torch.__version__}, "
                             f"CUDA build: {torch.version.cuda or 'none'}); install a CUDA build of torch on a "
                             "machine with a GPU, or use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise ValueError(f"--device {device!r}: the learner runs on cpu or cuda, not {dev.type}")
    return dev


def option(default, text: str, *, factory=None):
    """A TrainConfig field with its one-line help ``text``: what `deepexplore train --help` prints
    for the field's flag (``--field-name``), kept beside the field so that it is written once."""
    if factory is not None:
        return field(default_factory=factory, metadata={"help": text})
    return field(default=default, metadata={"help": text})


# The range of every numeric field: (low, high, low_open); None = unbounded on that side. A
# field not named here only has to be a finite number of its type. Checked by
# ``TrainConfig.validate`` before any work, each message naming the flag.
BOUNDS: dict[str, tuple[float | None, float | None, bool]] = {
    "seed": (0, None, False), "holdout": (0, None, False), "workers": (0, None, False),
    "learner_threads": (1, None, False), "max_hours": (0, None, True), "checkpoint_minutes": (0, None, False),
    "eval_minutes": (0, None, False), "eval_maps": (1, None, False), "dagger_iterations": (0, None, False),
    "dagger_episodes": (1, None, False), "dagger_updates": (1, None, False), "dagger_beta0": (0, 1, False),
    "dagger_beta_decay": (0, 1, False), "dagger_dataset": (1, None, False), "rehearsal_samples": (1, None, False),
    "bc_lr": (0, None, True), "bc_batch": (1, None, False), "dagger_max_steps": (1, None, False),
    "sac_episodes": (0, None, False), "batch_size": (1, None, False), "buffer_size": (1, None, False),
    "learning_starts": (0, None, False), "actor_lr": (0, None, True), "critic_lr": (0, None, True),
    "alpha_lr": (0, None, True), "gamma": (0, 1, False), "n_step": (1, None, False), "episode_steps": (1, None, False),
    "updates_per_episode": (0, None, False), "target_update_every": (1, None, False),
    "critic_warmup_updates": (0, None, False), "grad_clip": (0, None, True), "bc_grad_clip": (0, None, True),
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _range_text(low, high, low_open: bool) -> str:
    if high is None:
        return f"{'>' if low_open else '>='} {low}"
    return f"in {'(' if low_open else '['}{low}, {high}]"


#: The policy networks ``train`` builds: the paper's attention network (the ``drl`` planner)
#: and the CNN baseline's (the ``cnn`` planner).
ARCHITECTURES = ("attention", CNN_ARCHITECTURE)


def check_net_overrides(net, architecture: str = "attention") -> None:
    """``--net``: a JSON object of the architecture's config fields (NetConfig, or CNNConfig for
    the CNN) with values of their types and sane sizes."""
    if not isinstance(net, dict):
        raise ValueError(f"--net must be a JSON object of network sizes, e.g. '{{\"n_layers\": 4}}', got "
                         f"{type(net).__name__} {net!r:.80}")
    problems = cnn_config_problems(net) if architecture == CNN_ARCHITECTURE else net_config_problems(net)
    if problems:
        raise ValueError(f"--net {json.dumps(net)[:200]}: {'; '.join(problems)}")


def parse_net_flag(text: str) -> dict:
    """The ``--net`` flag's JSON, checked (a ValueError naming the flag)."""
    try:
        net = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--net {text!r:.80} is not JSON ({e}); give NetConfig overrides as a JSON object, "
                         "e.g. --net '{\"n_layers\": 4}'") from None
    if not isinstance(net, dict):
        check_net_overrides(net)  # its message
    return net  # its fields are checked with the architecture (TrainConfig.validate)


@dataclass
class TrainConfig:
    # --- run ---
    run_dir: str = option("runs/drl", "directory of the run: config, checkpoint, logs, policy.pt (resume from it)")
    seed: int = option(0, "random seed of the map sampling, the networks' initial weights and the workers")
    maps: str = option("generated", "training maps: 'generated' (procedural seeds) or a directory of map files")
    holdout: int = option(200, "last maps of a --maps directory kept out of training (validation and test)")
    profile: str = option("small", "simulator profile of the episodes: small (pixels) or large (metric floors)")
    motion: str | None = option(None, "motion of DAgger's rollouts and of the evaluation: engine (what a robot "
                                "runs), continuous or discrete (the simulator); unset: the profile's default, "
                                "the engine on large and discrete on small")
    workers: int = option(2, "Ray rollout actors; 0 plays every episode in this process")
    address: str | None = option(None, "an existing Ray cluster ('auto' or host:port); unset starts a local one")
    learner_threads: int = option(1, "torch threads of the learner (its updates) in this process")
    # The rollout actors, the evaluation and every saved file stay on the CPU, so a run may resume
    # on another device.
    device: str = option("cpu", "where the learner's networks and updates run: cpu, cuda or cuda:N")
    precision: str = option("auto", "matmul precision of the networks in training: fp32, bf16 or auto (bf16 where AMX)")
    init_policy: str | None = option(None, "start the actor from this policy checkpoint (e.g. the shipped model)")
    max_hours: float = option(1.0, "wall-clock budget of this invocation in hours (resume to continue)")
    checkpoint_minutes: float = option(5.0, "minutes between checkpoints of the run")
    eval_minutes: float = option(10.0, "minutes between greedy evaluations (one more runs at the end)")
    eval_maps: int = option(20, "held-out validation maps of the greedy evaluation")
    # For stages whose training maps differ from the maps the model is meant for: on small office
    # floors the held-out floors' score stayed flat while full-size floors got 20 % shorter.
    eval_spec: str | None = option(None, "a map set to evaluate on instead (e.g. office:300-309), played as "
                                         "benchmark plays it")
    snapshots: bool = option(False, "keep the policy of every checkpoint as snapshots/policy-UPDATES.pt "
                                    "(~6 MB each), to pick one later")
    # --- warm start by imitation (DAgger); 0 iterations = SAC only ---
    dagger_iterations: int = option(0, "DAgger (imitation) iterations before SAC; 0 = no imitation")
    # A trained policy as teacher ("drl" or "drl:checkpoint=PATH,precision=fp32") makes DAgger a
    # distillation: the student (`net`, from scratch unless init_policy) matches the teacher
    # network's action probabilities on the states the student visits (rl/workers.py DaggerChooser).
    teacher: str = option("oracle", "DAgger teacher: a planner spec (e.g. utility:potential_scale=1.0, "
                                    "rollout) or a policy (drl, drl:checkpoint=PATH)")
    dagger_episodes: int = option(8, "episodes collected per DAgger iteration")
    dagger_updates: int = option(100, "actor (behaviour-cloning) updates per DAgger iteration")
    dagger_beta0: float = option(1.0, "share of decisions the teacher drives in DAgger iteration 0")
    dagger_beta_decay: float = option(0.7, "factor on the teacher's share (beta) after every DAgger iteration")
    dagger_dataset: int = option(40_000, "capacity of the DAgger dataset in samples (oldest dropped first)")
    # Each rehearsal directory contributes its newest rehearsal_samples labels, so a stage on new
    # maps or another profile keeps what the model already does well.
    rehearsal_data: str | None = option(None, "earlier runs' DAgger shards to rehearse (RUN/dagger_data, "
                                              "comma-separated)")
    rehearsal_fraction: float = option(0.5, "share of every imitation batch drawn from --rehearsal-data, in [0, 1)")
    rehearsal_samples: int = option(40_000, "newest labels kept from each --rehearsal-data directory")
    # The offset keeps the coordinates in the small profile's map box ([0, 1] x [0, 0.75] in
    # feature units): exploration does not depend on where a floor lies, but a policy taught on
    # small floors near the origin does.
    augment_shift: bool = option(False, "translate each imitation sample's node coordinates by a random offset")
    bc_lr: float = option(1e-4, "learning rate of the behaviour-cloning (DAgger) updates")
    # log_mse regresses the logits on the targets' log-probabilities (their geometric mean where
    # the targets of one belief disagree, the risk-neutral choice for a rollout teacher's).
    bc_loss: str = option("cross_entropy", "how soft targets are taught: cross_entropy or log_mse")
    bc_batch: int = option(64, "batch size of the behaviour-cloning updates")
    dagger_max_steps: int = option(200, "decision cap of a DAgger episode")
    # --- SAC (paper §IV-C) ---
    sac_episodes: int = option(0, "SAC episodes to run after the warm start (0 = none)")
    critic: str = option("ground_truth", "SAC critic's view: ground_truth (privileged) or belief (the ARiADNE "
                                         "ablation)")
    batch_size: int = option(_SAC.batch_size, "SAC batch size (transitions per update)")
    buffer_size: int = option(_SAC.buffer_size, "replay buffer capacity in transitions")
    learning_starts: int = option(_SAC.learning_starts, "transitions in the buffer before the first SAC update")
    actor_lr: float = option(_SAC.actor_lr, "learning rate of the SAC actor")
    critic_lr: float = option(_SAC.critic_lr, "learning rate of the SAC critics")
    alpha_lr: float = option(_SAC.alpha_lr, "learning rate of the SAC temperature (alpha)")
    gamma: float = option(_SAC.gamma, "discount factor of the SAC targets")
    # With gamma = 1 and up to 128-decision episodes, 1-step targets need far more updates than
    # a CPU run makes to carry the finishing reward back (see rl/buffer.py).
    n_step: int = option(1, "critic targets over N decisions (1 = the paper's one-step targets)")
    episode_steps: int = option(128, "decision cap of a SAC episode")
    updates_per_episode: int = option(_SAC.updates_per_episode, "SAC updates after each collected episode")
    target_update_every: int = option(_SAC.target_update_every, "SAC updates between hard copies of the "
                                                                "critics to their targets")
    target_entropy_scale: float = option(_SAC.target_entropy_scale, "target entropy as a multiple of log(K), "
                                                                    "K the action slots")
    # The default (alpha = 0.135) flattened a warm-started policy in ~100 updates (entropy 0.43 ->
    # 2.9 of log 20 = 3.0: the critic's Q barely differs between actions early on, so the entropy
    # bonus dominates); fine-tuning wants it far lower.
    init_log_alpha: float = option(_SAC.init_log_alpha, "log of the initial SAC temperature")
    critic_warmup_updates: int = option(0, "after a warm start, first train the critics this many updates "
                                           "with the actor frozen")
    # Improves the warm start by the critics' Q in soft steps instead of following critics that
    # rank actions roughly (rl/sac.py).
    anchor_kl: float = option(_SAC.anchor_kl, "C > 0 adds C * KL(actor || warm start) to the actor loss; "
                                              "0 = the paper's SAC")
    grad_clip: float | None = option(_SAC.grad_clip, "one gradient-norm bound for actor and critics; unset = "
                                                     "the authors' (actor 100, critics 20000)")
    bc_grad_clip: float = option(10.0, "gradient-norm bound of the behaviour-cloning updates")
    reward_distance_scale: float = option(1 / 64, "SAC reward per unit of distance driven (subtracted)")
    reward_frontier_scale: float = option(1 / 50, "SAC reward per newly observed frontier cell")
    reward_finish: float = option(20.0, "SAC reward for finishing the exploration")
    # The CNN baseline learns by imitation only: SAC's critics read graphs, not images.
    architecture: str = option("attention", "policy network: attention (the paper's, planner drl) or cnn (the CNN "
                                            "baseline, planner cnn; DAgger only)")
    net: dict = option(None, "network size overrides as JSON: NetConfig fields (e.g. '{\"n_layers\": 4}'), "
                             "CNNConfig fields with --architecture cnn (e.g. '{\"channels\": 16}')", factory=dict)

    def rehearsal_dirs(self) -> list[str]:
        return [d.strip() for d in (self.rehearsal_data or "").split(",") if d.strip()]

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        data = json.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"config {path} has unknown keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**data)

    def _validate_teacher(self) -> None:
        """The DAgger teacher: given, buildable, and runnable in the profile's motion."""
        if self.dagger_iterations > 0 and not self.teacher:
            raise ValueError("--dagger-iterations needs a --teacher planner (oracle, utility, nearest)")
        if self.dagger_iterations > 0:
            name, _ = parse_planner_spec(self.teacher)
            if name.startswith("drl") and name != "drl":
                raise ValueError(f"--teacher {self.teacher!r}: a policy teacher is 'drl' or 'drl:checkpoint=PATH' "
                                 "(it scores the student's own graph, so the drl variants mean nothing here)")
            # Unknown names or settings, and a policy teacher's missing or damaged checkpoint, fail
            # here, before any work.
            teacher = make_planner(self.teacher)
            if self.bc_loss == "log_mse" and not (name == "drl" or getattr(teacher, "policy_base", False)):
                raise ValueError(f"--bc-loss log_mse regresses on a teacher's probabilities over the slots, and "
                                 f"--teacher {self.teacher!r} gives labels only: use a policy teacher ('drl:...', "
                                 "\"rollout:base='drl:...'\") or --bc-loss cross_entropy")
            check_planner_motion(self.teacher, self.episode_motion)

    @property
    def episode_motion(self) -> str:
        """The motion DAgger's rollouts and the evaluation play (``motion``, else the profile's default)."""
        return self.motion or default_motion(PROFILES[self.profile])

    def _validate_numbers(self) -> None:
        """Every numeric field: of its type, finite, and in its range (``BOUNDS``)."""
        for f in fields(self):
            kind = str(f.type)
            if kind not in ("int", "float", "float | None", "bool"):
                continue
            value = getattr(self, f.name)
            if value is None and kind == "float | None":
                continue
            if kind == "bool":
                if not isinstance(value, bool):
                    raise ValueError(f"{_flag(f.name)} must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                    kind == "int" and not isinstance(value, int)):
                raise ValueError(f"{_flag(f.name)} must be {'a whole number' if kind == 'int' else 'a number'}, "
                                 f"got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{_flag(f.name)} must be a finite number, got {value}")
            if f.name not in BOUNDS:
                continue
            low, high, low_open = BOUNDS[f.name]
            if (low is not None and (value < low or (low_open and value == low))) or (
                    high is not None and value > high):
                raise ValueError(f"{_flag(f.name)} must be {_range_text(low, high, low_open)}, got {value}")

    def _validate_architecture(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"--architecture must be one of {', '.join(ARCHITECTURES)}, got {self.architecture!r}")
        if self.architecture != CNN_ARCHITECTURE:
            return
        if self.sac_episodes > 0:
            raise ValueError("--architecture cnn is trained by imitation only (SAC's critics read the graph, not "
                             "belief images): drop --sac-episodes, or train the attention network")
        if self.dagger_iterations > 0 and parse_planner_spec(self.teacher)[0] in ("drl", "cnn"):
            raise ValueError(f"--teacher {self.teacher!r}: the CNN learns from a planner's choices (e.g. utility, "
                             "hierarchical), not from a network's probabilities over another observation")
        if self.bc_loss != "cross_entropy":
            raise ValueError("--architecture cnn learns by --bc-loss cross_entropy (a planner teacher's labels)")

    def validate(self) -> None:
        self._validate_numbers()
        if not isinstance(self.architecture, str):
            raise ValueError(f"--architecture must be one of {', '.join(ARCHITECTURES)}, got {self.architecture!r}")
        check_net_overrides(self.net, self.architecture)
        self._validate_architecture()
        check_device(self.device)
        if self.profile not in PROFILES:
            raise ValueError(f"--profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        if self.critic not in ("ground_truth", "belief"):
            raise ValueError(f"--critic must be 'ground_truth' or 'belief', got {self.critic!r}")
        if self.bc_loss not in BC_LOSSES:
            raise ValueError(f"--bc-loss must be one of {', '.join(BC_LOSSES)}, got {self.bc_loss!r}")
        if self.motion is not None and self.motion not in (*MOTIONS, ENGINE_MOTION):
            raise ValueError(f"--motion must be one of {', '.join((*MOTIONS, ENGINE_MOTION))} or unset (the "
                             f"profile's default), got {self.motion!r}")
        self._validate_teacher()
        if not 0.0 <= self.rehearsal_fraction < 1.0:
            raise ValueError(f"--rehearsal-fraction must be in [0, 1), got {self.rehearsal_fraction}")
        for d in self.rehearsal_dirs():
            if not Path(d).is_dir():
                raise ValueError(f"--rehearsal-data {d!r} is not a directory; pass runs' dagger_data "
                                 "directories (e.g. runs/NAME/dagger_data), comma-separated")
        if self.eval_spec is not None:
            try:
                list_map_specs(self.eval_spec)
            except MapError as e:
                raise ValueError(f"--eval-spec {self.eval_spec!r}: {e}") from e
        if self.anchor_kl < 0:
            raise ValueError(f"--anchor-kl must be >= 0 (0 = no anchor), got {self.anchor_kl}")
        if self.anchor_kl > 0 and self.sac_episodes > 0 and not self.init_policy and self.dagger_iterations == 0:
            raise ValueError("--anchor-kl ties the actor to its warm start; give one (--init-policy or "
                             "--dagger-iterations), or leave --anchor-kl at 0")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch size {self.batch_size} exceeds the buffer size {self.buffer_size}")
