"""Issue 35 (round 2 of hostile inputs): planner settings without bounds, shipped names shadowed
by the working directory, unsafe pickles refused with the whole reason, and sizes refused from
the numbers before anything is allocated (those run in a child process under a memory cap)."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from _capped import run_capped
from deepexplore.maps import MapError, load_ros_map
from deepexplore.planners import make_planner
from deepexplore.policy.checkpoint import (
    MAX_NET_PARAMETERS,
    CheckpointError,
    load_checkpoint,
    load_policy,
    policy_checkpoint,
    resolve_policy_path,
    save_atomic,
)
from deepexplore.specs import SpecError


# ------------------------------------------------------------ planner settings
@pytest.mark.parametrize("spec, fragment", [
    ("utility:potential_scale=nan", "potential_scale must be a finite number >= 0"),
    ("utility:potential_scale=inf", "potential_scale must be a finite number >= 0"),
    ("utility:potential_scale=-1", "potential_scale must be a finite number >= 0"),
    ("utility:gain_scale=nan", "gain_scale must be a finite number >= 0"),
    ("utility:patience=0", "patience must be a whole number >= 1"),
    ("nbvp:max_samples=1000000000", "max_samples must be at most MAX_SAMPLES = 100,000"),
    ("dsvp:loop_count=1000000000", "loop_count must be at most MAX_LOOP_COUNT = 100,000"),
    ("tare-local:iterations=1000000000", "iterations must be at most MAX_ITERATIONS = 1,000"),
])
def test_planner_settings_out_of_range_are_refused(spec, fragment):
    with pytest.raises(ValueError, match=fragment):
        make_planner(spec)


def test_planner_settings_at_their_bounds_still_build():
    make_planner("utility:potential_scale=0,gain_scale=2.5,patience=1")
    make_planner("nbvp:max_samples=100000")
    make_planner("dsvp:loop_count=100000")
    make_planner("tare-local:iterations=1000")


def test_drl_threads_beyond_the_limit_name_the_limit_not_a_corrupted_checkpoint():
    """threads=100000 made torch fail inside the checkpoint load ("could not be read ...
    corrupted") or crash the process; run in a child, since before the fix it could segfault."""
    out = run_capped("""
        from deepexplore.planners import make_planner
        try:
            make_planner("drl:threads=100000")
        except ValueError as e:
            print("ERROR", e)
    """)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ERROR threads must be at most MAX_THREADS = 1024" in out.stdout, out.stdout + out.stderr[-2000:]
    assert "corrupted" not in out.stdout


@pytest.mark.parametrize("key, value", [("rarefaction", "no"), ("rarefaction", 0), ("keep_covered", "no"),
                                        ("greedy", "false")])
def test_drl_flags_given_as_truthy_strings_are_refused(key, value):
    with pytest.raises(ValueError, match=f"{key} must be true or false"):
        make_planner("drl", **{key: value})


def test_drl_flags_from_a_spec_are_typed():
    assert make_planner("drl:rarefaction=no").rarefaction is False
    with pytest.raises(SpecError, match="is not true or false"):
        make_planner("drl:rarefaction=maybe")


def test_drl_dense_refuses_to_be_rarefied():
    with pytest.raises(ValueError, match="rarefaction"):
        make_planner("drl-dense:rarefaction=True")


# ------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("kind", ["folder", "file"])
def test_a_file_or_folder_named_compact_does_not_shadow_the_shipped_model(tmp_path, monkeypatch, kind):
    monkeypatch.chdir(tmp_path)
    if kind == "folder":
        (tmp_path / "compact").mkdir()
    else:
        (tmp_path / "compact").write_bytes(b"not a model")
    shipped = resolve_policy_path(None).with_name("drl_compact.pt")
    assert resolve_policy_path("compact") == shipped
    planner = make_planner("drl:checkpoint=compact")
    assert planner.policy.cfg.embed_dim == 64  # the compact model (docs/models.md)
    # A path form reaches the local file (and is refused for what it is).
    with pytest.raises(CheckpointError, match="directory" if kind == "folder" else "could not be read"):
        load_policy("./compact")
    assert resolve_policy_path(Path("compact")) == Path("compact")


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("echo this should never run",))


@pytest.mark.parametrize("writer", ["torch", "pickle"])
def test_a_pickle_with_code_is_refused_with_the_whole_reason(tmp_path, capsys, writer):
    path = tmp_path / "evil.pt"
    if writer == "torch":
        torch.save({"format": "deepexplore-policy-v1", "policy": _RunsCode()}, path)
    else:
        path.write_bytes(pickle.dumps(_RunsCode(), protocol=4))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert "this should never run" not in capsys.readouterr().out
    assert "Weights only load failed" not in message  # torch's advice to load it unsafely is not passed on
    if writer == "torch":  # the global it blocked, named whole
        assert "refused" in message and "could run code" in message and "weights_only=True" in message
        assert "posix.system" in message or "os.system" in message
        assert message.rstrip().endswith("policy checkpoint")  # not cut mid-sentence
    else:  # a bare pickle: an instruction torch's reader does not take, named whole
        assert "could not be read (UnpicklingError: Unsupported operand 149)" in message


