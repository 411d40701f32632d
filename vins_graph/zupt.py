"""Zero-velocity detection and the zero-velocity measurement, shared by the EKF and the smoother.

A camera frame is *static* against a reference frame (the EKF's newest clone,
the smoother's previous keyframe) when both tests pass (OpenVINS's
``UpdaterZeroVelocity`` idea, with both tests required):

* **IMU and state.**  At rest the IMU measures its biases and gravity, and the
  body does not move.  Over the interval since the last frame (length ``T``)
  the zero-velocity measurement is ``z = 0`` of::

      r_g = mean(gyro)  - b_g                      (true rate 0)
      r_a = mean(accel) - b_a + R_GI^T g           (specific force of gravity alone)
      r_v = - R_GI^T v_G                           (body velocity 0)

  with noise variances ``sigma_g^2 / T + sigma_vib,g^2``, ``sigma_a^2 / T +
  sigma_vib,a^2`` (the white noise averaged over the interval, plus what a
  vibrating platform adds to the mean; EuRoC's idling MAV shows a few 1e-3
  rad/s and 1e-2 m/s^2, see :mod:`vins_graph.static_init`) and
  ``sigma_v^2``.  The innovation ``r^T (H P H^T + R)^-1 r`` must stay below
  the chi-square quantile of 9 degrees of freedom, so a filter that is sure
  it is moving is not told otherwise.
* **Features.**  The features seen in both frames must not have moved more
  than their pixel noise allows: ``sum |uv - uv_ref|^2 / (2 sigma_px^2)``
  below the chi-square quantile of ``2 n`` degrees of freedom, with at least
  ``min_features`` of them.  Testing against the first frame of the static
  run (not the previous frame) accumulates a slow drift until it shows.

Every row of the measurement is a body-frame quantity, unchanged by a rotation
of the world about gravity and by a translation; so its Jacobian, taken at any
point, annihilates the four unobservable directions at that same point (tested
for every variant in ``tests/test_zupt.py``).  The world-frame Jacobian
(error ``R_true = Exp(theta) R``, additive p, v and biases, order theta, p, v,
b_g, b_a) of the predicted measurement ``h = (b_g, b_a - R^T g, R^T v)`` is::

    dh_g / d b_g   = I
    dh_a / d theta = -R^T [g]x       dh_a / d b_a = I
    dh_v / d theta = R^T [v]x        dh_v / d v   = R^T

since ``R_true^T x = R^T Exp(-theta) x = R^T x + R^T [x]x theta``; the residual
is ``z - h`` with ``z = (mean gyro, mean accel, 0)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from .errors import ConfigError
from .lie import SO3

ROWS = 9      # gyro (3), accelerometer (3), body velocity (3)


@dataclass
class ZuptOptions:
    """Zero-velocity options, shared by ``ekf:*`` and ``smoother:*`` (``--set KEY=VALUE``).

    zupt                 detect static frames and apply the zero-velocity update (on)
    zupt_chi2_gate       probability of both chi-square tests (0.99)
    zupt_velocity_sigma  sigma of the zero body velocity, m/s (0.01)
    zupt_vibration_gyro  rate noise a vibrating platform adds to a frame's mean gyro, rad/s (5e-3)
    zupt_vibration_accel the same for the mean accelerometer, m/s^2 (5e-2)
    zupt_min_features    fewest features seen in both frames for the disparity test (10)
    """
    zupt: bool = True
    zupt_chi2_gate: float = 0.99
    zupt_velocity_sigma: float = 0.01
    zupt_vibration_gyro: float = 5e-3
    zupt_vibration_accel: float = 5e-2
    zupt_min_features: int = 10

    NAMES = ("zupt", "zupt_chi2_gate", "zupt_velocity_sigma", "zupt_vibration_gyro", "zupt_vibration_accel",
             "zupt_min_features")

    @classmethod
    def take(cls, options: dict) -> "ZuptOptions":
        """Pop the zupt_* keys out of ``options`` and check them."""
        kw = {k: options.pop(k) for k in cls.NAMES if k in options}
        try:
            z = cls(**kw)
            z.zupt = _boolean(z.zupt)
            z.zupt_min_features = int(z.zupt_min_features)
            for name in cls.NAMES[1:5]:
                setattr(z, name, float(getattr(z, name)))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad zupt option value ({exc})") from None
        if not 0.0 < z.zupt_chi2_gate < 1.0:
            raise ConfigError(f"zupt_chi2_gate is a probability in (0, 1), got {z.zupt_chi2_gate}")
        if not z.zupt_velocity_sigma > 0:
            raise ConfigError(f"zupt_velocity_sigma must be positive, got {z.zupt_velocity_sigma}")
        if z.zupt_vibration_gyro < 0 or z.zupt_vibration_accel < 0:
            raise ConfigError("zupt_vibration_gyro and zupt_vibration_accel must be >= 0")
        if z.zupt_min_features < 1:
            raise ConfigError(f"zupt_min_features must be >= 1, got {z.zupt_min_features}")
        return z

    def as_dict(self):
        return {k: getattr(self, k) for k in self.NAMES}


def _boolean(v):
    if isinstance(v, str):
        if v.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"zupt must be true or false, got {v!r}")
        return v.lower() in ("true", "1")
    return bool(v)


def interval_means(t, gyro, accel):
    """Time-weighted means of the IMU samples over ``[t[0], t[-1]]`` (trapezoid rule) and the length."""
    t = np.asarray(t, dtype=float)
    T = float(t[-1] - t[0])
    if T <= 0:
        return 0.0, np.asarray(gyro[0], float), np.asarray(accel[0], float)
    w = np.diff(t)
    mean = lambda x: (0.5 * (x[:-1] + x[1:]) * w[:, None]).sum(axis=0) / T  # noqa: E731
    return T, mean(np.asarray(gyro, float)), mean(np.asarray(accel, float))


def residual(R_GI, v_G, bg, ba, gyro_mean, accel_mean, gravity):
    """The 9 residuals ``z - h`` of the zero-velocity measurement at the estimate."""
    return np.concatenate([gyro_mean - bg, accel_mean - ba + R_GI.T @ gravity, -R_GI.T @ v_G])


def jacobian_world(R_GI, v_G, gravity):
    """``H = dh/dx`` (9 x 15) in world-frame error coordinates (theta, p, v, b_g, b_a) at (R, v)."""
    H = np.zeros((ROWS, 15))
    RT = R_GI.T
    H[0:3, 9:12] = np.eye(3)
    H[3:6, 0:3] = -RT @ SO3.hat(gravity)
    H[3:6, 12:15] = np.eye(3)
    H[6:9, 0:3] = RT @ SO3.hat(v_G)
    H[6:9, 6:9] = RT
    return H


def noise_variances(calib, T, opts: ZuptOptions):
    """Variances (9,) of the measurement's rows for an interval of length ``T``."""
    T = max(T, 1e-6)
    vg = calib.gyro_noise_density ** 2 / T + opts.zupt_vibration_gyro ** 2
    va = calib.accel_noise_density ** 2 / T + opts.zupt_vibration_accel ** 2
    return np.concatenate([np.full(3, vg), np.full(3, va), np.full(3, opts.zupt_velocity_sigma ** 2)])


