"""Initial state and P0, one definition for every estimator.

    P0 = P_base + sigma_yaw^2 n n^T

in the world-frame error coordinates (theta, p, v, b_g, b_a) of
:mod:`vins_graph.conventions`: ``R_true = Exp(theta) R_est``, ``p_true = p_est + dp``,
``v_true = v_est + dv``, additive biases.  ``n`` is the yaw unobservable direction
at the initial estimate: rotation g_hat, position g_hat x p0, velocity g_hat x v0.
Each estimator maps P0 into its own error coordinates.

On simulated data the initial estimate is drawn from the seed's ``init`` stream:
``e = sqrt(P_base) z`` with ``z`` unit normal, independent of sigma_yaw, so runs
that differ only in sigma_yaw start from the same estimate.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .conventions import UP_G
from .errors import ConfigError
from .lie import SO3
from .rng import stream


@dataclass
class PriorConfig:
    """Standard deviations of P_base (a diagonal), per axis."""
    sigma_theta_deg: float = 0.5      # roll, pitch and yaw
    sigma_p_m: float = 0.02
    sigma_v_mps: float = 0.05
    sigma_bg_radps: float = 2.0e-3
    sigma_ba_mps2: float = 2.0e-2

    def diagonal(self):
        s = np.concatenate([np.full(3, np.deg2rad(self.sigma_theta_deg)), np.full(3, self.sigma_p_m),
                            np.full(3, self.sigma_v_mps), np.full(3, self.sigma_bg_radps),
                            np.full(3, self.sigma_ba_mps2)])
        return s**2


def yaw_direction(p0, v0, up=UP_G):
    """The yaw unobservable direction at (p0, v0) in world-frame error coordinates."""
    n = np.zeros(15)
    n[0:3] = up
    n[3:6] = np.cross(up, p0)
    n[6:9] = np.cross(up, v0)
    return n


def make_P0(p0, v0, yaw_sigma_deg, prior: PriorConfig | None = None):
    prior = prior or PriorConfig()
    n = yaw_direction(p0, v0)
    return np.diag(prior.diagonal()) + np.deg2rad(yaw_sigma_deg) ** 2 * np.outer(n, n)


@dataclass
class InitialState:
    t: float
    R_GI: np.ndarray
    p_GI: np.ndarray
    v_GI: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    P0: np.ndarray          # 15x15, world-frame (theta, p, v, bg, ba)
    source: str             # truth | draw | data
    yaw_sigma_deg: float

    def transformed(self, R_w, t_w):
        """The same initial state in a world moved by x' = R_w x + t_w (R_w about gravity)."""
        A = np.eye(15)
        for i in range(3):
            A[3 * i:3 * i + 3, 3 * i:3 * i + 3] = R_w
        return InitialState(self.t, R_w @ self.R_GI, R_w @ self.p_GI + t_w, R_w @ self.v_GI, self.bg.copy(),
                            self.ba.copy(), A @ self.P0 @ A.T, self.source, self.yaw_sigma_deg)

    def to_dict(self):
        d = {k: np.asarray(v).tolist() for k, v in asdict(self).items() if k != "P0"}
        d["P0_diagonal"] = np.diag(self.P0).tolist()
        return d


def initial_state(dataset, mode="draw", yaw_sigma_deg=1.0, prior: PriorConfig | None = None, t0=None):
    """The estimators' initial state at the first camera frame (or ``t0``).

    ``mode`` is ``truth`` (start at the truth), ``draw`` (truth perturbed by a
    draw from P_base out of the seed's init stream), ``data`` (static
    initialization from the IMU, for real data) or ``auto`` (``draw`` on
    simulated data, ``data`` otherwise).
    """
    prior = prior or PriorConfig()
    if mode == "auto":
        simulated = dataset.groundtruth is not None and dataset.meta.get("seed") is not None
        mode = "draw" if simulated else "data"
    if t0 is None:
        t0 = float(dataset.frame_times[0])
    if mode == "data":
        from .static_init import static_initialization
        return static_initialization(dataset, yaw_sigma_deg=yaw_sigma_deg, prior=prior)
    if dataset.groundtruth is None:
        raise ConfigError(f"--init {mode} needs ground truth; this dataset has none (use --init data)")
    R, p, v, bg, ba = dataset.groundtruth.state(t0)
    if mode == "draw":
        seed = dataset.meta.get("seed")
        if seed is None:
            raise ConfigError("--init draw needs the dataset's seed (simulated data); use --init truth")
        e = np.sqrt(prior.diagonal()) * stream(seed, "init").standard_normal(15)
        R = SO3.exp(e[0:3]).T @ R           # R_true = Exp(theta) R_est
        p, v, bg, ba = p - e[3:6], v - e[6:9], bg - e[9:12], ba - e[12:15]
    elif mode != "truth":
        raise ConfigError(f"unknown --init {mode!r} (truth, draw, data)")
    return InitialState(t0, R, p, v, bg, ba, make_P0(p, v, yaw_sigma_deg, prior), mode, yaw_sigma_deg)
