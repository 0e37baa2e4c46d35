"""Discrete-time filters with explicit state: Butterworth low-pass (SOS) and a dirty differentiator.

Both act element-wise on arrays of any fixed shape (agents x axes x batch), one sample per call.
"""

from __future__ import annotations

import numpy as np

NYQUIST_FRACTION = 0.45  # the cut-off is clamped below this fraction of the sample rate
MAX_DESIGNS = 64  # Butterworth designs kept per filter (one per distinct design interval)
INTERVAL_SMOOTHING = 0.02  # weight of one sample's dt in the filter's running mean sample interval
REDESIGN_TOLERANCE = 0.2  # the filter is re-designed when that mean drifts this far from its design


def butter_lowpass_sos(order: int, cutoff_hz: float, fs: float) -> np.ndarray:
    """``scipy.signal.butter(order, cutoff_hz, fs=fs, output="sos")`` in closed form (equal to 1e-12,
    tests/test_control_filters.py), without importing scipy.signal (1.5 CPU-s per process).

    Analog Butterworth poles pre-warped and mapped by the bilinear transform, all zeros at z = -1;
    sections ordered and paired as scipy's zpk2sos (the pole pair nearest the unit circle last; an odd
    order's real pole over (1, -p, 0)), the whole gain in the first section.
    """
    n = int(order)
    if n < 1:
        raise ValueError(f"butter_lowpass_sos: order must be >= 1, got {order!r}")
    if not 0.0 < cutoff_hz < fs / 2.0:
        raise ValueError(f"butter_lowpass_sos: cutoff_hz must be in (0, fs/2 = {fs / 2.0}), got {cutoff_hz!r}")
    warped = 4.0 * np.tan(np.pi * (2.0 * cutoff_hz / fs) / 2.0)  # scipy's pre-warp at its internal fs = 2
    m = np.arange(-n + 1, n, 2)
    analog = warped * -np.exp(1j * np.pi * m / (2 * n))
    gain = warped ** n * np.real(1.0 / np.prod(4.0 - analog))
    half = m <= 0  # one pole of each conjugate pair (imag > 0), and the real pole (m = 0) of an odd order
    poles, real = ((4.0 + analog) / (4.0 - analog))[half], m[half] == 0
    worst_first = np.argsort(np.abs(1.0 - np.abs(poles)), kind="stable")  # nearest |z| = 1 first
    sos = np.zeros((len(poles), 6))
    origin_zero = n % 2 == 1  # scipy pads an odd order with a pole and a zero at z = 0
    for si, g in zip(range(len(poles) - 1, -1, -1), worst_first):
        p = poles[g]
        # scipy's pairing: a section takes the zero at 0 if it is nearer its pole than -1 (or is the last left)
        takes_origin = origin_zero and (abs(p) < abs(p + 1.0) or si == 0)
        origin_zero = origin_zero and not takes_origin
        num = (1.0, 1.0, 0.0) if takes_origin else (1.0, 2.0, 1.0)
        den = (1.0, -p.real, 0.0) if real[g] else (1.0, -2.0 * p.real, p.real * p.real + p.imag * p.imag)
        sos[si] = num + den
    sos[0, :3] *= gain
    return sos


def sos_steady_state(sos: np.ndarray) -> np.ndarray:
    """Transposed-direct-form-II state (n_sections, 2) of a unit step in steady state, as
    ``scipy.signal.sosfilt_zi``: each section sees the DC gain of the sections before it."""
    zi = np.zeros((sos.shape[0], 2))
    scale = 1.0
    for k, (b0, b1, b2, a0, a1, a2) in enumerate(sos):
        y = (b0 + b1 + b2) / (a0 + a1 + a2)
        zi[k] = scale * (y - b0), scale * (b2 - a2 * y)
        scale *= y
    return zi


