"""What the dashboard computes, without any UI or I/O: plot ring buffers
and axes, the heading as shown, step-response metrics for the PID tuner,
and the magnetometer fit.

Everything here is plain Python over lists of floats so it can be tested on
its own and runs the same with or without the dashboard extra installed."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass


class RingBuffer:
    """The newest `capacity` (time, value...) samples, oldest overwritten.

    Every sample is kept (a 100 Hz stream over 10 s is 1,000 rows); only
    `decimated()` thins them, and only for drawing."""

    def __init__(self, capacity: int, columns: int) -> None:
        if capacity < 1 or columns < 1:
            raise ValueError("capacity and columns must be >= 1")
        self.capacity = capacity
        self.columns = columns
        self._t = [0.0] * capacity
        self._v = [[0.0] * capacity for _ in range(columns)]
        self._next = 0
        self._len = 0
        #: Samples appended since creation (or clear()), including overwritten ones.
        self.total = 0

    def __len__(self) -> int:
        return self._len

    def clear(self) -> None:
        self._next = 0
        self._len = 0
        self.total = 0

    def append(self, t: float, values: Sequence[float]) -> None:
        i = self._next
        self._t[i] = t
        for c in range(self.columns):
            self._v[c][i] = values[c]
        self._next = (i + 1) % self.capacity
        if self._len < self.capacity:
            self._len += 1
        self.total += 1

    def _order(self) -> range:
        start = (self._next - self._len) % self.capacity
        return range(start, start + self._len)

    def times(self) -> list[float]:
        n = self.capacity
        return [self._t[i % n] for i in self._order()]

    def column(self, c: int) -> list[float]:
        n, v = self.capacity, self._v[c]
        return [v[i % n] for i in self._order()]

    def last_time(self) -> float | None:
        return self._t[(self._next - 1) % self.capacity] if self._len else None

    def window(self, since: float) -> tuple[list[float], list[list[float]]]:
        """Times and columns of the samples with time >= since."""
        t = self.times()
        k = _first_at_or_after(t, since)
        return t[k:], [self.column(c)[k:] for c in range(self.columns)]


def _first_at_or_after(t: list[float], since: float) -> int:
    lo, hi = 0, len(t)
    while lo < hi:
        mid = (lo + hi) // 2
        if t[mid] < since:
            lo = mid + 1
        else:
            hi = mid
    return lo


def decimate_minmax(t: Sequence[float], v: list[float], buckets: int) -> list[tuple[float, float]]:
    """At most 2 * buckets points that keep each bucket's minimum and maximum
    in time order, so spikes survive thinning (a stride would drop them).
    Fewer samples than that are returned as they are."""
    n = len(t)
    if n <= 2 * buckets or buckets < 1:
        return list(zip(t, v))
    out: list[tuple[float, float]] = []
    for b in range(buckets):
        lo = b * n // buckets
        hi = (b + 1) * n // buckets
        if hi <= lo:
            continue
        seg = v[lo:hi]  # min/max/index run in C: this is called 100 times a second
        imin = lo + seg.index(min(seg))
        imax = lo + seg.index(max(seg))
        if imin == imax:
            out.append((t[imin], v[imin]))
        else:
            a, b_ = (imin, imax) if imin < imax else (imax, imin)
            out.append((t[a], v[a]))
            out.append((t[b_], v[b_]))
    return out


#: A wheel-velocity plot spans at least this much either side of its data's middle (rad/s).
WHEEL_MIN_HALF_SPAN = 1.0


def velocity_axis(values: Iterable[float], *, min_half_span: float = WHEEL_MIN_HALF_SPAN) -> tuple[float, float, float]:
    """(min, max, tick interval) of a wheel-velocity plot's y axis: every
    value (target and actual alike), at least +-min_half_span around their
    middle. An axis fitted to the data alone zooms in on a steady wheel
    until quantisation noise of a few hundredths fills the plot like an
    oscillation, and the target line sits on its edge.

    The ends are on the ticks (about 5 of them, 1, 2, 3 or 5 times a power
    of ten apart): an end between two ticks gets its own label, which can
    sit on its neighbour's."""
    lo = hi = None
    for v in values:
        lo = v if lo is None or v < lo else lo
        hi = v if hi is None or v > hi else hi
    if lo is None:
        lo = hi = 0.0
    mid = (lo + hi) / 2
    lo, hi = min(lo, mid - min_half_span), max(hi, mid + min_half_span)
    step = _nice_step((hi - lo) / 5)
    # (rounded: 0.1 * 3 is 0.30000000000000004, and would be labelled so)
    return round(math.floor(lo / step) * step, 9), round(math.ceil(hi / step) * step, 9), step


