"""Magnetometer array: its geometry (``calibration.yaml``), samples (``mag.csv``), the true field (``magfield.csv``).

``calibration.yaml`` section::

    magnetometer:
      rate_hz: 100.0
      noise_uT: 0.05          # white noise sigma per axis and sample
      saturation_uT: 1600.0   # a sample with an axis at or beyond this is clipped: skipped and counted
      offsets_m: [[x, y, z], ...]   # sensor j at r_j in the IMU frame I

``mag.csv``: ``t, sensor, mx, my, mz`` (uT, sensor frame = I), rows sorted by
time; sensor j measures B^I(p + R r_j).  ``magfield.csv`` (simulated data):
``t, bx, by, bz, g00 .. g22``, the true world field B^G and its gradient
``g_ij = dB_i / dp_j`` at the IMU origin.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..conventions import TIME_FMT, VALUE_FMT
from ..errors import DatasetError
from .table import LINE, check_times, read_csv_columns, write_csv

MAG_COLUMNS = ["t", "sensor", "mx", "my", "mz"]
FIELD_COLUMNS = ["t", "bx", "by", "bz"] + [f"g{i}{j}" for i in range(3) for j in range(3)]


def cube_offsets(edge_m=0.2):
    """Eight sensors at the corners of a cube of edge ``edge_m`` centred on the IMU origin."""
    h = 0.5 * edge_m
    return np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])


def gradient_design(offsets):
    """The (3J, 8) matrix A of the array model m_j = B + G r_j, unknowns (B, gxx, gyy, gxy, gxz, gyz).

    ``G`` is symmetric and traceless (gzz = -gxx - gyy): 5 of its 9 entries are free."""
    r = np.asarray(offsets, dtype=float).reshape(-1, 3)
    A = np.zeros((len(r), 3, 8))
    A[:, :, :3] = np.eye(3)
    x, y, z = r.T
    A[:, 0, 3], A[:, 0, 5], A[:, 0, 6] = x, y, z
    A[:, 1, 4], A[:, 1, 5], A[:, 1, 7] = y, x, z
    A[:, 2, 3], A[:, 2, 4], A[:, 2, 6], A[:, 2, 7] = -z, -z, x, y
    return A.reshape(-1, 8)


def gradient_matrix(g):
    """(..., 5) free entries -> (..., 3, 3) symmetric traceless gradient."""
    g = np.asarray(g)
    gxx, gyy, gxy, gxz, gyz = np.moveaxis(g, -1, 0)
    return np.stack([np.stack([gxx, gxy, gxz], -1), np.stack([gxy, gyy, gyz], -1),
                     np.stack([gxz, gyz, -gxx - gyy], -1)], -2)


@dataclass
class MagArray:
    """The array's geometry and noise."""
    offsets_m: np.ndarray = field(default_factory=cube_offsets)   # (J, 3) in I
    rate_hz: float = 100.0
    noise_uT: float = 0.05
    saturation_uT: float = 1600.0

    def check(self, path="calibration.yaml"):
        r = np.asarray(self.offsets_m, dtype=float)
        if r.ndim != 2 or r.shape[1] != 3:
            raise DatasetError(path, f"magnetometer.offsets_m must be a list of [x, y, z], got shape {r.shape}")
        if len(r) < 3:
            raise DatasetError(path, f"magnetometer array has {len(r)} sensor(s); the field gradient needs "
                                     "at least 3 non-collinear ones")
        if not np.all(np.isfinite(r)):
            raise DatasetError(path, "magnetometer.offsets_m holds NaN or Inf")
        centred = r - r.mean(axis=0)
        if np.linalg.matrix_rank(centred, tol=1e-6 * max(1e-9, np.abs(centred).max())) < 2:
            raise DatasetError(path, "magnetometer sensors are collinear: the field gradient is not determined")
        if np.linalg.matrix_rank(gradient_design(r)) < 8:
            raise DatasetError(path, "magnetometer offsets do not determine the field gradient")
        bad = [k for k in ("rate_hz", "noise_uT", "saturation_uT") if not getattr(self, k) > 0]
        if bad:
            raise DatasetError(path, f"magnetometer {', '.join(bad)} must be positive")
        return self

    def to_dict(self):
        return {"rate_hz": float(self.rate_hz), "noise_uT": float(self.noise_uT),
                "saturation_uT": float(self.saturation_uT),
                "offsets_m": [[float(x) for x in row] for row in np.asarray(self.offsets_m)]}

    @classmethod
    def from_dict(cls, d, path="calibration.yaml"):
        if not isinstance(d, dict):
            raise DatasetError(path, "magnetometer must be a mapping (rate_hz, noise_uT, offsets_m)")
        try:
            if "offsets_m" not in d:
                raise DatasetError(path, "magnetometer has no array geometry (offsets_m)")
            arr = cls(np.array(d["offsets_m"], dtype=float), float(d.get("rate_hz", 100.0)),
                      float(d.get("noise_uT", 0.05)), float(d.get("saturation_uT", 1600.0)))
        except (TypeError, ValueError) as exc:
            raise DatasetError(path, f"bad magnetometer value ({exc})") from None
        return arr.check(path)


