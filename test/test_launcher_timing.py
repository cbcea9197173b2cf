"""The launcher's real-time cycle accounting (``_Monitor.timing_stats``), on a hand-made
record of measurement stamps and command arrivals with the answers counted by hand."""

from __future__ import annotations

import threading

import pytest

from bsr_ros.launcher import _Monitor

PERIOD_NS = 50_000_000
T0 = 1_700_000_000_000_000_000  # wall-clock stamps [ns]


def _monitor(gt: list[int], cmd: dict[int, int], ref_start: int) -> _Monitor:
    mon = _Monitor.__new__(_Monitor)  # the accounting only: no node, no DDS
    mon.lock = threading.RLock()
    mon.gt_wall = {k: (k - T0) * 1e-9 for k in gt}
    mon.cmd_rx_ns = dict(cmd)
    mon.cmd_cb_ns = {k: v + 1_000_000 for k, v in cmd.items()}  # the callback 1 ms later
    mon.ref_start_ns = ref_start
    return mon


def _record() -> _Monitor:
    """101 measurements 50 ms apart; the reference starts at the 10th; each is answered
    5 ms later except the 40th (never) and the 41st (60 ms: after the next measurement);
    the graph is stopped after the 94th, so 95-100 go unanswered."""
    ks = [T0 + i * PERIOD_NS for i in range(101)]
    cmd = {k: k + 5_000_000 for i, k in enumerate(ks) if i != 40 and i < 95}
    cmd[ks[41]] = ks[41] + 60_000_000
    return _monitor(ks, cmd, ref_start=ks[10])


def test_cycles_count_from_the_reference_start_to_the_end_of_the_run() -> None:
    out = _record().timing_stats(True, PERIOD_NS * 1e-9, settle_s=2.0, duration_s=4.0)
    assert out["cycles"] == 81  # measurements 10..90: 4 s of the reference, both ends in
    assert out["missed_cycles"] == 2
    assert out["missed_at_s"] == [1.5, 1.55]
    assert out["startup_cycles"] == 10 and out["startup_missed"] == 0
    lat = out["latency_ms"]
    assert lat["median"] == pytest.approx(5.0) and lat["max"] == pytest.approx(60.0)
    cb = out["callback_latency_ms"]
    assert cb["median"] == pytest.approx(6.0) and cb["max"] == pytest.approx(61.0)
    steady = out["steady"]  # from measurement 50 on
    assert steady["cycles"] == 41 and steady["missed_cycles"] == 0
    assert out["sim_per_wall"] == pytest.approx(1.0)


def test_without_a_duration_the_unanswered_stop_counts_as_missed() -> None:
    out = _record().timing_stats(True, PERIOD_NS * 1e-9, settle_s=2.0)
    assert out["cycles"] == 90  # 10..99 (the last measurement is never counted)
    assert out["missed_cycles"] == 2 + 5
