"""``deepexplore train``'s command line: one flag per ``TrainConfig`` field (its help written beside
the field), ``--config`` and ``--resume``, and the exit codes."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from deepexplore.rl.outcomes import TrainingDiverged, TrainingInterrupted, TrainingSaveFailed
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig, parse_net_flag
from deepexplore.specs import SpecError, parse_bool


def _flag_value(text: str) -> bool:
    """``parse_bool`` for argparse (its message, as an ArgumentTypeError)."""
    try:
        return parse_bool(text)
    except SpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="a config JSON (e.g. a run's config.json); flags override it")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
    for f in dataclasses.fields(TrainConfig):  # each field's help is its metadata (rl/train_config.py)
        flag = "--" + f.name.replace("_", "-")
        if f.name == "net":
            p.add_argument(flag, default=None, help=f.metadata["help"])
            continue
        kind = {"int": int, "float": float, "str": str, "str | None": str,
                "float | None": float, "bool": _flag_value}.get(str(f.type), str)
        default = "unset" if f.default is None else f.default
        p.add_argument(flag, type=kind, default=None, help=f"{f.metadata['help']} (default: {default})")


def config_from_args(args) -> tuple[TrainConfig, set[str]]:
    """The config from --config and flags, and the names of the flags actually given."""
    cfg = TrainConfig.load(args.config) if args.config else TrainConfig()
    given = set()
    for f in dataclasses.fields(TrainConfig):
        value = getattr(args, f.name, None)
        if value is not None:
            setattr(cfg, f.name, parse_net_flag(value) if f.name == "net" else value)
            given.add(f.name)
    return cfg, given


def main(args) -> int:
    command = "deepexplore train " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "deepexplore train"
    try:
        cfg, given = config_from_args(args)  # a missing --config or bad --net JSON is an error, not a traceback
        train(cfg, resume=args.resume, command=command, overrides=given)
    except (TrainingInterrupted, TrainingDiverged, TrainingSaveFailed) as e:
        print(f"{'' if isinstance(e, TrainingInterrupted) else 'error: '}{e}", file=sys.stderr)
        return e.exit_code
    except (ValueError, OSError) as e:  # CheckpointError, MapError, SpecError are ValueErrors
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
