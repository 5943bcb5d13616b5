"""DrivingPolicy with a fake model: the normal path with hand-computed controls, every safety
case, controls in range over random outputs, and the mixing rule chosen by the config."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from efficientfuser.config import Config, ControlConfig, DataConfig, ModelConfig
from efficientfuser.control.policy import DrivingPolicy, SensorReadings, TorchModel

CAMERA = (64, 128)
ROUTE = [((0.0, 0.0), 4), ((10.0, 0.0), 4), ((50.0, 0.0), 3), ((100.0, 0.0), 4)]


def small_config(mixing: str = "dynamic") -> Config:
    return Config(
        model=ModelConfig(main_size=(64, 64), focus_size=(32, 32)),
        data=DataConfig(camera_size=CAMERA, augment=False),
        control=ControlConfig(mixing=mixing),
    )


class FakeModel:
    """Straight waypoints (desired 4 m/s), Beta giving throttle 1/3 and steer 0, predicted losses
    giving Prefer sigmoid(0.5 - 0.1) at k = 1; its own ``prefer`` output (0.6) is not used."""

    def __init__(self, **override):
        self.outputs = {
            "waypoints": np.array([[[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]]]),
            "alpha": np.array([[3.0, 2.0]]),
            "beta": np.array([[2.0, 2.0]]),
            "pred_loss_control": np.array([[0.1]]),
            "pred_loss_waypoint": np.array([[0.5]]),
            "prefer": np.array([[0.6]]),
        }
        self.outputs.update(override)
        self.calls: list[dict] = []

    def __call__(self, inputs):
        self.calls.append(inputs)
        return {k: v for k, v in self.outputs.items() if v is not None}


def stamps_at(t: float, **override) -> dict[str, float]:
    """Every reading stamped at ``t`` (the speed one frame earlier), but for ``override``."""
    return {"front_rgb": t, "focus_rgb": t, "speed": t - 0.05, "position": t, "gps": t, "compass": t, **override}


def readings(**override) -> SensorReadings:
    t = override.get("timestamp", 10.0)
    base = dict(
        front_rgb=np.full((*CAMERA, 3), 100, np.uint8),
        speed=3.0,
        position=(0.0, 0.0),
        compass=0.0,
        timestamp=t,
        stamps=stamps_at(t),
    )
    base.update(override)
    return SensorReadings(**base)


def policy(model=None, mixing="dynamic") -> DrivingPolicy:
    p = DrivingPolicy(model or FakeModel(), small_config(mixing))
    p.set_route(ROUTE)
    return p


def assert_full_brake(controls, diag, reason_part):
    assert (controls.throttle, controls.steer, controls.brake) == (0.0, 0.0, 1.0)
    assert diag["branch"] == "safety"
    assert reason_part in diag["reason"], diag["reason"]


def test_normal_step_dynamic_hand_numbers():
    model = FakeModel()
    controls, diag = policy(model).step(readings())
    # tracker: desired 4 m/s, speed 3 -> throttle 0.75 (clipped), steer 0; control branch 1/3
    # mix with Prefer p = sigmoid(0.5 - 0.1): p * 1/3 + (1 - p) * 0.75
    p = 1 / (1 + math.exp(-0.4))
    assert controls.throttle == pytest.approx(p / 3 + (1 - p) * 0.75)
    assert controls.steer == pytest.approx(0.0) and controls.brake == 0.0
    assert diag["branch"] == "ctrl" and diag["control_weight"] == pytest.approx(p)
    assert diag["reason"] is None
    assert diag["target_point"] == pytest.approx((10.0, 0.0))  # north of us, facing north
    assert diag["ctrl"]["throttle"] == pytest.approx(1 / 3) and diag["traj"]["throttle"] == 0.75
    assert diag["pred_loss_control"] == pytest.approx(0.1)
    assert diag["prefer"] == pytest.approx(p) and diag["prefer_network"] == pytest.approx(0.6)
    assert len(diag["waypoints"]) == 4
    batch = model.calls[0]
    assert batch["main"].shape == (1, 3, 64, 64) and batch["focus"].shape == (1, 3, 32, 32)
    assert batch["speed"].tolist() == [[pytest.approx(3.0 / 12.0)]]
    assert batch["target_point"].shape == (1, 2) and batch["command"].shape == (1, 6)


def test_tcp_mixing_chosen_by_config():
    controls, diag = policy(mixing="tcp").step(readings())
    # not turning: 0.3 on the control branch, 0.7 on the tracker: 0.3/3 + 0.7 * 0.75 = 0.625
    assert controls.throttle == pytest.approx(0.625)
    assert diag["branch"] == "traj" and diag["control_weight"] == pytest.approx(0.3)
    assert diag["mixing"] == "tcp"


def test_tcp_mixing_switches_to_control_branch_when_turning():
    # control branch steer: mode (5-1)/(5+2-2) = 0.8 -> 0.6; tracker steer 0 (straight ahead)
    p = policy(FakeModel(alpha=np.array([[3.0, 5.0]]), beta=np.array([[2.0, 2.0]])), mixing="tcp")
    steps = [p.step(readings()) for _ in range(12)]
    # not turning: final steer 0.3 * 0.6 = 0.18 > 0.1; after 11 such steps TCP calls it turning
    assert [d["branch"] for _, d in steps] == ["traj"] * 11 + ["ctrl"]
    assert steps[0][0].steer == pytest.approx(0.18)
    assert steps[11][0].steer == pytest.approx(0.42)  # 0.7 * 0.6
    p.reset()
    assert p.step(readings())[1]["branch"] == "traj"


def test_beta_decode_chosen_by_config():
    # steer Beta(2, 0.9): TCP's rule gives full lock (beta <= 1 < alpha), the mean 2 * 2/2.9 - 1
    fake = dict(alpha=np.array([[3.0, 2.0]]), beta=np.array([[2.0, 0.9]]))
    assert policy(FakeModel(**fake)).step(readings())[1]["ctrl"]["steer"] == pytest.approx(1.0)
    cfg = small_config()
    cfg.control = ControlConfig(beta_decode="mean")
    p = DrivingPolicy(FakeModel(**fake), cfg)
    p.set_route(ROUTE)
    diag = p.step(readings())[1]
    assert diag["ctrl"]["steer"] == pytest.approx(2 * 2.0 / 2.9 - 1)
    assert diag["ctrl"]["throttle"] == pytest.approx(2 * 3.0 / 5.0 - 1)  # the mean, not the mode's 1/3
    with pytest.raises(ValueError, match="control.beta_decode"):
        ControlConfig(beta_decode="mode")


def test_prefer_computed_from_losses_when_model_gives_none():
    controls, diag = policy(FakeModel(prefer=None)).step(readings())
    assert diag["prefer"] == pytest.approx(1 / (1 + math.exp(-0.4)))  # sigmoid(0.5 - 0.1)
    assert diag["prefer_network"] is None


def test_prefer_uses_the_configs_calibrated_k():
    """calibrate-mixing writes k_c, k_w into config.yaml, not into the exported graph."""
    p = DrivingPolicy(FakeModel(), small_config())
    p.cfg.model.k_c, p.cfg.model.k_w = 10.0, 0.5
    p.set_route(ROUTE)
    _, diag = p.step(readings())
    assert diag["prefer"] == pytest.approx(1 / (1 + math.exp(-(0.5 * 0.5 - 10.0 * 0.1))))


@pytest.mark.parametrize("mixing, weight", [("control", 1.0), ("trajectory", 0.0)])
def test_one_branch_mixing_modes(mixing, weight):
    controls, diag = policy(mixing=mixing).step(readings())
    assert diag["control_weight"] == weight
    assert controls.throttle == pytest.approx(1 / 3 if weight else 0.75)


def test_gps_position():
    p = DrivingPolicy(FakeModel(), small_config())
    p.set_route([((0.0, 0.0), 4), ((1e-4, 0.0), 4), ((2e-4, 0.0), 4)], gps=True)
    _, diag = p.step(readings(position=None, gps=(0.0, 0.0)))
    assert diag["target_point"] == pytest.approx((11.132460662786, 0.0))


@pytest.mark.parametrize(
    "override, reason",
    [
        (dict(front_rgb=None), "missing front_rgb"),
        (dict(speed=None), "missing speed"),
        (dict(speed=float("nan")), "speed is not finite"),
        (dict(speed=float("inf")), "speed is not finite"),
        (dict(stamps=stamps_at(10.0, speed=9.0)), "stale speed"),
        (dict(stamps=stamps_at(10.0, front_rgb=9.2)), "stale front_rgb"),
        (dict(front_rgb=np.zeros((*CAMERA, 4), np.uint8)), "malformed front_rgb"),
        (dict(front_rgb=np.zeros(CAMERA, np.uint8)), "malformed front_rgb"),
        (dict(front_rgb=np.zeros((*CAMERA, 3), np.float32)), "malformed front_rgb"),
        (dict(front_rgb=np.zeros((50, 50, 3), np.uint8)), "bad input: front_rgb"),
        (dict(front_rgb="not an image"), "malformed front_rgb"),
        (dict(position=None), "missing position"),
        (dict(position=(float("nan"), 0.0)), "position"),
        (dict(compass=None), "missing compass"),
        (dict(compass=float("inf")), "compass is not finite"),
    ],
)
def test_bad_readings_give_full_brake(override, reason, caplog):
    model = FakeModel()
    with caplog.at_level(logging.WARNING, logger="efficientfuser.control.policy"):
        controls, diag = policy(model).step(readings(**override))
    assert_full_brake(controls, diag, reason)
    assert not model.calls
    assert reason in caplog.text


def test_nan_compass_reads_as_north():
    controls, diag = policy().step(readings(compass=float("nan")))
    assert diag["reason"] is None and diag["target_point"] == pytest.approx((10.0, 0.0))


@pytest.mark.parametrize(
    "override, reason",
    [
        (dict(waypoints=np.array([[[2.0, np.nan], [4, 0], [6, 0], [8, 0]]])), "'waypoints' is not finite"),
        (dict(alpha=np.array([[np.inf, 2.0]])), "'alpha' is not finite"),
        (dict(pred_loss_control=np.array([[np.nan]])), "'pred_loss_control' is not finite"),
        (dict(prefer=np.array([[np.nan]])), "'prefer' is not finite"),
        (dict(beta=np.array([[0.0, 2.0]])), "must be > 0"),
        (dict(waypoints=np.zeros((1, 4, 3))), "expected (1, N>=2, 2)"),
        (dict(alpha=None), "lacks 'alpha'"),
    ],
)
def test_bad_model_outputs_give_full_brake(override, reason):
    assert_full_brake(*policy(FakeModel(**override)).step(readings()), reason)


def test_model_raising_gives_full_brake():
    def broken(inputs):
        raise RuntimeError("CUDA error: device lost")

    assert_full_brake(*policy(broken).step(readings()), "model raised RuntimeError: CUDA error")
    assert_full_brake(*policy(lambda inputs: [1, 2]).step(readings()), "not a dict")


def test_no_route_gives_full_brake():
    assert_full_brake(*DrivingPolicy(FakeModel(), small_config()).step(readings()), "no route")


def test_recovers_after_a_safety_brake():
    p = policy()
    assert p.step(readings(speed=None))[1]["branch"] == "safety"
    assert p.step(readings())[1]["branch"] == "ctrl"


@pytest.mark.parametrize("mixing", ["dynamic", "tcp"])
def test_controls_stay_in_range_over_random_outputs(mixing):
    rng = np.random.default_rng(1)
    cfg = small_config(mixing)
    model = FakeModel()
    p = policy(model, mixing)
    for _ in range(150):
        model.outputs = {
            "waypoints": rng.normal(0, 10, size=(1, 4, 2)) * rng.choice([0.01, 1, 100]),
            "alpha": rng.uniform(1e-3, 20, size=(1, 2)),
            "beta": rng.uniform(1e-3, 20, size=(1, 2)),
            "pred_loss_control": rng.normal(0, 5, size=(1, 1)),
            "pred_loss_waypoint": rng.normal(0, 5, size=(1, 1)),
            "prefer": rng.uniform(-0.5, 1.5, size=(1, 1)),
        }
        controls, diag = p.step(
            readings(speed=float(rng.uniform(0, 15)), compass=float(rng.uniform(-math.pi, math.pi)))
        )
        assert 0.0 <= controls.throttle <= cfg.control.max_throttle
        assert -1.0 <= controls.steer <= 1.0 and 0.0 <= controls.brake <= 1.0
        assert diag["reason"] is None, diag["reason"]
        if controls.brake > 0.5:
            assert controls.throttle == 0.0


def test_to_moves_a_torch_network_and_leaves_any_other_as_it_is():
    import torch

    module = torch.nn.Linear(2, 2)
    p = DrivingPolicy(TorchModel(module), small_config())
    assert p.to("cpu") is p and p.model.device == "cpu" and module.weight.device.type == "cpu"
    fake = FakeModel()
    assert DrivingPolicy(fake, small_config()).to("cpu").model is fake  # not a torch network


def test_torch_model_adapter():
    torch = pytest.importorskip("torch")

    class Tiny(torch.nn.Module):
        def forward(self, main, focus, speed, target_point, command):
            b = main.shape[0]
            return {
                "waypoints": torch.tensor([[[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]]]).expand(b, -1, -1),
                "alpha": torch.full((b, 2), 2.0),
                "beta": torch.full((b, 2), 2.0),
                "pred_loss_control": speed * 0,
                "pred_loss_waypoint": speed * 0 + 1.0,
                "prefer": torch.full((b, 1), 0.7),
            }

    controls, diag = policy(TorchModel(Tiny())).step(readings())
    # ctrl: acc 0, steer 0; tracker throttle 0.75; Prefer p = sigmoid(1 - 0): p * 0 + (1 - p) * 0.75
    p = 1 / (1 + math.exp(-1.0))
    assert diag["reason"] is None and controls.throttle == pytest.approx((1 - p) * 0.75)


@pytest.mark.slow
def test_from_checkpoint_torch(tmp_path):
    pytest.importorskip("efficientfuser.checkpoint")
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.model import build_model

    cfg = small_config()
    cfg.model = ModelConfig(main_size=(64, 64), focus_size=(64, 64), decoder_depth=1)
    save_checkpoint(tmp_path / "ckpt", build_model(cfg.model, load_pretrained=False), cfg)
    p = DrivingPolicy.from_checkpoint(tmp_path / "ckpt", backend="torch")
    assert p.cfg.model.decoder_depth == 1 and p.cfg.control.backend == "torch"
    p.set_route(ROUTE)
    controls, diag = p.step(readings())
    assert diag["reason"] is None, diag["reason"]
    assert 0 <= controls.throttle <= 0.75 and -1 <= controls.steer <= 1 and 0 <= controls.brake <= 1


def test_focus_camera_required_when_configured():
    cfg = small_config()
    cfg.agent.focus_camera = True
    p = DrivingPolicy(FakeModel(), cfg)
    p.set_route(ROUTE)
    assert_full_brake(*p.step(readings()), "missing focus_rgb")
    _, diag = p.step(readings(focus_rgb=np.zeros((40, 40, 3), np.uint8)))
    assert diag["reason"] is None


def test_creep_unit_timing():
    from efficientfuser.control.creep import Creep
    from efficientfuser.control.mixing import Controls

    off = Creep(0.0, 1.5, 0.4)
    assert not any(off.active(t, 0.0) for t in np.arange(0, 60, 0.2))
    c = Creep(after_s=10.0, for_s=1.0, throttle=0.4)
    # standing from t=0: nothing until 10 s, then 1 s of creep, then the wait starts over
    states = {round(t, 1): c.active(t, 0.0) for t in np.arange(0.0, 23.0, 0.5)}
    assert [t for t, on in states.items() if on] == [10.0, 10.5, 21.0, 21.5]
    # moving resets the wait
    c.reset()
    assert not c.active(0.0, 0.0) and not c.active(9.5, 0.0)
    assert not c.active(9.8, 2.0) and not c.active(19.5, 0.0) and c.active(29.5, 0.0)
    # while creeping: the throttle is at least creep_throttle, no brake, the policy's steer
    assert c.apply(Controls(0.0, 0.3, 1.0)).as_tuple() == (0.4, 0.3, 0.0)
    assert c.apply(Controls(0.6, -0.2, 0.0)).as_tuple() == (0.6, -0.2, 0.0)


def test_creep_in_policy_after_standing():
    braking = FakeModel(
        waypoints=np.zeros((1, 4, 2)), alpha=np.array([[1.5, 2.0]]), beta=np.array([[6.0, 2.0]])
    )  # stand: zero waypoints, braking Beta
    cfg = small_config()
    cfg.control = ControlConfig(creep_after_s=2.0, creep_for_s=0.5, creep_throttle=0.3)
    p = DrivingPolicy(braking, cfg)
    p.set_route(ROUTE)
    out = [p.step(readings(speed=0.0, timestamp=t)) for t in np.arange(0.0, 3.0, 0.2)]
    branches = [d["branch"] for _, d in out]
    first = branches.index("creep")
    assert first == 10  # 2.0 s of standing
    assert branches[first : first + 3] == ["creep"] * 3  # 2.0, 2.2, 2.4 < 2.5
    assert branches[first + 3] != "creep"
    for (c, _), b in zip(out, branches):
        if b == "creep":
            assert (c.throttle, c.brake) == (0.3, 0.0)
        else:
            assert c.throttle == 0.0 and c.brake > 0
    # off by default; bad settings are refused with the field named
    assert "creep" not in [
        policy(braking).step(readings(speed=0.0, timestamp=t))[1]["branch"] for t in np.arange(0.0, 30.0, 1.0)
    ]
    with pytest.raises(ValueError, match="control.creep_throttle"):
        ControlConfig(creep_throttle=0.9)  # above max_throttle 0.75
    with pytest.raises(ValueError, match="control.creep_after_s"):
        ControlConfig(creep_after_s=-1.0)


@pytest.mark.parametrize(
    "override, reason",
    [
        (dict(position=(1e300, 0.0)), "position (1e+300, 0.0) is beyond the network's float32 range"),
        (dict(position=(3e38, 3e38), compass=0.7), "does not fit the network's float32 input"),
        (dict(timestamp="10.0"), "timestamp is not a real number"),
        (dict(timestamp=True), "timestamp is not a real number"),
        (dict(stamps=stamps_at(10.0, front_rgb="10.0")), "stamps['front_rgb'] is not a real number"),
        (dict(stamps=stamps_at(10.0, compass=None)), "missing stamps['compass']"),
    ],
)
def test_overflowing_target_and_string_stamps_brake(override, reason):
    model, r = FakeModel(), readings()
    for name, value in override.items():
        setattr(r, name, value)
    assert_full_brake(*policy(model).step(r), reason)
    assert not model.calls


def test_clock_going_back_brakes_once_and_reset_forgets_it():
    p = policy()
    assert p.step(readings(timestamp=10.0))[1]["reason"] is None
    assert p.step(readings(timestamp=10.0))[1]["reason"] is None  # the same time again is no fault
    assert_full_brake(*p.step(readings(timestamp=9.0)), "clock fault: time went back from 10.0 s to 9.0 s")
    assert p.step(readings(timestamp=9.05))[1]["reason"] is None  # the next tick follows the new clock
    p.reset()  # a new episode may start its clock anew
    assert p.step(readings(timestamp=1.0))[1]["reason"] is None
