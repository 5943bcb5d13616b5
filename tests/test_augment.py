"""Training-image augmentation: ``data.augment`` none / jitter / tcp, and each of TCP's ops."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from efficientfuser.config import ConfigError, config_from_dict
from efficientfuser.data.augment import apply_jitter, draw_jitter
from efficientfuser.data.dataset import SAMPLE_KEYS, DrivingDataset
from efficientfuser.data.synthetic import make_synthetic_dataset
from efficientfuser.data.tcp_augment import (
    OPS,
    Step,
    TcpAugment,
    apply_tcp,
    draw_tcp,
    gaussian_blur,
    tcp_reads,
    tcp_schedule,
)
from tests.test_data import CFG

FULL = 32 * 200000 * 40  # reads far along TCP's schedule: every op on every image


def _with(**data) -> object:
    cfg = copy.deepcopy(CFG)
    for key, value in data.items():
        setattr(cfg.data, key, value)
    return cfg


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("augment")
    make_synthetic_dataset(root, 1, 8, CFG)  # 4 samples
    return root


def _views(ds, i):
    s = ds[i]
    return s["main"].numpy(), s["focus"].numpy()


# ----------------------------------------------------------------------------------------------
# the switch


def test_augment_reads_older_configs_and_names_its_kinds():
    assert CFG.data.augment == "jitter"
    assert config_from_dict({"data": {"augment": True}}).data.augment == "jitter"
    assert config_from_dict({"data": {"augment": False}}).data.augment == "none"
    assert config_from_dict({"data": {"augment": False}}).to_dict()["data"]["augment"] == "none"
    assert config_from_dict({"data": {"augment": "tcp"}}).data.augment == "tcp"
    with pytest.raises(ConfigError, match="data.augment: must be one of none, jitter, tcp, got 'strong'"):
        config_from_dict({"data": {"augment": "strong"}})
    with pytest.raises(ConfigError, match="data.augment: must be a string, got 1"):
        config_from_dict({"data": {"augment": 1}})
    with pytest.raises(ConfigError, match="data.augment_schedule: must be one of epoch, run"):
        config_from_dict({"data": {"augment_schedule": "step"}})
    with pytest.raises(ConfigError, match="data.augment_workers: must be >= 1, got 0"):
        config_from_dict({"data": {"augment_workers": 0}})


def test_none_gives_the_images_and_jitter_gives_the_same_numbers_as_before(data):
    val = DrivingDataset(data, CFG, train=False)
    off = DrivingDataset(data, _with(augment="none"), train=True)
    jitter = DrivingDataset(data, CFG, train=True)
    jitter.set_epoch(3)
    # the draws of before the kinds, kept: the jitter of (seed 0, epoch 0, index 2)
    j = draw_jitter(0, 0, 2)
    assert (j.brightness, j.contrast, j.saturation) == pytest.approx(
        (1.0142972200612943, 0.9418814636678929, 0.8945507460912775), abs=1e-15
    )
    img = np.arange(48, dtype=np.float32).reshape(3, 4, 4) / 47
    np.testing.assert_allclose(
        apply_jitter(img, draw_jitter(7, 3, 11)).ravel()[[0, 5, 17, 33, 47]],
        [0.05896768, 0.16703427, 0.40857083, 0.7365607, 1.0],
        rtol=1e-6,
    )
    for i in range(len(val)):
        plain = _views(val, i)
        for view, unaugmented in zip(_views(off, i), plain):
            np.testing.assert_array_equal(view, unaugmented)
        jittered = _views(jitter, i)
        for view, unaugmented in zip(jittered, plain):
            np.testing.assert_array_equal(view, apply_jitter(unaugmented, draw_jitter(CFG.train.seed, 3, i)))


# ----------------------------------------------------------------------------------------------
# TCP's pipeline


def test_tcp_schedule_and_count_are_tcps():
    start = tcp_schedule(0)
    assert (start.frequency, start.per_channel, start.blur, start.add) == (0.05, 0.0, 0.5, 10.0)
    assert start.dropout == pytest.approx(0.03856658) and start.multiply == start.contrast == (1.0, 1.0)
    mid = tcp_schedule(32 * 100000)  # TCP's iteration 100000
    assert (mid.frequency, mid.per_channel, mid.blur, mid.add) == pytest.approx((0.55, 0.1, 1.0, 20.0))
    assert mid.multiply == pytest.approx((0.818, 2.25)) and mid.contrast == pytest.approx((0.9, 1.1))
    assert mid.dropout == pytest.approx(0.198667 + (0.03856658 - 0.198667) / (1 + (100000 / 196416.6) ** 1.863486))
    assert tcp_schedule(FULL).frequency == 1.0 and tcp_schedule(FULL).per_channel == 1.0
    assert tcp_reads(epoch=5, index=80, epoch_length=100, schedule="epoch", workers=8) == 10.0
    assert tcp_reads(epoch=2, index=5, epoch_length=100, schedule="run", workers=8) == 205.0


def test_tcp_is_deterministic_differs_by_index_and_stays_in_range():
    image = np.random.default_rng(0).uniform(0, 1, size=(3, 32, 48)).astype(np.float32)
    a = draw_tcp(1, 2, 3, FULL)
    assert a == draw_tcp(1, 2, 3, FULL) and sorted(s.op for s in a.steps) == sorted(OPS)
    assert [s.op for s in a.steps] != [s.op for s in draw_tcp(1, 2, 4, FULL).steps]  # its own order
    out = apply_tcp(image, a, 0)
    np.testing.assert_array_equal(out, apply_tcp(image, draw_tcp(1, 2, 3, FULL), 0))
    assert out.dtype == np.float32 and out.shape == image.shape
    assert np.abs(out - apply_tcp(image, draw_tcp(1, 2, 4, FULL), 0)).max() > 0.05
    assert np.abs(out - apply_tcp(image, draw_tcp(1, 3, 3, FULL), 0)).max() > 0.05  # another epoch
    for index in range(20):
        x = apply_tcp(image, draw_tcp(0, 0, index, FULL), 0)
        assert 0.0 <= x.min() and x.max() <= 1.0
    at_start = [len(draw_tcp(0, 0, i, 0).steps) for i in range(400)]  # each op on 5 % of images
    assert 0.03 < np.mean(at_start) / len(OPS) < 0.07


def test_each_tcp_op_does_what_it_says():
    grey = np.full((3, 100, 100), 0.5, np.float32)
    rng = np.random.default_rng(0).uniform(0.2, 0.8, size=(3, 100, 100)).astype(np.float32)

    def one(step, image, view=0):
        return apply_tcp(image, TcpAugment(steps=(step,), seed=(0, 0, 0)), view)

    out = one(Step("grayscale", (1.0,)), rng)
    np.testing.assert_allclose(out[0], out[1], atol=1e-6)
    np.testing.assert_allclose(out[0], out[2], atol=1e-6)
    np.testing.assert_allclose(out[0], 0.299 * rng[0] + 0.587 * rng[1] + 0.114 * rng[2], atol=1e-6)
    out = one(Step("dropout", (0.3,)), rng)
    dropped = out == 0
    assert abs(dropped[0].mean() - 0.3) < 0.02 and (dropped == dropped[0]).all()  # whole pixels
    np.testing.assert_array_equal(out[~dropped], rng[~dropped])
    dropped = one(Step("dropout", (0.3,), per_channel=True), rng) == 0
    assert abs(dropped.mean() - 0.3) < 0.02 and not (dropped == dropped[0]).all()
    out = one(Step("coarse_dropout", (0.5,), size=(0.1, 0.2)), rng)  # 10 x 20 cells
    cells = (out == 0)[0].reshape(10, 10, 20, 5)
    assert (cells.all(axis=(1, 3)) == cells.any(axis=(1, 3))).all()  # whole cells
    assert 0.35 < cells.all(axis=(1, 3)).mean() < 0.65
    noise = one(Step("noise", (25.5,)), grey) - grey  # 0.1 std
    assert abs(noise.std() - 0.1) < 0.005 and (noise == noise[0]).all()
    np.testing.assert_allclose(one(Step("add", (25.5,)), grey), 0.6, atol=1e-6)
    np.testing.assert_allclose(
        one(Step("add", (-25.5, 0.0, 25.5), per_channel=True), grey)[:, 0, 0], [0.4, 0.5, 0.6], atol=1e-6
    )
    np.testing.assert_allclose(one(Step("multiply", (1.5,)), rng), np.clip(rng * 1.5, 0, 1), atol=1e-6)
    np.testing.assert_allclose(one(Step("contrast", (2.0,)), rng), np.clip(0.5 + 2 * (rng - 0.5), 0, 1), atol=1e-6)
    np.testing.assert_array_equal(one(Step("multiply", (10.0,)), rng), np.ones_like(rng))  # saturates
    # the views: the same ops and values, their own pixel draws
    np.testing.assert_array_equal(one(Step("contrast", (0.5,)), rng, 0), one(Step("contrast", (0.5,)), rng, 1))
    assert (one(Step("dropout", (0.3,)), rng, 0) != one(Step("dropout", (0.3,)), rng, 1)).any()


def test_tcp_blur_is_opencvs_five_tap_kernel_with_mirrored_edges():
    delta = np.zeros((3, 11, 11), np.float32)
    delta[:, 5, 5] = 1.0
    taps = np.exp(-0.5 * (np.arange(-2, 3) / 0.8) ** 2)
    taps /= taps.sum()
    out = gaussian_blur(delta, 0.8)
    np.testing.assert_allclose(out[0, 3:8, 3:8], np.outer(taps, taps), rtol=1e-5)
    assert out[0].sum() == pytest.approx(1.0) and out[0, :3].max() == 0.0  # 5 x 5 support
    flat = np.full((3, 8, 8), 0.25, np.float32)
    np.testing.assert_allclose(gaussian_blur(flat, 1.0), flat, rtol=1e-6)  # edges mirrored
    edge = np.zeros((1, 1, 6), np.float32)
    edge[0, 0, 0] = 1.0  # reflect-101: the edge pixel is not repeated
    np.testing.assert_allclose(gaussian_blur(np.repeat(edge, 5, axis=1), 0.8)[0, 2, 0], taps[2], rtol=1e-5)
    assert gaussian_blur(delta, 0.0005) is delta


def test_tcp_augments_training_samples_deterministically(data):
    cfg = _with(augment="tcp", augment_schedule="run")
    val, train, again = (
        DrivingDataset(data, cfg, train=False),
        DrivingDataset(data, cfg, train=True),
        DrivingDataset(data, cfg, train=True),
    )
    for ds in (train, again):
        ds.set_epoch(10**7)  # run count 4e7 + index: the full schedule
    main, focus = _views(train, 2)
    draw = draw_tcp(cfg.train.seed, 10**7, 2, 4 * 10**7 + 2)
    plain_main, plain_focus = _views(val, 2)
    np.testing.assert_array_equal(main, apply_tcp(plain_main, draw, 0))
    np.testing.assert_array_equal(focus, apply_tcp(plain_focus, draw, 1))
    np.testing.assert_array_equal(main, _views(again, 2)[0])
    assert np.abs(main - plain_main).max() > 0.05 and 0.0 <= main.min() and main.max() <= 1.0
    assert np.abs(main - _views(train, 3)[0]).max() > 0.05
    for key in SAMPLE_KEYS:  # labels untouched
        if key not in ("main", "focus"):
            np.testing.assert_array_equal(train[2][key].numpy(), val[2][key].numpy(), err_msg=key)
    start = DrivingDataset(data, _with(augment="tcp"), train=True)  # as TCP ran: index / 8 images
    start.set_epoch(10**7)
    np.testing.assert_array_equal(
        _views(start, 3)[0], apply_tcp(_views(val, 3)[0], draw_tcp(cfg.train.seed, 10**7, 3, 3 / 8), 0)
    )
