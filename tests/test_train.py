"""Losses, the schedule, overfitting, resume and DDP of the training recipe."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from efficientfuser.config import LossConfig, load_config
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.synthetic import make_synthetic_dataset
from efficientfuser.model import INPUT_NAMES, build_model
from efficientfuser.train.losses import action_beta_targets, compute_losses, decoded_actions, tcp_metric
from efficientfuser.train.module import EpochSampler, learning_rate
from efficientfuser.train.run import batch_plan, fit

TINY = [
    "model.main_size=[64, 64]",
    "model.focus_size=[64, 64]",
    "model.decoder_depth=1",
    "data.camera_size=[64, 144]",
    "data.augment=false",
    "train.num_workers=0",
]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    cfg = load_config("cpu_tiny", TINY)
    root = tmp_path_factory.mktemp("data")
    make_synthetic_dataset(root, routes=2, frames=8, cfg=cfg, seed=3)  # 2 x (8 - 4) = 8 samples
    return root


def _batch(cfg, root, n=8):
    ds = DrivingDataset(root, cfg, train=False)
    items = [ds[i] for i in range(min(n, len(ds)))]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_paper_schedule():
    t = load_config("paper").train
    assert [learning_rate(e, t) for e in (0, 29, 30, 59, 60, 89, 90, 119)] == [
        5e-4,
        5e-4,
        2.5e-4,
        2.5e-4,
        1e-4,
        1e-4,
        5e-5,
        5e-5,
    ]


def test_batch_plan_accumulates_to_the_effective_batch():
    cfg = load_config("paper", ["train.micro_batch_size=32"])
    assert batch_plan(cfg, world=2) == (32, 4)  # 32 x 2 devices x 4 steps = 256
    assert batch_plan(load_config("paper"), world=4) == (64, 1)


def test_losses_are_zero_at_the_targets_and_use_l1_without_distributions(tiny_data):
    cfg = load_config("cpu_tiny", TINY)
    batch = _batch(cfg, tiny_data)
    perfect = {
        "waypoints": batch["waypoints"],
        "alpha": batch["action_alpha"],
        "beta": batch["action_beta"],
        "future_alpha": batch["future_alpha"],
        "future_beta": batch["future_beta"],
        "pred_speed": batch["speed_target"],
        "feature": batch["feature"],
        "future_feature": batch["future_feature"],
        "traj_feature": batch["feature"],
        "value_traj": batch["value"][:, None],
        "value_ctrl": batch["value"][:, None],
    }
    b = batch["main"].shape[0]
    perfect["pred_loss_waypoint"] = torch.zeros(b, 1)
    perfect["pred_loss_control"] = torch.zeros(b, 1)
    losses = compute_losses(perfect, batch, LossConfig())
    assert set(losses) == {f.name for f in dataclasses.fields(LossConfig)} - {"action_concentration"} | {"total"}
    for k in (
        "waypoint",
        "control",
        "future_control",
        "speed",
        "feature",
        "traj_feature",
        "future_feature",
        "value",
        "loss_estimator",
    ):
        assert losses[k].item() == pytest.approx(0.0, abs=1e-5), k
    # TCP's value term: MSE of both branches' values, weighted 0.001, only where there is a value
    assert batch["has_value"].all()
    off = dict(perfect, value_traj=perfect["value_traj"] + 1.0, value_ctrl=perfect["value_ctrl"] - 2.0)
    assert compute_losses(off, batch, LossConfig())["value"].item() == pytest.approx(5.0)
    no_value = dict(batch, has_value=torch.zeros(b))
    assert compute_losses(off, no_value, LossConfig())["value"].item() == 0.0
    # without Beta targets the control term is the L1 between Beta mean and [acc, steer]
    nodist = dict(batch, has_dist=torch.zeros(b), future_has_dist=torch.zeros_like(batch["future_has_dist"]))
    guess = dict(perfect, alpha=torch.full((b, 2), 2.0), beta=torch.full((b, 2), 2.0))  # mean 0.5 -> 0
    acc = torch.where(batch["action"][:, 0] > 0, batch["action"][:, 0], -batch["action"][:, 2])
    expected = ((acc.abs() + batch["action"][:, 1].abs()) / 2).mean()
    assert compute_losses(guess, nodist, LossConfig())["control"].item() == pytest.approx(expected.item(), rel=1e-5)


def test_action_concentration_makes_beta_targets_from_the_actions(tiny_data):
    cfg = load_config("cpu_tiny", TINY)
    batch = _batch(cfg, tiny_data)
    b = batch["main"].shape[0]
    nodist = dict(batch, has_dist=torch.zeros(b), future_has_dist=torch.zeros_like(batch["future_has_dist"]))
    kappa = 40.0
    alpha, beta = action_beta_targets(batch["action"], kappa)
    # mode (a - 1) / (a + b - 2) is the action mapped to [0, 1]; the concentration is kappa
    acc = torch.where(batch["action"][:, 0] > 0, batch["action"][:, 0], -batch["action"][:, 2])
    assert torch.allclose(
        2 * (alpha - 1) / (alpha + beta - 2) - 1, torch.stack([acc, batch["action"][:, 1]], 1), atol=1e-6
    )
    assert torch.allclose(alpha + beta, torch.full_like(alpha, 2 + kappa))
    fa, fb = action_beta_targets(batch["future_action"], kappa)
    out = {
        "waypoints": batch["waypoints"],
        "alpha": alpha,
        "beta": beta,
        "future_alpha": fa,
        "future_beta": fb,
        "pred_speed": batch["speed_target"],
        "feature": batch["feature"],
        "future_feature": batch["future_feature"],
        "pred_loss_waypoint": torch.zeros(b, 1),
        "pred_loss_control": torch.zeros(b, 1),
        "traj_feature": batch["feature"],
        "value_traj": batch["value"][:, None],
        "value_ctrl": batch["value"][:, None],
    }
    weights = LossConfig(action_concentration=kappa)
    losses = compute_losses(out, nodist, weights)
    assert losses["control"].item() == pytest.approx(0.0, abs=1e-5)
    assert losses["future_control"].item() == pytest.approx(0.0, abs=1e-5)
    # a wider Beta at the same mode is penalised (KL > 0), which the L1 on the mean is not
    wide = dict(out, alpha=(alpha - 1) / 4 + 1, beta=(beta - 1) / 4 + 1)
    assert compute_losses(wide, nodist, weights)["control"].item() > 0.1
    # where the data has Beta targets they are used as they are
    assert compute_losses(out, batch, weights)["control"].item() == pytest.approx(
        compute_losses(out, batch, LossConfig())["control"].item()
    )


def test_every_parameter_gets_a_gradient_without_expert_features(tiny_data):
    # DDP needs every parameter in the loss: the feature heads too when the data has no latent
    cfg = load_config("cpu_tiny", TINY)
    model = build_model(cfg.model, load_pretrained=False)
    batch = _batch(cfg, tiny_data, 4)
    batch["has_feature"] = torch.zeros_like(batch["has_feature"])
    batch["future_has_feature"] = torch.zeros_like(batch["future_has_feature"])
    losses = compute_losses(model(**{k: batch[k] for k in INPUT_NAMES}), batch, cfg.train.loss)
    assert losses["feature"].item() == 0.0 and losses["future_feature"].item() == 0.0
    losses["total"].backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []


def test_tcp_metric_weights_steer_five_times():
    out = {"alpha": torch.tensor([[3.0, 2.0]]), "beta": torch.tensor([[2.0, 2.0]]), "waypoints": torch.zeros(1, 4, 2)}
    batch = {"action": torch.tensor([[0.0, 0.1, 0.0]]), "waypoints": torch.ones(1, 4, 2)}
    assert decoded_actions(out["alpha"], out["beta"])[0].tolist() == pytest.approx([1 / 3, 0.0, 0.0])
    m = tcp_metric(out, batch)
    assert m["tcp_metric"].item() == pytest.approx(1.0 + 1 / 3 + 5 * 0.1 + 0.0, rel=1e-5)
    # decoded by the mean (control.beta_decode: mean) the throttle is 2 * 3/5 - 1 = 0.2
    m = tcp_metric(out, batch, "mean")
    assert m["tcp_metric"].item() == pytest.approx(1.0 + 0.2 + 5 * 0.1 + 0.0, rel=1e-5)
    # mean_steer: acc by TCP's rule (1/3), steer by the mean (Beta(2, 2): 0), as the agent does
    wide = dict(out, alpha=torch.tensor([[3.0, 3.0]]), beta=torch.tensor([[2.0, 1.0]]))
    assert decoded_actions(wide["alpha"], wide["beta"], "mean_steer")[0].tolist() == pytest.approx([1 / 3, 0.5, 0.0])
    m = tcp_metric(wide, batch, "mean_steer")
    assert m["tcp_metric"].item() == pytest.approx(1.0 + 1 / 3 + 5 * 0.4 + 0.0, rel=1e-5)


def test_sampler_is_a_function_of_seed_epoch_and_rank(tiny_data):
    cfg = load_config("cpu_tiny", TINY)
    ds = DrivingDataset(tiny_data, cfg, train=True)
    a, b = EpochSampler(ds, 0, True), EpochSampler(ds, 0, True)
    a.set_epoch(3), b.set_epoch(3)
    assert list(a) == list(b)
    b.set_epoch(4)
    assert list(a) != list(b)
    ranks = [list(EpochSampler(ds, 0, True, rank=r, world=3)) for r in range(3)]
    assert set(sum(ranks, [])) == set(range(len(ds)))  # every sample, padded by wrapping
    assert len({len(r) for r in ranks}) == 1


class _Weighted:
    weights = np.array([3.0, 0.0, 0.5, 0.5, 1.0, 1.0])

    def __len__(self) -> int:
        return len(self.weights)


def test_weighted_sampler_draws_each_sample_its_weight_per_epoch():
    epochs = []
    for epoch in range(6):
        ranks = [EpochSampler(_Weighted(), 0, True, rank=r, world=2) for r in range(2)]
        for s in ranks:
            s.set_epoch(epoch)
        assert [len(s) for s in ranks] == [3, 3]  # round(sum of weights) = 6
        counts = np.bincount(sum((list(s) for s in ranks), []), minlength=6)
        assert counts[[0, 1, 4, 5]].tolist() == [3, 0, 1, 1]
        assert counts[2] + counts[3] == 1  # one of the two halves
        epochs.append(counts[2])
    assert 0 < sum(epochs) < 6  # ... not always the same one


def test_overfits_eight_samples(tiny_data):
    cfg = load_config("cpu_tiny", TINY)
    batch = _batch(cfg, tiny_data)
    torch.manual_seed(0)
    model = build_model(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    curve = []
    for _ in range(60):
        losses = compute_losses(model(**{k: batch[k] for k in INPUT_NAMES}), batch, cfg.train.loss)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        curve.append(losses["total"].item())
    assert curve[-1] < 0.1 * curve[0], curve[::10]


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(folder / "model.safetensors"))


def test_weight_average_follows_each_optimizer_step_and_swaps_in_and_out():
    from types import SimpleNamespace

    from efficientfuser.train.run import WeightAverage

    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    module = SimpleNamespace(model=model)
    ema = WeightAverage(decay=0.75)
    trainer = SimpleNamespace(global_step=0)
    ema.on_fit_start(trainer, module)
    w0 = model[0].weight.detach().clone()
    with torch.no_grad():
        model[0].weight.add_(4.0)
    model[1].num_batches_tracked.fill_(7)
    ema.on_train_batch_end(trainer, module, None, None, 0)  # global step 0: no step taken yet
    torch.testing.assert_close(ema.average["0.weight"], w0)
    trainer.global_step = 1
    for _ in range(2):  # the second: accumulating, skipped
        ema.on_train_batch_end(trainer, module, None, None, 0)
    torch.testing.assert_close(ema.average["0.weight"], w0 + 1.0)  # 0.75 w0 + 0.25 (w0 + 4)
    assert int(ema.average["1.num_batches_tracked"]) == 7
    with ema.applied(module):
        torch.testing.assert_close(model[0].weight.detach(), w0 + 1.0)
    torch.testing.assert_close(model[0].weight.detach(), w0 + 4.0)
    trainer.global_step = 2  # still follows the live weights
    ema.on_train_batch_end(trainer, module, None, None, 0)
    torch.testing.assert_close(ema.average["0.weight"], w0 + 1.75)  # 0.75 (w0 + 1) + 0.25 (w0 + 4)
    restored = WeightAverage(decay=0.75)
    restored.load_state_dict(ema.state_dict())
    restored.on_fit_start(trainer, module)  # keeps the restored average
    torch.testing.assert_close(restored.average["0.weight"], w0 + 1.75)
    assert restored.step == 2


def test_channels_last_trains_the_same_network(tiny_data):
    from efficientfuser.train.module import EfficientFuserModule

    runs = []
    for flag in ("false", "true"):
        cfg = load_config("cpu_tiny", TINY + [f"train.channels_last={flag}"])
        torch.manual_seed(0)
        module = EfficientFuserModule(cfg, load_pretrained=False)
        batch = _batch(cfg, tiny_data)
        loss = compute_losses(module(batch), batch, cfg.train.loss)["total"]
        loss.backward()
        runs.append((module, loss.detach()))
    (plain, loss_a), (nhwc, loss_b) = runs
    convs = [p for p in nhwc.model.parameters() if p.dim() == 4]
    assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    assert not all(p.is_contiguous(memory_format=torch.channels_last) for p in plain.model.parameters() if p.dim() == 4)
    torch.testing.assert_close(loss_a, loss_b, rtol=1e-5, atol=1e-6)
    pairs = [
        (a.grad.flatten(), b.grad.flatten())
        for a, b in zip(plain.model.parameters(), nhwc.model.parameters())
        if a.grad is not None
    ]
    g_a, g_b = torch.cat([a for a, _ in pairs]), torch.cat([b for _, b in pairs])
    assert (g_a - g_b).norm() <= 1e-4 * g_a.norm()  # only the float summation order differs


def test_freezing_image_stages_holds_them_and_their_batchnorm_fixed(tiny_data, tmp_path):
    from efficientfuser.train.module import EfficientFuserModule

    init = tmp_path / "init"
    fit(
        load_config("cpu_tiny", TINY + ["train.max_steps=1"]),
        str(tiny_data),
        None,
        init,
        accelerator="cpu",
        progress=False,
    )
    cfg = load_config("cpu_tiny", TINY + ["train.max_steps=3", "train.freeze_image_stages=2"])
    fit(cfg, str(tiny_data), None, tmp_path / "tuned", accelerator="cpu", progress=False, init=init / "last")
    before, after = _weights(init / "last"), _weights(tmp_path / "tuned" / "last")
    module = EfficientFuserModule(cfg, load_pretrained=False)
    model = module.model
    frozen = {
        f"{prefix}.{n}"
        for prefix, part in model.named_modules()
        if part in module.frozen
        for n, _ in part.named_parameters()
    }
    frozen_buffers = {
        f"{prefix}.{b}"
        for prefix, part in model.named_modules()
        if part in module.frozen
        for b, _ in part.named_buffers()
    } & set(before)  # the saved ones
    assert "main_backbone.patch_embed.conv1.conv.weight" in frozen and "fusions.1.main_from_focus.q.weight" in frozen
    assert not any(n.startswith(("main_backbone.stages.2", "fusions.2", "decoder")) for n in frozen)
    assert any(k.endswith("running_mean") for k in frozen_buffers)
    for key in frozen | frozen_buffers:  # weights and running statistics
        assert torch.equal(before[key], after[key]), key
    moved = [k for k in before if k not in frozen and not torch.equal(before[k], after[k])]
    assert any(k.startswith("main_backbone.stages.2") for k in moved) and any(k.startswith("decoder") for k in moved)
    module.train()
    assert all(not part.training for part in module.frozen) and model.decoder.training
    assert all(not p.requires_grad for part in module.frozen for p in part.parameters())


def test_freeze_image_stages_is_checked_against_the_model():
    from efficientfuser.config import ConfigError
    from efficientfuser.train.module import EfficientFuserModule

    with pytest.raises(ConfigError, match="--set train.freeze_image_stages=-1: must be >= 0"):
        load_config("cpu_tiny", ["train.freeze_image_stages=-1"])
    with pytest.raises(ConfigError, match="--set train.freeze_image_stages=4: the image path has 3 stages"):
        EfficientFuserModule(load_config("cpu_tiny", TINY + ["train.freeze_image_stages=4"]), load_pretrained=False)
    full = EfficientFuserModule(load_config("cpu_tiny", TINY + ["train.freeze_image_stages=3"]), load_pretrained=False)
    trainable = {n.split(".")[0] for n, p in full.model.named_parameters() if p.requires_grad}
    assert not trainable & {"main_backbone", "focus_backbone", "fusions"} and "decoder" in trainable


def test_ema_decay_must_be_below_one():
    from efficientfuser.config import ConfigError

    with pytest.raises(ConfigError, match="train.ema_decay"):
        load_config("cpu_tiny", ["train.ema_decay=1.0"])


@pytest.mark.slow
@pytest.mark.parametrize("ema, workers", [(0.0, 0), (0.5, 1)])
def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tiny_data, tmp_path, ema, workers):
    # with a loader worker the resumed epoch's order and augmentation are drawn in the worker,
    # from the epoch the loader was restored to before its first iterator was made
    common = TINY + [
        "train.batch_size=4",
        "data.augment=true",
        f"train.ema_decay={ema}",
        f"train.num_workers={workers}",
    ]
    cfg = load_config("cpu_tiny", common + ["train.epochs=2"])
    straight = fit(
        cfg, str(tiny_data), None, tmp_path / "straight", accelerator="cpu", progress=False, load_pretrained=False
    )
    half = load_config("cpu_tiny", common + ["train.epochs=1"])
    first = fit(half, str(tiny_data), None, tmp_path / "resumed", accelerator="cpu", progress=False)
    fit(
        cfg,
        str(tiny_data),
        None,
        tmp_path / "resumed",
        accelerator="cpu",
        progress=False,
        resume=first / "checkpoints" / "last.ckpt",
    )
    a, b = _weights(straight / "last"), _weights(tmp_path / "resumed" / "last")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
    live = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    moved = [k for k in a if not torch.equal(a[k], live[f"model.{k}"])]
    assert bool(moved) == (ema > 0), moved[:3]  # exported: the average, not the live weights


@pytest.mark.slow
def test_a_training_killed_mid_epoch_resumes_to_the_uninterrupted_weights(tmp_path):
    # 2 epochs of 6 steps, a resume point every 2 steps; EMA and augmentation on, so the
    # point must restore the average and the loader's position within the epoch to match
    settings = TINY + [
        "model.main_backbone=efficientvit_m0",
        "train.batch_size=2",
        "train.epochs=2",
        "data.augment=true",
        "train.ema_decay=0.5",
        "train.checkpoint_every_steps=2",
    ]
    cfg = load_config("cpu_tiny", settings)
    data = tmp_path / "data"
    make_synthetic_dataset(data, routes=2, frames=10, cfg=cfg, seed=4)  # 2 x (10 - 4) = 12 samples
    straight = fit(cfg, str(data), None, tmp_path / "straight", accelerator="cpu", progress=False)
    out = tmp_path / "killed"
    point = out / "checkpoints" / "last.ckpt"
    # kill -9 right after step 3 of 12, by the child itself (tests/fakes/killed_training.py), so
    # the kill lands at the same step on every machine: the last point is step 2, mid-epoch 1
    child = subprocess.run(
        [sys.executable, "-m", "tests.fakes.killed_training", str(data), str(out), "3", *settings],
        cwd=Path(__file__).resolve().parents[1],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
    assert torch.load(point, weights_only=True)["global_step"] == 2
    fit(cfg, str(data), None, out, accelerator="cpu", progress=False, resume=point)
    a, b = _weights(straight / "last"), _weights(out / "last")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)


def test_a_resume_point_carries_the_rng_states(tmp_path):
    import random

    from efficientfuser.train.resume import ResumePoints

    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    saved = ResumePoints(tmp_path).state_dict()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(9), np.random.seed(9), random.seed(9)
    restored = ResumePoints(tmp_path)
    restored.load_state_dict(saved)
    restored.on_train_start(None, None)
    again = (torch.rand(3), np.random.rand(3), random.random())
    torch.testing.assert_close(again[0], expected[0])
    assert again[1].tolist() == expected[1].tolist() and again[2] == expected[2]


def test_the_loader_resumes_at_the_batch_after_the_last_trained(tiny_data):
    from efficientfuser.train.module import ResumableLoader

    cfg = load_config("cpu_tiny", TINY)
    ds = DrivingDataset(tiny_data, cfg, train=True)
    trained = {"n": 3}
    loader = ResumableLoader(ds, EpochSampler(ds, 0, True), 2, trained=lambda: trained["n"])
    loader.epoch_sampler.set_epoch(1)
    full = [b["speed"].tolist() for b in loader]
    state = loader.state_dict()
    assert state == {"epoch": 1, "batches": 3, "length": 4}
    again = ResumableLoader(ds, EpochSampler(ds, 0, True), 2, trained=lambda: 0)
    again.load_state_dict(state)
    assert [b["speed"].tolist() for b in again] == full[3:]
    assert len([b for b in again]) == 4  # the epoch after is whole
    again.load_state_dict(dict(state, batches=4))  # saved at the epoch's end
    assert again.epoch_sampler.epoch == 2 and again.epoch_sampler.skip == 0


def test_init_starts_from_the_checkpoint_and_refuses_another_shape(tiny_data, tmp_path):
    from efficientfuser.checkpoint import CheckpointError, save_checkpoint

    cfg = load_config(
        "cpu_tiny", TINY + ["train.epochs=1", "train.batch_size=8", "train.lr=1e-9", "train.lr_second_phase=1e-9"]
    )
    torch.manual_seed(5)
    start = save_checkpoint(tmp_path / "start", build_model(cfg.model, load_pretrained=False), cfg)
    fresh = fit(cfg, str(tiny_data), None, tmp_path / "fresh", accelerator="cpu", progress=False, load_pretrained=False)
    tuned = fit(
        cfg,
        str(tiny_data),
        None,
        tmp_path / "tuned",
        accelerator="cpu",
        progress=False,
        load_pretrained=False,
        init=start,
    )
    a, b, c = _weights(start), _weights(tuned / "last"), _weights(fresh / "last")
    # one step at lr 1e-9 leaves the initial weights: the tuned run started from the checkpoint
    key = "pos_embed"
    torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6)
    assert not torch.allclose(a[key], c[key])
    other = load_config("cpu_tiny", TINY + ["model.decoder_depth=2"])
    wrong = save_checkpoint(tmp_path / "wrong", build_model(other.model, load_pretrained=False), other)
    with pytest.raises(CheckpointError, match="unexpected keys"):
        fit(
            cfg,
            str(tiny_data),
            None,
            tmp_path / "bad",
            accelerator="cpu",
            progress=False,
            load_pretrained=False,
            init=wrong,
        )


@pytest.mark.slow
def test_ddp_on_cpu_with_two_processes_trains_one_epoch(tiny_data, tmp_path):
    out = tmp_path / "ddp"
    args = [
        sys.executable,
        "-m",
        "efficientfuser.cli",
        "train",
        "--config",
        "cpu_tiny",
        "--data",
        str(tiny_data),
        "--devices",
        "2",
        "--accelerator",
        "cpu",
        "--out",
        str(out),
        "--set",
        *TINY,
        "train.epochs=1",
        "train.batch_size=4",
    ]
    env = dict(os.environ, PL_DISABLE_FORK="1")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "last" / "model.safetensors").exists()
    metrics = (out / "csv" / "version_0" / "metrics.csv").read_text()
    assert "train/total" in metrics
