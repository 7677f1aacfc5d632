"""Training: labels, losses, cached samples, and a smoke run of `bufferx train` with resume."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bufferx.geometry import random_rotation, rotation_z
from bufferx.training.data import ScanPair, extract_samples, yaw_label
from bufferx.training.losses import batch_hard_contrastive, circular_bin_error, equivariance_cross_entropy, yaw_huber


def test_yaw_label_recovers_the_in_plane_rotation():
    rng = np.random.default_rng(0)
    A_p = np.stack([random_rotation(rng) for _ in range(5)])
    theta = np.radians([0.0, 18.0, 90.0, 200.0, 359.0])
    # choose R so that A_q R A_p^T = Rz(theta) with an arbitrary A_q
    A_q = np.stack([random_rotation(rng) for _ in range(5)])
    for k in range(5):
        R = A_q[k].T @ rotation_z(theta[k]) @ A_p[k]
        label = yaw_label(A_p[k : k + 1], A_q[k : k + 1], R)
        assert label[0] == pytest.approx(np.degrees(theta[k]) / 18.0, abs=1e-9)


def test_contrastive_loss_is_zero_for_separated_perfect_matches():
    desc = torch.eye(8)  # distinct unit vectors: positives at 0, negatives at sqrt(2) > 1.4
    keypoints = torch.arange(8.0)[:, None].repeat(1, 3) * 10
    loss, accuracy = batch_hard_contrastive(desc, desc, keypoints, torch.full((8,), 1.0))
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    assert float(accuracy) == 1.0
    # swapping two targets makes those two rows wrong
    swapped = desc[[1, 0, 2, 3, 4, 5, 6, 7]]
    loss, accuracy = batch_hard_contrastive(desc, swapped, keypoints, torch.full((8,), 1.0))
    assert float(loss) > 0.5 and float(accuracy) == pytest.approx(6 / 8)


def test_equivariance_loss_prefers_the_labelled_shift():
    eqv = torch.nn.functional.normalize(torch.randn(6, 32, 7, 20), dim=1)
    shifts = torch.tensor([0, 3, 7, 10, 15, 19])
    rolled = torch.stack([torch.roll(m, int(k), dims=-1) for m, k in zip(eqv, shifts)])
    right, acc_right = equivariance_cross_entropy(eqv, rolled, shifts.float())
    wrong, acc_wrong = equivariance_cross_entropy(eqv, rolled, (shifts.float() + 5) % 20)
    assert float(acc_right) == 1.0 and float(acc_wrong) == 0.0
    assert float(right) < float(wrong)


def test_circular_error_and_huber_wrap_around():
    assert float(circular_bin_error(torch.tensor(19.5), torch.tensor(0.5))) == pytest.approx(-1.0)
    scores = torch.full((1, 20), -30.0)
    scores[0, 0] = 30.0
    loss, err = yaw_huber(scores, torch.tensor([19.9]))
    assert float(err) == pytest.approx(0.1, abs=1e-3) and float(loss) < 0.01


@pytest.mark.parametrize("kind", ["object", "outdoor_lidar"])
def test_samples_from_a_simulated_pair(kind):
    from bufferx.synth.pairs import make_pair

    pair = make_pair(1, kind=kind)
    sample = extract_samples(ScanPair(pair.source, pair.target, pair.T_target_source), np.random.default_rng(0))
    assert sample is not None
    k = len(sample["yaw"])
    assert 8 <= k <= 96
    assert sample["source"].shape == (k, 3, 420, 10) and sample["source"].dtype == torch.float16
    assert torch.all((sample["yaw"] >= 0) & (sample["yaw"] < 20))
    assert bool(sample["gravity"][0]) == (kind == "outdoor_lidar")
    # binned values are normalised coordinates inside the unit ball
    assert float(sample["source"].float().norm(dim=1).max()) <= 1.0 + 1e-3


def test_train_command_smoke_run_writes_loadable_weights_and_resumes(tmp_path):
    from bufferx.tools.cli import main
    from bufferx.nn.weights import load_networks

    out = tmp_path / "w.pt"
    args = ["train", "--out", str(out), "--workdir", str(tmp_path / "run"), "--pairs", "2", "--steps-descriptor", "3",
            "--steps-yaw", "2", "--batch-size", "8", "--workers", "1", "--device", "cpu"]
    assert main(args) == 0
    networks = load_networks(out, device="cpu")
    assert networks.trained
    first = out.read_bytes()
    # a second run resumes from the finished checkpoint: no more steps, same weights
    assert main(args) == 0
    reloaded = load_networks(out, device="cpu")
    for a, b in zip(networks.spinnet.state_dict().values(), reloaded.spinnet.state_dict().values()):
        assert torch.equal(a, b)
    assert len(first) > 1_000_000


def test_train_on_a_dataset_in_a_public_layout(tmp_path):
    """--data NAME:ROOT trains on any benchmark loader's pairs (here a pairs CSV of simulated scans)."""
    from bufferx.tools.cli import main
    from bufferx.synth.pairs import write_pairs

    csv_path = write_pairs(tmp_path / "sim", 2, seed=5, kinds=["object"], progress=False)
    out = tmp_path / "w.pt"
    args = ["train", "--data", f"pairs:{csv_path}", "--out", str(out), "--workdir", str(tmp_path / "run"),
            "--steps-descriptor", "2", "--steps-yaw", "1", "--batch-size", "8", "--device", "cpu"]
    assert main(args) == 0
    assert out.exists()
    assert list((tmp_path / "run" / "cache" / "pairs").glob("shard_*.pt"))