def innovation_chi2(r, H, P, variances):
    """``r^T (H P H^T + R)^-1 r``."""
    S = H @ P @ H.T + np.diag(variances)
    return float(r @ np.linalg.solve(S, r))


def disparity_chi2(uv_ref, uv_cur, sigma_px):
    """(statistic, dof) of the features' pixel motion under no motion (independent noise per frame)."""
    d = np.asarray(uv_cur, float) - np.asarray(uv_ref, float)
    return float(np.sum(d * d) / (2.0 * sigma_px ** 2)), 2 * len(d)


class Detector:
    """Both tests with one set of options; counts what it decided (for run.json)."""

    def __init__(self, opts: ZuptOptions, calib, sigma_px=None):
        self.opts, self.calib = opts, calib
        self.sigma_px = float(sigma_px or calib.pixel_noise_px)
        self._q = {}
        self.counts = {"static_frames": 0, "zupt_rejected_imu": 0, "zupt_rejected_disparity": 0,
                       "zupt_too_few_features": 0}

    def threshold(self, dof):
        if dof not in self._q:
            # chi2.ppf(p, dof) by scipy.special (scipy.stats takes most of a second to import)
            self._q[dof] = float(chdtri(dof, 1.0 - self.opts.zupt_chi2_gate))
        return self._q[dof]

    def features_static(self, uv_ref, uv_cur):
        """Disparity test in pixels; False (and counted) with too few common features."""
        if len(uv_cur) < self.opts.zupt_min_features:
            self.counts["zupt_too_few_features"] += 1
            return False
        stat, dof = disparity_chi2(uv_ref, uv_cur, self.sigma_px)
        if stat > self.threshold(dof):
            self.counts["zupt_rejected_disparity"] += 1
            return False
        return True

    def imu_static(self, r, H, P, variances):
        if innovation_chi2(r, H, P, variances) > self.threshold(ROWS):
            self.counts["zupt_rejected_imu"] += 1
            return False
        self.counts["static_frames"] += 1
        return True