def saturate_norm(x: np.ndarray, limit: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Scale rows of x (..., d) to norm <= limit; returns (x, saturated (...)).

    ``limit=None`` returns x unchanged (the same values, bit for bit). Non-finite rows become 0
    and count as saturated: a limit means the output is always a usable number.
    """
    if limit is None:
        return x, np.zeros(x.shape[:-1], dtype=bool)
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.linalg.norm(x, axis=-1)
    finite = np.isfinite(norm) & np.all(np.isfinite(x), axis=-1)
    over = ~finite | (norm > limit)
    scale = np.where(finite & over, limit / np.where(over & finite, norm, 1.0), 1.0)
    out = np.where(finite[..., None], x * scale[..., None], 0.0)
    return out, over


class ButterworthFilter:
    """Butterworth low-pass of order ``order`` and cut-off ``cutoff_hz``, designed with
    ``scipy.signal.butter(..., output="sos")`` (closed form, butter_lowpass_sos) for the filter's
    sample interval.

    The sample interval is the running mean of the ``dt`` passed to ``step`` (``design_interval``):
    a fixed dt is used exactly; a jittered one (the daemon's ticks) keeps one design and the
    filter's state, as an autopilot's filters run at their loop's nominal rate. Only when the mean
    drifts more than ``REDESIGN_TOLERANCE`` from the design (a lasting change of rate) is the filter
    re-designed, restarting at the steady state of its last output, so it does not jump.

    One sample per call for every element of ``shape``: the second-order sections run in
    transposed direct form II with the state layout of ``scipy.signal.sosfilt``'s ``zi``
    (n_sections, 2, elements) -- the same recursion as sosfilt without its per-call overhead.
    """

    def __init__(self, order: int, cutoff_hz: float, shape: tuple):
        self.order, self.cutoff_hz, self.shape = int(order), float(cutoff_hz), tuple(shape)
        self._designs: dict[float, np.ndarray] = {}
        self._dt: float | None = None  # the design's sample interval
        self._mean_dt: float | None = None
        self._zi: np.ndarray | None = None
        self._y = np.zeros(self.shape)

    def design(self, dt: float) -> np.ndarray:
        """SOS coefficients (n_sections, 6) for sample interval dt (cached)."""
        key = round(float(dt), 12)
        sos = self._designs.get(key)
        if sos is None:
            fs = 1.0 / dt
            sos = butter_lowpass_sos(self.order, self.effective_cutoff_hz(dt), fs)
            if len(self._designs) >= MAX_DESIGNS:  # a daemon's measured dt never repeats: bounded, oldest out
                del self._designs[next(iter(self._designs))]
            self._designs[key] = sos
        return sos

    def effective_cutoff_hz(self, dt: float) -> float:
        return min(self.cutoff_hz, NYQUIST_FRACTION / dt)

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        """Forget the state and the sample interval; the next sample starts the filter at steady
        state ``value``, designed for that sample's dt."""
        self._zi = None
        self._dt = self._mean_dt = None
        self._y = np.broadcast_to(np.asarray(value, float), self.shape).copy()

    def design_interval(self, dt: float) -> tuple[float, bool]:
        """Take one sample interval ``dt``: returns (the sample interval the filter is designed
        for, whether that design is new, i.e. the filter restarts at the steady state of its last
        output). The compiled controllers call this too, so both decide alike."""
        dt = float(dt)
        if self._dt is None:
            self._dt = self._mean_dt = dt
            return dt, True
        self._mean_dt += INTERVAL_SMOOTHING * (dt - self._mean_dt)
        if abs(self._mean_dt - self._dt) > REDESIGN_TOLERANCE * self._dt:
            self._dt = self._mean_dt
            return self._dt, True
        return self._dt, False

    def step(self, dt: float, x: np.ndarray) -> np.ndarray:
        design_dt, new = self.design_interval(dt)
        sos = self.design(design_dt)
        if self._zi is None or new:
            self._zi = sos_steady_state(sos)[:, :, None] * self._y.reshape(1, 1, -1)
        y = np.asarray(x, float).reshape(-1)
        zi = self._zi
        for k in range(sos.shape[0]):
            b0, b1, b2, _, a1, a2 = sos[k]
            z0, z1 = zi[k, 0], zi[k, 1]
            out = b0 * y + z0
            zi[k, 0] = b1 * y - a1 * out + z1
            zi[k, 1] = b2 * y - a2 * out
            y = out
        self._y = y.reshape(self.shape)
        return self._y


class DirtyDerivative:
    """y ~ dx/dt through s / (tau s + 1), Tustin-discretised at the step's dt:

    y_k = 2 (x_k - x_{k-1}) / (2 tau + dt) + (2 tau - dt) / (2 tau + dt) * y_{k-1}.

    The first sample (and any element flagged in ``restart``) outputs 0 and re-arms from x_k, so a
    jump in x caused by a change of the measured edge set is not differentiated into a spike.
    """

    def __init__(self, tau: float, shape: tuple):
        self.tau, self.shape = float(tau), tuple(shape)
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._y = np.zeros(self.shape)

    def step(self, dt: float, x: np.ndarray, restart: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(x, float)
        if self._x is None:
            self._x, self._y = x.copy(), np.zeros(self.shape)
            return self._y.copy()
        a = 2.0 / (2.0 * self.tau + dt)
        b = (2.0 * self.tau - dt) / (2.0 * self.tau + dt)
        y = a * (x - self._x) + b * self._y
        if restart is not None:
            y = np.where(restart, 0.0, y)
        self._x, self._y = x.copy(), y
        return y.copy()
