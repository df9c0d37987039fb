"""The DAgger dataset: FIFO sampling and its append-only shards for --resume."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.policy.checkpoint import CheckpointError
from deepexplore.rl.imitation import ImitationDataset


def _sample(i: int, n_nodes: int = 5, k: int = 3):
    rng = np.random.default_rng(i)
    obs = {"node_features": rng.random((n_nodes, 4), dtype=np.float32),
           "neighbors": rng.integers(0, n_nodes, (n_nodes, k)).astype(np.int16),
           "neighbor_mask": rng.random((n_nodes, k)) < 0.7,
           "current": np.asarray(i % n_nodes, dtype=np.int64).reshape(())}
    return obs, i % k


def _same(a, b) -> bool:
    return a[1] == b[1] and all(np.array_equal(a[0][key], b[0][key]) and a[0][key].dtype == b[0][key].dtype
                                for key in a[0])


def test_shards_restore_the_fifo_exactly(tmp_path):
    data = ImitationDataset(10, tmp_path)
    for it in range(3):
        data.extend([_sample(10 * it + j, n_nodes=4 + j) for j in range(4)], iteration=it)
    assert len(data) == 10  # 12 collected, the 2 oldest fell out
    back = ImitationDataset(10, tmp_path)
    assert back.restore(iterations=3) == 10
    assert all(_same(a, b) for a, b in zip(data.items, back.items, strict=True))
    [(batch, labels)] = back.sample(6, np.random.default_rng(0))
    assert batch["node_features"].shape[0] == 6 and labels.shape == (6,)


def test_shards_out_of_the_fifo_are_deleted(tmp_path):
    data = ImitationDataset(8, tmp_path)
    for it in range(5):
        data.extend([_sample(it * 4 + j) for j in range(4)], iteration=it)
    # The two newest shards hold the 8 samples the FIFO keeps; older ones are gone.
    assert sorted(f.name for f in tmp_path.iterdir()) == ["iter-00003.pt", "iter-00004.pt"]


def test_restore_deletes_shards_older_than_the_fifo(tmp_path):
    data = ImitationDataset(100, tmp_path)
    for it in range(5):
        data.extend([_sample(it * 4 + j) for j in range(4)], iteration=it)
    back = ImitationDataset(8, tmp_path)  # a smaller FIFO than the one that wrote them
    assert back.restore(iterations=5) == 8
    assert sorted(f.name for f in tmp_path.iterdir()) == ["iter-00003.pt", "iter-00004.pt"]


def test_restore_drops_shards_written_after_the_checkpoint(tmp_path):
    data = ImitationDataset(100, tmp_path)
    for it in range(3):
        data.extend([_sample(it)], iteration=it)
    back = ImitationDataset(100, tmp_path)
    # The checkpoint counted 2 iterations: the third is collected again after the resume.
    assert back.restore(iterations=2) == 2
    assert not (tmp_path / "iter-00002.pt").exists()


def test_corrupted_shard_gives_a_clear_error(tmp_path):
    ImitationDataset(10, tmp_path).extend([_sample(0)], iteration=0)
    (tmp_path / "iter-00000.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupted"):
        ImitationDataset(10, tmp_path).restore(iterations=1)


def test_without_a_directory_nothing_is_written(tmp_path):
    data = ImitationDataset(10)
    data.extend([_sample(0)], iteration=0)
    assert len(data) == 1 and data.restore(iterations=1) == 0


def test_shards_with_different_neighbour_widths_round_trip(tmp_path):
    # Sparse graphs (large profile) vary in width from state to state; small ones have k = 20.
    mixed = [_sample(0, k=3), _sample(1, k=7), _sample(2, n_nodes=9, k=5)]
    ImitationDataset(10, tmp_path).extend(mixed, iteration=0)
    back = ImitationDataset(10, tmp_path)
    assert back.restore(iterations=1) == 3
    for (obs, label), (got, got_label) in zip(mixed, back.items, strict=True):
        k = obs["neighbors"].shape[1]
        assert got_label == label and got["neighbors"].shape[1] == 7
        np.testing.assert_array_equal(got["neighbors"][:, :k], obs["neighbors"])
        np.testing.assert_array_equal(got["neighbor_mask"][:, :k], obs["neighbor_mask"])
        assert not got["neighbor_mask"][:, k:].any()  # the padding is masked out


def test_rehearsal_draws_its_share_from_an_earlier_runs_shards(tmp_path):
    from deepexplore.rl.imitation import load_shards
    old_dir = tmp_path / "old"
    old = ImitationDataset(100, old_dir)
    for it in range(3):
        old.extend([_sample(100 + 10 * it + j, k=7) for j in range(4)], iteration=it)
    rehearsal = load_shards(old_dir, max_samples=8)
    assert len(rehearsal) == 8  # the newest two shards
    assert all(_same(a, b) for a, b in zip(list(old.items)[4:], rehearsal.items, strict=True))
    assert sorted(f.name for f in old_dir.iterdir()) == ["iter-00000.pt", "iter-00001.pt", "iter-00002.pt"]

    new = ImitationDataset(10)
    new.extend([_sample(j, k=3) for j in range(4)])
    (batch, labels), (old_batch, old_labels) = new.sample(8, np.random.default_rng(0), rehearsal,
                                                          rehearsal_fraction=0.25)
    # 6 new graphs (width 3) and 2 old ones (width 7), each part padded only to its own width.
    assert batch["neighbors"].shape[:3:2] == (6, 3) and labels.shape == (6,)
    assert old_batch["neighbors"].shape[:3:2] == (2, 7) and old_labels.shape == (2,)
    assert (old_batch["neighbor_mask"].any(dim=1).sum(dim=1) > 3).any()
    with pytest.raises(FileNotFoundError, match="no DAgger shards"):
        load_shards(tmp_path / "nothing", 8)


def test_shift_moves_coordinates_only_and_stays_in_the_box():
    from deepexplore.graph.informative import COORD_BOX
    from deepexplore.rl.imitation import shifted
    obs, _ = _sample(3, n_nodes=6)
    obs["node_features"][:, :2] *= 0.3  # a small floor near the origin
    rng = np.random.default_rng(0)
    offsets = []
    for _ in range(50):
        out = shifted(obs, rng)
        xy = out["node_features"][:, :2]
        assert (xy >= -1e-6).all() and (xy <= np.asarray(COORD_BOX) + 1e-6).all()
        delta = xy - obs["node_features"][:, :2]
        assert np.allclose(delta, delta[0], atol=1e-6)  # one rigid translation
        np.testing.assert_array_equal(out["node_features"][:, 2:], obs["node_features"][:, 2:])
        assert out["neighbors"] is obs["neighbors"]
        offsets.append(delta[0])
    offsets = np.array(offsets)
    assert offsets[:, 0].max() > 0.3 and offsets[:, 1].max() > 0.2  # it uses the room there is
    spanning, _ = _sample(4, n_nodes=6)
    spanning["node_features"][:2, :2] = [[0.0, 0.0], [1.0, 0.75]]  # a graph filling the box stays put
    np.testing.assert_allclose(shifted(spanning, rng)["node_features"], spanning["node_features"], atol=1e-6)


def test_rehearsal_from_several_runs(tmp_path):
    from deepexplore.rl.imitation import load_shards
    for name, base in (("a", 0), ("b", 50)):
        ImitationDataset(100, tmp_path / name).extend([_sample(base + j) for j in range(3)], iteration=0)
    both = load_shards([tmp_path / "a", tmp_path / "b"], max_samples=10)
    assert len(both) == 6


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_bc_update_over_parts_equals_one_mixed_batch():
    """Collating the rehearsed part apart (less padding) must not change the step."""
    import copy

    import torch

    from deepexplore.graph.observation import OBS_KEYS
    from deepexplore.policy.batch import collate
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.imitation import bc_update

    def sample(i, n_nodes, k):
        obs, label = _sample(i, n_nodes, k)
        obs["neighbor_mask"][:] = True  # every slot valid, so every label is a legal action
        return obs, label

    small = [sample(i, 4, 3) for i in range(5)]
    large = [sample(10 + i, 30, 7) for i in range(3)]
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(embed_dim=32, n_heads=4, n_layers=2, ff_dim=64))
    twin = copy.deepcopy(net)
    parts = [(collate([o for o, _ in group], OBS_KEYS), torch.tensor([y for _, y in group]))
             for group in (small, large)]
    mixed = [(collate([o for o, _ in small + large], OBS_KEYS), torch.tensor([y for _, y in small + large]))]
    a = bc_update(net, torch.optim.SGD(net.parameters(), lr=0.1), parts, grad_clip=1e9)
    b = bc_update(twin, torch.optim.SGD(twin.parameters(), lr=0.1), mixed, grad_clip=1e9)
    for key in ("bc/loss", "bc/accuracy", "bc/entropy", "bc/grad_norm"):
        assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-6), key
    for p, q in zip(net.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert a["bc/loss"] > 0.0


def _soft_sample(i: int, n_nodes: int = 5, k: int = 3):
    obs, label = _sample(i, n_nodes, k)
    probs = np.random.default_rng(100 + i).random(k).astype(np.float32)
    probs /= probs.sum()
    return obs, int(np.argmax(probs)), probs


def test_teacher_probabilities_round_trip_and_batch(tmp_path):
    """Distillation samples (obs, label, probs) keep their probabilities through a shard, and a
    batch carries them as targets, padded with zeros to the batch's widest graph; a rehearsed
    part without probabilities stays a plain (graphs, labels) part."""
    soft = [_soft_sample(j, k=3 + j % 2) for j in range(4)]
    ImitationDataset(10, tmp_path).extend(soft, iteration=0)
    back = ImitationDataset(10, tmp_path)
    assert back.restore(iterations=1) == 4
    for (_, label, probs), got in zip(soft, back.items, strict=True):
        assert len(got) == 3 and got[1] == label
        np.testing.assert_allclose(got[2][: len(probs)], probs)
        assert not got[2][len(probs):].any()
    rehearsal = ImitationDataset(10)
    rehearsal.extend([_sample(50 + j) for j in range(3)])
    (batch, labels, targets), (old_batch, old_labels) = back.sample(6, np.random.default_rng(1), rehearsal, 0.5)
    assert targets.shape == (3, batch["neighbors"].shape[2]) and labels.shape == (3,)
    np.testing.assert_allclose(targets.sum(dim=1).numpy(), 1.0, rtol=1e-5)
    assert (targets.argmax(dim=1) == labels).all()
    with pytest.raises(ValueError, match="mixes"):
        ImitationDataset(10, tmp_path / "mixed").extend([soft[0], _sample(9)], iteration=0)


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_distillation_loss_moves_the_student_to_the_teacher_probabilities():
    """bc_update on (graphs, labels, targets) lowers the KL divergence to the targets, and with
    one-hot targets it is exactly the cross-entropy step."""
    import copy

    import torch

    from deepexplore.graph.observation import OBS_KEYS
    from deepexplore.policy.batch import collate
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.imitation import bc_update

    samples = []
    for i in range(6):
        obs, label, probs = _soft_sample(i, n_nodes=6, k=4)
        obs["neighbor_mask"][:] = True
        samples.append((obs, label, probs))
    batch = collate([s[0] for s in samples], OBS_KEYS)
    labels = torch.tensor([s[1] for s in samples])
    targets = torch.tensor(np.stack([s[2] for s in samples]))
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(embed_dim=16, n_heads=2, n_layers=1, ff_dim=32))

    def kl() -> float:
        with torch.no_grad():
            logp = torch.log_softmax(net(batch).float(), -1)
        return float((targets * (torch.log(targets) - logp)).sum())

    before = kl()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(30):
        bc_update(net, opt, [(batch, labels, targets)], grad_clip=1e9)
    assert kl() < 0.5 * before

    onehot = torch.nn.functional.one_hot(labels, 4).float()
    twin = copy.deepcopy(net)
    a = bc_update(net, torch.optim.SGD(net.parameters(), lr=0.1), [(batch, labels, onehot)], grad_clip=1e9)
    b = bc_update(twin, torch.optim.SGD(twin.parameters(), lr=0.1), [(batch, labels)], grad_clip=1e9)
    assert a["bc/loss"] == pytest.approx(b["bc/loss"], rel=1e-5)
    for p, q in zip(net.parameters(), twin.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
@pytest.mark.parametrize("loss_kind", ["cross_entropy", "log_mse"])
def test_disagreeing_targets_of_one_state_meet_at_their_arithmetic_or_geometric_mean(loss_kind):
    """One belief, two rollout targets: slot 0 far better on one map, slot 1 good on both. The
    cross-entropy's student settles at the targets' arithmetic mean and picks slot 0; the log-space
    regression's at their normalised geometric mean and picks slot 1, better on average."""
    import torch

    from deepexplore.graph.observation import OBS_KEYS
    from deepexplore.policy.batch import collate
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.imitation import bc_update

    obs, _ = _sample(0, n_nodes=6, k=3)
    obs["neighbor_mask"][:] = True
    p = np.array([[0.9698, 0.03, 0.0002], [0.0002, 0.6, 0.3998]], dtype=np.float32)
    batch = collate([obs, obs], OBS_KEYS)
    labels = torch.tensor(p.argmax(1))
    targets = torch.tensor(p)
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(embed_dim=16, n_heads=2, n_layers=1, ff_dim=32))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(300):
        bc_update(net, opt, [(batch, labels, targets)], grad_clip=1e9, loss_kind=loss_kind)
    with torch.no_grad():
        got = torch.softmax(net(batch).float(), -1)[0].numpy()
    if loss_kind == "cross_entropy":
        want = p.mean(0)
    else:
        want = np.sqrt(p[0] * p[1])
        want /= want.sum()
    np.testing.assert_allclose(got, want, atol=0.03)
    assert int(got.argmax()) == (0 if loss_kind == "cross_entropy" else 1)


def test_log_mse_needs_teacher_probabilities():
    import torch

    from deepexplore.graph.observation import OBS_KEYS
    from deepexplore.policy.batch import collate
    from deepexplore.policy.network import NetConfig, PolicyNet
    from deepexplore.rl.imitation import bc_update

    obs, label = _sample(0)
    obs["neighbor_mask"][:] = True
    net = PolicyNet(NetConfig(embed_dim=16, n_heads=2, n_layers=1, ff_dim=32))
    part = (collate([obs], OBS_KEYS), torch.tensor([label]))
    with pytest.raises(ValueError, match="needs a teacher with probabilities"):
        bc_update(net, torch.optim.SGD(net.parameters(), lr=0.1), [part], grad_clip=1.0, loss_kind="log_mse")
    with pytest.raises(ValueError, match="not one of"):
        bc_update(net, torch.optim.SGD(net.parameters(), lr=0.1), [part], grad_clip=1.0, loss_kind="mse")
