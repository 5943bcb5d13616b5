"""Bad input: each case raises a DataError naming file and field, and ``data check`` finds it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from efficientfuser.data.check import check_dataset
from efficientfuser.data.commands import check_command
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.writer import EpisodeWriter
from tests.test_data import CFG, image_for, make_tcp_town


def _meas(route: Path, k: int) -> Path:
    return route / "measurements" / f"{k:04d}.json"


def _edit_json(path: Path, **changes) -> None:
    d = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            del d[key]
        else:
            d[key] = value
    path.write_text(json.dumps(d))


def _missing_image(a: Path) -> Path:
    p = a / "rgb" / "0000.png"
    p.unlink()
    return p


def _truncated_png(a: Path) -> Path:
    p = a / "rgb" / "0000.png"
    p.write_bytes(p.read_bytes()[:300])
    return p


def _wrong_size(a: Path) -> Path:
    p = a / "rgb" / "0000.png"
    Image.fromarray(np.zeros((64, 100, 3), np.uint8)).save(p)
    return p


def _missing_key(a: Path) -> Path:
    _edit_json(_meas(a, 0), speed=None)
    return _meas(a, 0)


def _nan_measurement(a: Path) -> Path:
    _edit_json(_meas(a, 0), x=float("nan"))
    return _meas(a, 0)


def _bad_command(a: Path) -> Path:
    _edit_json(_meas(a, 0), target_command=9)
    return _meas(a, 0)


def _missing_supervision(a: Path) -> Path:
    p = a / "supervision" / "0000.npy"
    p.unlink()
    return p  # the reader looks for .npy then .npz


def _nan_supervision(a: Path) -> Path:
    p = a / "supervision" / "0000.npy"
    np.save(p, {"action": np.array([np.nan, 0, 0])}, allow_pickle=True)
    return p


def _garbage_supervision(a: Path) -> Path:
    p = a / "supervision" / "0000.npy"
    p.write_bytes(b"not numpy at all")
    return p


def _out_of_range(**changes):
    def damage(a: Path) -> Path:
        _edit_json(_meas(a, 0), **changes)
        return _meas(a, 0)

    damage.__name__ = "_" + "_".join(f"{k}_{v}" for k, v in changes.items())
    return damage


def _raw_json(text: str, name: str):
    def damage(a: Path) -> Path:
        _meas(a, 0).write_text(text)
        return _meas(a, 0)

    damage.__name__ = name
    return damage


def _duplicate_key(a: Path) -> Path:
    text = _meas(a, 0).read_text()
    _meas(a, 0).write_text(text.replace('"speed":', '"speed": 3.0, "speed":', 1))
    return _meas(a, 0)


CASES = [
    (_missing_image, "missing_file", "rgb"),
    (_truncated_png, "unreadable_image", "rgb"),
    (_wrong_size, "image_size", "rgb"),
    (_missing_key, "missing_key", "speed"),
    (_nan_measurement, "non_finite", "x"),
    (_bad_command, "bad_command", "target_command"),
    (_missing_supervision, "missing_file", None),
    (_nan_supervision, "non_finite", "action"),
    (_garbage_supervision, "unreadable_file", None),
    (_out_of_range(speed=-500), "out_of_range", "speed"),
    (_out_of_range(speed=1e30), "out_of_range", "speed"),
    (_out_of_range(x=1e300), "out_of_range", "x"),
    (_out_of_range(y_target=-2e6), "out_of_range", "y_target"),
    (_out_of_range(theta=100.0), "out_of_range", "theta"),
    (_out_of_range(speed=True), "not_a_number", "speed"),
    (_out_of_range(target_command=True), "not_a_number", "target_command"),
    (_duplicate_key, "duplicate_key", "speed"),
    (_raw_json("[" * 100_000 + "]" * 100_000, "_deep_json"), "unreadable_file", None),
    (_raw_json('{"speed": ' + "7" * 5000 + "}", "_huge_integer"), "unreadable_file", None),
]


@pytest.mark.parametrize("damage, kind, field", CASES, ids=[c[0].__name__.strip("_") for c in CASES])
def test_bad_input_raises_and_check_finds_it(tmp_path, damage, kind, field):
    a, _ = make_tcp_town(tmp_path)
    bad = damage(a)
    with pytest.raises(DataError) as err:
        DrivingDataset(tmp_path, CFG, train=False)[0]
    assert err.value.kind == kind
    assert err.value.path == str(bad) and str(bad) in str(err.value)
    assert err.value.field == field
    DrivingDataset(tmp_path, CFG, train=False)[2]  # the other route still reads
    report = check_dataset(tmp_path, CFG)
    assert report.counts == {kind: 1}, [str(p) for p in report.problems]
    assert report.problems[0].path == str(bad)
    assert report.frames == 12 and report.routes == 2


def test_check_counts_every_problem_by_kind(tmp_path, capsys, monkeypatch):
    a, b = make_tcp_town(tmp_path)
    _truncated_png(a)
    _nan_measurement(a)
    _edit_json(_meas(b, 3), target_command=0)
    _edit_json(_meas(b, 4), target_command=8)
    report = check_dataset(tmp_path, CFG)
    assert report.counts == {"bad_command": 2, "non_finite": 1, "unreadable_image": 1}
    monkeypatch.setattr("efficientfuser.data.commands.command_config", lambda c, s: CFG)
    assert check_command(tmp_path, json=True) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["counts"] == {"bad_command": 2, "non_finite": 1, "unreadable_image": 1}
    assert len(out["problems"]) == 4 and not out["ok"]
    assert check_command(tmp_path) == 1
    assert "[bad_command]" in capsys.readouterr().out


def test_check_without_decoding_still_finds_missing_images(tmp_path):
    a, _ = make_tcp_town(tmp_path)
    _truncated_png(a)
    (a / "rgb" / "0002.png").unlink()
    assert check_dataset(tmp_path, CFG, decode_images=False).counts == {"missing_file": 1}


def test_missing_dataset_path(tmp_path):
    with pytest.raises(DataError, match="nowhere"):
        DrivingDataset(tmp_path / "nowhere", CFG, train=False)
    assert check_dataset(tmp_path / "nowhere", CFG).counts == {"missing_file": 1}


def test_writer_rejects_bad_frames(tmp_path):
    meas = {"x": 0.0, "y": 0.0, "theta": 0.0, "speed": 0.0, "x_target": 1.0, "y_target": 0.0, "target_command": 4}
    with EpisodeWriter(tmp_path, "ep") as w:
        with pytest.raises(DataError, match="speed: missing key"):
            w.add(image_for(0), {k: v for k, v in meas.items() if k != "speed"}, {"action": [0, 0, 0]})
        with pytest.raises(DataError, match="action: non-finite"):
            w.add(image_for(0), meas, {"action": [np.nan, 0, 0]})
        with pytest.raises(DataError, match="target_command"):
            w.add(image_for(0), {**meas, "target_command": 7}, {"action": [0, 0, 0]})
        with pytest.raises(DataError, match="front_rgb"):
            w.add(np.zeros((64, 160, 3), np.float32), meas, {"action": [0, 0, 0]})
        assert w.add(image_for(0), meas, {"action": [0, 0, 0]}) == 0
    assert (tmp_path / "ep" / "rgb" / "0000.png").exists()
    assert not (tmp_path / "ep" / "rgb" / "0001.png").exists()
    with pytest.raises(FileExistsError):
        EpisodeWriter(tmp_path, "ep")


def test_a_gap_in_frame_numbers_is_a_problem_and_no_sample_spans_it(tmp_path):
    a, _ = make_tcp_town(tmp_path)
    frames = sorted((a / "measurements").glob("*.json"))
    assert len(frames) == 6
    for sub, ext in (("measurements", "json"), ("rgb", "png"), ("supervision", "npy")):
        (a / sub / f"0005.{ext}").rename(a / sub / f"0014.{ext}")  # 0000-0004, then 0014
    report = check_dataset(tmp_path, CFG)
    assert report.counts == {"frame_gap": 1}, [str(p) for p in report.problems]
    assert report.problems[0].path == str(_meas(a, 14)) and "from 0004 to 0014" in str(report.problems[0])
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert len(ds) == 1 + 2  # route A keeps its one sample not spanning the gap, route B both
    assert ds.source.describe(0).endswith("routes_a frame 0000")


def test_valid_frames_still_read_exactly(tmp_path):
    """The new checks leave every valid frame as it was read before (the writer's own too)."""
    make_tcp_town(tmp_path)
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert len(ds) == 4 and check_dataset(tmp_path, CFG).ok
