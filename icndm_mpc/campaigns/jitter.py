"""The machine's own interruptions, and what they do to a step of constant work.

A thread on a shared machine (here a virtual machine whose host runs other jobs) loses its CPU
for tens to hundreds of microseconds at times it does not choose. A controller step's wall time
is its work plus the interruptions that fall inside it, so the p99 of a step is bounded below by
the p99 that a step of *constant* work of the same length would show on the same machine at the
same time. Benchmarks use this to say how much of a measured tail is the machine's:

- :func:`record_gaps` measures the interruptions: a tight loop reads the clock, and every gap
  between two readings longer than a threshold is one (its start and length);
- :func:`constant_work_times` gives the wall times that constant work started at random running
  times of that recording would have seen.

The thread's CPU time does not separate these gaps out: interrupt handling, and the host's
preemption of a virtual CPU, are charged to the thread that was running (only the scheduler's
switches to other threads are missing from it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_int, positive

__all__ = ["GapTrace", "constant_work_times", "merge_traces", "record_gaps"]


@dataclass(frozen=True)
class GapTrace:
    """Interruptions seen by a thread over a recording.

    Attributes
    ----------
    span_s
        Length of the recording in s.
    starts_s
        Start of each gap, s from the recording's start, increasing.
    lengths_s
        Length of each gap in s (each longer than ``threshold_s``).
    threshold_s
        Shortest gap recorded (the clock loop's own iteration is far shorter).
    """

    span_s: float
    starts_s: np.ndarray
    lengths_s: np.ndarray
    threshold_s: float

    @property
    def per_second(self) -> float:
        """Gaps per second of recording."""
        return len(self.lengths_s) / self.span_s

    @property
    def lost_share(self) -> float:
        """Share of the recording's time lost in gaps."""
        return float(np.sum(self.lengths_s)) / self.span_s


def record_gaps(seconds: float = 0.5, threshold_s: float = 2e-6) -> GapTrace:
    """Record this thread's interruptions for ``seconds`` (a busy loop: it uses one CPU).

    Parameters
    ----------
    seconds
        Length of the recording.
    threshold_s
        A gap between two clock readings longer than this is an interruption.

    Returns
    -------
    GapTrace
    """
    seconds, threshold_s = positive(seconds, "seconds"), positive(threshold_s, "threshold_s")
    clock = time.perf_counter_ns
    thr = int(threshold_s * 1e9)
    starts: list[int] = []
    lengths: list[int] = []
    t0 = last = clock()
    end = t0 + int(seconds * 1e9)
    while last < end:
        t = clock()
        if t - last > thr:
            starts.append(last - t0)
            lengths.append(t - last)
        last = t
    return GapTrace((last - t0) * 1e-9, np.array(starts, float) * 1e-9,
                    np.array(lengths, float) * 1e-9, threshold_s)


def merge_traces(traces: list[GapTrace]) -> GapTrace:
    """Recordings one after the other, as one trace (their spans add)."""
    if not traces:
        raise ConfigError("traces: expected at least one GapTrace, got none")
    offsets = np.cumsum([0.0] + [t.span_s for t in traces[:-1]])
    return GapTrace(float(sum(t.span_s for t in traces)),
                    np.concatenate([t.starts_s + o for t, o in zip(traces, offsets,
                                                                    strict=True)]),
                    np.concatenate([t.lengths_s for t in traces]),
                    max(t.threshold_s for t in traces))


def constant_work_times(trace: GapTrace, work_s: float, n: int = 20_000,
                        seed: int = 0) -> np.ndarray:
    """Wall times (s) of ``n`` steps of ``work_s`` of work each, started at random running times.

    On the axis of running time (the recording's time less the gaps before it) each gap is a
    point that carries its length; a step that runs over ``[a, a + work_s)`` of running time
    takes ``work_s`` plus the lengths of the gaps inside. The starts are uniform over the
    running time, so a step is hit with the probability its length gives it.

    Parameters
    ----------
    trace
        The recording (:func:`record_gaps`).
    work_s
        The step's work in s (its length without interruptions).
    n
        Number of steps drawn.
    seed
        Seed of the start times.

    Returns
    -------
    numpy.ndarray
        Shape ``(n,)``.
    """
    work_s = positive(work_s, "work_s")
    check_int(n, "n", 1)
    lost = np.concatenate([[0.0], np.cumsum(trace.lengths_s)])
    at = trace.starts_s - lost[:-1]  # running time at each gap
    running = trace.span_s - lost[-1]
    if running <= work_s:
        raise ConfigError(f"work_s: expected less than the trace's running time {running:.3g} "
                          f"s, got {work_s!r}")
    a = np.random.default_rng(seed).uniform(0.0, running - work_s, n)
    first = np.searchsorted(at, a, side="right")
    last = np.searchsorted(at, a + work_s, side="left")
    return work_s + lost[last] - lost[first]
