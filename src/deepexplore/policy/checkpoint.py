"""Checkpoint formats: the one module that writes and reads model files.

Deployment (the ``drl`` planner, the CLI) and training both import this module. Four formats,
each a plain dict tagged with ``format``:

- ``deepexplore-policy-v1`` (:func:`policy_checkpoint`): a policy network's ``net_config``,
  its ``policy`` state dict and a ``meta`` dict (lineage, counters, command). The shipped models
  and ``runs/NAME/policy.pt`` are such files; ``net_config["architecture"] == "cnn"`` marks the
  CNN baseline's network (:func:`build_network`), any other the attention network.
- ``deepexplore-run-v1`` (:func:`run_checkpoint`): a whole training run (actor, learner,
  optimiser, counters, RNG states, config), for ``deepexplore train --resume``.
- ``deepexplore-buffer-v1``: a run's SAC replay buffer (``buffer.pt`` beside its checkpoint);
- ``deepexplore-dagger-shard-v1``: one DAgger iteration's labelled states (``dagger_data/``,
  written and read by ``rl/imitation.py``).

Files are written atomically (a crash leaves the previous file intact) and read with
``torch.load(weights_only=True)``, so a checkpoint can never run code; errors say what to do.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deepexplore.graph.belief_image import CANDIDATE_FEATURES, IMAGE_SIZE, MAX_CANDIDATES
from deepexplore.policy.batch import random_observation
from deepexplore.policy.cnn import CNNConfig, CNNPolicy, cnn_config_problems, is_cnn_config
from deepexplore.policy.network import NetConfig, PolicyNet

POLICY_FORMAT = "deepexplore-policy-v1"
RUN_FORMAT = "deepexplore-run-v1"
BUFFER_FORMAT = "deepexplore-buffer-v1"
SHARD_FORMAT = "deepexplore-dagger-shard-v1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, corrupted, of the wrong kind)."""


def remove_stale_temporaries(directory: str | os.PathLike) -> list[Path]:
    """Delete the temporary files that a process killed inside :func:`save_atomic` left in
    ``directory`` (``NAME.XXXXXX.tmp`` beside ``NAME``), and return them.

    Call it only where no other process is writing checkpoints into ``directory`` (a run
    being resumed): a killed save never renames its temporary, so nothing else cleans it up,
    and a replay buffer's can be large.
    """
    removed = []
    for tmp in Path(directory).glob("*.pt.*.tmp"):
        if tmp.is_file():
            tmp.unlink()
            removed.append(tmp)
    return removed


def _write_errno(directory: Path) -> int:
    """ENOSPC where the file system holding ``directory`` has no block left, else EIO."""
    try:
        return errno.ENOSPC if os.statvfs(directory).f_bavail == 0 else errno.EIO
    except OSError:
        return errno.EIO


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file beside ``path``, then rename over it.

    A crash mid-write leaves the previous checkpoint intact instead of a truncated file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make shared checkpoints unreadable to others
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, RuntimeError) and "write" in str(e):
            # torch.save reports a failed write (a full disk, a quota) as its stream writer's
            # RuntimeError: callers handle it as the OSError it is.
            raise OSError(_write_errno(path.parent), f"could not write {path}: {e}") from e
        raise
    return path


def load_checkpoint(path: str | os.PathLike, expected_format: str | None = None) -> dict:
    """Load a checkpoint safely (``weights_only=True``) and check its format tag."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory; pass the path of a .pt file in it, e.g. "
                              f"{path / 'policy.pt'} (a run directory holds checkpoint.pt, policy.pt and best.pt)")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass the path of a .pt file written by "
                              "`deepexplore train` (runs/NAME/checkpoint.pt or runs/NAME/policy.pt)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / foreign files
        weights_only = str(e).startswith("Weights only load failed")
        reason = _unsafe_reason(str(e)) if weights_only else ""
        if weights_only and "global" in reason.lower():  # a class or function: what a pickle runs code with
            raise CheckpointError(
                f"checkpoint {path} was refused: it is a pickle holding more than weights and plain data "
                f"({reason}), and loading it could run code; deepexplore reads checkpoints "
                "with torch.load(weights_only=True) only. Use a checkpoint written by deepexplore (runs/NAME/"
                "policy.pt, the shipped models), or, only if you trust where the file came from, load it "
                "yourself and save its weights as a policy checkpoint") from e
        # Some carry no message at all (an empty file gives an EOFError without one).
        first = reason or next(iter(str(e).splitlines()), "") or (
            "empty file" if path.stat().st_size == 0 else "no message")
        raise CheckpointError(
            f"checkpoint {path} could not be read ({type(e).__name__}: {first[:200]}); "
            "the file is corrupted or not a deepexplore checkpoint: re-download it or resume from an "
            "earlier checkpoint of the run") from e
    if not isinstance(obj, dict) or "format" not in obj:
        raise CheckpointError(f"checkpoint {path} is not a deepexplore checkpoint (no format tag)")
    if expected_format is not None and obj["format"] != expected_format:
        raise CheckpointError(f"checkpoint {path} has format {obj['format']!r}, expected {expected_format!r}")
    return obj


def _unsafe_reason(message: str) -> str:
    """What torch's weights-only unpickler refused, whole (its message wraps it in advice)."""
    skip = ("Weights only load failed", "Please file an issue", "Check the documentation of torch.load",
            "WeightsUnpickler error:")
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    reason = [ln for ln in lines if not ln.startswith(skip)]
    if not reason:  # the refusal on the same line as "WeightsUnpickler error:"
        reason = [ln.split("WeightsUnpickler error:", 1)[1].strip() for ln in lines if "WeightsUnpickler error:" in ln]
    text = " ".join(r for r in reason if r) or "an object torch's weights-only reader does not allow"
    return text[:1000]


