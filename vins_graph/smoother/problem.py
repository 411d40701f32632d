"""The factor stream shared by the vins-graph smoother and the GTSAM baselines.

Per keyframe k the variables are ``X(k)`` (gtsam.Pose3, IMU in world),
``V(k)`` (world velocity) and ``B(k)`` (imuBias.ConstantBias, accelerometer
first).  Between consecutive keyframes there is one ``CombinedImuFactor``; each
feature track is one ``SmartProjectionPoseFactorCal3_S2`` with
``body_P_sensor = T_IC``.  :class:`TrackBook` decides which observations a smart
factor holds: when a keyframe leaves the window every smart factor that sees it
is absorbed (into the prior, or into gtsam's marginal factor), and a track
that goes on restarts with its later observations only, so no measurement is
counted twice.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, M, V, X

from factors.triangulation import TriangulationParams

from ..errors import ConfigError, DatasetError
from ..zupt import ZuptOptions

DIMS = {"x": 6, "v": 3, "b": 6, "m": 3, "l": 3}       # l: a landmark (offline:batch)


def key_dim(key):
    return DIMS[key_kind(key)]


def key_kind(key):
    """The symbol's letter: GTSAM keeps it in a key's top 8 bits (gtsam.Symbol costs 1 us a call)."""
    return chr(key >> 56)


def keyframe_keys(k, magnetometer=False):
    """The variables of keyframe k: X, V, B, and the world field M with the magnetometer."""
    return [X(k), V(k), B(k)] + ([M(k)] if magnetometer else [])


@dataclass
class Options:
    """Options of ``smoother:*`` and ``gtsam:*`` (``--set KEY=VALUE``).

    lag_s               seconds of keyframes kept in the window after marginalization (2.0):
                        ``lag = max(2, round(lag_s / frame period))`` keyframes.  Measured on the
                        built-in EuRoC (20 Hz) and on 10 runs of each simulated trajectory (10 Hz),
                        smoother:invariant: EuRoC 0.050, 0.041, 0.028, 0.022 and 0.043 m ATE at 0.5,
                        1, 1.5, 2 and 3 s; circle 0.46, 0.33 and 0.33 m at 1, 2 and 3 s
    lag                 the same in keyframes; when given it overrides lag_s
    keyframe_period_s   a camera frame becomes a keyframe when it comes at least this long after
                        the last keyframe (0.1 s: every frame of the 10 Hz simulator, every second
                        one of EuRoC's 20 Hz; 0: every frame); the frames in between are skipped.
                        On the built-in EuRoC, smoother:invariant at lag 2 s: 0.028 m with 0.1 s,
                        0.022 m with every frame at about a fifth of the speed
    max_iterations      smoother:*: Gauss-Newton/LM iterations per keyframe (1).  The window is
                        warm-started, so every keyframe is relinearized once per new keyframe
                        while it is in the window (as iSAM2 relinearizes once per update).  With a
                        window of 10 keyframes, on 20 seeds of the 60 s circle, 1 and 5 iterations
                        give for std an ATE of 0.411 and 0.414 m and a position NEES of 4.16
                        and 4.20 (invariant 0.416 and 0.420 m, 4.19 and 4.24); on EuRoC V1_01
                        invariant gives 0.034 m with either.  1 is 3x faster than 5
    rel_tol             stop when the step's norm falls below this (1e-6)
    cost_tol            stop when the predicted cost decrease is below this, and accept
                        steps that raise the cost by less (1e-3; a smart factor's error
                        is only as smooth as its triangulation)
    rank_tolerance      triangulation rank tolerance (2.0, pixels): a track whose views barely
                        move is degenerate (ZERO_ON_DEGENERACY) rather than a point whose depth
                        wanders by metres between iterations; with gtsam's 1.0 a two-view track
                        at the start of motion on EuRoC made the estimate jump by 2 mm on a
                        1e-9 change of the prior (heading invariance, issue 6)
    landmark_distance   smart factors whose point is farther are degenerate (100 m)
    outlier_px          dynamic outlier rejection threshold (5 px: five sigma at the 1 px of the
                        simulator and of the EuRoC data; a smart factor whose worst reprojection
                        error is larger contributes nothing)
    max_imu_gap_s       longest tolerated IMU gap before the run stops (0.5 s)
    ground_truth_linearization   test only: every Jacobian at the ground truth,
                        one linear solve per keyframe (exact-marginalization test)
    nullspace_free_prior   test only: remove the initial prior's information along
                        the four unobservable directions (nullspace test)
    keep_factors        keep every factor ever used (tests; default off)
    relinearize_threshold   gtsam:isam2 relinearization threshold (0.01)
    lm_iterations       gtsam:batch: Levenberg-Marquardt iterations per update (5)
    lm_lambda           gtsam:batch: fixed Levenberg-Marquardt damping lambda * I (1000; lower
                        values let gtsam's Cholesky reject the window as ill-conditioned)
    drop_leaving_views  gtsam:*: take a leaving keyframe's observations out of the smart factors
                        (on); off lets gtsam marginalize the smart factors themselves
    solver              "gn": Gauss-Newton with a continuous step clamp (default; no decision
                        depends on the noisy smart-factor cost), "lm": Levenberg-Marquardt
                        with cost-based step acceptance
    max_step            gn: longest step (norm over the window's tangent) (0.5)
    refine_points       refine each smart factor's triangulation by Gauss-Newton (on), so
                        that its error is the reprojection error at the optimal point,
                        which its Schur-complement Hessian assumes
    lost_s              smoother:*: stop with a DivergenceError when, over the last lost_s seconds,
                        more than half of the window's non-degenerate smart factors triangulate as
                        outliers or behind the camera (3 s; 0 disables)
    zupt, zupt_*        smoother:*: zero-velocity detection (:mod:`vins_graph.zupt`); a static
                        keyframe gets a zero-motion factor to the previous one and a zero
                        body-velocity factor (:mod:`factors.zero_velocity`)
    magnetometer        the world field M(k) at each keyframe with the array's magnetic
                        factors (:mod:`factors.magnetic`; needs mag.csv; off), in
                        smoother:*, gtsam:* and offline:batch
    mag_samples         with the magnetometer: "all" (default) puts every array sample into one
                        factor per keyframe interval (:func:`factors.magnetic.mag_interval_factor`),
                        "keyframes" uses the fit at the keyframes only, with the trapezoid
                        gradient factor between them
    """
    lag: int | None = None
    lag_s: float = 2.0
    keyframe_period_s: float = 0.1
    max_iterations: int = 1
    rel_tol: float = 1e-6
    cost_tol: float = 1e-3
    rank_tolerance: float = 2.0
    landmark_distance: float = 100.0
    outlier_px: float = 5.0
    max_imu_gap_s: float = 0.5
    ground_truth_linearization: bool = False
    nullspace_free_prior: bool = False
    keep_factors: bool = False
    relinearize_threshold: float = 0.01
    lm_iterations: int = 5
    lm_lambda: float = 1000.0
    drop_leaving_views: bool = True
    refine_points: bool = True
    solver: str = "gn"
    max_step: float = 0.5
    lost_s: float = 3.0
    magnetometer: bool = False
    mag_samples: str = "all"
    zupt: ZuptOptions = field(default_factory=ZuptOptions)
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d):
        d = dict(d)
        zupt = ZuptOptions.take(d)
        names = set(cls.__dataclass_fields__) - {"extra", "zupt"}
        unknown = sorted(set(d) - names)
        if unknown:
            known = ", ".join(sorted([*names, *ZuptOptions.NAMES]))
            raise ConfigError(f"unknown smoother option(s) {', '.join(unknown)}; known: {known}")
        opts = cls(**d, zupt=zupt)
        if opts.lag is not None and int(opts.lag) < 2:
            raise ConfigError(f"lag must be >= 2 keyframes, got {opts.lag}")
        try:
            opts.lag_s = float(opts.lag_s)
        except (TypeError, ValueError):
            raise ConfigError(f"lag_s must be a number of seconds, got {opts.lag_s!r}") from None
        if not opts.lag_s > 0:
            raise ConfigError(f"lag_s must be positive, got {opts.lag_s}")
        if opts.solver not in ("gn", "lm"):
            raise ConfigError(f"solver must be gn or lm, got {opts.solver!r}")
        for name in ("max_iterations", "lm_iterations"):
            if int(getattr(opts, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(opts, name)}")
            setattr(opts, name, int(getattr(opts, name)))
        opts.lag = None if opts.lag is None else int(opts.lag)
        if not isinstance(opts.magnetometer, bool):
            raise ConfigError(f"magnetometer is true or false, got {opts.magnetometer!r}")
        if opts.mag_samples not in ("all", "keyframes"):
            raise ConfigError(f"mag_samples must be all or keyframes, got {opts.mag_samples!r}")
        return opts

    def resolved(self, schedule):
        """A copy with ``lag`` in keyframes, from ``lag_s`` and the keyframe period when not given."""
        import dataclasses
        if self.lag is not None:
            return self
        times = np.array([s[0] for s in schedule])
        period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
        return dataclasses.replace(self, lag=max(2, int(round(self.lag_s / period))))


def imu_params(calib):
    """PreintegrationCombinedParams from the calibration's noise densities and gravity."""
    g = np.asarray(calib.gravity, dtype=float)
    p = gtsam.PreintegrationCombinedParams(g)
    p.setGyroscopeCovariance(np.eye(3) * calib.gyro_noise_density ** 2)
    p.setAccelerometerCovariance(np.eye(3) * calib.accel_noise_density ** 2)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)   # smaller makes gtsam's elimination indeterminate
    p.setBiasOmegaCovariance(np.eye(3) * calib.gyro_random_walk ** 2)
    p.setBiasAccCovariance(np.eye(3) * calib.accel_random_walk ** 2)
    return p


def smart_params(opts: Options):
    sp = gtsam.SmartProjectionParams()
    sp.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
    sp.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    sp.setRankTolerance(float(opts.rank_tolerance))
    sp.setEnableEPI(bool(opts.refine_points))
    sp.setLandmarkDistanceThreshold(float(opts.landmark_distance))
    sp.setDynamicOutlierRejectionThreshold(float(opts.outlier_px))
    return sp


class ImuStream:
    """Preintegration between keyframe times (midpoint rule)."""

    def __init__(self, imu, params, max_gap_s, source="imu.csv"):
        from ..io import ImuData
        self.t, self.gyro, self.accel = np.asarray(imu.t), np.asarray(imu.gyro), np.asarray(imu.accel)
        self.data = ImuData(self.t, self.gyro, self.accel)
        self.params, self.max_gap_s, self.source = params, max_gap_s, source
        if len(self.t) < 2:
            raise DatasetError(source, f"need at least 2 IMU samples, found {len(self.t)}")
        dts = np.diff(self.t)
        nominal = float(np.median(dts))
        self.gaps = int(np.count_nonzero(dts > 5 * nominal))
        worst = int(np.argmax(dts))
        if dts[worst] > max_gap_s:
            raise DatasetError(source, f"IMU gap of {dts[worst]:.3f} s after t={self.t[worst]:.9f} is longer than "
                                       f"max_imu_gap_s={max_gap_s} s", row=worst + 2)

    def segment(self, t0, t1):
        """(times, gyro, accel) covering [t0, t1], ends interpolated (:meth:`ImuData.segment`)."""
        return self.data.segment(t0, t1)

    def preintegrate(self, t0, t1, bias):
        """Preintegration over [t0, t1] with the midpoint rule, as the EKF propagates.

        Each step between consecutive samples integrates the mean of its two samples.  Holding
        the first one instead (a zero-order hold) lags the rotation by ``omega dt / 2`` per step:
        on the handheld trajectory's glances that is up to 0.10 deg per 0.1 s keyframe interval
        (0.0008 deg with the midpoint rule, ``tests/test_imu_integration.py``), a bias no noise
        model covers; it made the smoother's orientation NEES 5.9 on handheld.
        """
        self._cover(t0, t1)
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        self._integrate(pim, t0, t1)
        return pim

    def deltas_at(self, times, bias):
        """The preintegrated ``(dR (N, 3, 3), dp (N, 3))`` from ``times[0]`` to each of the sorted ``times``,
        integrated piece by piece as :meth:`preintegrate` does (the magnetometer's interval factor)."""
        self._cover(times[0], times[-1])
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        dR, dp = np.zeros((len(times), 3, 3)), np.zeros((len(times), 3))
        dR[0] = np.eye(3)
        for i in range(1, len(times)):
            self._integrate(pim, times[i - 1], times[i])
            dR[i], dp[i] = pim.deltaRij().matrix(), pim.deltaPij()
        return dR, dp

    def _cover(self, t0, t1):
        if t0 < self.t[0] - 1e-9 or t1 > self.t[-1] + 1e-9:
            raise DatasetError(self.source, f"no IMU data covering keyframes {t0:.9f}..{t1:.9f} "
                                            f"(IMU spans {self.t[0]:.3f}..{self.t[-1]:.3f} s)")

    def _integrate(self, pim, t0, t1):
        ts, gyro, accel = self.segment(t0, t1)
        g = 0.5 * (gyro[:-1] + gyro[1:])
        a = 0.5 * (accel[:-1] + accel[1:])
        for k, dt in enumerate(np.diff(ts)):
            if dt > 0:
                pim.integrateMeasurement(a[k], g[k], dt)


@dataclass
class Track:
    """One smart factor's observations: keyframe indices and undistorted pixels."""
    feature_id: int
    keyframes: list = field(default_factory=list)
    uv: list = field(default_factory=list)
    factor: object = None          # the current gtsam smart factor (>= 2 views), else None

    def first(self):
        return self.keyframes[0]


class TrackBook:
    """Feature tracks -> smart factors, with the absorb-and-restart rule."""

    def __init__(self, calib, opts: Options):
        self.K = gtsam.Cal3_S2(calib.fx, calib.fy, 0.0, calib.cx, calib.cy)
        self.calib = calib
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, float(calib.pixel_noise_px))
        self.body_P_sensor = gtsam.Pose3(np.asarray(calib.T_IC, dtype=float))
        self.params = smart_params(opts)
        self.tracks: dict[int, Track] = {}
        self.in_place = False          # extend smart factors in place (gtsam's smoothers need new ones)
        self.single_view_tracks = 0
        self.absorbed_factors = 0
        self.dropped_observations = 0  # drop_keyframe (gtsam baselines)
        self.measurements = {}        # id(factor) -> (keys, uv (m, 2)) for factors alive or being absorbed
        R = np.asarray(calib.T_IC, dtype=float)
        self.camera = ((calib.fx, calib.fy, 0.0, calib.cx, calib.cy), R[:3, :3], R[:3, 3],
                       float(calib.pixel_noise_px))
        # the smart factors' triangulation settings, for factors.triangulation (which does all tracks at once)
        self.triangulation = TriangulationParams(float(opts.rank_tolerance), bool(opts.refine_points),
                                                 float(opts.landmark_distance), float(opts.outlier_px))

    def _make_factor(self, track):
        f = gtsam.SmartProjectionPoseFactorCal3_S2(self.noise, self.K, self.body_P_sensor, self.params)
        for k, uv in zip(track.keyframes, track.uv):
            f.add(gtsam.Point2(uv), X(k))
        self.measurements[id(f)] = ([X(k) for k in track.keyframes], np.array(track.uv))
        return f

    def measurement_rows(self, factors):
        """(factor, keys, uv) for :func:`factors.smart_fej.smart_fej_system`."""
        return [(f, *self.measurements[id(f)]) for f in factors]

    def forget(self, factors):
        for f in factors:
            self.measurements.pop(id(f), None)

    def add_frame(self, k, feature_ids, uv_pixels, build=True):
        """Observations of keyframe k; returns [(track, old_factor_or_None)] of changed smart factors.

        ``build=False`` only collects the observations (a batch builds each factor once at the end).
        """
        if len(feature_ids) == 0:
            return []
        und = self.calib.normalize(uv_pixels) * [self.calib.fx, self.calib.fy] + [self.calib.cx, self.calib.cy]
        changed = []
        for fid, uv in zip(np.asarray(feature_ids).tolist(), und):
            tr = self.tracks.get(fid)
            if tr is None:
                tr = self.tracks[fid] = Track(fid)
            tr.keyframes.append(k)
            tr.uv.append(np.array(uv, dtype=float))
            if build and len(tr.keyframes) >= 2:
                old = tr.factor
                if old is not None and self.in_place:
                    # our own smoother holds its factors itself: extend the smart factor (gtsam
                    # retriangulates when its cameras change) instead of building a new one
                    old.add(gtsam.Point2(uv), X(k))
                    keys, pix = self.measurements[id(old)]
                    self.measurements[id(old)] = (keys + [X(k)], np.vstack([pix, uv]))
                    changed.append((tr, old))
                    continue
                tr.factor = self._make_factor(tr)
                changed.append((tr, old))
                if old is not None:
                    self.measurements.pop(id(old), None)
        return changed

    def absorbing(self, k):
        """The smart factors :meth:`absorb` would return for keyframe k (nothing changes)."""
        return [tr.factor for tr in self.tracks.values()
                if tr.keyframes and tr.keyframes[0] <= k and tr.factor is not None]

    def absorb(self, k):
        """Smart factors that see keyframe k leave with it; their tracks restart empty.

        Returns the absorbed factors.  Single observations pending a second view
        at k are dropped with k (they carry no information alone).
        """
        out = []
        for fid in list(self.tracks):
            tr = self.tracks[fid]
            if tr.keyframes and tr.keyframes[0] <= k:
                if tr.factor is not None:
                    out.append(tr.factor)
                    self.absorbed_factors += 1
                else:
                    self.single_view_tracks += 1
                del self.tracks[fid]
        return out

    def drop_keyframe(self, k):
        """Remove the observations at keyframes <= k from every track, before k leaves gtsam's window.

        This is the usual way to run gtsam's fixed-lag smoothers with smart
        factors (as in Kimera-VIO): a smart factor left for gtsam's batch
        smoother to marginalize becomes a dense linear factor over its track,
        and the smoother freezes the linearization point of every pose it
        touches (see :mod:`.baselines`).  The observations at k are discarded,
        never counted.  Returns [(track, old_factor_or_None)] of the
        tracks whose smart factor changed; ``tr.factor`` is None below two views.
        """
        changed = []
        for fid in list(self.tracks):
            tr = self.tracks[fid]
            if not tr.keyframes or tr.keyframes[0] > k:
                continue
            keep = [i for i, kf in enumerate(tr.keyframes) if kf > k]
            self.dropped_observations += len(tr.keyframes) - len(keep)
            tr.keyframes, tr.uv = [tr.keyframes[i] for i in keep], [tr.uv[i] for i in keep]
            old = tr.factor
            if old is not None:
                self.measurements.pop(id(old), None)
            tr.factor = self._make_factor(tr) if len(tr.keyframes) >= 2 else None
            if not tr.keyframes:
                del self.tracks[fid]
            if old is not None or tr.factor is not None:
                changed.append((tr, old))
        return changed

    def end_tracks(self, k_now):
        """Tracks not seen at keyframe k_now are finished; forget the single-view ones."""
        for fid in list(self.tracks):
            tr = self.tracks[fid]
            if tr.keyframes[-1] < k_now and tr.factor is None:
                self.single_view_tracks += 1
                del self.tracks[fid]

    def factors(self):
        return [tr.factor for tr in self.tracks.values() if tr.factor is not None]


def magnetic_factors(fit, opts, imu, gravity, k, t, T, prev=None):
    """:func:`factors.magnetic.keyframe_magnetic_factors` for keyframe k (time t, pose T) by
    ``opts.mag_samples``; ``prev = (kp, t_p, T_p, v_p, b_p)``, keyframe kp's time and estimates."""
    from factors.magnetic import keyframe_magnetic_factors
    samples = None
    if prev is not None and opts.mag_samples == "all":
        samples = (imu.deltas_at, prev[3], prev[4], gravity)
    return keyframe_magnetic_factors(fit, k, t, T, None if prev is None else prev[:3], samples)


def anchored(dataset, initial):
    """The same problem with the world origin moved to the initial position estimate.

    Estimation is equivariant to world translations, but gtsam's DLT
    triangulation works in homogeneous world coordinates and is not; working
    about the initial estimate makes every estimator exactly invariant to a
    translation of the world and keeps the triangulation well conditioned.
    World-frame errors (theta, dp, dv) do not change, so P0 stays as it is.
    Returns (dataset, initial, origin); add ``origin`` to output positions.
    """
    origin = np.asarray(initial.p_GI, dtype=float).copy()
    return dataset.transformed_world(np.eye(3), -origin), initial.transformed(np.eye(3), -origin), origin


def keyframe_schedule(dataset, t0, min_period_s=0.0):
    """Keyframe times and their observations: every camera frame from t0 on, or with
    ``min_period_s`` the first frame at least that long after the last keyframe (the frames
    in between are not used; the IMU is integrated across them)."""
    feats = dataset.features
    if feats.camera is not None and len(feats.camera) and np.any(np.asarray(feats.camera) != 0):
        keep = np.asarray(feats.camera) == 0
        feats = type(feats)(feats.t[keep], feats.camera[keep], feats.feature_id[keep], feats.uv[keep])
    all_times = np.asarray(dataset.frame_times, dtype=float)
    frames = feats.frames()
    if frames and len(all_times):
        ft = np.array([f[0] for f in frames])
        j = np.clip(np.searchsorted(all_times, ft), 1, max(len(all_times) - 1, 1))
        nearest = np.minimum(np.abs(all_times[j] - ft), np.abs(all_times[j - 1] - ft))
        bad = np.flatnonzero(nearest > 1e-6)
        if len(bad):
            raise DatasetError("features.csv", f"observations at t={ft[bad[0]]:.9f} match no camera frame "
                                               f"(frames.csv)")
    by_time = {round(float(t), 6): (ids, uv) for t, ids, uv in frames}
    times = all_times[all_times >= t0 - 1e-9]
    if len(times) == 0:
        raise DatasetError("features.csv", f"no camera frame at or after the initial time {t0:.9f}")
    if min_period_s > 0:
        kept, last = [], -np.inf
        for t in times:
            if t - last >= min_period_s - 1e-6:
                kept.append(t)
                last = t
        times = np.array(kept)
    empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    return [(float(t), *by_time.get(round(float(t), 6), empty)) for t in times]
