"""The array's field fit: B^I and grad B^I at the IMU origin from the sensors of one sample time.

Model: sensor j at offset r_j reads m_j = B + G r_j + n_j, with G symmetric
and traceless (a static field outside its sources is curl- and
divergence-free), so 3 + 5 = 8 unknowns and at least 3 non-collinear
sensors.  Least squares gives the estimate and its covariance ``s^2 (A^T A)^-1``
with ``s^2 = max(sigma^2, RSS / (3J - 8))``: the sensor noise, or the
residuals' own variance (the a-posteriori variance of unit weight) where
the first-order model does not fit the field.  That covariance is the
field measurement's R (its B block) and the gradient-input noise of
propagation (its G block).

The model is first order, so near a dipole it is not exact.  For the
default cube the curvature's bias of B, ``1/2 d2B : <r r> = h^2/2 lap(B)``,
vanishes (the field is harmonic and the corners' second moment isotropic):
B's error is fourth order in the array size, G's second order (third
derivatives of the field).  On the built-in ``dipoles`` scene along the
60 s circle this model error is larger than the noise (B: 0.09 uT rms
against sigma 0.018; G: 0.8-1.0 uT/m rms against sigma 0.14; seeds 1 and 2),
most of it on close passes; tests/test_magfield.py checks the orders.
With ``sigma^2`` alone, ``mi:ri`` on that scene (4 runs x 30 s) reached
NEES 970 / 200 and 5.8 deg / 0.46 m; given the true field and gradient with
the stated noise it gave 2.1 / 1.3 and 0.22 deg / 0.026 m; the residual
variance factor restores consistency (1.8 / 2.7, 0.43 deg / 0.053 m).  The
residuals see the model's even and xyz terms, not the part of the third
derivatives that aliases into G, so this is an estimate of the model error,
not a bound.

Skipped and counted, with a warning: samples with a saturated axis (the
sensor is dropped from that time's fit) and times whose remaining sensors
give an ill-conditioned fit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .io.mag import MagArray, MagData, gradient_design, gradient_matrix

COND_LIMIT = 1e6    # of the column-scaled design; a complete cube gives 1.7


@dataclass
class FieldFit:
    t: np.ndarray            # (N,)
    B_I: np.ndarray          # (N, 3) uT at the IMU origin, in I
    G_I: np.ndarray          # (N, 3, 3) uT/m, G[i, j] = dB_i / dp_j, in I
    cov: np.ndarray          # (N, 8, 8) of (B, gxx, gyy, gxy, gxz, gyz)
    skipped_saturated: int = 0
    skipped_ill_conditioned: int = 0
    warnings: list = field(default_factory=list)
    variance_factor: np.ndarray | None = None   # (N,) >= 1: how far the residuals exceed the sensor noise

    def at(self, t):
        """``(B_I, G_I, cov)`` at time t, linear between the two samples around it (clamped at the ends)."""
        j = int(np.clip(np.searchsorted(self.t, t), 1, len(self.t) - 1))
        a = float(np.clip((t - self.t[j - 1]) / (self.t[j] - self.t[j - 1]), 0.0, 1.0))
        return tuple((1 - a) * x[j - 1] + a * x[j] for x in (self.B_I, self.G_I, self.cov))

    def require(self, what):
        """Stop with one clear line when fewer than two samples survived the fit."""
        from .errors import DatasetError
        if len(self.t) < 2:
            raise DatasetError("mag.csv", f"fewer than two usable magnetometer samples for {what} "
                                          f"({self.skipped_saturated} saturated, {self.skipped_ill_conditioned} "
                                          "times ill-conditioned)")
        return self

    @property
    def counters(self):
        """The samples the fit left out, as run.json counts them."""
        return {"mag_skipped_saturated": self.skipped_saturated,
                "mag_skipped_ill_conditioned": self.skipped_ill_conditioned}


def field_fit_for(dataset, what, how="--mag-scene earth|dipoles|FILE"):
    """The array fit of ``dataset`` for ``what`` (the method needing it): one clear line when the data
    have no magnetometer or fewer than two usable samples."""
    if dataset.mag is None or dataset.calibration.magnetometer is None:
        from .errors import ConfigError
        raise ConfigError(f"{what} needs magnetometer data (mag.csv and the calibration's array); "
                          f"simulate with {how}")
    return fit_field(dataset.mag, dataset.calibration.magnetometer).require(what)


def vec_of_free():
    L = np.zeros((9, 5))
    for i in range(5):
        e = np.zeros(5)
        e[i] = 1.0
        L[:, i] = gradient_matrix(e).ravel()
    return L


def _scaled_cond(A):
    s = np.linalg.norm(A, axis=0)
    if np.any(s == 0):
        return np.inf
    return np.linalg.cond(A / s)


def fit_field(mag: MagData, array: MagArray) -> FieldFit:
    """Fit every sample time of ``mag`` (see the module docs)."""
    r = np.asarray(array.offsets_m)
    J = len(r)
    sigma2 = array.noise_uT ** 2
    sat = np.any(np.abs(mag.B) >= array.saturation_uT, axis=1)
    keep = ~sat
    t_all = np.unique(mag.t)
    times, inv = np.unique(mag.t[keep], return_inverse=True)
    have = np.zeros((len(times), J), dtype=bool)
    have[inv, mag.sensor[keep]] = True
    Y = np.zeros((len(times), J, 3))
    Y[inv, mag.sensor[keep]] = mag.B[keep]
    full = have.all(axis=1)
    x = np.zeros((len(times), 8))
    cov = np.zeros((len(times), 8, 8))
    ok = np.ones(len(times), dtype=bool)
    A = gradient_design(r)
    AtA_inv = np.linalg.inv(A.T @ A)
    x[full] = Y[full].reshape(-1, 3 * J) @ (AtA_inv @ A.T).T
    cov[full] = sigma2 * AtA_inv
    factor = np.ones(len(times))
    if 3 * J > 8:
        res = Y[full].reshape(-1, 3 * J) - x[full] @ A.T
        factor[full] = _variance_factor(res, 3 * J - 8, sigma2)
        cov[full] *= factor[full, None, None]
    for k in np.flatnonzero(~full):
        rows = np.repeat(have[k], 3)
        Ak = A[rows]
        if Ak.shape[0] < 8 or _scaled_cond(Ak) > COND_LIMIT:
            ok[k] = False
            continue
        inv_k = np.linalg.inv(Ak.T @ Ak)
        yk = Y[k].reshape(-1)[rows]
        x[k] = inv_k @ Ak.T @ yk
        if len(yk) > 8:
            factor[k] = _variance_factor((yk - Ak @ x[k])[None], len(yk) - 8, sigma2)[0]
        cov[k] = sigma2 * factor[k] * inv_k
    n_ill = int((~ok).sum()) + len(t_all) - len(times)
    warnings = []
    if sat.any():
        warnings.append(f"{int(sat.sum())} magnetometer sample(s) at the saturation limit "
                        f"({array.saturation_uT:g} uT) skipped")
    if n_ill:
        warnings.append(f"{n_ill} magnetometer time(s) skipped: too few unsaturated sensors for a "
                        "well-conditioned gradient fit")
    return FieldFit(times[ok], x[ok, :3], gradient_matrix(x[ok, 3:]), cov[ok], int(sat.sum()), n_ill, warnings,
                    factor[ok])


def _variance_factor(res, dof, sigma2):
    """max(1, s^2 / sigma^2) with s^2 = RSS / dof, the a-posteriori variance of unit weight."""
    return np.maximum(1.0, (res ** 2).sum(axis=1) / dof / sigma2)
