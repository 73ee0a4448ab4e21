"""The interruption recording and the constant-work floor of a step's time distribution."""

from __future__ import annotations

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.jitter import GapTrace, constant_work_times, merge_traces, record_gaps


def _periodic(span: float = 1.0, every: float = 1e-3, length: float = 50e-6) -> GapTrace:
    starts = np.arange(every / 2, span, every)
    return GapTrace(span, starts, np.full(len(starts), length), 2e-6)


def test_no_gaps_is_the_work_itself() -> None:
    t = constant_work_times(GapTrace(1.0, np.zeros(0), np.zeros(0), 2e-6), 20e-6, n=1000)
    assert t.shape == (1000,)
    np.testing.assert_allclose(t, 20e-6, rtol=0, atol=1e-15)


def test_periodic_gaps_hit_a_step_as_often_as_its_length_says() -> None:
    trace = _periodic()
    work = 10e-6
    t = constant_work_times(trace, work, n=200_000, seed=1)
    hit = t > work + 1e-9
    # one gap per 0.95 ms of running time: a 10 us step holds one with probability 10 / 950
    expected = work / (1e-3 - 50e-6)
    assert abs(hit.mean() - expected) < 5 * np.sqrt(expected / len(t))
    np.testing.assert_allclose(t[hit], work + 50e-6, rtol=1e-9)
    assert trace.per_second == pytest.approx(1000.0)
    assert trace.lost_share == pytest.approx(0.05)


def test_a_step_longer_than_the_spacing_holds_every_gap_inside() -> None:
    t = constant_work_times(_periodic(), 3.2e-3, n=5000, seed=2)
    # 3.2 ms of running time spans 3 or 4 gaps of 50 us (one per 0.95 ms)
    np.testing.assert_allclose(np.unique(np.round((t - 3.2e-3) / 50e-6, 9)), [3.0, 4.0])


def test_merge_shifts_the_second_recording() -> None:
    a, b = _periodic(0.01), _periodic(0.02)
    m = merge_traces([a, b])
    assert m.span_s == pytest.approx(0.03)
    assert len(m.starts_s) == len(a.starts_s) + len(b.starts_s)
    assert np.all(np.diff(m.starts_s) > 0)
    assert m.starts_s[len(a.starts_s)] == pytest.approx(0.01 + b.starts_s[0])


def test_recording_is_a_consistent_trace() -> None:
    # a 1 ns threshold makes nearly every interval between two clock readings a gap, so the
    # bookkeeping is checked on a quiet host too: the gaps tile the span, none overlaps
    tr = record_gaps(0.005, threshold_s=1e-9)
    assert tr.lengths_s.size > 100
    assert 0.5 * tr.span_s < tr.lengths_s.sum() <= tr.span_s + 1e-12
    assert tr.span_s >= 0.005
    ends = tr.starts_s + tr.lengths_s
    assert np.all(tr.starts_s[1:] >= ends[:-1] - 1e-12)
    assert ends[-1] <= tr.span_s + 1e-12
    tr = record_gaps(0.05, threshold_s=1e-6)
    assert tr.span_s >= 0.05
    assert np.all(tr.lengths_s > 1e-6)
    ends = tr.starts_s + tr.lengths_s
    assert np.all(tr.starts_s[1:] >= ends[:-1] - 1e-12)  # a gap may start where one ends
    assert ends.size == 0 or ends[-1] <= tr.span_s + 1e-12


@pytest.mark.parametrize(("kw", "match"), [
    ({"work_s": 0.0}, "work_s: expected a finite number > 0"),
    ({"work_s": float("nan")}, "work_s: expected a finite number > 0"),
    ({"work_s": 2.0}, "work_s: expected less than the trace's running time"),
    ({"n": 0}, "n: expected an int >= 1"),
])
def test_bad_arguments_name_what_was_expected(kw: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        constant_work_times(_periodic(), **{"work_s": 1e-5, **kw})


def test_bad_recording_arguments_are_named() -> None:
    with pytest.raises(ConfigError, match="seconds"):
        record_gaps(-1.0)
    with pytest.raises(ConfigError, match="traces"):
        merge_traces([])
