"""Training life-cycle: DAgger and SAC phases, Ray workers, resume, checkpoints, the DRL planner."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deepexplore.cli import main as cli_main
from deepexplore.maps import generate_dungeon
from deepexplore.planners import make_planner
from deepexplore.policy.checkpoint import CheckpointError, load_checkpoint, save_atomic
from deepexplore.rl.command import add_train_arguments
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig
from deepexplore.sim import Explorer
from deepexplore.sim.episode import run_discrete_episode

TINY_NET = {"n_layers": 1, "embed_dim": 16, "n_heads": 2, "ff_dim": 32}


def tiny_config(tmp_path, **kw) -> TrainConfig:
    base = dict(run_dir=str(tmp_path / "run"), workers=0, eval_maps=1, max_hours=0.2, episode_steps=12,
                learning_starts=20, batch_size=4, buffer_size=200, updates_per_episode=2, net=TINY_NET,
                dagger_episodes=1, dagger_updates=2, dagger_max_steps=15, bc_batch=4, precision="fp32")
    base.update(kw)
    return TrainConfig(**base)


def test_sac_phase_updates_and_checkpoints(tmp_path):
    run = train(tiny_config(tmp_path, sac_episodes=3))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["sac_episodes"] == 3
    assert ckpt["counters"]["sac_updates"] == 2 * 2  # learning starts after 20 steps = 2 episodes
    assert json.loads((run / "config.json").read_text())["sac_episodes"] == 3
    assert (run / "buffer.pt").is_file() and (run / "policy.pt").is_file()
    assert any((run / "tb").iterdir())


def test_a_run_directory_linked_to_storage_not_made_yet(tmp_path):
    link = tmp_path / "run"
    link.symlink_to(tmp_path / "storage" / "run3")
    train(tiny_config(tmp_path, sac_episodes=1))
    assert (tmp_path / "storage" / "run3" / "checkpoint.pt").is_file()


def test_resume_continues_counters_and_weights(tmp_path):
    run = train(tiny_config(tmp_path, sac_episodes=3))
    first = load_checkpoint(run / "checkpoint.pt")
    with pytest.raises(SystemExit, match="--resume"):
        train(tiny_config(tmp_path, sac_episodes=3))  # refuses to overwrite a run
    # A save killed mid-write leaves its temporary behind; the resumed run removes it.
    stale = run / "buffer.pt.k1ll3d.tmp"
    stale.write_bytes(b"half a buffer")
    run = train(tiny_config(tmp_path, sac_episodes=5), resume=True)
    assert not stale.exists()
    second = load_checkpoint(run / "checkpoint.pt")
    assert second["counters"]["sac_episodes"] == 5
    assert second["counters"]["sac_updates"] == first["counters"]["sac_updates"] + 2 * 2
    assert second["learner"]["updates"] == second["counters"]["sac_updates"]
    # The buffer came back: 5 episodes of 12 steps fit in 200.
    assert len(load_checkpoint(run / "buffer.pt")["buffer"]["action"]) == 5 * 12


def test_resume_restores_exact_state(tmp_path):
    """Resuming with no further work leaves weights, optimiser and counters as saved."""
    run = train(tiny_config(tmp_path, sac_episodes=3))
    before = load_checkpoint(run / "checkpoint.pt")
    train(tiny_config(tmp_path, sac_episodes=3), resume=True)
    after = load_checkpoint(run / "checkpoint.pt")
    for k, v in before["actor"].items():
        assert torch.equal(v, after["actor"][k]), k
    assert before["counters"]["sac_updates"] == after["counters"]["sac_updates"]
    assert before["rng"]["numpy"] == after["rng"]["numpy"]


def test_dagger_phase_learns_teacher_labels(tmp_path):
    run = train(tiny_config(tmp_path, dagger_iterations=2, teacher="nearest"))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["dagger_iterations"] == 2
    assert ckpt["counters"]["bc_updates"] == 4
    assert sorted(f.name for f in (run / "dagger_data").iterdir()) == ["iter-00000.pt", "iter-00001.pt"]


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_distillation_from_a_policy_teacher(tmp_path):
    """teacher="drl:checkpoint=..." distils that policy into a student of another size: every
    decision the student meets is labelled with the teacher's probabilities on the student's own
    observation (stay and invalid slots at 0, the label their argmax), and the shards keep them
    for a resume. (That the loss moves a student to the probabilities: tests/test_imitation.py.)"""
    from deepexplore.graph.observation import OBS_KEYS
    from deepexplore.policy.batch import collate
    from deepexplore.policy.checkpoint import load_policy
    from deepexplore.rl.imitation import read_shard

    teacher_run = train(tiny_config(tmp_path / "t", dagger_iterations=2, teacher="nearest"))
    teacher_path = teacher_run / "policy.pt"
    spec = f"drl:checkpoint={teacher_path},precision=fp32"
    student_net = {"n_layers": 1, "embed_dim": 8, "n_heads": 2, "ff_dim": 16}
    kw = dict(teacher=spec, net=student_net, dagger_updates=20, bc_lr=3e-3, dagger_beta0=0.5)
    run = train(tiny_config(tmp_path / "s", dagger_iterations=2, **kw))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["net_config"]["embed_dim"] == 8 and ckpt["meta"]["teacher"] == spec
    teacher, _ = load_policy(teacher_path)
    samples = read_shard(run / "dagger_data" / "iter-00001.pt")
    assert samples and all(len(s) == 3 for s in samples)
    for obs, label, probs in samples[:5]:
        cur = int(obs["current"])
        with torch.inference_mode():
            logits = teacher(collate([obs], OBS_KEYS))[0]
        stay = obs["neighbors"][cur] == cur
        logits = logits.masked_fill(torch.from_numpy(stay), float("-inf"))
        np.testing.assert_allclose(probs, torch.softmax(logits, -1).numpy(), atol=1e-5)
        assert label == int(np.argmax(probs)) and probs.sum() == pytest.approx(1.0, abs=1e-5)
        assert not probs[stay | ~obs["neighbor_mask"][cur]].any()
    run = train(tiny_config(tmp_path / "s", dagger_iterations=3, **kw), resume=True)
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["dagger_iterations"] == 3


def test_dagger_resume_gets_its_dataset_back(tmp_path, caplog):
    run = train(tiny_config(tmp_path, dagger_iterations=2, teacher="nearest"))
    collected = load_checkpoint(run / "checkpoint.pt")["counters"]["env_steps"]
    with caplog.at_level("INFO"):
        train(tiny_config(tmp_path, dagger_iterations=3, teacher="nearest"), resume=True)
    # Every step of the two first iterations was a labelled sample (capacity 40000).
    assert f"DAgger dataset: {collected} samples restored" in caplog.text


@pytest.mark.slow
def test_two_ray_workers_smoke(tmp_path):
    pytest.importorskip("ray")
    run = train(tiny_config(tmp_path, sac_episodes=4, workers=2))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["sac_episodes"] == 4
    assert ckpt["counters"]["env_steps"] > 0


def test_corrupted_checkpoint_gives_clear_error(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"\x80\x02 this is not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    save_atomic({"no": "format"}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a deepexplore checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temporaries


def test_truncated_checkpoint_is_rejected_by_planner_and_cli(tmp_path, capsys):
    run = train(tiny_config(tmp_path, sac_episodes=1))
    data = (run / "policy.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        make_planner("drl", checkpoint=tmp_path / "cut.pt")
    code = cli_main(["explore", "--planner", "drl", "--checkpoint", str(tmp_path / "cut.pt"), "--map", "generated:1"])
    assert code == 2
    assert "corrupted" in capsys.readouterr().err


def test_drl_planner_from_checkpoint_moves_validly(tmp_path):
    run = train(tiny_config(tmp_path, sac_episodes=1))
    planner = make_planner("drl", checkpoint=run / "policy.pt")
    sim = Explorer(generate_dungeon(3))
    res = run_discrete_episode(sim, planner, max_steps=30)  # move_to raises on an invalid waypoint
    assert res.steps > 0 and res.distance_cells > 0
    # the no-stay rule: the robot never "moves" to its own node
    assert all(a != b for a, b in zip(res.trajectory, res.trajectory[1:], strict=False))


def test_config_rejects_bad_values(tmp_path):
    with pytest.raises(ValueError, match="critic"):
        tiny_config(tmp_path, critic="oracle").validate()
    with pytest.raises(ValueError, match="batch size"):
        tiny_config(tmp_path, batch_size=500, buffer_size=100).validate()
    with pytest.raises(ValueError, match="--n-step must be >= 1"):
        tiny_config(tmp_path, n_step=0).validate()
    with pytest.raises(ValueError, match="not a torch device"):
        tiny_config(tmp_path, device="banana").validate()
    with pytest.raises(ValueError, match="runs on cpu or cuda"):
        tiny_config(tmp_path, device="meta").validate()
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU is usable here.*--device cpu"):
            tiny_config(tmp_path, device="cuda").validate()
    with pytest.raises(ValueError, match="--bc-loss must be one of"):
        tiny_config(tmp_path, bc_loss="mse").validate()
    with pytest.raises(ValueError, match="gives labels only"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="utility", bc_loss="log_mse").validate()
    tiny_config(tmp_path, dagger_iterations=1, teacher="drl:checkpoint=compact", bc_loss="log_mse").validate()
    with pytest.raises(ValueError, match="--anchor-kl must be >= 0"):
        tiny_config(tmp_path, anchor_kl=-1.0).validate()
    with pytest.raises(ValueError, match="ties the actor to its warm start"):
        tiny_config(tmp_path, anchor_kl=1.0, sac_episodes=5, init_policy=None, dagger_iterations=0).validate()
    with pytest.raises(ValueError, match="no setting bogus"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="utility:bogus=1").validate()
    with pytest.raises(ValueError, match="a policy teacher is 'drl'"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="drl-dense").validate()
    with pytest.raises(ValueError, match="does not exist"):
        tiny_config(tmp_path, dagger_iterations=1, teacher=f"drl:checkpoint={tmp_path / 'none.pt'}").validate()
    tiny_config(tmp_path, dagger_iterations=1, teacher="utility:potential_scale=1.0").validate()
    with pytest.raises(ValueError, match="--profile must be one of small, large"):
        tiny_config(tmp_path, profile="huge").validate()
    # The rollout teacher steps copies of the discrete simulator on the true map: refused
    # through the robot engine (the large profile's default motion), which has no ground truth,
    # and in continuous motion, before any episode; accepted at the small profile.
    with pytest.raises(ValueError, match="reads the ground truth.*--motion continuous"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="rollout", profile="large").validate()
    with pytest.raises(ValueError, match="only in discrete motion.*another planner"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="rollout", profile="large", motion="continuous").validate()
    with pytest.raises(ValueError, match="reads the ground truth"):
        tiny_config(tmp_path, dagger_iterations=1, teacher="oracle", profile="large").validate()
    tiny_config(tmp_path, dagger_iterations=1, teacher="rollout").validate()
    tiny_config(tmp_path, dagger_iterations=1, teacher="rollout", profile="large", motion="discrete").validate()
    with pytest.raises(ValueError, match="--motion must be one of discrete, continuous, engine"):
        tiny_config(tmp_path, motion="teleport").validate()
    (tmp_path / "c.json").write_text(json.dumps({"bogus_key": 1}))
    with pytest.raises(ValueError, match="unknown keys"):
        TrainConfig.load(tmp_path / "c.json")


def test_learning_curve_from_tensorboard_logs(tmp_path):
    from PIL import Image

    from deepexplore.rl.curves import plot_learning_curve, read_scalars
    run = train(tiny_config(tmp_path, sac_episodes=1))
    pts = read_scalars(run, "eval/distance_vs_hours")
    assert len(pts) == 1 and pts[0][1] > 0
    plot_learning_curve([run], tmp_path / "curve.png")
    assert Image.open(tmp_path / "curve.png").size[0] > 100
    # Against updates, with reference lines, through the module's command line.
    from deepexplore.rl.curves import main as curves_main
    assert read_scalars(run, "eval/distance")[0][0] == 0  # one 12-step episode: no update before 20 steps
    assert curves_main([str(run), "--x", "updates", "--reference", "warm start=12.5",
                        "--out", str(tmp_path / "upd.png")]) == 0
    assert Image.open(tmp_path / "upd.png").size[0] > 100
    with pytest.raises(SystemExit):
        curves_main([str(run), "--reference", "no-number", "--out", str(tmp_path / "x.png")])


class _GreedyUtilityPolicy(torch.nn.Module):
    """A myopic policy: the neighbour with the most utility, else the lowest index.

    Once no neighbour has utility it oscillates between two nodes forever -- the failure the
    loop guard exists for.
    """

    def forward(self, obs):
        b = torch.arange(obs["current"].numel())
        cur = obs["current"].reshape(-1)
        nbr = obs["neighbors"][b, cur]
        utility = obs["node_features"][b[:, None], nbr, 2]
        logits = 10 * utility - 1e-3 * nbr.float()
        return logits.masked_fill(~obs["neighbor_mask"][b, cur], float("-inf"))


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_drl_loop_guard_rescues_a_looping_policy():
    from deepexplore.planners.drl import DRLPlanner
    planner = DRLPlanner.from_policy(_GreedyUtilityPolicy())
    sim = Explorer(generate_dungeon(4))
    res = run_discrete_episode(sim, planner)
    assert res.success and planner.guard_fired > 0

    class Unguarded(DRLPlanner):  # the same policy with no rescue to fall back on never finishes
        def _start_rescue(self, sim):
            return None

    bare = Unguarded.from_policy(_GreedyUtilityPolicy())
    stuck = run_discrete_episode(sim, bare)
    # At each loop it hands back None instead of repeating the loop; the episode core's decision
    # path then lays the rescue's anchors and asks it again (sim.stepper.decide), it fires its
    # guard once more, and the robot takes one step towards the anchored frontier, which this
    # policy undoes.
    assert not stuck.success and stuck.end_reason == "max_steps"
    assert stuck.rescues == stuck.fallback_decisions > 1 and bare.guard_fired == 2 * stuck.rescues


def test_drl_loop_guard_on_the_sparse_graph_in_the_discrete_sim():
    """On the rarefied graph the discrete sim walks to a far waypoint edge by edge; the loop
    test must look at the waypoint (where the next decision is made), not the first edge."""
    from deepexplore.config import LARGE
    from deepexplore.maps import load_map
    from deepexplore.planners.drl import DRLPlanner

    class LowestIndex(torch.nn.Module):  # shuttles between the graph's first two nodes
        def forward(self, obs):
            b = torch.arange(obs["current"].numel())
            nbr = obs["neighbors"][b, obs["current"].reshape(-1)]
            return (-nbr.float()).masked_fill(~obs["neighbor_mask"][b, obs["current"].reshape(-1)], float("-inf"))

    sim = Explorer(load_map("office:1003:width_m=50,height_m=40"), LARGE)
    planner = DRLPlanner.from_policy(LowestIndex(), rarefaction=True)
    res = run_discrete_episode(sim, planner, max_steps=1500)
    assert res.success and planner.guard_fired > 0


def test_shipped_model_loads_and_explores():
    from deepexplore.planners.drl import DRLPlanner
    from deepexplore.policy.checkpoint import POLICY_FORMAT, default_policy_path
    ckpt = load_checkpoint(default_policy_path(), POLICY_FORMAT)
    for key in ("command", "data", "training_seconds", "git_revision"):
        assert key in ckpt["meta"], key
    planner = DRLPlanner()  # the default checkpoint
    res = run_discrete_episode(Explorer(generate_dungeon(11)), planner)
    assert res.success


def test_explore_defaults_to_the_shipped_model(capsys):
    assert cli_main(["explore", "--map", "generated:2"]) == 0
    assert "planner       drl" in capsys.readouterr().out


def test_cli_resume_keeps_saved_budgets_unless_given(tmp_path):
    run_dir = tmp_path / "run"
    common = ["train", "--run-dir", str(run_dir), "--workers", "0", "--eval-maps", "1", "--episode-steps", "12",
              "--learning-starts", "20", "--batch-size", "4", "--buffer-size", "200", "--updates-per-episode", "1",
              "--precision", "fp32", "--net", json.dumps(TINY_NET)]
    assert cli_main(common + ["--sac-episodes", "2"]) == 0
    # --resume without --sac-episodes keeps the saved budget (2): nothing more to do.
    assert cli_main(["train", "--run-dir", str(run_dir), "--resume"]) == 0
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["sac_episodes"] == 2
    assert cli_main(["train", "--run-dir", str(run_dir), "--resume", "--sac-episodes", "3"]) == 0
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["sac_episodes"] == 3


def test_init_policy_starts_the_actor_from_a_checkpoint(tmp_path):
    first = train(tiny_config(tmp_path / "a", dagger_iterations=1, teacher="nearest"))
    src = load_checkpoint(first / "policy.pt")
    # No work in the second run: its saved actor must be exactly the initial one.
    second = train(tiny_config(tmp_path / "b", init_policy=str(first / "policy.pt")))
    got = load_checkpoint(second / "policy.pt")
    assert got["meta"]["init_policy"]["path"] == str(first / "policy.pt")
    assert got["meta"]["init_policy"]["meta"]["counters"]["dagger_iterations"] == 1
    for k, v in src["policy"].items():
        assert torch.equal(v, got["policy"][k]), k
    # The learning curve of the second run starts where the first one's training ended.
    from deepexplore.rl.curves import lineage_seconds
    assert lineage_seconds(second) == pytest.approx(src["meta"]["training_seconds"])
    assert lineage_seconds(first) == 0.0
    with pytest.raises(ValueError, match="does not exist"):
        train(tiny_config(tmp_path / "c", init_policy=str(tmp_path / "missing.pt")))


@pytest.mark.slow
def test_anchored_sac_from_a_warm_start_keeps_the_warm_start_across_a_resume(tmp_path):
    first = train(tiny_config(tmp_path / "a", dagger_iterations=1, teacher="nearest"))
    warm = load_checkpoint(first / "policy.pt")["policy"]
    kw = dict(init_policy=str(first / "policy.pt"), anchor_kl=1.0, actor_lr=1e-2)
    run = train(tiny_config(tmp_path / "b", sac_episodes=3, **kw))
    run = train(tiny_config(tmp_path / "b", sac_episodes=5, **kw), resume=True)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["sac_updates"] == 4 * 2
    anchor, actor = ckpt["learner"]["anchor"], ckpt["learner"]["actor"]
    assert all(torch.equal(anchor[k], v) for k, v in warm.items())  # the warm start, not the resumed actor
    assert any(not torch.equal(actor[k], v) for k, v in warm.items())  # while the actor has moved


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_init_policy_widened_to_the_path_distance_feature(tmp_path):
    first = train(tiny_config(tmp_path / "a", dagger_iterations=1, teacher="nearest"))
    src = load_checkpoint(first / "policy.pt")
    assert src["net_config"]["input_dim"] == 4
    # Widened and trained (DAgger, then SAC with the 4-feature ground-truth critic) without errors.
    second = train(tiny_config(tmp_path / "b", init_policy=str(first / "policy.pt"), net={"input_dim": 5},
                               dagger_iterations=1, teacher="nearest", sac_episodes=3))
    got = load_checkpoint(second / "policy.pt")
    assert got["net_config"]["input_dim"] == 5 and got["policy"]["encoder.embed.weight"].shape[1] == 5
    assert load_checkpoint(second / "checkpoint.pt")["counters"]["sac_updates"] > 0
    # With no training the widened model decides exactly as the one it came from.
    third = train(tiny_config(tmp_path / "c", init_policy=str(first / "policy.pt"), net={"input_dim": 5}))
    old, new = make_planner("drl", checkpoint=first / "policy.pt"), make_planner("drl", checkpoint=third / "policy.pt")
    assert new.policy.cfg.input_dim == 5
    a = run_discrete_episode(Explorer(generate_dungeon(2)), old)
    b = run_discrete_episode(Explorer(generate_dungeon(2)), new)
    assert a.distance_cells == b.distance_cells and a.steps == b.steps
    with pytest.raises(ValueError, match="cannot narrow the node embedding from 5 to 4"):
        train(tiny_config(tmp_path / "d", init_policy=str(third / "policy.pt"), net={"input_dim": 4}))


def test_resume_of_a_run_started_from_a_policy_keeps_its_shape(tmp_path):
    """A run started with --init-policy and no --net takes the policy's shape; so must its resume."""
    first = train(tiny_config(tmp_path / "a", dagger_iterations=1, teacher="nearest"))
    kw = dict(init_policy=str(first / "policy.pt"), net={}, teacher="nearest")
    run = train(tiny_config(tmp_path / "b", dagger_iterations=1, **kw))
    run = train(tiny_config(tmp_path / "b", dagger_iterations=2, **kw), resume=True)
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["dagger_iterations"] == 2
    assert ckpt["net_config"]["embed_dim"] == TINY_NET["embed_dim"]
    assert load_checkpoint(run / "policy.pt")["policy"]["encoder.embed.weight"].shape == (TINY_NET["embed_dim"], 4)


