"""Two results files compared drive by drive (efficientfuser/eval/paired.py): the paired
difference, its Student's t interval, the refusals of drives that do not pair, and
``efficientfuser evaluate --compare``."""

from __future__ import annotations

import json
import math
import statistics

import pytest

from efficientfuser import cli
from efficientfuser.eval.paired import drive_key, paired_difference, t_cdf, t_quantile
from efficientfuser.eval.records import ResultsError, make_record
from efficientfuser.eval.results import write_results

# drives of A and B on the same five (route, repetition, traffic seed): DS = route completion
DRIVES = [("sim-short_00", 0, 11), ("sim-short_01", 0, 12), ("sim-short_00", 1, 21), ("sim-short_01", 1, 22)]
DRIVES.append(("sim-short_02", 2, 33))
DS_A = [80.0, 60.0, 90.0, 70.0, 100.0]
DS_B = [70.0, 55.0, 80.0, 50.0, 85.0]

# Student's t 0.975 quantiles from the printed tables, by degrees of freedom
T975 = {1: 12.7062047, 2: 4.3026527, 3: 3.1824463, 4: 2.7764451, 5: 2.5705818, 10: 2.2281389, 30: 2.0422725}


def record(route: str, repetition: int, seed: int, ds: float, index: int, drop: str = "") -> dict:
    route_id = route if repetition == 0 else f"{route}_rep{repetition}"
    r = make_record(route_id, index, {}, ds, route_length=100.0, duration_game=10.0, duration_system=1.0)
    r["meta"].update(repetition=repetition, traffic_seed=seed, town="Town01")
    if drop:
        del r["meta"][drop]
    return r


def records(scores: list[float], drives: list[tuple[str, int, int]] = DRIVES) -> list[dict]:
    return [record(*drive, ds, i) for i, (drive, ds) in enumerate(zip(drives, scores))]


@pytest.mark.parametrize("df", sorted(T975))
def test_the_t_quantile_matches_the_tables(df):
    assert t_quantile(0.975, df) == pytest.approx(T975[df], abs=1e-6)
    assert t_quantile(0.025, df) == pytest.approx(-T975[df], abs=1e-6)
    assert t_cdf(t_quantile(0.975, df), df) == pytest.approx(0.975, abs=1e-12)


def test_the_t_quantile_tends_to_the_normal_one():
    assert t_quantile(0.975, 1e7) == pytest.approx(statistics.NormalDist().inv_cdf(0.975), abs=1e-6)
    assert t_quantile(0.995, 1) == pytest.approx(63.6567412, abs=1e-6)
    assert t_quantile(0.5, 7) == pytest.approx(0.0, abs=1e-12)


def test_a_drive_is_its_base_route_its_repetition_and_its_traffic_seed():
    assert drive_key(record("sim-short_07", 2, 99, 50.0, 3)) == ("sim-short_07", 2, 99)
    assert drive_key(record("sim-short_07", 0, 98, 50.0, 0)) == ("sim-short_07", 0, 98)
    with pytest.raises(ResultsError, match=r"^A\.json: .*meta\.repetition: missing"):
        drive_key(record("sim-short_07", 2, 99, 50.0, 3, drop="repetition"), "A.json")
    with pytest.raises(ResultsError, match=r"meta\.traffic_seed: missing"):
        drive_key(record("sim-short_07", 2, 99, 50.0, 3, drop="traffic_seed"))
    wrong = record("sim-short_07", 2, 99, 50.0, 3)
    wrong["meta"]["repetition"] = 1
    with pytest.raises(ResultsError, match=r"meta\.repetition: 1, but the route id names repetition 2"):
        drive_key(wrong)


def test_a_known_difference_has_its_exact_mean_and_interval():
    differences = [a - b for a, b in zip(DS_A, DS_B)]  # 10, 5, 10, 20, 15
    mean = sum(differences) / 5
    stderr = statistics.stdev(differences) / math.sqrt(5)
    low, high = mean - 2.7764451 * stderr, mean + 2.7764451 * stderr

    diff = paired_difference(records(DS_A), records(DS_B), "A", "B")
    assert diff.n == 5
    assert diff.mean == pytest.approx(12.0) == pytest.approx(mean)
    assert diff.stderr == pytest.approx(math.sqrt(32.5 / 5)) == pytest.approx(stderr)
    assert diff.ci95[0] == pytest.approx(low, abs=1e-6) and diff.ci95[1] == pytest.approx(high, abs=1e-6)
    assert diff.mean_a == pytest.approx(80.0) and diff.mean_b == pytest.approx(68.0)
    assert diff.resolved  # [4.92, 19.08]
    assert diff.to_json() == {
        "a": "A",
        "b": "B",
        "drives": 5,
        "mean_a": diff.mean_a,
        "mean_b": diff.mean_b,
        "mean": diff.mean,
        "stderr": diff.stderr,
        "ci95": [diff.ci95[0], diff.ci95[1]],
        "resolved": True,
    }
    # B - A: the same interval, mirrored
    back = paired_difference(records(DS_B), records(DS_A), "B", "A")
    assert back.mean == pytest.approx(-12.0)
    assert back.ci95[0] == pytest.approx(-high, abs=1e-6) and back.ci95[1] == pytest.approx(-low, abs=1e-6)


