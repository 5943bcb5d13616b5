"""The benchmarks' timer: how many calls it makes, and what it counts (on a fake clock)."""

from __future__ import annotations

import types

import pytest

from efficientfuser.deploy import timing


def fake_clock(monkeypatch) -> types.SimpleNamespace:
    """A clock that moves only when told: ``clock.now`` seconds."""
    clock = types.SimpleNamespace(now=0.0)
    monkeypatch.setattr(timing, "time", types.SimpleNamespace(perf_counter=lambda: clock.now))
    return clock


def test_it_makes_the_runs_asked_and_more_until_the_seconds_pass(monkeypatch):
    clock = fake_clock(monkeypatch)

    def call():  # each call takes 2 ms
        clock.now += 0.002

    assert timing.call_times_ms(call, runs=7) == [2.0] * 7
    assert len(timing.call_times_ms(call, runs=3, min_seconds=0.03)) == 15
    assert len(timing.call_times_ms(call, runs=20, min_seconds=0.03)) == 20


def test_the_sync_is_inside_the_timed_call_and_the_median_is_the_middle(monkeypatch):
    clock = fake_clock(monkeypatch)
    costs = iter([0.001, 0.009, 0.003])

    def call():
        clock.now += next(costs)

    def sync():  # the queued work finishes here
        clock.now += 0.004

    assert timing.median_ms(call, runs=3, sync=sync) == pytest.approx(7.0)  # 5, 13, 7 ms