def test_save_atomic_writes_readable_files_and_leaves_no_temporaries(tmp_path):
    import os
    import stat
    path = save_atomic({"format": "x", "a": torch.ones(2)}, tmp_path / "c.pt")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]
    assert torch.equal(load_checkpoint(path)["a"], torch.ones(2))


def test_dagger_on_the_sparse_graph_of_the_large_profile(tmp_path):
    """With a rarefying profile, DAgger labels the policy's own observation (the sparse graph)
    and drives to sparse waypoints through the robot engine (the large profile's default
    motion, what ships), as the drl planner does."""
    from deepexplore.config import LARGE
    from deepexplore.online.closedloop import run_episode
    from deepexplore.policy.network import NetConfig
    from deepexplore.rl.mappool import MapPool
    from deepexplore.rl.workers import RolloutWorker
    pool = MapPool("office:1003:width_m=50,height_m=40", holdout=0)
    torch.manual_seed(0)  # the untrained policy acts where the teacher gives no label
    worker = RolloutWorker(pool, LARGE, NetConfig(precision="fp32", **TINY_NET).to_dict(), "hierarchical",
                           seed=0, max_steps=1500)
    ep = worker.dagger_episode(beta=1.0)  # the teacher's labels drive
    teacher = run_episode(pool.sample(np.random.default_rng(0)), make_planner("hierarchical"), LARGE)
    assert teacher.loop == "engine"
    assert ep["success"] and ep["samples"]
    # Executed on the sparse graph, with the planner's commitment to each sparse waypoint, the
    # teacher's labels drive 1.47 times the teacher's own path on this floor through the engine
    # (hierarchical's choice is not what the sparse graph can express, docs/training.md).
    assert ep["distance"] <= 1.6 * teacher.distance_m
    for obs, label in ep["samples"]:
        cur = int(obs["current"])
        assert obs["neighbor_mask"][cur, label] and obs["neighbors"][cur, label] != cur
    # Several replanning ticks per decision: the planner keeps its sparse waypoint until reached.
    assert ep["steps"] > 1.5 * len(ep["samples"])


