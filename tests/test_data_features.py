"""The one sensor -> model-input path (efficientfuser.data.features)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efficientfuser.config import config_from_dict
from efficientfuser.data.features import command_index, command_one_hot, global_to_ego, model_inputs, views_from_images

CFG = config_from_dict({"model": {"main_size": [64, 64], "focus_size": [64, 64]}, "data": {"camera_size": [64, 160]}})


def test_main_view_is_the_centre_crop():
    img = np.zeros((64, 160, 3), np.uint8)
    img[..., 0] = np.arange(160, dtype=np.uint8)[None, :]  # red = column index
    img[..., 1] = np.arange(64, dtype=np.uint8)[:, None]  # green = row index
    main, focus = views_from_images(img, CFG)
    assert main.shape == (3, 64, 64) and main.dtype == np.float32
    assert focus.shape == (3, 64, 64) and focus.dtype == np.float32
    np.testing.assert_allclose(main[0, 0], np.arange(48, 112) / 255.0, atol=1e-6)
    np.testing.assert_allclose(main[1, :, 0], np.arange(64) / 255.0, atol=1e-6)
    assert 0.0 <= main.min() and main.max() <= 1.0


def test_focus_view_is_the_centre_of_the_main_view():
    img = np.zeros((64, 160, 3), np.uint8)
    img[..., 2] = 255  # blue everywhere ...
    img[16:48, 64:96] = (255, 0, 0)  # ... red centre 32x32 = focus crop
    main, focus = views_from_images(img, CFG)
    np.testing.assert_array_equal(focus[0], 1.0)  # focus: all red
    np.testing.assert_array_equal(focus[2], 0.0)
    assert main[2, 0, 0] == 1.0 and main[0, 32, 32] == 1.0  # main: blue border, red centre
    assert main[2].mean() == pytest.approx(0.75)  # 3/4 of the main crop is blue


def test_focus_camera_is_resized_instead():
    img = np.zeros((64, 160, 3), np.uint8)
    focus_cam = np.zeros((32, 40, 3), np.uint8)
    focus_cam[..., 1] = 200
    _, focus = views_from_images(img, CFG, focus_rgb=focus_cam)
    assert focus.shape == (3, 64, 64)
    np.testing.assert_allclose(focus[1], 200 / 255.0, atol=1e-6)
    np.testing.assert_array_equal(focus[0], 0.0)


def test_small_camera_is_upscaled_before_cropping():
    cfg = config_from_dict(
        {"model": {"main_size": [64, 64], "focus_size": [32, 32]}, "data": {"camera_size": [32, 48]}}
    )
    img = np.full((32, 48, 3), 77, np.uint8)
    main, focus = views_from_images(img, cfg)
    assert main.shape == (3, 64, 64) and focus.shape == (3, 32, 32)
    np.testing.assert_allclose(main, 77 / 255.0, atol=1e-6)


@pytest.mark.parametrize(
    "bad, word",
    [
        (np.zeros((64, 160, 3), np.float32), "uint8"),
        (np.zeros((64, 160), np.uint8), "(H, W, 3)"),
        (np.zeros((64, 150, 3), np.uint8), "data.camera_size"),
    ],
)
def test_views_reject_bad_images(bad, word):
    with pytest.raises(ValueError, match="front_rgb") as err:
        views_from_images(bad, CFG)
    assert word in str(err.value)


def test_global_to_ego_heading_north():
    # theta = 0 (north): 2 m north, 1 m east of the ego is 2 m ahead, 1 m to the right.
    out = global_to_ego(np.array([[12.0, 21.0]]), np.array([10.0, 20.0]), 0.0)
    np.testing.assert_allclose(out, [[2.0, -1.0]], atol=1e-12)


def test_global_to_ego_heading_east_and_south():
    # theta = pi/2 (east): 1 m north, 2 m east is 2 m ahead, 1 m to the left.
    np.testing.assert_allclose(global_to_ego(np.array([1.0, 2.0]), np.zeros(2), math.pi / 2), [2.0, 1.0], atol=1e-12)
    # theta = pi (south): 3 m south, 1 m east is 3 m ahead, 1 m to the left.
    np.testing.assert_allclose(global_to_ego(np.array([-3.0, 1.0]), np.zeros(2), math.pi), [3.0, 1.0], atol=1e-12)
    pts = np.zeros((5, 4, 2))
    assert global_to_ego(pts, np.zeros(2), 0.3).shape == (5, 4, 2)


def test_command_one_hot_tcp_order():
    assert command_one_hot(-1).tolist() == [0, 0, 0, 1, 0, 0]  # VOID -> LANEFOLLOW
    assert command_one_hot(1).tolist() == [1, 0, 0, 0, 0, 0]  # LEFT
    assert command_one_hot(3).tolist() == [0, 0, 1, 0, 0, 0]  # STRAIGHT
    assert command_one_hot(6).tolist() == [0, 0, 0, 0, 0, 1]  # CHANGELANERIGHT
    assert command_one_hot(4).dtype == np.float32
    assert [command_index(c) for c in (1, 2, 3, 4, 5, 6)] == [0, 1, 2, 3, 4, 5]
    for bad in (0, 7, 2.5):
        with pytest.raises(ValueError, match="command"):
            command_one_hot(bad)


def test_model_inputs_values_and_shapes():
    img = np.zeros((64, 160, 3), np.uint8)
    out = model_inputs(img, 6.0, np.array([3.0, -1.5]), 2, CFG)
    assert set(out) == {"main", "focus", "speed", "target_point", "command"}
    assert out["speed"].tolist() == [0.5] and out["speed"].dtype == np.float32
    assert out["target_point"].tolist() == [3.0, -1.5] and out["target_point"].dtype == np.float32
    assert out["command"].tolist() == [0, 1, 0, 0, 0, 0]
    assert out["main"].shape == (3, 64, 64)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"speed": float("nan")}, "speed"),
        ({"speed": float("inf")}, "speed"),
        ({"target_point_ego": np.array([np.nan, 0.0])}, "target_point"),
        ({"target_point_ego": np.array([1.0, 2.0, 3.0])}, "target_point"),
        ({"command": float("nan")}, "command"),
    ],
)
def test_model_inputs_reject_bad_values(kwargs, field):
    args = {
        "front_rgb": np.zeros((64, 160, 3), np.uint8),
        "speed": 1.0,
        "target_point_ego": np.zeros(2),
        "command": 4,
        "cfg": CFG,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        model_inputs(**args)