@dataclass
class MagData:
    """Array samples, one row per sensor reading; rows sorted by time."""
    t: np.ndarray        # (M,)
    sensor: np.ndarray   # (M,) int, index into the array's offsets
    B: np.ndarray        # (M, 3) uT in I


@dataclass
class MagFieldTruth:
    """The true world field and gradient at the IMU origin (simulated data)."""
    t: np.ndarray        # (N,)
    B_G: np.ndarray      # (N, 3)
    G_G: np.ndarray      # (N, 3, 3)

    def transformed(self, R_w):
        return MagFieldTruth(self.t, self.B_G @ R_w.T, R_w @ self.G_G @ R_w.T)

    def B_at(self, t):
        """B_G (3,) at time t, linear between samples."""
        return np.array([np.interp(t, self.t, self.B_G[:, i]) for i in range(3)])


def write_mag(path, mag: MagData):
    write_csv(path, MAG_COLUMNS, [mag.t, mag.sensor, *mag.B.T], [TIME_FMT, "%d"] + ["%.6f"] * 3)


def write_magfield(path, truth: MagFieldTruth):
    write_csv(path, FIELD_COLUMNS, [truth.t, *truth.B_G.T, *truth.G_G.reshape(-1, 9).T],
              [TIME_FMT] + [VALUE_FMT] * 12)


def read_mag(path, array: MagArray | None) -> MagData:
    """``mag.csv``; times must not decrease, each sensor at most once per time, sensors in the array."""
    c = read_csv_columns(path, MAG_COLUMNS)
    check_times(path, c["t"], c[LINE], strict=False, what="magnetometer timestamp")
    if array is None:
        raise DatasetError(path, "magnetometer samples but no array geometry (magnetometer.offsets_m) in "
                                 "calibration.yaml")
    s = c["sensor"]
    n = len(array.offsets_m)
    bad = np.flatnonzero((s != np.round(s)) | (s < 0) | (s >= n))
    if bad.size:
        k = bad[0]
        raise DatasetError(path, f"sensor {s[k]:g} is not one of the array's {n} (0..{n - 1})", row=int(c[LINE][k]))
    s = s.astype(np.int64)
    key = np.stack([c["t"], s], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    if len(first) != len(s):
        k = np.setdiff1d(np.arange(len(s)), first)[0]
        raise DatasetError(path, f"sensor {s[k]} sampled twice at t={c['t'][k]:.9f}", row=int(c[LINE][k]))
    return MagData(c["t"], s, np.column_stack([c["mx"], c["my"], c["mz"]]))


def read_magfield(path) -> MagFieldTruth:
    c = read_csv_columns(path, FIELD_COLUMNS)
    check_times(path, c["t"], c[LINE], what="magnetic field timestamp")
    G = np.column_stack([c[k] for k in FIELD_COLUMNS[4:]]).reshape(-1, 3, 3)
    return MagFieldTruth(c["t"], np.column_stack([c["bx"], c["by"], c["bz"]]), G)
