"""Where a training run starts from: on ``--resume`` the run's saved config, with only the
``RESUME_OVERRIDABLE`` fields taken from the flags (any other flag that would change it is
refused), and the actor's network shape, from the run's checkpoint, an ``--init-policy``
checkpoint (possibly widened by ``--net '{"input_dim": N}'``) or the flags. They read the config and
the checkpoints and write nothing; :class:`~deepexplore.rl.train.TrainingRun` loads the weights."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

from deepexplore.policy.checkpoint import POLICY_FORMAT, CheckpointError, checked_net_config, load_checkpoint
from deepexplore.policy.cnn import CNN_ARCHITECTURE, CNNConfig, is_cnn_config
from deepexplore.policy.network import NetConfig, widen_input
from deepexplore.rl.train_config import TrainConfig

log = logging.getLogger("deepexplore.train")

RESUME_OVERRIDABLE = ("max_hours", "workers", "address", "device", "dagger_iterations", "sac_episodes", "eval_minutes",
                      "checkpoint_minutes", "learner_threads", "eval_spec", "eval_maps", "snapshots")


def resumed_config(cfg: TrainConfig, saved: dict, overrides: set[str] | None, path: Path) -> TrainConfig:
    """The run's saved config, with the ``RESUME_OVERRIDABLE`` fields named in ``overrides``
    (default: all of them) taken from ``cfg``. A flag in ``overrides`` that resume cannot
    honour (any other field) is refused when its value differs from the saved one, instead of
    being ignored; a saved config with keys TrainConfig lacks is a CheckpointError."""
    if not isinstance(saved, dict):
        raise CheckpointError(f"checkpoint {path}: its config is a {type(saved).__name__}, not a dict; the file "
                              "is damaged: resume from a copy of the run")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(str(k) for k in set(saved) - known)
    if unknown:
        raise CheckpointError(f"checkpoint {path}: its config has keys this deepexplore does not know: "
                              f"{', '.join(unknown)} (written by another version, or damaged); resume it with "
                              "the version that wrote it, or start a new run with --init-policy RUN/policy.pt")
    try:
        resumed = TrainConfig(**saved)
    except TypeError as e:
        raise CheckpointError(f"checkpoint {path}: its config cannot be read ({e}); the file is damaged") from e
    fixed = sorted(n for n in (overrides or ()) if n not in RESUME_OVERRIDABLE and n in known
                   and getattr(cfg, n) != getattr(resumed, n))
    if fixed:
        flags = ", ".join(f"--{n.replace('_', '-')} (saved: {getattr(resumed, n)!r}, given: {getattr(cfg, n)!r})"
                          for n in fixed)
        raise ValueError(f"--resume keeps the run's saved settings, and these flags would change them: {flags}. "
                         f"Only {', '.join('--' + n.replace('_', '-') for n in RESUME_OVERRIDABLE)} may change on "
                         "resume; drop the others, or start a new run (--init-policy RUN/policy.pt to keep the "
                         "weights)")
    names = RESUME_OVERRIDABLE if overrides is None else [n for n in RESUME_OVERRIDABLE if n in overrides]
    for name in names:
        setattr(resumed, name, getattr(cfg, name))
    return resumed


def net_config_of(ckpt: dict, path, **changes) -> NetConfig | CNNConfig:
    """The checkpoint's network shape, or a CheckpointError naming what is wrong with it."""
    raw = checked_net_config(ckpt, path)
    try:
        if is_cnn_config(raw):
            return CNNConfig(**raw)
        return NetConfig(**{**raw, **changes})
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: net_config {raw} does not describe a network ({e})") from e


def actor_net_config(cfg: TrainConfig, ckpt: dict | None, ckpt_path: Path) -> tuple[NetConfig | CNNConfig, dict | None]:
    """The actor's shape, and the --init-policy checkpoint it starts from (if any); ``ckpt`` is
    the run's own checkpoint on resume, else None."""
    if ckpt is not None:
        # The shape the run was built with (from its --init-policy, possibly widened), not the
        # flags': a run started from a 5-feature model has no "net" settings of its own.
        return net_config_of(ckpt, ckpt_path, precision=cfg.precision), None
    if cfg.architecture == CNN_ARCHITECTURE:
        return _cnn_config(cfg)
    net_config = NetConfig(precision=cfg.precision, **cfg.net)  # checks --net even if replaced below
    if not cfg.init_policy:
        return net_config, None
    init = load_checkpoint(cfg.init_policy, POLICY_FORMAT)
    # The network's shape comes from the checkpoint; only the run's precision is kept, and
    # --net '{"input_dim": 5}' may widen its input (new features start with zero weight).
    saved = net_config_of(init, cfg.init_policy)
    init_dim = saved.input_dim
    clash = {k: v for k, v in cfg.net.items() if k not in ("input_dim", "precision")
             and getattr(saved, k) != v}
    if clash:
        raise ValueError(f"--net {json.dumps(clash)} conflicts with --init-policy {cfg.init_policy}: the "
                         f"network's shape comes from that checkpoint ({saved.to_dict()}), and only "
                         "--net '{\"input_dim\": N}' (widening its input) applies; drop the other --net "
                         "keys, or train that shape from scratch without --init-policy")
    input_dim = int(cfg.net.get("input_dim", init_dim))
    net_config = saved.with_(precision=cfg.precision, input_dim=input_dim)
    if input_dim != init_dim:
        init["policy"] = widen_input(init["policy"], input_dim)  # narrowing is refused there
        log.info("node embedding widened from %d to %d input features", init_dim, input_dim)
    return net_config, init


def _cnn_config(cfg: TrainConfig) -> tuple[CNNConfig, dict | None]:
    """The CNN's shape: from --net, or from its --init-policy checkpoint (which must be a CNN)."""
    if not cfg.init_policy:
        return CNNConfig(**cfg.net), None
    init = load_checkpoint(cfg.init_policy, POLICY_FORMAT)
    saved = checked_net_config(init, cfg.init_policy)
    if not is_cnn_config(saved):
        raise ValueError(f"--init-policy {cfg.init_policy} holds the attention network, and --architecture cnn "
                         "trains the CNN: start from a CNN checkpoint, or drop --architecture")
    if cfg.net and any(saved.get(k) != v for k, v in cfg.net.items()):
        raise ValueError(f"--net {json.dumps(cfg.net)} conflicts with --init-policy {cfg.init_policy} "
                         f"({saved}): the network's shape comes from that checkpoint; drop --net")
    return CNNConfig(**saved), init