def default_policy_path() -> Path:
    """The model shipped inside the package."""
    return Path(__file__).resolve().parents[1] / "checkpoints" / "drl.pt"


#: Other models shipped inside the package, by the name ``--checkpoint`` / ``drl:checkpoint=``
#: takes for them. ``compact``: 3 layers, d = 64 (215 k parameters, a third of the default's
#: forward time), distilled from the default model (its card: docs/models.md). ``cnn``: the
#: CNN baseline's network, the default of the ``cnn`` planner.
SHIPPED_MODELS = {"compact": "drl_compact.pt", "cnn": "cnn.pt"}


def resolve_policy_path(checkpoint: str | os.PathLike | None) -> Path:
    """The file of ``checkpoint``: a path, a name of :data:`SHIPPED_MODELS`, or None (the default).

    A shipped name written as a bare string always means the shipped model, even where a file or
    folder of that name lies in the working directory (which would otherwise decide, silently,
    what runs); write a path form (``./compact``, or a ``Path``) for such a local file."""
    if checkpoint is None:
        return default_policy_path()
    if isinstance(checkpoint, str) and checkpoint in SHIPPED_MODELS:
        return default_policy_path().with_name(SHIPPED_MODELS[checkpoint])
    return Path(checkpoint)


def policy_checkpoint(net_config: dict, policy_state: dict, meta: dict) -> dict:
    """A policy checkpoint (``POLICY_FORMAT``), ready for :func:`save_atomic`."""
    return {"format": POLICY_FORMAT, "net_config": net_config, "policy": policy_state, "meta": meta}


def run_checkpoint(*, config: dict, net_config: dict, actor: dict, learner: dict, bc_optimizer: dict,
                   counters: dict, rng: dict, meta: dict) -> dict:
    """A training-run checkpoint (``RUN_FORMAT``): everything ``train --resume`` restores."""
    return {"format": RUN_FORMAT, "config": config, "net_config": net_config, "actor": actor, "learner": learner,
            "bc_optimizer": bc_optimizer, "counters": counters, "rng": rng, "meta": meta}


_NET_FIELDS = tuple(f.name for f in dataclasses.fields(NetConfig))
# The type of each field's value, from its default (ints stay ints: a size of 1.5 is no size).
_NET_TYPES = {f.name: type(f.default) for f in dataclasses.fields(NetConfig)}


# Bounds on a network's sizes, checked from the numbers before anything is allocated: a damaged
# or hostile net_config (n_layers 10**6) would otherwise take all the memory there is. Far above
# the shipped models (6 layers, d = 128, 0.8 M parameters) and what a CPU run trains.
MAX_NET_SIZES = {"input_dim": 1024, "embed_dim": 4096, "n_heads": 256, "n_layers": 64, "ff_dim": 16384}
MAX_NET_PARAMETERS = 200_000_000  # 0.8 GB of fp32 weights


def net_parameters(sizes: dict) -> int:
    """About how many weights a network of these sizes has (encoder layers, embedding, decoder)."""
    f = {**NetConfig().to_dict(), **sizes}
    d, ff, layers, inp = int(f["embed_dim"]), int(f["ff_dim"]), int(f["n_layers"]), int(f["input_dim"])
    per_layer = 4 * d * d + 2 * d * ff + 9 * d + ff
    return layers * per_layer + inp * d + 8 * d * d + 2 * d * ff