@pytest.mark.slow
def test_rehearsal_run_mixes_profiles(tmp_path):
    """A large-profile DAgger stage that rehearses a small-profile run's labels trains on both."""
    small = train(tiny_config(tmp_path / "a", dagger_iterations=1, teacher="nearest"))
    assert any((small / "dagger_data").iterdir())
    run = train(tiny_config(tmp_path / "b", profile="large", maps="office:1000-1003:width_m=50,height_m=40",
                            holdout=2, dagger_iterations=1, teacher="nearest", dagger_max_steps=60,
                            rehearsal_data=str(small / "dagger_data"), rehearsal_fraction=0.5))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["counters"]["bc_updates"] == 2 and ckpt["config"]["rehearsal_data"] == str(small / "dagger_data")
    # The same from the command line, rehearsing two runs, with translated samples.
    data = f"{small / 'dagger_data'},{run / 'dagger_data'}"
    assert cli_main(["train", "--run-dir", str(tmp_path / "c"), "--workers", "0", "--eval-maps", "1",
                     "--profile", "large", "--maps", "office:1000-1003:width_m=50,height_m=40", "--holdout", "2",
                     "--dagger-iterations", "1", "--dagger-episodes", "1", "--dagger-updates", "2",
                     "--dagger-max-steps", "40", "--bc-batch", "4", "--teacher", "nearest",
                     "--net", json.dumps(TINY_NET),
                     "--rehearsal-data", data, "--augment-shift", "true", "--precision", "fp32"]) == 0
    saved = json.loads((tmp_path / "c" / "config.json").read_text())
    assert saved["augment_shift"] is True and saved["rehearsal_data"] == data
    with pytest.raises(SystemExit):
        cli_main(["train", "--run-dir", str(tmp_path / "d"), "--augment-shift", "maybe"])
    with pytest.raises(ValueError, match="--rehearsal-fraction"):
        tiny_config(tmp_path, rehearsal_fraction=1.0).validate()
    with pytest.raises(ValueError, match="not a directory"):
        tiny_config(tmp_path, rehearsal_data=str(tmp_path / "none")).validate()


