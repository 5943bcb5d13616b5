"""calibrate-mixing: eq. 4's k_c, k_w chosen on held-out frames, and written beside the weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from efficientfuser.checkpoint import save_checkpoint
from efficientfuser.cli import main
from efficientfuser.config import load_config
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.synthetic import make_synthetic_dataset
from efficientfuser.eval.calibrate import (
    CALIBRATION_FILE,
    K_LIMITS,
    BranchFrames,
    action_error,
    branch_frames,
    calibrate,
    choice_loss,
    dynamic_error,
)
from efficientfuser.model import build_model

TINY = [
    "model.main_size=[64, 64]",
    "model.focus_size=[64, 64]",
    "model.decoder_depth=1",
    "data.camera_size=[64, 144]",
    "data.augment=false",
    "train.num_workers=0",
]


def frames_where_each_branch_is_right_half_the_time(n: int = 200) -> BranchFrames:
    """The control branch is exact where its predicted loss is the smaller, the tracker elsewhere;
    the losses are in units (0.1 vs 1.0, 0.6 vs 0.2) that k = 1 weighs poorly."""
    rng = np.random.default_rng(0)
    expert = np.stack([rng.uniform(0, 0.7, n), rng.uniform(-0.5, 0.5, n), np.zeros(n)], axis=1)
    wrong = expert + np.array([0.0, 0.3, 0.0])
    ctrl_right = np.arange(n) % 2 == 0
    ctrl = np.where(ctrl_right[:, None], expert, wrong)
    traj = np.where(ctrl_right[:, None], wrong, expert)
    l_c = np.where(ctrl_right, 0.1, 0.6)
    l_w = np.where(ctrl_right, 1.0, 0.2)
    return BranchFrames(ctrl, traj, expert, l_c, l_w, np.arange(n) % 50 == 0)


def test_action_error_is_tcps_metric():
    assert action_error(np.array([0.5, 0.1, 0.0]), np.array([0.3, 0.0, 1.0])) == pytest.approx(0.2 + 0.5 + 1.0)


def test_calibration_picks_the_k_that_trusts_the_right_branch():
    frames = frames_where_each_branch_is_right_half_the_time()
    cfg = load_config("sim_demo")
    result = calibrate(frames, cfg)
    e = result.errors
    assert e["control"] == pytest.approx(0.75) and e["trajectory"] == pytest.approx(0.75)  # 5 x 0.3 half the time
    assert e["dynamic_k1"] == pytest.approx(dynamic_error(frames, 1.0, 1.0, cfg.control.max_throttle))
    assert e["dynamic_calibrated"] < 0.1 * min(e["control"], e["trajectory"], e["tcp"], e["dynamic_k1"])
    assert result.branch_choice == 1.0 and result.frames == 200
    # the chosen pair separates the two cases: k_w 1.0 - k_c 0.1 >> 0 and k_w 0.2 - k_c 0.6 << 0
    assert result.k_w - 0.1 * result.k_c > 5 and 0.2 * result.k_w - 0.6 * result.k_c < -5


def test_branch_choice_reads_prefer_as_the_probability_of_the_closer_branch():
    frames = frames_where_each_branch_is_right_half_the_time()
    result = calibrate(frames, load_config("sim_demo"), objective="branch_choice")
    assert result.objective == "branch_choice" and result.branch_choice == 1.0
    assert choice_loss(frames, result.k_c, result.k_w) < 0.01 < choice_loss(frames, 1.0, 1.0)
    # the control branch closer on 3 frames in 4, the losses telling nothing: Prefer ~ 0.75
    flat = BranchFrames(frames.ctrl, frames.traj, frames.expert, np.ones(200), np.ones(200) * 2, frames.route_starts)
    flat.ctrl[1::4] = flat.expert[1::4]
    flat.traj[1::4] += 0.5
    p = calibrate(flat, load_config("sim_demo"), objective="branch_choice").prefer_mean
    assert 0.6 < p < 0.9


@pytest.mark.parametrize("objective", ["mix_error", "branch_choice"])
def test_equal_branches_keep_k_at_one(objective):
    f = frames_where_each_branch_is_right_half_the_time()
    same = BranchFrames(f.ctrl, f.ctrl.copy(), f.expert, f.loss_control, f.loss_waypoint, f.route_starts)
    result = calibrate(same, load_config("sim_demo"), objective=objective)
    assert (result.k_c, result.k_w) == (1.0, 1.0)


def _frames_with_losses(l_c, l_w, ctrl_closer) -> BranchFrames:
    n = len(l_c)
    expert = np.zeros((n, 3))
    wrong = expert + np.array([0.0, 0.3, 0.0])
    ctrl = np.where(ctrl_closer[:, None], expert, wrong)
    traj = np.where(ctrl_closer[:, None], wrong, expert)
    return BranchFrames(ctrl, traj, expert, np.asarray(l_c, float), np.asarray(l_w, float), np.arange(n) % 50 == 0)


def test_an_optimum_past_the_grids_edge_is_found_by_widening_it():
    # the waypoint loss tells the branches apart (the control branch closer 9 times in 10 where it
    # is 1.0, once in 10 where it is 0.2), the control loss is a large constant: Prefer 0.9 and 0.1
    # want k_w - 1000 k_c = 2.2 and 0.2 k_w - 1000 k_c = -2.2, so k_w = 5.5 and k_c = 0.0033,
    # below the first grid's 0.01
    rng = np.random.default_rng(1)
    n = 400
    ctrl_closer = rng.uniform(size=n) < np.where(np.arange(n) % 2 == 0, 0.9, 0.1)
    frames = _frames_with_losses(np.full(n, 1000.0), np.where(np.arange(n) % 2 == 0, 1.0, 0.2), ctrl_closer)
    result = calibrate(frames, load_config("sim_demo"), objective="branch_choice")
    assert 0.002 < result.k_c < 0.005 and 4.0 < result.k_w < 7.0
    assert result.edge == {"k_c": None, "k_w": None}
    # a control loss that is larger where the control branch is the closer: k_c wants to be
    # below 0, and stays at the widened grid's limit, which the record says
    ctrl_closer = np.arange(n) % 2 == 0
    frames = _frames_with_losses(np.where(ctrl_closer, 2.0, 1.0), np.ones(n), ctrl_closer)
    result = calibrate(frames, load_config("sim_demo"), objective="branch_choice")
    assert result.k_c == K_LIMITS[0] and result.edge["k_c"] == "low"


def test_empty_held_out_data_is_refused():
    f = frames_where_each_branch_is_right_half_the_time(0)
    with pytest.raises(ValueError, match="no frames"):
        calibrate(f, load_config("sim_demo"))


def test_the_tracker_restarts_at_each_routes_first_frame_across_roots(tmp_path):
    cfg = load_config("cpu_tiny", TINY)
    make_synthetic_dataset(tmp_path / "a", routes=2, frames=10, cfg=cfg, seed=5)
    make_synthetic_dataset(tmp_path / "b", routes=1, frames=10, cfg=cfg, seed=6)
    data = DrivingDataset([tmp_path / "a", tmp_path / "b"], cfg, train=False)
    torch.manual_seed(0)
    frames = branch_frames(build_model(cfg.model, load_pretrained=False).eval(), cfg, data, progress=False)
    assert np.flatnonzero(frames.route_starts).tolist() == [0, 6, 12]  # 10 frames, 6 with futures


def test_command_writes_k_into_the_checkpoints_config(tmp_path, capsys):
    cfg = load_config("cpu_tiny", TINY)
    make_synthetic_dataset(tmp_path / "heldout", routes=2, frames=10, cfg=cfg, seed=5)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model, load_pretrained=False), cfg)
    assert (
        main(
            [
                "calibrate-mixing",
                "--checkpoint",
                str(tmp_path / "ckpt"),
                "--data",
                str(tmp_path / "heldout"),
                "--objective",
                "mix_error",
                "--no-progress",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "ckpt" / CALIBRATION_FILE).read_text())
    saved = load_config(tmp_path / "ckpt" / "config.yaml")
    assert (saved.model.k_c, saved.model.k_w) == (report["k_c"], report["k_w"])
    assert report["frames"] == 2 * (10 - 4)
    assert set(report["errors"]) == {"control", "trajectory", "tcp", "dynamic_k1", "dynamic_calibrated"}
    assert report["errors"]["dynamic_calibrated"] <= report["errors"]["dynamic_k1"] + 1e-12
    assert "TCP's fixed mix" in printed and f"k_c = {report['k_c']:g}" in printed
    assert ckpt.exists()
    assert (
        main(
            [
                "calibrate-mixing",
                "--checkpoint",
                str(tmp_path / "ckpt"),
                "--data",
                str(tmp_path / "nowhere"),
                "--no-progress",
            ]
        )
        == 2
    )
    assert (
        main(
            [
                "calibrate-mixing",
                "--checkpoint",
                str(tmp_path / "ckpt"),
                "--data",
                str(tmp_path / "heldout"),
                "--objective",
                "guess",
            ]
        )
        == 2
    )