def net_config_problems(raw: dict) -> list[str]:
    """What is wrong with ``raw`` as NetConfig keyword arguments (unknown keys, values of the
    wrong type, sizes below 1 or above ``MAX_NET_SIZES`` / ``MAX_NET_PARAMETERS``), each naming
    the limit; empty when it describes a network that may be built."""
    unknown = sorted(str(k) for k in set(raw) - set(_NET_FIELDS))
    if unknown:
        return [f"unknown keys {unknown}; known: {', '.join(_NET_FIELDS)}"]
    wrong = [f"{k}={v!r} (not a {_NET_TYPES[k].__name__})" for k, v in raw.items() if not _fits(v, _NET_TYPES[k])]
    if wrong:
        return wrong
    problems = []
    for k, limit in MAX_NET_SIZES.items():
        if k in raw and not 1 <= raw[k] <= limit:
            problems.append(f"{k}={raw[k]} is outside [1, {limit}] (MAX_NET_SIZES)")
    if "tanh_clip" in raw and not (np.isfinite(raw["tanh_clip"]) and raw["tanh_clip"] > 0):
        problems.append(f"tanh_clip={raw['tanh_clip']} must be a finite number > 0")
    if problems:
        return problems
    sizes = {**NetConfig().to_dict(), **raw}
    if sizes["embed_dim"] % sizes["n_heads"]:
        problems.append(f"embed_dim={sizes['embed_dim']} is not a multiple of n_heads={sizes['n_heads']}")
    n = net_parameters(sizes)
    if n > MAX_NET_PARAMETERS:
        problems.append(f"{n:,} parameters exceed the limit of {MAX_NET_PARAMETERS:,} (MAX_NET_PARAMETERS)")
    return problems


def _fits(value: Any, kind: type) -> bool:
    if isinstance(value, bool):
        return kind is bool
    return isinstance(value, (int, float)) if kind is float else isinstance(value, kind)


def checked_net_config(ckpt: dict, path: str | os.PathLike) -> dict:
    """The checkpoint's ``net_config`` (``NetConfig`` keyword arguments), checked: present, a
    dict, no key that ``NetConfig`` lacks and values of its fields' types; otherwise
    :class:`CheckpointError` naming the problem.

    Training (``--init-policy``, ``--resume``) and deployment read the network's shape here, so
    a damaged file is refused with its path instead of failing later inside the network.
    """
    if "net_config" not in ckpt:
        raise CheckpointError(f"checkpoint {path} has no net_config (the network's sizes); it was not written "
                              "by deepexplore or is damaged: use another checkpoint")
    raw = ckpt["net_config"]
    if not isinstance(raw, dict):
        raise CheckpointError(f"checkpoint {path}: net_config is a {type(raw).__name__} ({raw!r:.80}), not a dict "
                              f"of network sizes ({', '.join(_NET_FIELDS)}); the file is damaged")
    if is_cnn_config(raw):  # the CNN baseline's network (policy/cnn.py)
        problems = cnn_config_problems(raw)
        if problems:
            raise CheckpointError(f"checkpoint {path}: net_config of a CNN that is refused ({'; '.join(problems)}); "
                                  "the file is damaged or not a deepexplore model")
        return dict(raw)
    unknown = sorted(str(k) for k in set(raw) - set(_NET_FIELDS))
    if unknown:
        raise CheckpointError(f"checkpoint {path}: net_config has unknown keys {unknown}; known: "
                              f"{', '.join(_NET_FIELDS)} (written by a newer deepexplore, or damaged)")
    wrong = [f"{k}={v!r} (not a {_NET_TYPES[k].__name__})" for k, v in raw.items() if not _fits(v, _NET_TYPES[k])]
    if wrong:
        raise CheckpointError(f"checkpoint {path}: net_config {', '.join(wrong)} does not describe a network; "
                              "the file is damaged")
    problems = net_config_problems(raw)  # sizes, before any weight is allocated
    if problems:
        raise CheckpointError(f"checkpoint {path}: net_config asks for a network that is refused ("
                              f"{'; '.join(problems)}); the file is damaged or not a deepexplore model")
    return dict(raw)


def check_finite(state: dict, path: str | os.PathLike) -> None:
    """Refuse a state dict with a NaN or infinite weight: such a network's scores are
    meaningless, yet its argmax still names a slot, so a broken model would otherwise act."""
    for name, value in state.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise CheckpointError(f"checkpoint {path}: weight {name!r} has {bad} of {value.numel()} values that are "
                                  "NaN or infinite (a diverged or damaged model); use an earlier checkpoint")


