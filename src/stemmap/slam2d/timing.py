"""The IMU's clock against the laser's: the time offset between their stamps, from the yaw rate.

The gyro measures the yaw rate; the laser odometry measures the yaw turned between two scans.
With the IMU's samples stamped ``d`` later than the scans, the yaw the gyro turned over
(t0 + d, t1 + d] matches the odometry's step between the scans stamped t0 and t1:

    Δθ_k ≈ G(t1 + d) − G(t0 + d) − b·(t1 − t0),    G = ∫ gyro z dt,  b = the gyro's bias.

:func:`imu_time_offset` scans ``d`` over ±``max_offset_s`` (least squares in b for every d, on
all the steps at once), refines the minimum with a parabola and gives the standard error from
the curvature (∂Δθ/∂d = ω(t1 + d) − ω(t0 + d): the turns' starts and ends carry the offset),
inflated for the residuals' autocorrelation. :class:`ImuClock` gathers the samples while driving
and estimates once enough turning has been seen, so the SLAM can use the offset online.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OffsetEstimate:
    """A time offset (s) with its standard error (s); ``offset_s`` None when the data cannot tell."""
    offset_s: float | None
    sd_s: float | None
    note: str            # "estimated" or why not
    n_steps: int = 0     # odometry steps used


def correlation_time(r: np.ndarray) -> float:
    """1 + 2·Σ ρ_k, the sum of the residuals' autocorrelation up to its first negative lag
    (Geyer's initial positive sequence): how many samples count as one independent one.
    ``r`` (n,) or (n, k): the autocorrelations of the k columns are summed."""
    x = np.asarray(r, float)
    x = x.reshape(len(x), -1)
    n = len(x)
    if n < 4:
        return 1.0
    x = x - x.mean(axis=0)
    f = np.fft.rfft(x, 2 * n, axis=0)
    acf = np.fft.irfft((f * f.conj()).real.sum(axis=1), 2 * n)[: n // 2]
    if not acf[0] > 0:
        return 1.0
    rho = acf[1:] / acf[0]
    stop = np.flatnonzero(rho <= 0)
    rho = rho[: stop[0]] if len(stop) else rho
    return float(max(1.0, 1.0 + 2.0 * rho.sum()))


def imu_time_offset(t_gyro: np.ndarray, w_gyro: np.ndarray, t0: np.ndarray, t1: np.ndarray,
                    dtheta: np.ndarray, max_offset_s: float = 0.25, resolution_s: float = 0.002,
                    max_sd_s: float = 0.02, min_yaw_accel: float = 0.01) -> OffsetEstimate:
    """The IMU's stamps minus the laser's (s), from gyro z samples (t, rad/s) and the odometry's
    yaw steps Δθ (rad) between scans stamped t0 → t1 (module docstring). Not estimated when the
    yaw rate hardly changes (RMS yaw acceleration below ``min_yaw_accel`` rad/s²: a stationary
    or dead straight drive) or the σ exceeds ``max_sd_s``."""
    tg, wg = np.asarray(t_gyro, float), np.asarray(w_gyro, float)
    t0, t1, dth = (np.asarray(a, float) for a in (t0, t1, dtheta))
    order = np.argsort(tg, kind="stable")
    tg, wg = tg[order], wg[order]
    inside = (t0 - max_offset_s > tg[0]) & (t1 + max_offset_s < tg[-1]) if len(tg) > 1 else np.zeros(len(t0), bool)
    t0, t1, dth = t0[inside], t1[inside], dth[inside]
    if len(t0) < 50:
        return OffsetEstimate(None, None, f"{len(t0)} odometry steps under the IMU's samples, 50 needed", len(t0))
    G = np.concatenate([[0.0], np.cumsum(0.5 * (wg[1:] + wg[:-1]) * np.diff(tg))])
    lags = np.arange(-max_offset_s, max_offset_s + resolution_s / 2, resolution_s)
    dt = t1 - t0
    keep = np.ones(len(t0), bool)

    def sse(lag_set, keep):
        dG = np.interp(t1[None, :] + lag_set[:, None], tg, G) - np.interp(t0[None, :] + lag_set[:, None], tg, G)
        e = dG[:, keep] - dth[keep]
        b = (e @ dt[keep]) / (dt[keep] @ dt[keep])       # the gyro's bias, per lag
        r = e - b[:, None] * dt[keep]
        return (r ** 2).sum(axis=1), r

    for _ in range(2):                                    # a fit, then without the odometry's outliers
        cost, res = sse(lags, keep)
        i = int(np.argmin(cost))
        r = res[i]
        mad = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-12
        new = keep.copy()
        new[keep] = np.abs(r - np.median(r)) < 5 * mad
        if np.array_equal(new, keep):
            break
        keep = new
    d = float(lags[i])
    if 0 < i < len(lags) - 1:                             # the parabola through the minimum
        c0, c1, c2 = cost[i - 1: i + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            d += 0.5 * resolution_s * (c0 - c2) / den
    h = 0.05                                              # ω smoothed over 0.1 s for the slope
    wi = lambda tt: (np.interp(tt + h, tg, G) - np.interp(tt - h, tg, G)) / (2 * h)  # noqa: E731
    J = (wi(t1 + d) - wi(t0 + d))[keep]
    _, res = sse(np.array([d]), keep)
    r = res[0]
    info = float(J @ J)
    n = int(keep.sum())
    accel = np.sqrt(info / n) / max(float(np.median(dt)), 1e-3)
    if not accel >= min_yaw_accel:
        return OffsetEstimate(None, None, f"the yaw rate hardly changes (RMS {accel:.3f} rad/s²): "
                                          "too little turning to tell the IMU's offset", n)
    s2 = float(r @ r) / max(n - 2, 1)
    sd = float(np.sqrt(s2 / info * correlation_time(r * J)))
    if abs(d) >= max_offset_s - resolution_s:
        return OffsetEstimate(None, sd, f"the best offset lies at the edge of ±{max_offset_s} s", n)
    if sd > max_sd_s:
        return OffsetEstimate(None, sd, f"σ {sd:.3f} s > {max_sd_s} s: too little turning to tell", n)
    return OffsetEstimate(d, sd, "estimated", n)


class ImuClock:
    """Gathers gyro z samples and the odometry's yaw steps while driving and estimates the IMU's
    offset once ``after_s`` of steps are in (then every ``retry_s`` until it is known, keeping
    at most ``keep_s`` of data); the SLAM then reads the gyro over (t0 + d, t1 + d]."""

    def __init__(self, after_s: float = 30.0, retry_s: float = 10.0, keep_s: float = 120.0):
        self.after_s, self.retry_s, self.keep_s = after_s, retry_s, keep_s
        self.estimate: OffsetEstimate | None = None
        self._g: list[tuple[float, float]] = []
        self._steps: list[tuple[float, float, float]] = []
        self._next = None
        self._t_last_gyro = -np.inf

    @property
    def done(self) -> bool:
        return self.estimate is not None and self.estimate.offset_s is not None

    def gyro(self, samples) -> None:
        """New (t, gyro z) samples (those not after the last one seen are ignored)."""
        if self.done:
            return
        for t, w in samples:
            if t > self._t_last_gyro:
                self._g.append((t, w))
                self._t_last_gyro = t

    def step(self, t0: float, t1: float, dtheta: float) -> None:
        """One odometry step between the scans stamped t0 and t1 (rad); estimates when it is time."""
        if self.done or not (np.isfinite(t0) and t1 > t0):
            return
        self._steps.append((t0, t1, dtheta))
        if self._next is None:
            self._next = self._steps[0][0] + self.after_s
        if t1 >= self._next:
            self.solve()
            self._next = t1 + self.retry_s
            lo = t1 - self.keep_s
            self._steps = [s for s in self._steps if s[0] >= lo]
            self._g = [g for g in self._g if g[0] >= lo - 1.0]

    def solve(self) -> OffsetEstimate | None:
        """The estimate on the data gathered so far (also at the end of a short drive)."""
        if self.done:
            return self.estimate
        if not self._g or not self._steps:
            self.estimate = OffsetEstimate(None, None, "no gyro samples" if not self._g else "no odometry steps")
            return self.estimate
        g = np.array(self._g, float)
        s = np.array(self._steps, float)
        self.estimate = imu_time_offset(g[:, 0], g[:, 1], s[:, 0], s[:, 1], s[:, 2])
        return self.estimate


__all__ = ["OffsetEstimate", "imu_time_offset", "ImuClock"]