def _nice_step(raw: float) -> float:
    """1, 2, 3 or 5 times a power of ten, the nearest to `raw` (as ECharts picks its own)."""
    exp = math.floor(math.log10(raw))
    f = raw / 10**exp
    nice = 1 if f < 1.5 else 2 if f < 2.5 else 3 if f < 4 else 5 if f < 7 else 10
    return round(nice * 10.0**exp, 12)


def wrap_angle(rad: float) -> float:
    """The angle in (-pi, pi]: the odometry's heading keeps counting turns
    (12.27 rad is two turns and -0.30 rad)."""
    w = math.remainder(rad, math.tau)
    return w + math.tau if w <= -math.pi else w


# --- step response --------------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    """Of one step from rest to `target` (rad/s).

    rise_time_s: from the step to the first sample past 90 % of the target,
    minus the time to the first past 10 % (None if never reached);
    overshoot_pct: how far the peak went past the target, in % of it (0 if
    it never did); steady_state_error: target minus the mean of the last
    `settle_fraction` of the run (same unit as the target)."""

    target: float
    rise_time_s: float | None
    overshoot_pct: float
    steady_state_error: float
    samples: int


def step_metrics(t: Sequence[float], actual: Sequence[float], target: float, *, settle_fraction: float = 0.2) -> StepMetrics:
    """`t` in seconds from the step; `actual` the measured velocity. Works for
    negative targets too (everything is measured in the target's direction)."""
    if len(t) != len(actual):
        raise ValueError("t and actual differ in length")
    if not t or target == 0 or not math.isfinite(target):
        raise ValueError("need samples and a non-zero finite target")
    sign = 1.0 if target > 0 else -1.0
    goal = abs(target)
    y = [sign * a for a in actual]
    t10 = next((ti for ti, yi in zip(t, y) if yi >= 0.1 * goal), None)
    t90 = next((ti for ti, yi in zip(t, y) if yi >= 0.9 * goal), None)
    rise = (t90 - t10) if (t10 is not None and t90 is not None) else None
    peak = max(y)
    overshoot = max(0.0, (peak - goal) / goal * 100.0)
    k = max(1, int(round(len(y) * settle_fraction)))
    tail = y[-k:]
    sse = sign * (goal - sum(tail) / len(tail))
    return StepMetrics(target=target, rise_time_s=rise, overshoot_pct=overshoot, steady_state_error=sse, samples=len(y))


# --- magnetometer ------------------------------------------------------------------


@dataclass(frozen=True)
class MagFit:
    """What `set_mag_calibration` takes: the per-axis extremes seen (the
    firmware derives the hard-iron offset (max + min) / 2 from them) and a
    row-major 3x3 soft-iron matrix."""

    hard_iron_max: list[float]
    hard_iron_min: list[float]
    soft_iron_matrix: list[float]
    samples: int

    @property
    def offset(self) -> list[float]:
        return [(a + b) / 2 for a, b in zip(self.hard_iron_max, self.hard_iron_min)]


IDENTITY = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]


def fit_magnetometer(samples: Sequence[Sequence[float]], *, soft_iron: bool = True, min_span_ratio: float = 0.5) -> MagFit:
    """Hard iron from the extremes of each axis; soft iron, when asked, as a
    diagonal scale that makes every axis's half-span equal to their mean.

    Why diagonal: a ground robot can be turned flat and tipped, not swung
    freely, so the full ellipsoid (9 parameters) is poorly determined from
    what a user collects; per-axis scale corrects the dominant soft-iron
    effect and degrades gracefully. An axis whose span is less than
    `min_span_ratio` of the widest was not turned through enough of the
    field to measure: it keeps scale 1 and does not enter the mean."""
    if len(samples) < 2:
        raise ValueError("need at least two magnetometer samples")
    hi = [max(s[a] for s in samples) for a in range(3)]
    lo = [min(s[a] for s in samples) for a in range(3)]
    matrix = list(IDENTITY)
    if soft_iron:
        half = [(h - l) / 2 for h, l in zip(hi, lo)]
        widest = max(half)
        usable = [a for a in range(3) if widest > 0 and half[a] >= min_span_ratio * widest]
        if len(usable) >= 2:
            mean = sum(half[a] for a in usable) / len(usable)
            for a in usable:
                matrix[4 * a] = mean / half[a]
    return MagFit(hard_iron_max=hi, hard_iron_min=lo, soft_iron_matrix=matrix, samples=len(samples))


def apply_calibration(sample: Sequence[float], fit: MagFit) -> list[float]:
    """M (s - offset): what a calibrated reading looks like."""
    d = [s - o for s, o in zip(sample, fit.offset)]
    m = fit.soft_iron_matrix
    return [m[3 * r] * d[0] + m[3 * r + 1] * d[1] + m[3 * r + 2] * d[2] for r in range(3)]
