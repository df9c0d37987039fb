"""Every hyper-parameter of a training run, named once, saved with the run, logged."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from deepexplore.config import PROFILES
from deepexplore.maps import MapError, list_map_specs
from deepexplore.planners import check_planner_motion, make_planner, parse_planner_spec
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


@dataclass
class TrainConfig:
    # --- run ---
    run_dir: str = "runs/drl"
    seed: int = 0
    maps: str = "generated"          # "generated" or a directory of maps
    holdout: int = 200               # last maps of a directory kept out of training (validation + test)
    profile: str = "small"
    workers: int = 2                 # Ray rollout actors; 0 = everything in this process
    address: str | None = None       # an existing Ray cluster ("auto" or host:port); None = local
    learner_threads: int = 1
    # Where the learner's networks and updates run ("cpu", "cuda", "cuda:1"); the rollout actors,
    # the evaluation and every saved file stay on the CPU, so a run may resume on another device.
    device: str = "cpu"
    precision: str = "auto"          # bf16 matmuls where the CPU has AMX, else fp32
    init_policy: str | None = None   # start the actor from this policy checkpoint (e.g. the shipped model)
    max_hours: float = 1.0           # wall-clock budget of this invocation (resume to continue)
    checkpoint_minutes: float = 5.0
    eval_minutes: float = 10.0
    eval_maps: int = 20              # validation maps (held out) for the greedy evaluation
    # A map set to evaluate on instead (e.g. "office:300-309"), played as `deepexplore benchmark`
    # plays it (the profile's motion). For stages whose training maps differ from the maps the
    # model is meant for: on small office floors the held-out floors' score stayed flat while
    # full-size floors got 20 % shorter.
    eval_spec: str | None = None
    # Keep the policy of every checkpoint as snapshots/policy-UPDATES.pt, to pick one later by
    # an evaluation the training loop does not run (each is ~6 MB).
    snapshots: bool = False
    # --- warm start by imitation (DAgger); 0 iterations = SAC only ---
    dagger_iterations: int = 0
    # A planner spec, e.g. "utility:potential_scale=1.0"; or a trained policy, "drl" (the shipped
    # model) or "drl:checkpoint=PATH,precision=fp32": then DAgger is distillation, the student
    # (`net`, from scratch unless init_policy) matching the teacher network's action
    # probabilities on the states the student visits (rl/rollout.py DaggerChooser).
    teacher: str = "oracle"
    dagger_episodes: int = 8         # episodes collected per iteration
    dagger_updates: int = 100        # actor updates per iteration
    dagger_beta0: float = 1.0        # teacher-driven share of steps in iteration 0 ...
    dagger_beta_decay: float = 0.7   # ... multiplied by this every iteration
    dagger_dataset: int = 40_000     # FIFO capacity, samples
    # Rehearsal: directories of earlier runs' DAgger shards (RUN/dagger_data, comma-separated);
    # this share of every imitation batch is drawn from their newest rehearsal_samples labels
    # (each), so a stage on new maps or another profile keeps what the model already does well.
    rehearsal_data: str | None = None
    rehearsal_fraction: float = 0.5
    rehearsal_samples: int = 40_000
    # Translate each imitation sample's node coordinates by a random offset that keeps them in
    # the small profile's map box ([0, 1] x [0, 0.75] in feature units): exploration does not
    # depend on where a floor lies, but a policy taught on small floors near the origin does.
    augment_shift: bool = False
    bc_lr: float = 1e-4
    # How soft targets are taught (rl/imitation.py): "cross_entropy", or "log_mse", the
    # regression of the logits on the targets' log-probabilities (their geometric mean where
    # the targets of one belief disagree, the risk-neutral choice for a rollout teacher's).
    bc_loss: str = "cross_entropy"
    bc_batch: int = 64
    dagger_max_steps: int = 200
    # --- SAC (paper §IV-C) ---
    sac_episodes: int = 0            # SAC episodes to run after the warm start (0 = none)
    critic: str = "ground_truth"     # "ground_truth" (privileged) or "belief" (ARiADNE ablation)
    batch_size: int = _SAC.batch_size
    buffer_size: int = _SAC.buffer_size
    learning_starts: int = _SAC.learning_starts
    actor_lr: float = _SAC.actor_lr
    critic_lr: float = _SAC.critic_lr
    alpha_lr: float = _SAC.alpha_lr
    gamma: float = _SAC.gamma
    # Critic targets over n decisions (1 = the paper's). With gamma = 1 and up to 128-decision
    # episodes, 1-step targets need far more updates than a CPU run makes to carry the
    # finishing reward back (see rl/buffer.py).
    n_step: int = 1
    episode_steps: int = 128
    updates_per_episode: int = _SAC.updates_per_episode
    target_update_every: int = _SAC.target_update_every
    target_entropy_scale: float = _SAC.target_entropy_scale   # target entropy = scale * log(K)
    # log of the initial temperature. The default (alpha = 0.135) flattened a warm-started policy
    # in ~100 updates (entropy 0.43 -> 2.9 of log 20 = 3.0: the critic's Q barely differs
    # between actions early on, so the entropy bonus dominates); fine-tuning wants it far lower.
    init_log_alpha: float = _SAC.init_log_alpha
    critic_warmup_updates: int = 0       # after a warm start: train critics with the actor frozen
    # c > 0 adds c * KL(pi || warm start) to the actor loss (rl/sac.py): improve the warm start
    # by the critics' Q in soft steps instead of following critics that rank actions roughly.
    anchor_kl: float = _SAC.anchor_kl
    grad_clip: float | None = _SAC.grad_clip  # None = the authors' norms (actor 100, critics 20000)
    bc_grad_clip: float = 10.0
    reward_distance_scale: float = 1 / 64
    reward_frontier_scale: float = 1 / 50
    reward_finish: float = 20.0
    net: dict = field(default_factory=dict)  # NetConfig overrides (embed_dim, n_layers, ...)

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
            check_planner_motion(self.teacher, PROFILES[self.profile].motion)

    def validate(self) -> None:
        check_device(self.device)
        if self.profile not in PROFILES:
            raise ValueError(f"--profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        if self.critic not in ("ground_truth", "belief"):
            raise ValueError(f"--critic must be 'ground_truth' or 'belief', got {self.critic!r}")
        if self.bc_loss not in BC_LOSSES:
            raise ValueError(f"--bc-loss must be one of {', '.join(BC_LOSSES)}, got {self.bc_loss!r}")
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")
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
        if self.n_step < 1:
            raise ValueError(f"--n-step must be >= 1, got {self.n_step}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch size {self.batch_size} exceeds the buffer size {self.buffer_size}")