def test_train_further_from_the_shipped_weights_on_chosen_kinds(tmp_path):
    """--init shipped starts from the package's weights (step 0 equals them), --kinds picks what is simulated,
    --lr sets the step size; an unknown kind is refused before anything is simulated."""
    from bufferx.errors import ConfigError
    from bufferx.nn.weights import load_networks
    from bufferx.tools.commands.train import _parse_kinds
    from bufferx.training.trainer import TrainConfig, Trainer

    assert _parse_kinds("object, cad,object") == ("object", "cad", "object")
    assert _parse_kinds("low_overlap,object") == ("low_overlap", "object")  # the test sets' kind trains too
    assert _parse_kinds(None) is None
    with pytest.raises(ConfigError, match="unknown kind.*teapot.*choose from"):
        _parse_kinds("object,teapot")

    from bufferx.training.cache import build_synthetic_cache

    shards = build_synthetic_cache(tmp_path / "cache", seed=3, num_pairs=1, workers=1, log=lambda _: None,
                                   kinds=("cad",))
    assert shards
    shipped = load_networks(None, device="cpu")
    trainer = Trainer(shards, tmp_path / "run", TrainConfig(steps_descriptor=1, steps_yaw=0, batch_size=8, device="cpu",
                                                            init_weights="shipped", lr=1e-5), log=lambda _: None)
    for name, value in shipped.spinnet.state_dict().items():
        assert torch.equal(trainer.spinnet.state_dict()[name], value), name
    assert trainer.optimiser.param_groups[0]["lr"] == 1e-5
    trainer.run(resume=False)
    moved = [n for n, v in shipped.spinnet.state_dict().items()
             if v.dtype.is_floating_point and not torch.equal(trainer.spinnet.state_dict()[n], v)]
    assert moved  # one step from the shipped weights changed them


def test_distill_command_smoke_run_writes_loadable_compact_weights_and_resumes(tmp_path):
    """`bufferx distill`: one simulated pair, two steps; a rerun resumes from the finished checkpoint."""
    from bufferx.nn.weights import load_compact
    from bufferx.tools.cli import main

    out, workdir = tmp_path / "compact.pt", tmp_path / "run"
    args = ["distill", "--workdir", str(workdir), "--out", str(out), "--pairs", "1", "--workers", "1", "--steps", "2",
            "--batch-size", "8", "--lr-halve-every", "1", "--threads", "1", "--seed", "3"]
    assert main(args) == 0
    loaded = load_compact(out, device="cpu")
    assert loaded.trained and loaded.meta["steps_done"] == 2 and loaded.meta["seed"] == 3
    assert (workdir / "teacher.pt").exists() and (workdir / "history.json").exists()
    assert main(args) == 0  # resumed at step 2: nothing left to do, same weights
    assert load_compact(out, device="cpu").meta["steps_done"] == 2