def test_blend_policies_interpolates_weights_and_keeps_lineage(tmp_path):
    from deepexplore.policy.checkpoint import POLICY_FORMAT, blend_policies
    from deepexplore.policy.network import NetConfig, PolicyNet
    cfg = NetConfig(precision="fp32", **TINY_NET)
    nets = []
    for seed, name in ((0, "a.pt"), (1, "b.pt")):
        torch.manual_seed(seed)
        net = PolicyNet(cfg)
        save_atomic({"format": POLICY_FORMAT, "net_config": cfg.to_dict(), "policy": net.state_dict(),
                     "meta": {"name": name}}, tmp_path / name)
        nets.append(net.state_dict())
    out = blend_policies(tmp_path / "a.pt", tmp_path / "b.pt", 0.75, tmp_path / "c.pt")
    c = load_checkpoint(out, POLICY_FORMAT)
    for k, v in c["policy"].items():
        torch.testing.assert_close(v, 0.25 * nets[0][k] + 0.75 * nets[1][k])
    assert c["meta"]["wise_ft"]["alpha"] == 0.75 and c["meta"]["wise_ft"]["base_meta"] == {"name": "a.pt"}
    make_planner("drl", checkpoint=str(out))  # loads as a planner
    other = NetConfig(precision="fp32", **{**TINY_NET, "embed_dim": 8})
    save_atomic({"format": POLICY_FORMAT, "net_config": other.to_dict(), "policy": PolicyNet(other).state_dict()},
                tmp_path / "d.pt")
    with pytest.raises(CheckpointError, match="networks differ"):
        blend_policies(tmp_path / "a.pt", tmp_path / "d.pt", 0.5, tmp_path / "e.pt")
    with pytest.raises(ValueError, match="alpha"):
        blend_policies(tmp_path / "a.pt", tmp_path / "b.pt", 1.5, tmp_path / "e.pt")
    # Averaging: the mean of the weights, lineage kept; one checkpoint or another net refused.
    from deepexplore.policy.checkpoint import average_policies
    out = average_policies([tmp_path / "a.pt", tmp_path / "b.pt", tmp_path / "c.pt"], tmp_path / "avg.pt")
    avg = load_checkpoint(out, POLICY_FORMAT)
    for k, v in avg["policy"].items():
        torch.testing.assert_close(v, (nets[0][k] + nets[1][k] + c["policy"][k]) / 3)
    assert avg["meta"]["average_of"] == [str(tmp_path / n) for n in ("a.pt", "b.pt", "c.pt")]
    make_planner("drl", checkpoint=str(out))
    with pytest.raises(ValueError, match="at least two"):
        average_policies([tmp_path / "a.pt"], tmp_path / "e.pt")
    with pytest.raises(CheckpointError, match="networks differ"):
        average_policies([tmp_path / "a.pt", tmp_path / "d.pt"], tmp_path / "e.pt")


