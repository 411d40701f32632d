"""The MSCKF filter: one state, one propagation, one update; the variant decides the rest.

State: IMU (R_GI, p_GI, v_GI, b_g, b_a) and a window of cloned IMU poses, one
per camera frame; covariance ``P`` in the variant's error coordinates, the IMU
block first (theta, p, v, b_g, b_a), then 6 per clone (theta, p).

Per camera frame (times from the dataset; IMU samples interpolated linearly
when a frame falls between two):

1. propagate the IMU state through the IMU samples since the last frame;
2. clone the IMU pose;
3. update with every track that ended (not seen in this frame) and, when the
   window is over-full, every track seen by its oldest clone;
4. marginalize the oldest clone when the window holds more than ``clones``;
5. write one estimate row (after the update).

With SLAM features (``slam_features``, ``msckf``; :mod:`vins_graph.ekf.slam`) the
state ends with 3 rows per feature, after the clones.  Step 3 then gives the
tracks that span the window free slots first (the rest are MSCKF features as
above), marginalizes the features no longer seen, updates with the ones seen in
this frame and initializes the new ones; before the oldest clone goes, the
features anchored to it are re-anchored (``dri_sw``).

Options (``RunConfig.options``)
    clones            window length (default 11)
    max_imu_gap_s     an IMU gap longer than this stops the run (default 0.05 s); shorter
                      gaps above 1.5 nominal periods are bridged and counted (``imu_gaps``)
    chi2_gate         chi-square gate probability (default 0.95; 1 disables)
    min_track         fewest views of a usable track (default 2)
    min_parallax_deg  smallest angle between first and last bearing (default 0.5)
    min_depth_m       / max_depth_m  depth limits of a triangulated point (0.1 / 200 m)
    pixel_noise_px    measurement sigma (default: the calibration's)
    triangulation_iterations  Gauss-Newton iterations (default 10)
    update_iterations iterated-EKF relinearizations of each update (default 1: the plain EKF)
    lost_s            stop with a DivergenceError when, over the last lost_s seconds, more than half
                      of the tracks that reached triangulation (at least 50) failed it or the
                      chi-square gate: the state no longer agrees with the images (default 3 s;
                      0 disables).  A consistent filter fails about 5 % (the gate's probability)
    zupt, zupt_*      zero-velocity detection and update (:mod:`vins_graph.zupt`; on by default)
    slam_features     at most this many SLAM features in the state (:mod:`vins_graph.ekf.slam`;
                      default 0: a pure MSCKF)
    msckf             false: no MSCKF update; every track that spans the window enters the state
                      (EKF V-SLAM; no cap unless slam_features is set) and shorter ones are dropped
    magnetometer      the magnetometer array's field in the state (:mod:`vins_graph.ekf.field`;
                      ``mvins:*`` sets it)
    vision_after_s    ignore the camera for this long after the start (default 0; the magneto-inertial
                      start of Caruso et al.'s Figs. 1-2)

Static frames (:mod:`vins_graph.zupt`): when a frame passes the zero-velocity
tests against the newest clone, the filter neither propagates the mean nor
clones (the body has not moved; only the biases' covariance random-walks over
the interval, as in OpenVINS) and applies the zero-velocity update instead.
Its Jacobian is taken at the variant's linearization point of the IMU state
(``variant.imu_point``), so it keeps the variant's unobservable directions.

``RunResult.info`` holds ``counters`` (features_updated; tracks skipped as
skipped_short_track, skipped_poor_parallax, skipped_triangulation,
skipped_chi2; observations_nan; frames_without_features, frames_before_start,
frames_after_imu, frames_before_vision (``vision_after_s``); imu_gaps; updates, compressed_updates; zupt_updates, static_frames,
zupt_rejected_imu, zupt_rejected_disparity, zupt_too_few_features) and ``timings``
(propagate_s, update_s, per_update_s: one entry per camera frame).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri   # chi2.ppf(p, k) = chdtri(k, 1 - p); scipy.stats is slow to import

from ..errors import ConfigError, DatasetError, DivergenceError
from ..estimators import RunResult, resolve_initial
from ..io import Estimate
from .. import zupt
from ..lie import SO3
from .imu import BA, BG, TH, ImuNoise, interval
from .update import camera_poses, left_nullspace_project, observation_blocks, screen, triangulate
from .slam import SlamMap
from .variants import Ends

DEFAULTS = {"clones": 11, "max_imu_gap_s": 0.05, "chi2_gate": 0.95, "min_track": 2, "min_parallax_deg": 0.5,
            "min_depth_m": 0.1, "max_depth_m": 200.0, "pixel_noise_px": None, "triangulation_iterations": 10,
            "update_iterations": 1, "lost_s": 3.0, "jacobian_noise": False, "slam_features": 0, "msckf": True,
            "magnetometer": False, "vision_after_s": 0.0}
COUNTERS = ("features_updated", "skipped_short_track", "skipped_poor_parallax", "skipped_triangulation",
            "skipped_chi2", "observations_nan", "frames_without_features", "frames_before_start",
            "frames_after_imu", "frames_before_vision", "imu_gaps", "updates", "compressed_updates", "zupt_updates")


def parse_options(options):
    options = dict(options)
    zopts = zupt.ZuptOptions.take(options)
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        known = ", ".join([*DEFAULTS, *zupt.ZuptOptions.NAMES])
        raise ConfigError(f"unknown ekf option(s) {', '.join(unknown)}; known: {known}")
    opts = {**DEFAULTS, **options, "zupt": zopts}
    try:
        opts["clones"] = int(opts["clones"])
        opts["min_track"] = int(opts["min_track"])
        opts["triangulation_iterations"] = int(opts["triangulation_iterations"])
        opts["update_iterations"] = int(opts["update_iterations"])
        L = opts["slam_features"]
        if isinstance(L, bool) or not float(L).is_integer():
            raise ConfigError(f"ekf option slam_features must be a whole number >= 0, got {L!r}")
        opts["slam_features"] = int(L)
        for key in ("max_imu_gap_s", "chi2_gate", "min_parallax_deg", "min_depth_m", "max_depth_m", "lost_s",
                    "vision_after_s"):
            opts[key] = float(opts[key])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bad ekf option value ({exc})") from None
    if opts["clones"] < 2:
        raise ConfigError(f"ekf option clones must be >= 2, got {opts['clones']}")
    if opts["min_track"] < 2:
        raise ConfigError(f"ekf option min_track must be >= 2, got {opts['min_track']}")
    if not 0.0 < opts["chi2_gate"] <= 1.0:
        raise ConfigError(f"ekf option chi2_gate is a probability in (0, 1], got {opts['chi2_gate']}")
    if opts["slam_features"] < 0:
        raise ConfigError(f"ekf option slam_features must be a whole number >= 0, got {opts['slam_features']}")
    if not isinstance(opts["msckf"], bool):
        raise ConfigError(f"ekf option msckf is true or false, got {opts['msckf']!r}")
    if not isinstance(opts["magnetometer"], bool):
        raise ConfigError(f"ekf option magnetometer is true or false, got {opts['magnetometer']!r}")
    if opts["vision_after_s"] < 0:
        raise ConfigError(f"ekf option vision_after_s must be >= 0, got {opts['vision_after_s']}")
    if opts["max_imu_gap_s"] <= 0:
        raise ConfigError(f"ekf option max_imu_gap_s must be positive, got {opts['max_imu_gap_s']}")
    return opts


@dataclass
class Clone:
    id: int
    t: float
    R: np.ndarray
    p: np.ndarray
    R_first: np.ndarray       # value when cloned (FEJ); also carries OC's basis
    p_first: np.ndarray
    R_true: np.ndarray | None = None
    p_true: np.ndarray | None = None


class Truth:
    """Ground-truth lookups for ``ekf:ideal``.

    ``align_to = (R0, p0)``: the filter runs in a frame of its own (a static
    initialization sets yaw and position to zero), so the truth is first moved by
    the yaw about gravity and the translation that put its pose at t0 on
    (R0, p0).  Both are unobservable, so the Jacobians keep their meaning.
    """

    def __init__(self, dataset, t0, align_to=None):
        gt = dataset.groundtruth
        if gt is None:
            raise ConfigError("ekf:ideal evaluates its Jacobians at the ground truth; this dataset has none")
        self._gt = gt
        lm = dataset.landmarks
        self._lm = {} if lm is None else dict(zip(np.asarray(lm["id"]).tolist(), np.asarray(lm["p_G"], float)))
        self._field = dataset.magfield                  # the true world field and gradient, or None
        self._R_a, self._t_a = np.eye(3), np.zeros(3)
        if align_to is not None:
            R_t, p_t, _ = self.state(t0)
            R0, p0 = align_to
            D = R0 @ R_t.T
            yaw = np.arctan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1])   # D's rotation about z
            self._R_a = SO3.exp(np.array([0.0, 0.0, yaw]))
            self._t_a = np.asarray(p0, float) - self._R_a @ p_t
        self.initial = self.state(t0)

    def state(self, t):
        gt = self._gt
        if t < gt.t[0] - 1e-9 or t > gt.t[-1] + 1e-9:
            raise ConfigError(f"ekf:ideal needs ground truth at t={t:.9f} (it covers {gt.t[0]:.3f}..{gt.t[-1]:.3f} s)")
        R, p, v, _, _ = gt.state(float(np.clip(t, gt.t[0], gt.t[-1])))
        A = self._R_a
        return A @ R, A @ p + self._t_a, A @ v

    def field(self, t):
        """The true world field B (3,) at t (magfield.csv, moved like the poses)."""
        return self._R_a @ self._field.B_at(t)

    def landmarks(self, ids):
        """(F, 3) true landmark positions, NaN where unknown."""
        p = np.array([self._lm.get(int(i), (np.nan,) * 3) for i in ids], dtype=float).reshape(-1, 3)
        return p @ self._R_a.T + self._t_a


class ObservabilityRecorder:
    """Builds the observability matrix from the filter's own Phi and H.

    ``T`` maps the initial IMU error state, and each SLAM feature's error at its
    initialization, to the current full error state through every propagation,
    clone augmentation, re-anchoring and marginalization; each update contributes
    the rows ``H T``.  ``O N = 0`` for a variant whose chain keeps the unobservable
    directions ``N`` (:meth:`basis`).
    """

    def __init__(self):
        self.start(15)

    def start(self, n_imu):
        """An empty record for an IMU block of n_imu error states (18 with the magnetic field)."""
        self.n_imu = n_imu
        self.T = np.eye(n_imu)
        self.rows = []
        self.feature_bases = []       # (3, 4) unobservable block of each SLAM feature, at its initialization

    def transform(self, J):
        """A linear map of the error state (propagation, re-anchoring): T <- J T."""
        self.T = J @ self.T

    def clone(self, at=None):
        at = len(self.T) if at is None else at
        self.T = np.vstack([self.T[:at], self.T[0:6], self.T[at:]])

    def add_feature(self, basis):
        """A new state feature: its error at initialization is a new variable of the initial state."""
        n, d = self.T.shape
        T = np.zeros((n + 3, d + 3))
        T[:n, :d] = self.T
        T[n:, d:] = np.eye(3)
        self.T = T
        self.rows = [np.pad(r, ((0, 0), (0, 3))) for r in self.rows]
        self.feature_bases.append(basis)

    def drop(self, rows):
        self.T = np.delete(self.T, rows, axis=0)

    def basis(self, N0):
        """The unobservable basis of the initial state: the IMU's N0 and each feature's block."""
        return np.vstack([N0, *self.feature_bases])

    def marginalize(self, slot):
        c = self.n_imu + 6 * slot
        keep = np.r_[0:c, c + 6:len(self.T)]
        self.T = self.T[keep]

    def update(self, H):
        self.rows.append(H @ self.T)

    @property
    def matrix(self):
        return np.vstack(self.rows) if self.rows else np.zeros((0, self.T.shape[1]))


class MsckfFilter:
    def __init__(self, dataset, config, variant, recorder=None):
        self.opts = parse_options(dict(config.options))
        self.variant, self.coords = variant, variant.coords
        self.calib = dataset.calibration
        self.gravity = np.asarray(self.calib.gravity, dtype=float)
        self.noise = ImuNoise(self.calib)
        self.recorder = recorder
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.warnings = []
        self.imu, self.counters["imu_gaps"] = _checked_imu(dataset.imu, self.opts["max_imu_gap_s"])
        init = resolve_initial(dataset, config)
        self.init = init
        if init.t < self.imu.t[0] - 1e-9:
            raise DatasetError("imu", f"the estimator starts at t={init.t:.9f}, before the first IMU sample "
                                      f"(t={self.imu.t[0]:.9f}); drop the earlier camera frames")
        align = (init.R_GI, init.p_GI) if init.source == "data" else None
        self.truth = Truth(dataset, init.t, align) if variant.needs_truth else None
        self.frames = _frames(dataset)
        self.t = self.t_chain = self._t_start = float(init.t)
        self.R, self.p, self.v = init.R_GI.copy(), init.p_GI.copy(), init.v_GI.copy()
        self.bg, self.ba = init.bg.copy(), init.ba.copy()
        self.field = None
        if self.opts["magnetometer"]:
            if self.opts["slam_features"] > 0 or not self.opts["msckf"]:
                raise ConfigError("the magnetometer is not combined with SLAM features yet")
            from .field import FieldState
            self.field = FieldState(self, dataset)
            self.P = self.field.initial_covariance(init)
            if "zupt" in config.options and self.opts["zupt"].zupt:
                self.warnings.append("the zero-velocity update is off with the magnetometer (a static frame "
                                     "would skip the array's samples)")
            self.opts["zupt"].zupt = False
        else:
            self.P = variant.initial_covariance(init, self.truth)
        self.n_imu = len(self.P)               # 15, or 18 with the field B
        if recorder is not None:
            recorder.start(self.n_imu)
        self.first = (self.R, self.p, self.v)
        self.clones: list[Clone] = []
        self.first_shift_total = np.zeros(3)     # every first-estimate shift so far (fejt)
        self._next_clone = 0
        self.tracks: dict[int, list] = {}
        px = self.opts["pixel_noise_px"] or self.calib.pixel_noise_px
        self.sigma_n = np.array([px / self.calib.fx, px / self.calib.fy])
        self._chi2 = {}
        self.timings = {"propagate_s": 0.0, "update_s": 0.0, "per_update_s": []}
        self.zupt = zupt.Detector(self.opts["zupt"], self.calib, px) if self.opts["zupt"].zupt else None
        self._health = []               # (t, tracks failed, tracks tested) of each update
        slam = self.opts["slam_features"] > 0 or not self.opts["msckf"]
        self.slam = SlamMap(self, self.opts["slam_features"], self.opts["msckf"]) if slam else None
        if self.slam is None and variant.needs_slam_features:
            self.warnings.append(f"ekf:{variant.name} without SLAM features (slam_features=0) is the MSCKF "
                                 f"form of ekf:ri; pass --set slam_features=L")

    # ------------------------------------------------------------ propagation

    def propagate_to(self, t):
        t0 = time.perf_counter()
        ts, gyro, accel = self.imu.segment(self.t, t)
        if self.field is not None:
            R, p, v, Phi, Q = self.field.interval(ts, gyro, accel)
        else:
            R, p, v, Phi_w, Q_w = interval(self.R, self.p, self.v, self.bg, self.ba, ts, gyro, accel,
                                           self.gravity, self.noise)
            # the transition chain starts where the last propagation ended (a static frame does not move it)
            truth = (self.truth.state(self.t_chain), self.truth.state(t)) if self.truth else (None, None)
            ends = Ends(t - self.t, self.gravity, (self.R, self.p, self.v), self.first, (R, p, v), *truth)
            Phi, Q = self.variant.phi(Phi_w, Q_w, ends)
        self.P = self._propagate_covariance(self.P, Phi, Q)
        self.R, self.p, self.v, self.t = R, p, v, float(t)
        self.first, self.t_chain = (R, p, v), float(t)
        self.timings["propagate_s"] += time.perf_counter() - t0

    def _propagate_covariance(self, P, Phi, Q, record=True):
        """``Phi P Phi^T + Q`` touching only the blocks that change (P is exactly symmetric).

        Only the IMU rows and columns move, plus, for features in the IMU state's group, the
        feature rows (``Phi_fI = [p_f]x (Phi_theta - E_theta)``) and their noise: O(n) per
        interval for the MSCKF and decoupled features, O(l^2) for coupled ones.
        """
        coupling = self.slam.propagation_coupling(Phi, Q) if self.slam else None
        k = len(Phi)                          # the IMU block (15, or 18 with the field)
        PI = P[:k, :].copy()
        P[:k, :] = Phi @ PI
        if coupling is not None:
            f, Phi_fI, Q_fI, Q_ff = coupling
            P[f, :] += Phi_fI @ PI
        PIc = P[:, :k].copy()
        P[:, :k] = PIc @ Phi.T
        P[:k, :k] += Q
        rows = slice(0, k)
        if coupling is not None:
            P[:, f] += PIc @ Phi_fI.T
            P[f, :k] += Q_fI
            P[:k, f] += Q_fI.T
            P[np.ix_(f, f)] += Q_ff
            rows = np.r_[0:k, f]
        if self.slam is None or not self.slam.features:
            # the MSCKF state is small (and the right-invariant P0 is symmetric only to rounding)
            P = 0.5 * (P + P.T)
        else:
            # P is exactly symmetric here, so only the rows that moved need it: O(n) per row
            sym = 0.5 * (P[rows, :] + P[:, rows].T)
            P[rows, :] = sym
            P[:, rows] = sym.T
        if record:
            self._record_transition(Phi, Q, len(P))
        return P

    def _record_transition(self, Phi, Q, n):
        if not self.recorder:
            return
        J = np.eye(n)
        k = len(Phi)
        J[:k, :k] = Phi
        coupling = self.slam.propagation_coupling(Phi, Q) if self.slam else None
        if coupling is not None:
            J[np.ix_(coupling[0], np.arange(k))] = coupling[1]
        self.recorder.transform(J)

    def augment(self):
        n = len(self.P)
        at = self.n_imu + 6 * len(self.clones)   # the new clone goes in before the SLAM features
        order = np.r_[0:at, 0:6, at:n]
        self.P = self.P[np.ix_(order, order)]
        true = self.truth.state(self.t)[:2] if self.truth else (None, None)
        self.clones.append(Clone(self._next_clone, self.t, self.R, self.p, self.R, self.p, *true))
        self._next_clone += 1
        if self.recorder:
            self.recorder.clone(at)

    def marginalize_oldest(self):
        if self.slam:
            self.slam.reanchor(self.clones[0].id)
        keep = np.r_[0:self.n_imu, self.n_imu + 6:len(self.P)]
        self.P = self.P[np.ix_(keep, keep)]
        gone = self.clones.pop(0)
        for fid in [f for f, obs in self.tracks.items() if obs[0][0] == gone.id]:
            obs = [o for o in self.tracks[fid] if o[0] != gone.id]
            if obs:
                self.tracks[fid] = obs
            else:
                del self.tracks[fid]
        if self.recorder:
            self.recorder.marginalize(0)

    # ------------------------------------------------------------ update

    def _threshold(self, dof):
        if dof not in self._chi2:
            gate = self.opts["chi2_gate"]
            self._chi2[dof] = np.inf if gate >= 1.0 else float(chdtri(dof, 1.0 - gate))
        return self._chi2[dof]

    def update(self, feature_ids):
        """One stacked MSCKF update with the given tracks (which are then dropped)."""
        t0 = time.perf_counter()
        tracks = [(fid, self.tracks.pop(fid)) for fid in feature_ids]
        short = [tr for tr in tracks if len(tr[1]) < self.opts["min_track"]]
        self.counters["skipped_short_track"] += len(short)
        tracks = [tr for tr in tracks if len(tr[1]) >= self.opts["min_track"]]
        if tracks:
            self._update_tracks(tracks)
        dt = time.perf_counter() - t0
        self.timings["update_s"] += dt
        self.timings["per_update_s"].append(dt)

    def _update_tracks(self, tracks):
        before = self.counters["skipped_triangulation"] + self.counters["skipped_chi2"]
        first = self._measurement(tracks, gate=True)
        failed = self.counters["skipped_triangulation"] + self.counters["skipped_chi2"] - before
        self._health.append((self.t, failed, failed + (len(first[2]) if first else 0)))
        if first is None:
            return
        H, res, kept = first
        self.counters["features_updated"] += len(kept)
        iterations = self.opts["update_iterations"]
        if iterations > 1:
            H, res = self._iterate(H, res, kept, iterations)
        if self.recorder:
            self.recorder.update(H)
        self.counters["compressed_updates"] += int(len(H) > len(self.P))
        self._kalman(*self._compress(H, res))

    def _iterate(self, H, res, kept, iterations):
        """Iterated EKF: relinearize the kept tracks at the updated estimate.

        With ``x_i = x (+) d_i`` the Gauss-Newton step of the update's MAP cost is
        ``d_i+1 = K_i (r_i + H_i d_i)``, ``K_i = P H_i^T (H_i P H_i^T + I)^-1``, where
        ``r_i`` and ``H_i`` come from re-triangulating every feature at ``x_i``.
        Returns the last (H_i, r_i + H_i d_i): the ordinary update with them gives
        ``x_i+1`` and its covariance.
        """
        saved = self._snapshot()
        rhs = res
        for _ in range(iterations - 1):
            d = self._gain(*self._compress(H, rhs))[0]
            self._inject(d)
            again = self._measurement(kept, gate=False)
            self._restore(saved)
            if again is None or len(again[2]) != len(kept):
                break
            H, res = again[0], again[1]
            rhs = res + H @ d
        return H, rhs

    def _snapshot(self):
        feats = [ft.p for ft in self.slam.features] if self.slam else []
        B = None if self.field is None else self.field.B
        return (self.R, self.p, self.v, self.bg, self.ba, [(c.R, c.p) for c in self.clones], feats, B)

    def _restore(self, saved):
        self.R, self.p, self.v, self.bg, self.ba, poses, feats, B = saved
        if self.field is not None:
            self.field.B = B
        for c, (R, p) in zip(self.clones, poses):
            c.R, c.p = R, p
        for ft, p in zip(self.slam.features if self.slam else [], feats):
            ft.p = p

    def _compress(self, H, res):
        if len(H) > len(self.P):
            Qh, H = np.linalg.qr(H)
            res = Qh.T @ res
        return H, res

    def _measurement(self, tracks, gate=True):
        """Whitened, projected rows (H, r) of the tracks at the current clones, and the tracks kept.

        With ``gate`` the tracks are screened (parallax, triangulation, chi-square) and counted;
        without, every track is expected to pass and None is returned if one does not.
        """
        o = self.opts
        slot = {c.id: i for i, c in enumerate(self.clones)}
        ids = np.array([fid for fid, _ in tracks])
        counts = np.array([len(obs) for _, obs in tracks])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        obs = np.array([ob for _, obs in tracks for ob in obs])
        obs_slot = np.array([slot[int(c)] for c in obs[:, 0]])
        uv = obs[:, 1:3]
        owner = np.repeat(np.arange(len(ids)), counts)

        R_cur = np.stack([c.R for c in self.clones])[obs_slot]
        p_cur = np.stack([c.p for c in self.clones])[obs_slot]
        R_GC, p_GC = camera_poses(R_cur, p_cur, self.calib.T_IC)
        p_f, r, parallax, converged, depth = triangulate(R_GC, p_GC, uv, starts, o["triangulation_iterations"])

        poor, failed = screen(p_f, r, parallax, converged, depth, starts, o)
        good = ~poor & ~failed
        if gate:
            self.counters["skipped_poor_parallax"] += int(poor.sum())
            self.counters["skipped_triangulation"] += int(failed.sum())
        elif not good.all():
            return None
        if not good.any():
            return None

        # Jacobians at the variant's linearization points
        lin = [self.variant.clone_point(c) for c in self.clones]
        R_lin = np.stack([a for a, _ in lin])[obs_slot]
        p_lin = np.stack([b for _, b in lin])[obs_slot]
        anchors = [self.clones[obs_slot[s]] for s in starts]
        p_f_lin = self.variant.feature_point(p_f, ids, self.truth, anchors)
        p_f_lin = np.where(np.isfinite(p_f_lin), p_f_lin, p_f)[owner]
        H_th, H_p, H_f = observation_blocks(R_lin, p_lin, p_f_lin, self.calib.T_IC)
        p_first = np.stack([c.p_first for c in self.clones])[obs_slot]
        H_th, H_p, H_f = self.variant.correct_H(H_th, H_p, H_f, p_first, p_f_lin, p_lin)
        H_th, H_p = self.coords.H_blocks(H_th, H_p, self.variant.map_point(p_cur, p_lin),
                                         R_c=self._clone_coord_rotations()[obs_slot])
        w = 1.0 / self.sigma_n
        H_x = np.concatenate([H_th, H_p], axis=2) * w[None, :, None]
        H_f = H_f * w[None, :, None]
        r = r * w

        dim = len(self.P)
        blocks = []                                  # (projected rows, residuals, state columns, tracks)
        chi2_rejected = 0
        for m in np.unique(counts[good]):
            sel = np.flatnonzero(good & (counts == m))
            oi = (starts[sel][:, None] + np.arange(m)[None, :])           # (F, m) observation indices
            Hx = np.zeros((len(sel), 2 * m, 6 * m))
            for j in range(m):
                Hx[:, 2 * j:2 * j + 2, 6 * j:6 * j + 6] = H_x[oi[:, j]]
            Hf = H_f[oi].reshape(len(sel), 2 * m, 3)
            rr = r[oi].reshape(len(sel), 2 * m)
            Ho, ro = left_nullspace_project(Hx, Hf, rr)
            cols = (self.n_imu + 6 * obs_slot[oi])[:, :, None] + np.arange(6)[None, None, :]
            cols = cols.reshape(len(sel), 6 * m)
            if o.get("jacobian_noise"):
                P_sub = self.P[cols[:, :, None], cols[:, None, :]]
                Sx = Hx @ P_sub @ np.transpose(Hx, (0, 2, 1))
                HfT = np.transpose(Hf, (0, 2, 1))
                A = np.linalg.solve(HfT @ Hf, HfT)
                Sf = A @ (Sx + np.eye(2 * m)) @ np.transpose(A, (0, 2, 1))
                d = p_f[sel] - p_GC[starts[sel]]
                z2 = np.einsum("fi,fi->f", d, d)
                eps2 = np.einsum("fi,fij,fj->f", d, Sf, d) / z2**2
                Rr = np.eye(2 * m - 3) + eps2[:, None, None] * (Ho @ P_sub @ np.transpose(Ho, (0, 2, 1)))
                L = np.linalg.cholesky(Rr)
                Ho = np.linalg.solve(L, Ho)
                ro = np.linalg.solve(L, ro[:, :, None])[:, :, 0]
            if gate:
                P_sub = self.P[cols[:, :, None], cols[:, None, :]]
                S = Ho @ P_sub @ np.transpose(Ho, (0, 2, 1)) + np.eye(2 * m - 3)
                d2 = np.einsum("fi,fi->f", ro, np.linalg.solve(S, ro[:, :, None])[:, :, 0])
                ok = d2 < self._threshold(2 * m - 3)
            else:
                ok = np.ones(len(sel), dtype=bool)
            chi2_rejected += int((~ok).sum())
            if ok.any():
                blocks.append((Ho[ok], ro[ok], cols[ok], sel[ok]))
        if gate:
            self.counters["skipped_chi2"] += chi2_rejected
        if not blocks:
            return None
        n_rows = sum(b[0].shape[0] * b[0].shape[1] for b in blocks)
        H = np.zeros((n_rows, dim))
        res = np.empty(n_rows)
        row = 0
        for Ho, ro, cols, _ in blocks:
            F, k = ro.shape
            rows = row + np.arange(F * k).reshape(F, k)
            H[rows[:, :, None], cols[:, None, :]] = Ho
            res[rows] = ro
            row += F * k
        kept = [tracks[i] for b in blocks for i in b[3]]
        return H, res, kept

    def _gain(self, H, res, HP=None):
        """(dx, P+) of the Kalman update with whitened rows (``HP``: ``H P`` if already at hand)."""
        P = self.P
        HP = H @ P if HP is None else HP
        S = HP @ H.T + np.eye(len(H))
        K = np.linalg.solve(S, HP).T
        P = P - K @ HP
        return K @ res, 0.5 * (P + P.T)

    def _inject(self, dx):
        self.R, self.p, self.v = self.coords.inject_imu(self.R, self.p, self.v, dx[:15], R_c=self._coord_rotation())
        self.bg = self.bg + dx[9:12]
        self.ba = self.ba + dx[12:15]
        if self.field is not None:
            self.field.inject(dx)
        if self.slam:
            self.slam.inject(dx)      # before the clones move: an anchored feature's theta is its clone's
        for i, c in enumerate(self.clones):
            c0 = self.n_imu + 6 * i
            c.R, c.p = self.coords.inject_clone(c.R, c.p, dx[c0:c0 + 6],
                                                R_c=self.variant.coord_rotation(c.R, c.R_first))

    def _kalman(self, H, res, counter="updates", HP=None):
        dx, self.P = self._gain(H, res, HP)
        self.counters[counter] = self.counters.get(counter, 0) + 1
        self._inject(dx)
        shift = self.variant.first_estimate_shift(dx)
        if shift is not None:
            for c in self.clones:
                c.p_first = c.p_first + shift
            self.first = (self.first[0], self.first[1] + shift, self.first[2])
            if self.slam:
                self.slam.shift_first_estimates(shift)
            self.first_shift_total = self.first_shift_total + shift

    def check(self):
        P = self.P
        name = f"ekf:{self.variant.name}"
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(self.p)) and np.all(np.isfinite(self.v))):
            raise DivergenceError(f"{name} diverged at t={self.t:.6f}: non-finite state or covariance")
        lost_s = self.opts["lost_s"]
        if lost_s > 0 and self._health and self._health[-1][0] == self.t:
            while self._health and self._health[0][0] < self.t - lost_s:
                self._health.pop(0)
            failed = sum(h[1] for h in self._health)
            tested = sum(h[2] for h in self._health)
            if tested >= 50 and failed > 0.5 * tested and self.t - self._t_start > lost_s:
                raise DivergenceError(f"{name} lost the images at t={self.t:.3f}: {failed} of the {tested} tracks "
                                      f"of the last {lost_s:g} s failed triangulation or the chi-square gate (the "
                                      f"state no longer agrees with the features)")
        d = np.diag(P)
        try:
            if (d <= 0).any():
                raise np.linalg.LinAlgError
            # a fresh clone duplicates the IMU pose, so P is only semidefinite: test it with a tiny jitter
            np.linalg.cholesky(P + np.diag(1e-9 * d))
        except np.linalg.LinAlgError:
            raise DivergenceError(f"ekf:{self.variant.name} diverged at t={self.t:.6f}: the covariance is not "
                                  f"positive definite (min eigenvalue {np.linalg.eigvalsh(P)[0]:.3g})") from None

    # ------------------------------------------------------------ run

    def pose_covariance(self):
        """6x6 (theta, dp) covariance of the IMU pose in the file convention."""
        M = self.coords.imu_map(self.p, self.v, R_c=self._coord_rotation())[0:6, 0:6]
        Minv = np.linalg.inv(M)
        return Minv @ self.P[0:6, 0:6] @ Minv.T

    # ------------------------------------------------------------ zero velocity

    def _static_reference(self, ids, uv):
        """Pixels (now, at the newest clone) of the features seen in both frames."""
        newest = self.clones[-1].id
        pairs = [(i, self.tracks[fid][-1][1:]) for i, fid in enumerate(ids.tolist())
                 if fid in self.tracks and self.tracks[fid][-1][0] == newest]
        f = np.array([self.calib.fx, self.calib.fy])
        now = np.array([uv[i] for i, _ in pairs]).reshape(-1, 2) * f
        ref = np.array([q for _, q in pairs]).reshape(-1, 2) * f
        return ref, now

    def _static_rotation(self, T, gyro_mean):
        """Orientation after a static interval T and the IMU state's transition, in this variant's coordinates.

        A body at rest still turns a little (0.16 deg over the 4.5 s rest of EuRoC V1_01's ground
        truth, four times the gyro noise's random walk).  The zero-velocity update takes most of
        a turn that slow for gyro bias, so the mean follows it only in part; what matters is that
        the orientation's uncertainty, relative to the clone the rest began at, grows through the
        gyro bias as propagation's would.  Without it the first tracks after the rest fail the
        gate by the dozen (26 of 47 on a simulated V1_01 run, 7 of 50 with it).  Position and
        velocity do not move (integrating the accelerometer at rest only adds the drift of its
        bias error), so the only coupling is the orientation's to the gyro bias, and the
        transition keeps every variant's unobservable directions (they have no bias part).
        """
        w = (gyro_mean - self.bg) * T
        Phi_w = np.eye(15)
        Phi_w[TH, BG] = -self.R @ SO3.Jr(w) * T
        R = self.R @ SO3.exp(w)
        M0 = self.coords.imu_map(self.p, self.v, R_c=self._coord_rotation())
        M1 = self.coords.imu_map(self.p, self.v, R_c=self._coord_rotation(R))
        return R, M1 @ Phi_w @ np.linalg.inv(M0)

    def _coord_rotation(self, R=None):
        """The rotation of the IMU state's body-frame error coordinates (left-invariant variants)."""
        return self.variant.coord_rotation(self.R if R is None else R, self.first[0])

    def _clone_coord_rotations(self):
        return np.stack([self.variant.coord_rotation(c.R, c.R_first) for c in self.clones])

    def _static_noise(self, T, R):
        """Process noise of a static interval T, in this variant's coordinates of the IMU state.

        What propagation adds over T where the body turns by the gyro alone: the gyro's white
        noise on the orientation and the biases' random walks.
        """
        I3 = np.eye(3)
        Q = np.zeros((15, 15))
        Q[TH, TH] = self.noise.sg2 * T * I3
        Q[BG, BG] = self.noise.sbg2 * T * I3
        Q[BA, BA] = self.noise.sba2 * T * I3
        M = self.coords.imu_map(self.p, self.v, R_c=self._coord_rotation(R))
        return M @ Q @ M.T

    def _zero_velocity(self, t, ids, uv):
        """Zero-velocity test and update at frame t; True when the frame was static (nothing else to do)."""
        if self.zupt is None or not self.clones or t <= self.t + 1e-12:
            return False
        ref, now = self._static_reference(ids, uv)
        if not self.zupt.features_static(ref, now):
            return False
        ts, gyro, accel = self.imu.segment(self.t, t)
        T, g_mean, a_mean = zupt.interval_means(ts, gyro, accel)
        R, Phi = self._static_rotation(T, g_mean)
        Q_static = self._static_noise(T, R)
        P = self._propagate_covariance(self.P.copy(), Phi, Q_static, record=False)
        r = zupt.residual(R, self.v, self.bg, self.ba, g_mean, a_mean, self.gravity)
        truth = self.truth.state(self.t_chain) if self.truth else None
        R_lin, _, v_lin = self.variant.imu_point((R, self.p, self.v), self.first, truth)
        H_w = np.zeros((zupt.ROWS, len(P)))
        H_w[:, :15] = zupt.jacobian_world(R_lin, v_lin, self.gravity)
        H = H_w.copy()
        H[:, :15] = H_w[:, :15] @ np.linalg.inv(self.coords.imu_map(self.p, self.v, R_c=self._coord_rotation(R)))
        var = zupt.noise_variances(self.calib, T, self.zupt.opts)
        if not self.zupt.imu_static(r, H, P, var):
            return False
        # at rest: the gyro turns the orientation, position and velocity stay, no clone
        t0 = time.perf_counter()
        self.P, self.R, self.t = P, R, float(t)
        w = 1.0 / np.sqrt(var)
        self._record_transition(Phi, Q_static, len(P))
        if self.recorder:
            self.recorder.update(H * w[:, None])
        self._kalman(H * w[:, None], r * w, counter="zupt_updates")
        self.timings["update_s"] += time.perf_counter() - t0
        return True

    def step(self, t, ids, uv):
        if self._zero_velocity(t, ids, uv):
            seen = set(ids.tolist())
            if self.slam:
                self.slam.marginalize(self.slam.ids() - seen)
            self.update([fid for fid in self.tracks if fid not in seen])
            self.check()
            return
        if self.field is not None:
            self._field_updates(t, inclusive=False)
        if t > self.t + 1e-12:
            self.propagate_to(t)
        self.augment()
        if self.field is not None:
            # the sample at the frame itself after the clone, so that the clone's first estimate is the
            # propagated pose (OC's and FEJ's chain), as without the field
            self._field_updates(t)
        if len(ids) == 0:
            self.counters["frames_without_features"] += 1
        clone_id = self.clones[-1].id
        in_state = self.slam.ids() if self.slam else set()
        seen = set()
        slam_seen = {}
        for fid, (u, v) in zip(ids.tolist(), uv.tolist()):
            if fid in in_state:
                slam_seen[fid] = (u, v)
            else:
                self.tracks.setdefault(fid, []).append((clone_id, u, v))
            seen.add(fid)
        lost = [fid for fid in self.tracks if fid not in seen]
        full = len(self.clones) > self.opts["clones"]
        oldest = self.clones[0].id
        spanning = [fid for fid, obs in self.tracks.items() if fid in seen and obs[0][0] == oldest] if full else []
        if self.slam:
            self._slam_step(slam_seen, seen, lost, spanning)
        else:
            self.update(lost + spanning)
        if full:
            self.marginalize_oldest()
        self.check()

    def _field_updates(self, t, inclusive=True):
        """Propagate to each array sample before frame t (and at t if ``inclusive``) and update with it."""
        times = self.field.fit.t
        while self.field.next_k < len(times):
            k = self.field.next_k
            t_k = float(times[k])
            if t_k > t + 1e-9 or (not inclusive and t_k > t - 1e-9):
                break
            if t_k > self.t + 1e-12:
                self.propagate_to(t_k)
            t0 = time.perf_counter()
            H, r = self.field.update_rows(k)
            if self.recorder:
                self.recorder.update(H)
            self._kalman(H, r, counter="mag_updates")
            self.timings["update_s"] += time.perf_counter() - t0
            self.field.next_k += 1

    def _slam_step(self, slam_seen, seen, lost, spanning):
        """MSCKF update, then the SLAM features' update, marginalization and new features.

        A track alive when it spans the window takes a free slot; the others, and the tracks
        that end, are MSCKF features (dropped in V-SLAM, which has no MSCKF update).
        """
        slam = self.slam
        k = int(min(slam.free(), len(spanning)))
        candidates, rest = spanning[:k], lost + spanning[k:]
        if slam.msckf:
            self.update(rest)
        else:
            for fid in rest:
                del self.tracks[fid]
        t0 = time.perf_counter()
        slam.marginalize(slam.ids() - seen)
        slam.update(slam_seen)
        taken = set(slam.initialize([(fid, self.tracks[fid]) for fid in candidates]))
        self.timings["update_s"] += time.perf_counter() - t0
        failed = [fid for fid in candidates if fid not in taken]
        for fid in taken:
            del self.tracks[fid]
        if slam.msckf:
            self.update(failed)        # a track that could not start as a SLAM feature stays an MSCKF one
        else:
            for fid in failed:
                del self.tracks[fid]

    def run(self):
        rows = []
        last_imu = self.imu.t[-1]
        for t, ids, uv in self.frames:
            if t < self.t - 1e-9:
                self.counters["frames_before_start"] += 1
                continue
            if t > last_imu + 1e-9:
                self.counters["frames_after_imu"] += 1
                continue
            ids, uv = self._clean(t, ids, uv)
            if t < self._t_start + self.opts["vision_after_s"] - 1e-9:
                self.counters["frames_before_vision"] += 1
                ids, uv = ids[:0], uv[:0]
            self.step(t, ids, uv)
            rows.append((self.t, self.R, self.p, self.v, self.bg, self.ba, self.pose_covariance()))
        if not rows:
            raise DatasetError("features", "no camera frame lies within the IMU data")
        est = Estimate(np.array([r[0] for r in rows]), np.array([r[2] for r in rows]),
                       np.array([SO3.to_quat(r[1]) for r in rows]), np.array([r[3] for r in rows]),
                       np.array([r[4] for r in rows]), np.array([r[5] for r in rows]),
                       np.array([r[6] for r in rows]))
        counters = dict(self.counters)
        if self.zupt is not None:
            counters.update(self.zupt.counts)
        if self.slam is not None:
            counters.update(self.slam.counts)
        if self.field is not None:
            counters.update(self.field.counts)
            self.warnings.extend(w for w in self.field.warnings if w not in self.warnings)
        opts = {**self.opts, "zupt": self.opts["zupt"].as_dict()}
        info = {"counters": counters, "variant": self.variant.name, "warnings": list(self.warnings),
                "error_coordinates": self.coords.name, "options": opts,
                "timings": {"propagate_s": self.timings["propagate_s"], "update_s": self.timings["update_s"],
                            "per_update_s": self.timings["per_update_s"]}}
        return RunResult(estimate=est, info=info)

    def _clean(self, t, ids, uv):
        ids = np.asarray(ids, dtype=np.int64)
        if len(np.unique(ids)) != len(ids):
            dup = ids[np.flatnonzero(np.diff(np.sort(ids)) == 0)[0]]
            raise DatasetError("features", f"feature {dup} observed twice at t={t:.9f}")
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        bad = ~np.isfinite(uv).all(axis=1)
        if bad.any():
            self.counters["observations_nan"] += int(bad.sum())
            ids, uv = ids[~bad], uv[~bad]
        return ids, self.calib.normalize(uv) if len(uv) else uv


def _checked_imu(imu, max_gap):
    t = np.asarray(imu.t, dtype=float)
    if len(t) < 2:
        raise DatasetError("imu", f"need at least 2 IMU samples, got {len(t)}")
    data = np.column_stack([t, imu.gyro, imu.accel])
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        # rows are file lines counted from 1, header included
        raise DatasetError("imu", "NaN or Inf measurement", row=int(np.flatnonzero(bad)[0]) + 2)
    dt = np.diff(t)
    if (dt <= 0).any():
        k = int(np.flatnonzero(dt <= 0)[0])
        what = "duplicate" if dt[k] == 0 else "decreasing"
        raise DatasetError("imu", f"{what} timestamp t={t[k + 1]:.9f}", row=k + 3)
    if (dt > max_gap).any():
        k = int(np.flatnonzero(dt > max_gap)[0])
        raise DatasetError("imu", f"gap of {dt[k]:.4f} s in the IMU data after t={t[k]:.9f} "
                                  f"(limit max_imu_gap_s={max_gap:g})", row=k + 3)
    # shorter gaps are bridged by the interval integration and only counted
    return imu, int((dt > 1.5 * np.median(dt)).sum())


def _frames(dataset):
    """(t, feature ids, pixels) per camera frame, frames without features included."""
    f = dataset.features
    by_t = {float(t): (ids, uv) for t, ids, uv in f.frames()}
    times = set(by_t)
    if dataset.camera_times is not None:
        times |= {float(t) for t in dataset.camera_times}
    empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    return [(t, *by_t.get(t, empty)) for t in sorted(times)]