def _probe(net: PolicyNet, path: Path) -> None:
    """One forward pass on a small synthetic graph: finite weights can still overflow."""
    obs = random_observation(np.random.default_rng(0), n_nodes=12, k=8)
    feats = np.zeros((obs.node_features.shape[0], net.cfg.input_dim), np.float32)
    width = min(net.cfg.input_dim, obs.node_features.shape[1])
    feats[:, :width] = obs.node_features[:, :width]
    tensors = {**obs.to_tensors(), "node_features": torch.from_numpy(feats).unsqueeze(0)}
    with torch.no_grad():
        logits = net(tensors)[0].float()
    valid = torch.from_numpy(np.asarray(obs.neighbor_mask[int(obs.current)], dtype=bool))
    if torch.isnan(logits).any() or not bool(torch.isfinite(logits[valid]).all()):
        raise CheckpointError(f"checkpoint {path}: the network's scores on a test graph are not finite "
                              f"({logits[valid][:4].tolist()} ...); the model is broken: use an earlier checkpoint")
    net.drop_inference_cache()  # packed for the probe's fp32 pass; the planner packs for its own precision


def load_weights(net: torch.nn.Module, state: Any, path: str | os.PathLike, key: str) -> None:
    """``net.load_state_dict(state)``, with a :class:`CheckpointError` naming the file and the
    checkpoint entry ``key`` when ``state`` is missing, not a state dict, or does not fit."""
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} has no {key!r} weights (found {type(state).__name__}); "
                              "the file is damaged")
    try:
        net.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path}: its {key!r} weights do not match the network ({e})") from e


def _probe_cnn(net: CNNPolicy, path: Path) -> None:
    """The CNN's forward pass on a blank observation with one candidate: finite scores or refused."""
    images = torch.zeros(1, 4, IMAGE_SIZE, IMAGE_SIZE, dtype=torch.uint8)
    mask = torch.zeros(1, MAX_CANDIDATES, dtype=torch.bool)
    mask[0, 0] = True
    obs = {"local": images, "global": images, "cand_local": torch.zeros(1, MAX_CANDIDATES, 2),
           "cand_global": torch.zeros(1, MAX_CANDIDATES, 2),
           "cand_features": torch.zeros(1, MAX_CANDIDATES, len(CANDIDATE_FEATURES)), "cand_mask": mask}
    with torch.no_grad():
        score = net(obs)[0, 0]
    if not bool(torch.isfinite(score)):
        raise CheckpointError(f"checkpoint {path}: the CNN's score on a test image is {float(score)}; the model "
                              "is broken: use an earlier checkpoint")


def build_network(net_cfg: dict) -> PolicyNet | CNNPolicy:
    """The policy network a (checked) net_config describes: the attention network, or the CNN
    where ``net_cfg["architecture"] == "cnn"``."""
    return CNNPolicy(CNNConfig(**net_cfg)) if is_cnn_config(net_cfg) else PolicyNet(NetConfig(**net_cfg))


def _build_policy(net_cfg: dict, state: Any, path: Path, key: str) -> PolicyNet | CNNPolicy:
    """The network of ``net_cfg`` with ``state`` loaded and checked (finite weights, finite scores)."""
    try:
        net = build_network(net_cfg)
    except (TypeError, ValueError, RuntimeError) as e:  # sizes of the wrong type or out of range
        raise CheckpointError(f"checkpoint {path}: net_config {net_cfg} does not describe a network ({e})") from e
    load_weights(net, state, path, key)
    check_finite(state, path)
    net.eval()
    if isinstance(net, CNNPolicy):
        _probe_cnn(net, path)
    else:
        _probe(net, path)
    return net