def test_eval_spec_plays_the_benchmark_and_snapshots_keep_every_checkpoint(tmp_path):
    """``eval_spec`` evaluates on another map set, in the profile's default motion (the robot
    engine on the large profile), against the same nearest baseline ``deepexplore benchmark``
    reports; ``snapshots`` keeps each checkpoint's policy."""
    from deepexplore.bench.runner import run_benchmark
    from deepexplore.config import LARGE
    spec = "office:1003:width_m=50,height_m=40"
    run = train(tiny_config(tmp_path, profile="large", maps="office:1000-1002:width_m=50,height_m=40", holdout=1,
                            dagger_iterations=2, teacher="nearest", dagger_max_steps=40, eval_spec=spec,
                            snapshots=True, checkpoint_minutes=0.0))
    base = json.loads((run / "eval_baseline.json").read_text())
    bench = run_benchmark(["nearest"], [spec], config=LARGE, motion="engine", progress=False)[0]
    assert base["specs"] == [spec] and base["motion"] == "engine"
    assert base["nearest"] == [pytest.approx(bench["distance_m"], abs=0.01)]  # metres, as the table
    assert (run / "eval.csv").read_text().strip().endswith(f"{base['nearest'][0]:.1f}")
    snaps = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snaps == ["policy-0000002.pt", "policy-0000004.pt"]
    last = load_checkpoint(run / "snapshots" / snaps[-1])
    for k, v in load_checkpoint(run / "policy.pt")["policy"].items():
        assert torch.equal(v, last["policy"][k]), k
    make_planner("drl", checkpoint=str(run / "snapshots" / snaps[0]))
    # Resumed with another evaluation set, the baseline is measured again for it.
    other = "office:1004:width_m=50,height_m=40"
    train(tiny_config(tmp_path, profile="large", maps="office:1000-1002:width_m=50,height_m=40", holdout=1,
                      dagger_iterations=2, eval_spec=other), resume=True, overrides={"eval_spec"})
    assert json.loads((run / "eval_baseline.json").read_text())["specs"] == [other]
    with pytest.raises(ValueError, match="--eval-spec"):
        tiny_config(tmp_path, eval_spec="office:9-3").validate()


