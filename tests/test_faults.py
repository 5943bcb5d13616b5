"""Fault injection: every bad input a hostile or careless user tried is one named error.

Each case runs the CLI as a user would (``efficientfuser.cli.main``) and asserts exit status 2
with one line ``error: <file or field>: <what>`` on stderr, or the right behaviour where there
is one (a link to a route folder is followed; a bad speed brakes). docs/reliability.md lists
the promises and the tests here that prove each.
"""

from __future__ import annotations

import json
import pickle
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from efficientfuser.cli import main
from efficientfuser.config import load_config
from efficientfuser.data.check import check_dataset
from efficientfuser.data.synthetic import make_synthetic_dataset

TINY = [
    "model.main_size=[64, 64]",
    "model.focus_size=[64, 64]",
    "model.decoder_depth=1",
    "data.camera_size=[64, 144]",
    "data.augment=false",
    "train.num_workers=0",
]
CFG = load_config("cpu_tiny", TINY)


def refused(capsys, args: list[str], *names: str) -> str:
    """Run the CLI; it must exit with 2 and end with one ``error:`` line naming each of
    ``names``, with no traceback (a training prints its progress log before it)."""
    code = main([str(a) for a in args])
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert code == 2, err[-3000:]
    assert "Traceback" not in err and [line for line in lines if line.startswith("error: ")] == lines[-1:], err[-3000:]
    for name in names:
        assert str(name) in lines[-1], (name, lines[-1])
    return lines[-1]


def train_args(data: Path, out: Path, *more: str) -> list[str]:
    return [
        "train",
        "--config",
        "cpu_tiny",
        "--data",
        data,
        "--out",
        out,
        "--accelerator",
        "cpu",
        "--set",
        *TINY,
        *more,
    ]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    make_synthetic_dataset(root, routes=2, frames=8, cfg=CFG, seed=3)  # 2 x 4 = 8 samples
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.model import build_model

    torch.manual_seed(0)
    return save_checkpoint(
        tmp_path_factory.mktemp("ckpt") / "model", build_model(CFG.model, load_pretrained=False), CFG
    )