# ------------------------------------------------------------ size bounds (memory-capped)
def _policy_with(tmp_path: Path, name: str, **net) -> Path:
    cfg = {"input_dim": 4, "embed_dim": 16, "n_heads": 2, "n_layers": 1, "ff_dim": 32, "tanh_clip": 10.0,
           "precision": "fp32", **net}
    return save_atomic(policy_checkpoint(cfg, {}, {}), tmp_path / name)


def test_absurd_network_sizes_are_refused_before_allocation(tmp_path):
    """n_layers 10**6 took 23.5 GB before its timeout; under the cap a missed bound fails with a
    MemoryError in the child instead. Each refusal names the limit."""
    cases = {
        "layers.pt": ({"n_layers": 10**6}, "n_layers=1000000 is outside [1, 64] (MAX_NET_SIZES)"),
        "embed.pt": ({"embed_dim": 10**8, "n_heads": 2}, "embed_dim=100000000 is outside [1, 4096] (MAX_NET_SIZES)"),
        "total.pt": ({"n_layers": 64, "embed_dim": 4096, "n_heads": 8, "ff_dim": 16384},
                     f"exceed the limit of {MAX_NET_PARAMETERS:,} (MAX_NET_PARAMETERS)"),
    }
    for name, (net, _) in cases.items():
        _policy_with(tmp_path, name, **net)
    out = run_capped(f"""
        from deepexplore.policy.checkpoint import CheckpointError, load_policy
        for name in {sorted(cases)!r}:
            try:
                load_policy({str(tmp_path)!r} + "/" + name)
                print(name, "LOADED")
            except CheckpointError as e:
                print(name, "REFUSED", e)
    """)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    for name, (_, fragment) in cases.items():
        assert lines[name].startswith("REFUSED") and fragment in lines[name], (name, lines.get(name))


def test_train_net_flag_with_absurd_sizes_is_refused_before_allocation(tmp_path):
    out = run_capped(f"""
        import json, sys
        from deepexplore.cli import main
        sys.exit(main(["train", "--run-dir", {str(tmp_path / "run")!r}, "--workers", "0",
                       "--net", json.dumps({{"n_layers": 1000000}})]))
    """)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "--net" in out.stderr and "MAX_NET_SIZES" in out.stderr


def test_a_map_resolution_in_millimetres_is_refused_before_the_grid_is_built(tmp_path):
    """resolution: 50 (50 mm written as metres) took 6-7 GB and a MemoryError in plan and
    explore --profile large; refused from the YAML with the limit and the likely fix."""
    a = np.full((400, 400), 254, np.uint8)
    a[:2] = a[-2:] = 0
    a[:, :2] = a[:, -2:] = 0
    (tmp_path / "m.pgm").write_bytes(b"P5\n400 400\n255\n" + a.tobytes())
    yaml = tmp_path / "m.yaml"
    yaml.write_text("image: m.pgm\nresolution: 50\norigin: [0, 0, 0]\n")
    with pytest.raises(MapError, match=r"MAX_RESOLUTION = 2 m .*50 mm would be 0\.05"):
        load_ros_map(yaml)
    out = run_capped(f"""
        import sys
        from deepexplore.cli import main
        sys.exit(main(["plan", "--map", {str(yaml)!r}, "--pose", "5000,5000"]))
    """)
    assert out.returncode == 2 and "MAX_RESOLUTION" in out.stderr, (out.returncode, out.stderr[-2000:])
    yaml.write_text("image: m.pgm\nresolution: 2\norigin: [0, 0, 0]\n")
    assert load_ros_map(yaml).resolution == 2.0


def test_size_bounds_keep_the_shipped_models():
    for name in ("drl.pt", "drl_compact.pt"):
        ckpt = load_checkpoint(resolve_policy_path(None).with_name(name))
        load_policy(resolve_policy_path(None).with_name(name))
        assert json.dumps(ckpt["net_config"])


@pytest.mark.parametrize("bad", ["no", "false", 1, None])
def test_engine_return_to_start_must_be_a_boolean(bad):
    from deepexplore.online.engine import EngineConfig
    with pytest.raises(ValueError, match="return_to_start must be true or false"):
        EngineConfig(return_to_start=bad)
    assert EngineConfig(return_to_start=True).return_to_start is True


def test_a_sealed_start_is_refused_through_the_engine_as_in_the_simulator():
    """A start inside a closed 2 m box on a 20 m floor: every loop refuses it, none says
    "100 % success, 0 m"."""
    from deepexplore.config import LARGE
    from deepexplore.maps.gridmap import GridMap, MapError
    from deepexplore.online.closedloop import run_episode
    free = np.zeros((400, 400), dtype=bool)
    free[5:395, 5:395] = True
    free[180:222, 180:222] = False  # a 2.1 m box with 0.05 m cells...
    free[182:220, 182:220] = True  # ...hollow, with the start inside
    gridmap = GridMap(free, (200, 200), resolution=0.05, name="sealed")
    for motion in ("engine", "continuous"):
        with pytest.raises(MapError, match="sealed off"):
            run_episode(gridmap, make_planner("nearest"), LARGE, motion)