def test_train_help_explains_every_option():
    """`deepexplore train --help` says what each option does, not only its default: every flag has a
    help text beyond "(default: ...)", and every TrainConfig field has a flag."""
    p = argparse.ArgumentParser()
    add_train_arguments(p)
    actions = {a.dest: a for a in p._actions if a.dest != "help"}
    for f in dataclasses.fields(TrainConfig):
        assert f.name in actions, f"--{f.name.replace('_', '-')} has no flag"
    for a in actions.values():
        text = (a.help or "").split("(default:")[0].strip()
        assert len(text) > 10, f"{a.option_strings[0]} has no help text: {a.help!r}"


# ------------------------------------------------------------ issue 35: divergence, flags, resume
TINY_ARGV = ["--workers", "0", "--eval-maps", "1", "--episode-steps", "12", "--learning-starts", "20",
             "--batch-size", "4", "--buffer-size", "200", "--updates-per-episode", "1", "--precision", "fp32",
             "--dagger-episodes", "1", "--dagger-updates", "2", "--dagger-max-steps", "15", "--bc-batch", "4",
             "--max-hours", "0.2", "--net", json.dumps(TINY_NET)]


def _finite(state: dict) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in state.values() if v.is_floating_point())


def test_a_diverged_run_stops_at_its_last_finite_state_and_ships_no_nan(tmp_path, capsys):
    """--bc-lr 1e30 --bc-grad-clip 1e30 turns every weight NaN within a few updates: the run
    stops at the first non-finite loss, keeps the last finite state, writes no best.pt and
    does not report success (it used to say "success 100 %" and ship NaN with rc 0)."""
    run_dir = tmp_path / "run"
    code = cli_main(["train", "--run-dir", str(run_dir), *TINY_ARGV, "--dagger-iterations", "3",
                     "--teacher", "nearest", "--dagger-updates", "4", "--bc-lr", "1e30", "--bc-grad-clip", "1e30"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "training diverged at behaviour-cloning update" in err and "--bc-lr" in err
    assert not (run_dir / "best.pt").exists()
    policy = load_checkpoint(run_dir / "policy.pt")
    assert _finite(policy["policy"])
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    assert _finite(ckpt["actor"])
    assert ckpt["counters"]["dagger_iterations"] < 3
    assert ckpt["counters"]["evals"] == 0  # nothing NaN was evaluated
    make_planner("drl", checkpoint=run_dir / "policy.pt")  # the kept state is a usable policy


def _same_tensors(a, b, where=""):
    """Two nested dicts / lists of tensors and numbers are equal, bit for bit."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _same_tensors(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_tensors(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


def test_a_sac_update_that_breaks_a_weight_goes_back_to_the_state_before_it(tmp_path, monkeypatch):
    """The kept state is exactly a clean run's after the same updates: networks, targets,
    temperature and every optimiser's moments."""
    from deepexplore.rl.outcomes import TrainingDiverged
    from deepexplore.rl.sac import SAC
    clean = load_checkpoint(train(tiny_config(tmp_path / "clean", sac_episodes=2)) / "checkpoint.pt")
    real, calls = SAC.update, []

    def update(self, batch, update_actor=True):
        stats = real(self, batch, update_actor=update_actor)
        calls.append(1)
        if len(calls) == 3:
            with torch.no_grad():
                next(self.actor.parameters()).fill_(float("nan"))
        return stats

    monkeypatch.setattr(SAC, "update", update)
    with pytest.raises(TrainingDiverged, match="SAC update 3 .*non-finite weights.*SAC update 2"):
        train(tiny_config(tmp_path, sac_episodes=4))
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["counters"]["sac_updates"] == clean["counters"]["sac_updates"] == 2
    _same_tensors(ckpt["learner"], clean["learner"], "learner")
    _same_tensors(ckpt["actor"], clean["actor"], "actor")
    assert _finite(load_checkpoint(tmp_path / "run" / "policy.pt")["policy"])


def test_a_non_finite_bc_loss_goes_back_to_the_last_update_whose_loss_was_finite(tmp_path, monkeypatch):
    """A NaN loss at update 3 means the weights it was computed on (after update 2) are broken:
    the run keeps the state after update 1, exactly as a clean run of one update left it."""
    import deepexplore.rl.train as train_module
    from deepexplore.rl.outcomes import TrainingDiverged
    clean = load_checkpoint(train(tiny_config(tmp_path / "clean", dagger_iterations=1, teacher="nearest",
                                              dagger_updates=1)) / "checkpoint.pt")
    real, calls = train_module.bc_update, []

    def bc_update(policy, *args, **kw):
        stats = real(policy, *args, **kw)
        calls.append(1)
        return {**stats, "bc/loss": float("nan")} if len(calls) == 3 else stats

    monkeypatch.setattr(train_module, "bc_update", bc_update)
    with pytest.raises(TrainingDiverged, match="behaviour-cloning update 3 .*bc/loss=nan.*behaviour-cloning update 1"):
        train(tiny_config(tmp_path, dagger_iterations=1, teacher="nearest", dagger_updates=4))
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["counters"]["bc_updates"] == 1 and ckpt["counters"]["dagger_iterations"] == 0
    _same_tensors(ckpt["actor"], clean["actor"], "actor")
    _same_tensors(ckpt["bc_optimizer"]["state"], clean["bc_optimizer"]["state"], "bc_optimizer")
    assert not (tmp_path / "run" / "best.pt").exists()


@pytest.mark.parametrize("flag, value", [
    ("--max-hours", "-1"), ("--max-hours", "nan"), ("--checkpoint-minutes", "nan"), ("--eval-maps", "0"),
    ("--eval-maps", "-2"), ("--holdout", "-5"), ("--dagger-beta0", "nan"), ("--bc-batch", "0"),
    ("--dagger-updates", "-3"), ("--net", '{"foo": 1}'), ("--net", "[1, 2]"), ("--net", "notjson"),
    ("--learner-threads", "0"), ("--dagger-episodes", "0"), ("--seed", "-1"), ("--bc-grad-clip", "nan"),
    ("--net", '{"n_layers": 1000000}'), ("--net", '{"embed_dim": 100000000}'), ("--bc-lr", "inf"),
])
def test_bad_train_flags_are_refused_with_the_flag_named(tmp_path, capsys, flag, value):
    argv = ["train", "--run-dir", str(tmp_path / "run"), *TINY_ARGV, "--dagger-iterations", "1",
            "--teacher", "nearest", flag, value]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and flag in err, err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_resume_and_init_policy_refuse_net_flags_they_would_ignore(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert cli_main(["train", "--run-dir", str(run_dir), *TINY_ARGV]) == 0
    capsys.readouterr()
    other = json.dumps({**TINY_NET, "n_layers": 2})
    assert cli_main(["train", "--run-dir", str(run_dir), "--resume", "--net", other]) == 2
    err = capsys.readouterr().err
    assert "--net" in err and "--resume keeps" in err, err
    assert cli_main(["train", "--run-dir", str(run_dir), "--resume", "--net", json.dumps(TINY_NET)]) == 0
    capsys.readouterr()
    assert cli_main(["train", "--run-dir", str(tmp_path / "b"), *TINY_ARGV[:-2], "--init-policy",
                     str(run_dir / "policy.pt"), "--net", other]) == 2
    err = capsys.readouterr().err
    assert '--net {"n_layers": 2} conflicts with --init-policy' in err, err


def test_resume_with_an_unknown_key_in_the_saved_config_names_it(tmp_path):
    run = train(tiny_config(tmp_path))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    ckpt["config"]["warp_factor"] = 9
    save_atomic(ckpt, run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="warp_factor"):
        train(tiny_config(tmp_path), resume=True)


def test_resume_of_a_run_saved_with_nan_weights_is_refused(tmp_path):
    """A run that an older version saved diverged would train on NaN (and save it again)."""
    run = train(tiny_config(tmp_path))
    ckpt = load_checkpoint(run / "checkpoint.pt")
    name = next(iter(ckpt["actor"]))
    ckpt["actor"][name] = torch.full_like(ckpt["actor"][name], float("nan"))
    save_atomic(ckpt, run / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=f"checkpoint.pt: weight {name!r} has .* NaN or infinite"):
        train(tiny_config(tmp_path, sac_episodes=1), resume=True)


def test_a_closed_terminal_stops_training_as_sigterm_does():
    """SIGHUP (the terminal that started the run closed) is one of the stop signals: the run
    saves and exits with the shell's code for it, 128 + 1."""
    import os
    import signal

    from deepexplore.rl.outcomes import TrainingInterrupted
    from deepexplore.signals import StopSignals

    with StopSignals().installed() as stop:
        os.kill(os.getpid(), signal.SIGHUP)
        assert stop.signal == "SIGHUP"
    assert TrainingInterrupted("SIGHUP", "stopped").exit_code == 129


def test_a_full_disk_while_saving_keeps_the_last_checkpoint_and_copies_the_policy_elsewhere(tmp_path, monkeypatch):
    """A save that cannot write (ENOSPC) stops the run with one message: the last complete
    checkpoint is intact (writes are atomic), the current policy is copied outside the run
    directory, and --resume continues once there is space again."""
    import errno

    import deepexplore.rl.train as train_module
    from deepexplore.policy.checkpoint import load_policy
    from deepexplore.rl.outcomes import TrainingSaveFailed

    run_dir = tmp_path / "run"
    real_save = train_module.save_atomic
    saves = {"checkpoint": 0}

    def full_after_first_checkpoint(obj, path):
        path = Path(path)
        if path.name == "checkpoint.pt":
            saves["checkpoint"] += 1
        if run_dir in path.parents and saves["checkpoint"] > 1:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_save(obj, path)

    monkeypatch.setattr(train_module, "save_atomic", full_after_first_checkpoint)
    monkeypatch.setattr(train_module.tempfile, "gettempdir", lambda: str(tmp_path / "elsewhere"))
    cfg = tiny_config(tmp_path, dagger_iterations=3, teacher="nearest", checkpoint_minutes=0)
    with pytest.raises(TrainingSaveFailed) as failed:
        train(cfg)
    message = str(failed.value)
    assert "no space left on the disk" in message and "DAgger iterations 1" in message and "--resume" in message
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["dagger_iterations"] == 1
    copy = tmp_path / "elsewhere" / "deepexplore-run-policy.pt"
    assert str(copy) in message
    load_policy(copy)
    monkeypatch.setattr(train_module, "save_atomic", real_save)  # space again
    train(tiny_config(tmp_path, dagger_iterations=3, teacher="nearest"), resume=True)
    assert load_checkpoint(run_dir / "checkpoint.pt")["counters"]["dagger_iterations"] == 3


def test_torch_s_failed_write_reaches_callers_as_an_oserror(tmp_path, monkeypatch):
    from deepexplore.policy import checkpoint

    def failing(obj, f):
        raise RuntimeError("[enforce fail at inline_container.cc] . PytorchStreamWriter failed writing file data/0: "
                           "file write failed")

    monkeypatch.setattr(checkpoint.torch, "save", failing)
    with pytest.raises(OSError, match="could not write"):
        checkpoint.save_atomic({"a": 1}, tmp_path / "x.pt")
    assert list(tmp_path.iterdir()) == []  # no temporary left behind