def test_drives_pair_by_key_not_by_file_order():
    shuffled = records(DS_B)[::-1]
    assert paired_difference(records(DS_A), shuffled, "A", "B").mean == pytest.approx(12.0)


def test_an_interval_that_holds_zero_is_not_resolved():
    b = [70.0, 65.0, 80.0, 50.0, 85.0]  # differences 10, -5, 10, 20, 15: mean 10, stdev sqrt(87.5)
    diff = paired_difference(records(DS_A), records(b), "A", "B")
    half = 2.7764451 * math.sqrt(87.5) / math.sqrt(5)
    assert diff.mean == pytest.approx(10.0)
    assert diff.ci95 == pytest.approx((10.0 - half, 10.0 + half), abs=1e-6)
    assert diff.ci95[0] < 0 < diff.ci95[1] and not diff.resolved


def test_drives_that_do_not_pair_are_refused_naming_the_file():
    other_seed = DRIVES[:4] + [("sim-short_02", 2, 34)]
    with pytest.raises(
        ResultsError, match=r"^B\.json: no drive route sim-short_02 repetition 2 traffic seed 33, which A"
    ):
        paired_difference(records(DS_A), records(DS_B, other_seed), "A.json", "B.json")
    with pytest.raises(
        ResultsError, match=r"^A\.json: no drive route sim-short_00 repetition 0 traffic seed 11, which B"
    ):
        paired_difference(records(DS_A[1:], DRIVES[1:]), records(DS_B), "A.json", "B.json")


def test_a_drive_given_twice_is_refused():
    twice = records(DS_B, DRIVES[:4] + [DRIVES[0]])
    with pytest.raises(ResultsError, match=r"^B\.json: record 4 repeats the drive of record 0 \(route sim-short_00"):
        paired_difference(records(DS_A), twice, "A.json", "B.json")


def test_fewer_than_two_drives_are_refused():
    with pytest.raises(ResultsError, match=r"1 paired drive\(s\); the interval needs at least 2"):
        paired_difference(records(DS_A[:1]), records(DS_B[:1]), "A.json", "B.json")


def test_evaluate_compare_prints_the_difference_and_drives_nothing(tmp_path, capsys, monkeypatch):
    from efficientfuser.sim import commands

    monkeypatch.setattr(commands, "evaluate", lambda *a, **k: pytest.fail("--compare drove"))
    a, b = write_results(tmp_path / "a.json", records(DS_A)), write_results(tmp_path / "b.json", records(DS_B))

    assert cli.main(["evaluate", "--compare", str(a), str(b), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["a"] == str(a) and out["b"] == str(b) and out["drives"] == 5 and out["resolved"] is True
    assert out["mean"] == pytest.approx(12.0) and out["mean_a"] == pytest.approx(80.0)
    assert out["ci95"] == pytest.approx([12.0 - 2.7764451 * math.sqrt(6.5), 12.0 + 2.7764451 * math.sqrt(6.5)])

    assert cli.main(["evaluate", "--compare", str(a), str(b), "--driver", "expert"]) == 0
    table = capsys.readouterr().out
    assert "drives               5" in table and "difference A - B     +12.000" in table
    assert f"yes: {a} scores higher" in table


def test_evaluate_compare_refuses_a_drive_without_its_traffic_seed(tmp_path, capsys):
    a = write_results(tmp_path / "a.json", records(DS_A))
    b_records = records(DS_B)
    del b_records[3]["meta"]["traffic_seed"]
    b = write_results(tmp_path / "b.json", b_records)

    assert cli.main(["evaluate", "--compare", str(a), str(b), "--json"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1
    assert lines[0].startswith(f"error: {b}: ") and "meta.traffic_seed: missing" in lines[0]


def test_evaluate_compare_wants_two_files(tmp_path, capsys):
    a = write_results(tmp_path / "a.json", records(DS_A))
    assert cli.main(["evaluate", "--compare", str(a)]) == 2
    assert "--compare: give two results files, A B; got 1" in capsys.readouterr().err