def load_policy(checkpoint: str | os.PathLike | None = None, architecture: str = "attention"
                ) -> tuple[PolicyNet | CNNPolicy, dict]:
    """A ``PolicyNet`` (eval mode) and its metadata from a policy or run checkpoint
    (default: the shipped model; ``"compact"``: the compact one, :data:`SHIPPED_MODELS`);
    with ``architecture="cnn"`` the CNN baseline's ``CNNPolicy`` (default: ``"cnn"``, the
    shipped one). A checkpoint of the other architecture is refused, naming the planner it is for.

    The model is checked before it is handed out: its ``net_config`` (:func:`checked_net_config`),
    finite weights (:func:`check_finite`) and finite scores on a small probe graph; any failure
    is a :class:`CheckpointError` naming the file.
    """
    if checkpoint is None and architecture == "cnn":
        checkpoint = "cnn"
    path = resolve_policy_path(checkpoint)
    if checkpoint in (None, "cnn") and not path.is_file():
        raise FileNotFoundError(f"no shipped model at {path}; train one with `deepexplore train` and pass "
                                "--checkpoint runs/NAME/policy.pt")
    ckpt = load_checkpoint(path)
    weights_key = {POLICY_FORMAT: "policy", RUN_FORMAT: "actor"}.get(ckpt["format"])
    if weights_key is None:
        raise CheckpointError(f"checkpoint {path} has unknown format {ckpt['format']!r}")
    if weights_key not in ckpt:
        raise CheckpointError(f"checkpoint {path} has no {weights_key!r} weights; the file is damaged")
    net_cfg = checked_net_config(ckpt, path)
    found = "cnn" if is_cnn_config(net_cfg) else "attention"
    if found != architecture:
        planner = "cnn" if found == "cnn" else "drl"
        raise CheckpointError(f"checkpoint {path} holds the {found} network, not the {architecture} one: run it with "
                              f"the {planner} planner ({planner}:checkpoint={path})")
    net = _build_policy(net_cfg, ckpt[weights_key], path, weights_key)
    meta = ckpt.get("meta", {})
    return net, meta if isinstance(meta, dict) else {}


def _load_same_networks(paths: list[str | os.PathLike], hint: str) -> list[dict]:
    cks = [load_checkpoint(p, POLICY_FORMAT) for p in paths]
    for p, c in zip(paths[1:], cks[1:], strict=True):
        if c["net_config"] != cks[0]["net_config"] or c["policy"].keys() != cks[0]["policy"].keys():
            raise CheckpointError(f"cannot combine {paths[0]} and {p}: their networks differ "
                                  f"({cks[0]['net_config']} vs {c['net_config']}); {hint}")
    return cks


def _weighted_policy(cks: list[dict], weights: list[float]) -> dict:
    """``sum_i w_i * weights_i / sum_i w_i`` of the floating-point tensors; integer buffers from the last."""
    first, total = cks[0]["policy"], float(sum(weights))
    return {k: (sum(w * c["policy"][k].float() for w, c in zip(weights, cks, strict=True)) / total).to(first[k].dtype)
            if first[k].is_floating_point() else cks[-1]["policy"][k] for k in first}


def blend_policies(base: str | os.PathLike, finetuned: str | os.PathLike, alpha: float,
                   out: str | os.PathLike) -> Path:
    """Write ``(1 - alpha) * base + alpha * finetuned`` (weight interpolation, "WiSE-FT") as a
    policy checkpoint and return its path.

    ``finetuned`` must be a fine-tuning of ``base`` (same network shape): a stage on new maps
    or another profile forgets some of the old skill, and the blend trades part of the new
    skill for it back (the shipped model is such a blend, see docs/results.md). Both lineages
    and ``alpha`` go into the new checkpoint's ``meta``.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    a, b = _load_same_networks([base, finetuned], "blend a model with its own fine-tuning")
    meta = {"wise_ft": {"alpha": alpha, "base": str(base), "base_meta": a.get("meta", {}),
                        "finetuned": str(finetuned), "finetuned_meta": b.get("meta", {})}}
    return save_atomic(policy_checkpoint(b["net_config"], _weighted_policy([a, b], [1.0 - alpha, alpha]), meta), out)


def average_policies(paths: list[str | os.PathLike], out: str | os.PathLike) -> Path:
    """Write the uniform weight average of policy checkpoints (stochastic weight averaging)
    and return its path.

    The checkpoints should be snapshots of one training run (``--snapshots true``) some
    updates apart: single snapshots of an imitation stage scatter by several per cent in mean
    path, and their average is better than most of them (the shipped model is such an average,
    see docs/training.md). Every source's path and counters go into ``meta``.
    """
    if len(paths) < 2:
        raise ValueError(f"average_policies needs at least two checkpoints, got {len(paths)}")
    cks = _load_same_networks(list(paths), "average snapshots of one training run")
    meta = {"average_of": [str(p) for p in paths],
            "sources_meta": [{"counters": c.get("meta", {}).get("counters"),
                              "init_policy": c.get("meta", {}).get("init_policy")}
                             for c in cks]}
    return save_atomic(policy_checkpoint(cks[0]["net_config"], _weighted_policy(cks, [1.0] * len(cks)), meta), out)