def copy_tree(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------------------- 2. empty data
def test_empty_data_is_refused_by_every_command_and_train_writes_nothing(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "run"
    refused(capsys, train_args(empty, out), empty, "no samples", "no route folders")
    assert not out.exists()  # no config.yaml, no logs: nothing ran
    assert main(["data", "check", str(empty)]) == 1
    assert "[no_samples]" in capsys.readouterr().out
    refused(capsys, ["data", "inspect", empty], empty, "no samples")
    refused(capsys, ["data", "throughput", empty], empty, "no samples")


def test_routes_too_short_to_be_samples_are_named(tmp_path, capsys):
    make_synthetic_dataset(tmp_path / "short", routes=1, frames=3, cfg=CFG)
    refused(capsys, ["data", "inspect", tmp_path / "short"], "none with more than 4 frames")


def test_route_folders_reached_through_links_are_read_once(tmp_path, data):
    root = tmp_path / "linked"
    root.mkdir()
    (root / "a").symlink_to(data / "route_000", target_is_directory=True)
    (root / "b").symlink_to(data / "route_001", target_is_directory=True)
    (root / "again").symlink_to(data / "route_001", target_is_directory=True)  # the same folder
    report = check_dataset(root, CFG)
    assert report.ok and report.routes == 2 and report.samples == 8
    (root / "loop").symlink_to(root, target_is_directory=True)  # a cycle: refused
    report = check_dataset(root, CFG)
    assert [p.kind for p in report.problems] == ["bad_value"]
    assert str(report.problems[0]).endswith(f"symlink loop: {root / 'loop'} points back to {root}")


# ---------------------------------------------------------------------------- atomic writes
def test_an_interrupted_write_leaves_the_old_file_whole_and_no_temporary(tmp_path):
    from efficientfuser.atomic import atomic_path, write_text

    target = write_text(tmp_path / "sub" / "config.yaml", "old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            assert target.read_text() == "old"  # readers see the old file meanwhile
            raise KeyboardInterrupt
    assert target.read_text() == "old" and sorted(p.name for p in target.parent.iterdir()) == ["config.yaml"]
    write_text(target, "new")
    assert target.read_text() == "new" and len(list(target.parent.iterdir())) == 1


# ------------------------------------------------------------------------ 3. non-finite runs
@pytest.mark.parametrize("field", ["train.lr", "data.speed_scale", "control.max_throttle", "model.k_w"])
def test_non_finite_numbers_are_refused_when_the_config_is_read(tmp_path, capsys, data, field):
    out = tmp_path / "run"
    refused(capsys, train_args(data, out, f"{field}=.inf"), field, "must be finite")
    assert not out.exists()


def test_a_diverging_training_stops_named_and_writes_no_weights(tmp_path, capsys, data):
    out = tmp_path / "run"
    refused(
        capsys,
        train_args(data, out, "train.lr=1e30", "train.batch_size=2", "train.epochs=1"),
        "train outputs",
        "not finite at epoch 0, step 1",
    )
    assert not (out / "last").exists() and not (out / "best").exists()


def test_non_finite_weights_are_never_written():
    from efficientfuser.train.module import NonFiniteError
    from efficientfuser.train.run import check_finite_weights

    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    check_finite_weights(model, 0)
    with torch.no_grad():
        model[1].running_var[0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"weights: 1 tensors not finite after epoch 3 \(1.running_var\)"):
        check_finite_weights(model, 3)


# ------------------------------------------------------- 4. tracebacks become named errors
def test_truncated_and_foreign_weights_are_named_by_every_command(tmp_path, capsys, data, checkpoint):
    cut = copy_tree(checkpoint, tmp_path / "cut")
    weights = cut / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    refused(
        capsys, ["export", "--checkpoint", cut, "--onnx", tmp_path / "m.onnx"], weights, "not a readable safetensors"
    )
    refused(capsys, train_args(data, tmp_path / "run", "train.epochs=1") + ["--init", cut], weights)
    refused(capsys, ["attention", "--checkpoint", cut, "--data", data, "--out", tmp_path / "a.png"], weights)
    foreign = copy_tree(checkpoint, tmp_path / "foreign")
    from safetensors.torch import save_file

    save_file({"linear.weight": torch.zeros(2, 2)}, str(foreign / "model.safetensors"))
    refused(
        capsys,
        ["export", "--checkpoint", foreign, "--onnx", tmp_path / "m.onnx"],
        foreign / "model.safetensors",
        "unexpected keys: ['linear.weight']",
    )
    assert not (tmp_path / "m.onnx").exists() and not (tmp_path / "run").exists()


def _png_with_header_size(src: Path, dst: Path, width: int, height: int) -> None:
    raw = bytearray(src.read_bytes())
    raw[16:24] = struct.pack(">II", width, height)  # IHDR width, height
    raw[29:33] = struct.pack(">I", zlib.crc32(bytes(raw[12:29])) & 0xFFFFFFFF)
    dst.write_bytes(bytes(raw))


def write_png16(path: Path, array: np.ndarray) -> None:
    """A 16-bit PNG (Pillow cannot write one): grey (H, W) or RGB (H, W, 3) uint16."""
    h, w = array.shape[:2]
    colour = 0 if array.ndim == 2 else 2

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    rows = b"".join(b"\0" + array[y].astype(">u2").tobytes() for y in range(h))
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def test_bad_images_are_counted_and_the_scan_goes_on(tmp_path, capsys, data):
    root = copy_tree(data, tmp_path / "d")
    rgb = root / "route_000" / "rgb"
    _png_with_header_size(rgb / "0001.png", rgb / "0000.png", 30000, 30000)  # Pillow's bomb check
    write_png16(rgb / "0002.png", np.full((64, 144, 3), 40000, np.uint16))  # 16-bit RGB
    write_png16(rgb / "0003.png", np.full((64, 144), 40000, np.uint16))  # 16-bit grey
    _png_with_header_size(rgb / "0001.png", rgb / "0004.png", 5000, 5000)  # never decoded
    (root / "route_001" / "rgb" / "0005.png").write_bytes(b"\x89PNG not really")  # a later one
    report = check_dataset(root, CFG)
    assert report.counts == {"image_format": 2, "image_size": 1, "unreadable_image": 2}
    messages = [str(p) for p in report.problems]
    assert "0000.png: rgb: unreadable or truncated image (Image size (900000000 pixels) exceeds" in messages[0]
    assert "16-bit RGB image" in messages[1] and "16-bit I;16 image" in messages[2]
    assert "0004.png: rgb: image is 5000x5000 (HxW), expected 64x144" in messages[3]
    assert main(["data", "check", str(root)]) == 1


class _Huge:
    """Pickles as a NumPy array reconstruction asking for 1 TiB."""

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return (_reconstruct, (np.ndarray, (1 << 40,), np.dtype("u1")))


class _HugeBytes:
    def __reduce__(self):
        return (bytearray, (1 << 40,))


@pytest.mark.parametrize("payload", [_Huge(), _HugeBytes()], ids=["array", "bytearray"])
def test_a_pickle_asking_for_a_terabyte_is_refused_without_allocating(tmp_path, capsys, data, payload):
    root = copy_tree(data, tmp_path / "d")
    sup = root / "route_000" / "supervision" / "0000.npz"
    sup.unlink()
    bad = sup.with_suffix(".npy")
    np.save(bad, np.array({"action": payload}, dtype=object), allow_pickle=True)
    report = check_dataset(root, CFG)
    assert [p.kind for p in report.problems] == ["unsafe_pickle"] and "does not hold" in str(report.problems[0])
    header = tmp_path / "header.npy"  # a plain array whose header claims 1 TiB
    with header.open("wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (1 << 37,)})
    from efficientfuser.data.errors import DataError
    from efficientfuser.data.safe_pickle import load_npy

    with pytest.raises(DataError, match="the header claims 1099511627776 bytes"):
        load_npy(header)


def _pack(tmp_path: Path, data: Path, change) -> Path:
    from tests.test_data import pack_tcp_town

    root = copy_tree(data, tmp_path / "town")
    packed = pack_tcp_town(root, [root / "route_000", root / "route_001"], relative_to=root)
    index = np.load(packed, allow_pickle=True).item()
    change(index)
    np.save(packed, index, allow_pickle=True)
    return packed


def test_a_packed_index_with_a_scalar_for_a_list_is_named(tmp_path, capsys, data):
    packed = _pack(tmp_path / "a", data, lambda d: d.update(speed=3.0))
    refused(capsys, ["data", "inspect", packed], packed, "speed", "must be a list")
    packed = _pack(tmp_path / "b", data, lambda d: d["future_x"].__setitem__(0, 7.0))
    refused(capsys, ["data", "inspect", packed, "--index", "0"], packed, "future_x[0]", "must be a list")


def test_a_packed_index_pointing_outside_the_dataset_is_refused(tmp_path, capsys, data):
    outside = data / "route_000" / "rgb" / "0000.png"
    packed = _pack(tmp_path / "a", data, lambda d: d["front_img"].__setitem__(0, [str(outside)]))
    refused(capsys, ["data", "inspect", packed], "front_img[0]", "outside the dataset root")
    packed = _pack(tmp_path / "b", data, lambda d: d["front_img"].__setitem__(1, ["../../etc/passwd"]))
    refused(capsys, ["data", "inspect", packed, "--index", "1"], "front_img[1]", "outside the dataset root")


def test_a_data_error_in_a_loader_worker_is_the_same_named_error(tmp_path, capsys, data):
    root = copy_tree(data, tmp_path / "d")
    broken = root / "route_001" / "rgb" / "0002.png"
    broken.write_bytes(broken.read_bytes()[:200])
    args = [
        "data",
        "throughput",
        root,
        "--workers",
        "1",
        "--batch-size",
        "8",
        "--batches",
        "1",
        "--config",
        "cpu_tiny",
        "--set",
        *TINY[:4],
    ]
    refused(capsys, args, broken, "rgb", "unreadable or truncated image")
    refused(capsys, train_args(root, tmp_path / "run", "train.num_workers=1", "train.epochs=1"), broken)


def test_resume_refuses_malicious_foreign_and_other_networks_files(tmp_path, capsys, data, checkpoint):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(pickle.dumps({"state_dict": Evil()}, protocol=2))  # torch.save's protocol
    refused(capsys, train_args(data, tmp_path / "r1") + ["--resume", evil], evil, "not a readable training checkpoint")
    assert not marker.exists()
    foreign = tmp_path / "weights.ckpt"
    torch.save({"a": torch.zeros(2)}, foreign)
    refused(capsys, train_args(data, tmp_path / "r2") + ["--resume", foreign], foreign, "not a training checkpoint")
    refused(
        capsys, train_args(data, tmp_path / "r3") + ["--resume", checkpoint / "model.safetensors"], "model.safetensors"
    )
    other = tmp_path / "other.ckpt"
    torch.save(
        {
            "state_dict": {"model.x": torch.zeros(1)},
            "optimizer_states": [],
            "lr_schedulers": [],
            "loops": {},
            "epoch": 0,
            "global_step": 0,
        },
        other,
    )
    refused(capsys, train_args(data, tmp_path / "r4") + ["--resume", other], other, "another network")
    refused(capsys, train_args(data, tmp_path / "r5") + ["--resume", tmp_path / "nope.ckpt"], "nope.ckpt", "no such")
    assert not any((tmp_path / f"r{i}").exists() for i in range(1, 6))


def test_score_refuses_folders_and_binary_files(tmp_path, capsys):
    refused(capsys, ["score", tmp_path], tmp_path, "not a file")
    binary = tmp_path / "results.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    refused(capsys, ["score", binary], binary, "not UTF-8")


def test_config_mistakes_are_named(tmp_path, capsys, data):
    refused(capsys, train_args(data, tmp_path / "r", "train.lr=[1,"), "--set 'train.lr=[1,'", "not valid YAML")
    recipe = tmp_path / "recipe.yaml"
    recipe.mkdir()
    refused(capsys, ["train", "--config", recipe, "--data", data], recipe, "a folder without a config.yaml")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\xfa")
    refused(capsys, ["train", "--config", binary, "--data", data], binary, "cannot be read as text")
    refused(capsys, train_args(data, tmp_path / "r", "model.main_size=[64, x]"), "model.main_size[1]", "integer")


@pytest.mark.parametrize(
    "setting, field",
    [
        ("train.seed=-1", "train.seed"),
        ("train.val_every=0", "train.val_every"),
        ("train.max_steps=-7", "train.max_steps"),
        ("train.precision=fp7", "train.precision"),
        ("train.checkpoint_every_steps=-1", "train.checkpoint_every_steps"),
        ("control.turn_window=0", "control.turn_window"),
        ("control.future_tolerance=-1", "control.future_tolerance"),
    ],
)
def test_out_of_range_fields_are_refused_before_training(tmp_path, capsys, data, setting, field):
    refused(capsys, train_args(data, tmp_path / "r", setting), field)
    assert not (tmp_path / "r").exists()


def test_a_recipe_can_be_a_run_folder(tmp_path):
    CFG.save(tmp_path / "run" / "config.yaml")
    assert load_config(tmp_path / "run").model.main_size == (64, 64)


# ------------------------------------------------------------- 5. impossible results files
def _results(tmp_path: Path, change) -> Path:
    from tests.test_scoring import HAND_FILE

    data = json.loads(json.dumps(HAND_FILE))
    change(data["_checkpoint"]["records"])
    path = tmp_path / "results.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda r: r[0]["scores"].update(score_composed=-500.0), "score_composed: must be in [0, 100]"),
        (lambda r: r[0]["scores"].update(score_composed=1e9), "score_composed: must be in [0, 100]"),
        (lambda r: r[1]["scores"].update(score_composed=30.0), "is not score_route x score_penalty = 40.0 x 0.45 = 18"),
        (lambda r: r.clear(), "no route records to score"),
    ],
)
def test_score_refuses_impossible_results(tmp_path, capsys, change, message):
    path = _results(tmp_path, change)
    line = refused(capsys, ["score", path], path, message)
    assert bool(re.search(r"record \d", line)) == (message != "no route records to score")


def test_composed_scores_rounded_for_display_are_accepted(tmp_path, capsys):
    # 40 x 0.45678 = 18.2712, written to three decimals
    path = _results(tmp_path, lambda r: r[1]["scores"].update(score_penalty=0.45678, score_composed=18.271))
    assert main(["score", str(path)]) == 0


# ----------------------------------------------------------------------------- 6. the policy
def _policy():
    from tests.test_policy import policy

    return policy()


def _readings(**override):
    from tests.test_policy import readings

    return readings(**override)


@pytest.mark.parametrize(
    "override, reason",
    [
        (dict(stamps={}), "stale front_rgb: no time stamp"),
        (dict(stamps={"front_rgb": 10.0, "speed": 10.0, "position": 10.0}), "stale compass: no time stamp"),
        (
            dict(stamps={"front_rgb": 10.0, "speed": 10.5, "position": 10.0, "compass": 10.0}),
            "clock fault: speed stamped 0.500 s",
        ),
        (dict(speed=-5.0), "speed -5.0 m/s is outside"),
        (dict(speed=500.0), "speed 500.0 m/s is outside"),
        (dict(speed="3.0"), "speed is not a real number: '3.0'"),
        (dict(speed=True), "speed is not a real number: True"),
    ],
)
def test_the_policy_brakes_on_unstamped_future_and_impossible_readings(override, reason):
    controls, diag = _policy().step(_readings(**override))
    assert diag["branch"] == "safety" and reason in diag["reason"], diag["reason"]
    assert (controls.throttle, controls.brake) == (0.0, 1.0)


def test_a_small_backward_roll_is_a_speed():
    controls, diag = _policy().step(_readings(speed=-0.3))
    assert diag["branch"] != "safety", diag["reason"]


def test_the_sim_agent_stamps_every_reading():
    from types import SimpleNamespace

    from efficientfuser.agents.sim_agent import SimAgent

    class Recorder:
        def step(self, readings):
            self.readings = readings
            from efficientfuser.control.mixing import Controls

            return Controls(0.0, 0.0, 1.0), {}

    recorder = Recorder()
    obs = SimpleNamespace(front_rgb=None, focus_rgb=None, speed=1.0, position=(0.0, 0.0), compass=0.0, timestamp=4.2)
    SimAgent(recorder).step(obs)
    assert recorder.readings.stamps == {k: 4.2 for k in ("front_rgb", "focus_rgb", "speed", "position", "compass")}


# ------------------------------------------------------------------------------- 7. smaller
def test_collect_with_a_refused_checkpoint_makes_no_folder(tmp_path, capsys, checkpoint):
    cfg = load_config("sim_demo")
    bad = tmp_path / "bad"
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.model import build_model

    save_checkpoint(bad, build_model(cfg.model, load_pretrained=False), cfg)
    weights = bad / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:500])
    out = tmp_path / "interventions"
    refused(
        capsys,
        ["interventions", "--checkpoint", bad, "--out", out, "--episodes", "1", "--waiting-episodes", "0"],
        weights,
    )
    assert not out.exists()
