"""Bench2Drive's driving smoothness ("comfort"): the share of one-second stretches of a drive
whose accelerations, jerks and yaw rate all stay inside fixed bounds (pure numpy functions).

The rule is that of Bench2Drive's ``tools/efficiency_smoothness_benchmark.py``:

* a route's ``metric_info.json`` (written by the agent, one entry per agent step, in file
  order) gives the ego's acceleration, angular velocity, forward and right vectors;
* the drive is cut into consecutive stretches of :data:`SEGMENT_STEPS` samples (a trailing
  shorter stretch is dropped; a drive of at most that many samples is one stretch);
* in each stretch, the planar acceleration is split into longitudinal and lateral parts and its
  magnitude taken, the yaw rate (angular velocity z) is phase-unwrapped, each is smoothed with a
  Savitzky-Golay filter (window :data:`SAVGOL_WINDOW`, order :data:`SAVGOL_ORDER`, scipy's
  ``mode='interp'`` edges), and the jerks are the filter's first derivative of the smoothed
  magnitude and longitudinal acceleration with a sample interval of :data:`TIME_INTERVAL` s;
* a stretch passes when every sample lies strictly inside every bound (:data:`BOUNDS`); the
  route's smoothness is the fraction of its stretches that pass.

Two quirks are kept so the numbers compare with published ones: the sample interval is taken
as 0.1 s although the leaderboard calls the agent at 20 Hz (0.05 s), and the quantity bounded
as "yaw acceleration" is the smoothed yaw rate itself (no derivative is taken). CARLA reports
the angular velocity in deg/s while the bounds read as rad/s; the values are used as given.

The Savitzky-Golay filter here reproduces ``scipy.signal.savgol_filter(x, w, p, deriv, delta)``
with its default ``mode='interp'``, odd and even windows alike; scipy is not needed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

SEGMENT_STEPS = 20  # samples per stretch
SAVGOL_WINDOW = 7  # capped at the stretch's length
SAVGOL_ORDER = 2
TIME_INTERVAL = 0.1  # s between samples, as Bench2Drive assumes
MIN_SAMPLES = SAVGOL_ORDER + 1  # the fewest samples a polynomial of that order can be fitted to

#: (low, high) bounds, open at both ends, of each smoothed quantity.
BOUNDS: dict[str, tuple[float, float]] = {
    "lon_acc": (-4.05, 2.40),  # m/s^2
    "lat_acc": (-4.89, 4.89),  # m/s^2
    "mag_jerk": (-8.37, 8.37),  # m/s^3
    "lon_jerk": (-4.13, 4.13),  # m/s^3
    "yaw_acc": (-1.93, 1.93),  # the smoothed yaw rate (see the module docstring)
    "yaw_rate": (-0.95, 0.95),
}

#: The metric_info.json fields the rule reads, each a vector of at least this many numbers.
METRIC_FIELDS: dict[str, int] = {"acceleration": 2, "angular_velocity": 3, "forward_vector": 2, "right_vector": 2}


# ----------------------------------------------------------------------------------------------
# Savitzky-Golay


def savgol_coefficients(window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """The weights that, dotted with ``window`` consecutive samples, give the ``deriv``-th
    derivative at the window's centre (between the two middle samples of an even window) of
    the least-squares polynomial of degree ``order`` through them."""
    if not 0 <= order < window:
        raise ValueError(f"Savitzky-Golay: order {order} must be >= 0 and less than the window {window}")
    if deriv > order:
        return np.zeros(window)
    centre = (window - 1) / 2.0
    t = np.arange(window, dtype=float) - centre
    design = t[np.newaxis, :] ** np.arange(order + 1)[:, np.newaxis]
    target = np.zeros(order + 1)
    target[deriv] = math.factorial(deriv) / delta**deriv
    coeffs, *_ = np.linalg.lstsq(design, target, rcond=None)
    return coeffs


def _edge_values(x: np.ndarray, order: int, deriv: int, delta: float, points: np.ndarray) -> np.ndarray:
    """The ``deriv``-th derivative at ``points`` (indices into ``x``) of the polynomial fitted
    to all of ``x``."""
    poly = np.polyfit(np.arange(len(x), dtype=float), x, order)
    if deriv:
        poly = np.polyder(poly, deriv) if deriv <= order else np.zeros(1)
    return np.polyval(poly, points.astype(float)) / delta**deriv


def savgol_filter(x: Any, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """``scipy.signal.savgol_filter(x, window, order, deriv=deriv, delta=delta)`` of a 1-D
    array, with scipy's default ``mode='interp'``: inside, each sample is the filter's value
    over the window around it; the first and last ``window // 2`` samples are the values of the
    polynomial fitted to the first (last) ``window`` samples."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if x.ndim != 1 or window > n:
        raise ValueError(f"Savitzky-Golay: needs a 1-D array of at least {window} samples, got shape {x.shape}")
    half = window // 2
    coeffs = savgol_coefficients(window, order, deriv, delta)
    y = np.empty(n)
    # inside: the window of sample i starts at i - half; an even window's one sample later, so
    # that its centre falls half a sample after i, where scipy's convolution places it
    first = 1 - window % 2
    windows = np.lib.stride_tricks.sliding_window_view(x, window)
    y[half : n - half] = windows[first : first + n - 2 * half] @ coeffs
    if half:
        y[:half] = _edge_values(x[:window], order, deriv, delta, np.arange(half))
        y[n - half :] = _edge_values(x[n - window :], order, deriv, delta, np.arange(window - half, window))
    return y


# ----------------------------------------------------------------------------------------------
# the rule


def phase_unwrap(headings: Any) -> np.ndarray:
    """Angles equal to ``headings`` modulo 2 pi whose successive differences are at most pi."""
    headings = np.asarray(headings, dtype=float)
    turns = np.zeros_like(headings)
    turns[1:] = np.cumsum(np.round(np.diff(headings) / (2.0 * np.pi)))
    return headings - 2.0 * np.pi * turns


def smoothed_quantities(
    acceleration: np.ndarray, angular_velocity: np.ndarray, forward_vector: np.ndarray, right_vector: np.ndarray
) -> dict[str, np.ndarray]:
    """The six bounded quantities of one stretch (keys of :data:`BOUNDS`); arrays of shape
    (samples, >=2) or (samples, >=3) for the angular velocity."""
    n = len(acceleration)
    if n < MIN_SAMPLES:
        raise ValueError(f"smoothness: a stretch needs at least {MIN_SAMPLES} samples, got {n}")
    window = min(SAVGOL_WINDOW, n)
    acc = np.asarray(acceleration, dtype=float)[:, :2]
    lon = np.einsum("ij,ij->i", acc, np.asarray(forward_vector, dtype=float)[:, :2])
    lat = np.einsum("ij,ij->i", acc, np.asarray(right_vector, dtype=float)[:, :2])
    mag = np.hypot(acc[:, 0], acc[:, 1])
    yaw_rate = phase_unwrap(np.asarray(angular_velocity, dtype=float)[:, 2])

    def smooth(values: np.ndarray, deriv: int = 0) -> np.ndarray:
        return savgol_filter(values, window, SAVGOL_ORDER, deriv=deriv, delta=TIME_INTERVAL)

    lon_s, mag_s, yaw_s = smooth(lon), smooth(mag), smooth(yaw_rate)
    return {
        "lon_acc": lon_s,
        "lat_acc": smooth(lat),
        "mag_jerk": smooth(mag_s, deriv=1),
        "lon_jerk": smooth(lon_s, deriv=1),
        "yaw_acc": yaw_s,
        "yaw_rate": yaw_s,
    }


def stretch_passes(quantities: Mapping[str, np.ndarray]) -> bool:
    """Whether every sample of every quantity lies strictly inside its bound."""
    return all(bool(np.all((quantities[k] > low) & (quantities[k] < high))) for k, (low, high) in BOUNDS.items())


def route_smoothness(arrays: Mapping[str, np.ndarray], segment: int = SEGMENT_STEPS) -> float:
    """The fraction (0 to 1) of a drive's stretches of ``segment`` samples that pass; a drive
    of at most ``segment`` samples is one stretch (1.0 or 0.0). ``arrays``: the
    :data:`METRIC_FIELDS` arrays, one row a sample (see :func:`metric_arrays`)."""
    fields = ("acceleration", "angular_velocity", "forward_vector", "right_vector")
    n = len(arrays["acceleration"])
    if n <= segment:
        return 1.0 if stretch_passes(smoothed_quantities(*(arrays[f] for f in fields))) else 0.0
    starts = range(0, n - segment + 1, segment)
    passed = [stretch_passes(smoothed_quantities(*(arrays[f][s : s + segment] for f in fields))) for s in starts]
    return sum(passed) / len(passed)


def metric_arrays(metric_info: Any, source: str) -> dict[str, np.ndarray]:
    """The :data:`METRIC_FIELDS` of a ``metric_info.json`` (``{step: {field: [x, y, z], ...}}``)
    as arrays, one row a step in the file's order. Raises ``ValueError`` naming ``source``, the
    step and the field when one is missing or not a vector of finite numbers, or when there are
    fewer than :data:`MIN_SAMPLES` steps."""
    if not isinstance(metric_info, dict):
        raise ValueError(f"{source}: must map steps to their metrics, got {type(metric_info).__name__}")
    if len(metric_info) < MIN_SAMPLES:
        raise ValueError(f"{source}: {len(metric_info)} steps; smoothness needs at least {MIN_SAMPLES}")
    rows: dict[str, list[list[float]]] = {name: [] for name in METRIC_FIELDS}
    for step, entry in metric_info.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{source}: step {step}: must be a mapping of metrics, got {type(entry).__name__}")
        for name, size in METRIC_FIELDS.items():
            vector = entry.get(name)
            if (
                not isinstance(vector, list)
                or len(vector) < size
                or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vector[:size]
                )
            ):
                raise ValueError(f"{source}: step {step}: {name}: must be a list of {size} or more finite numbers")
            rows[name].append([float(v) for v in vector[:size]])
    return {name: np.array(values) for name, values in rows.items()}
