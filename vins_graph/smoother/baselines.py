"""GTSAM's own fixed-lag smoothers on vins-graph's factor stream.

``gtsam:batch`` is ``BatchFixedLagSmoother`` (LM over the window; in 4.3 its
marginal factors are LinearContainerFactors and enforceConsistency is on),
``gtsam:isam2`` is ``IncrementalFixedLagSmoother`` (relinearizeSkip = 1).
Both get the factors of ``smoother:*``: the same joint initial prior (a
LinearContainerFactor at x0 with the full P0), the same IMU factors and the
same smart factors (:class:`.problem.TrackBook`) and, with ``magnetometer=true``,
the same field variables and magnetic factors (:mod:`factors.magnetic`), with one difference, the
usual practice with gtsam's smoothers (as in Kimera-VIO): before a keyframe
leaves the window its observations are taken out of every smart factor
(:meth:`.problem.TrackBook.drop_keyframe`), so that gtsam marginalizes only the
IMU chain and the prior.  Left to gtsam, a smart factor on the leaving pose
becomes a dense linear factor over every pose of its track, and the batch
smoother (enforceConsistency, fixed on in 4.3) freezes the linearization point
of every variable such a factor touches; with tracks spanning the window,
every new pose is frozen right after its first optimization and the smart
factors are relinearized at stale poses from then on.  At lag 10 on the 30 s
circle the runs diverged (ATE > 100 deg); ``--set drop_leaving_views=0``
restores gtsam's own marginalization, which does better with long lags on
EuRoC (lag 30: 0.037 m against 0.115 m with the views dropped).

A smart factor that changes is replaced (removed by index, re-added), as gtsam
cannot see a factor change in place.  The key timestamps are the keyframe
times and the lag in seconds, ``(lag - 0.5) * frame period``, keeps the same
number of keyframes as ``smoother:*``.

gtsam 4.3's Cholesky tests every pivot of a frontal block against that
variable's own diagonal, R_ii^2 >= 2^-24 A_ii (a scale-free test: rescaling the
variables does not change it), and throws "indeterminate linear system" below.
On the simulated circle the pivots that fail are the keyframe positions: an
IMU factor over 0.1 s pins a position to its neighbour's within ~30 um
(A_ii ~ 1.5e9), while the window knows a position in absolute terms only to a
few centimetres (its weak directions: velocity and scale), so the last pivot
is R_ii^2 / A_ii ~ (30 um / 4 cm)^2 ~ 4e-7 in the best (oldest-first) order
and below the bound in gtsam's.  The bias random walk is not the cause (ten
or a hundred times larger walks still fail), nor the gauge (a 1 mm / 1 mrad
prior on it only delays the failure from 3.4 s to 4.7 s).  ``gtsam:batch``
keeps a fixed LM damping ``lm_lambda * I``, which bounds those ratios and
leaves the optimum unchanged; ``gtsam:isam2`` has no damping and stops on the
simulated circle.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, M, V, X

from factors.invariant_prior import pose_tangent_to_world

from .modes import StdMode, initial_information, nullspace_gtsam
from .problem import (ImuStream, TrackBook, anchored, imu_params, key_dim, keyframe_keys, keyframe_schedule,
                      magnetic_factors)


def initial_prior_factor(initial, nullspace_free=False):
    """LinearContainerFactor on (X0, V0, B0) with information (J P0 J^T)^-1 at the initial estimate.

    ``nullspace_free`` projects the information onto the complement of the
    four unobservable directions (the nullspace test).
    """
    x0 = gtsam.Values()
    x0.insert(X(0), gtsam.Pose3(gtsam.Rot3(initial.R_GI), initial.p_GI))
    x0.insert(V(0), np.asarray(initial.v_GI, dtype=float))
    x0.insert(B(0), gtsam.imuBias.ConstantBias(initial.ba, initial.bg))
    info = initial_information(StdMode(), initial, keyframe_keys(0), x0, nullspace_free)
    w, U = np.linalg.eigh(0.5 * (info + info.T))
    keep = w > 1e-12 * w.max()
    A = np.sqrt(w[keep])[:, None] * U[:, keep].T                    # A^T A = information
    jf = gtsam.JacobianFactor(X(0), A[:, 0:6], V(0), A[:, 6:9], B(0), A[:, 9:15], np.zeros(A.shape[0]),
                              gtsam.noiseModel.Unit.Create(A.shape[0]))
    return gtsam.LinearContainerFactor(jf, x0), x0


class GtsamFixedLag:
    def __init__(self, dataset, initial, variant, opts):
        self.variant, self.opts = variant, opts
        self.ds, self.initial, self.origin = anchored(dataset, initial)
        dataset, initial = self.ds, self.initial
        calib = dataset.calibration
        self.imu = ImuStream(dataset.imu, imu_params(calib), opts.max_imu_gap_s)
        self.tracks = TrackBook(calib, opts)
        self.schedule = keyframe_schedule(dataset, initial.t, self.opts.keyframe_period_s)
        self.opts = opts = opts.resolved(self.schedule)
        times = np.array([s[0] for s in self.schedule])
        period = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
        self.lag_s = (opts.lag - 0.5) * period
        if variant == "batch":
            lm = gtsam.LevenbergMarquardtParams()
            lm.setMaxIterations(opts.lm_iterations)
            # The batch smoother's own LM damps with lambda * I and lowers lambda down to 1e-10 after
            # every accepted step; gtsam 4.3's Cholesky then rejects the window (its pivot test,
            # R_ii^2 >= 2^-24 A_ii, fails on positions the IMU pins to tens of micrometres: module
            # notes).  A fixed lambda keeps every damped solve within it.
            lm.setlambdaInitial(float(opts.lm_lambda))
            lm.setlambdaFactor(1.0)
            lm.setlambdaUpperBound(float(opts.lm_lambda))
            self.smoother = gtsam.BatchFixedLagSmoother(self.lag_s, lm)
        else:
            p = gtsam.ISAM2Params()
            p.relinearizeSkip = 1
            p.setRelinearizeThreshold(opts.relinearize_threshold)
            self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, p)
        self.counters = dict(gtsam_exceptions=0, iterations=0)
        self.mag_fit = None
        if opts.magnetometer:
            from ..magnetic import field_fit_for
            self.mag_fit = field_fit_for(dataset, f"gtsam:{variant} with magnetometer=true", how="--mag-scene")
            self.counters.update(self.mag_fit.counters)
        self.timing = dict(build=[], optimize=[], marginalize=[])
        self.online, self.smoothed = [], {}
        self.window: list[int] = []
        self.times = {}
        self.estimate = gtsam.Values()
        self._cov_cache = None            # (estimate, keys, inverse window Hessian)

    def _kf_keys(self, k):
        return keyframe_keys(k, magnetometer=self.mag_fit is not None)

    def _graph(self):
        graph = gtsam.NonlinearFactorGraph()
        factors = self.smoother.getFactors()
        for i in range(factors.size()):
            if factors.exists(i):
                graph.add(factors.at(i))
        return graph

    @staticmethod
    def _hessian(graph, est, keys):
        order = gtsam.Ordering()
        for key in keys:
            order.push_back(key)
        H, _ = graph.linearize(est).hessian(order)
        return H

    def nullspace_energy(self):
        """n^T H n / (n^T n lambda_max(H)) for x, y, z, yaw, H of gtsam's window at its estimate.

        The marginal LinearContainerFactors keep their frozen Jacobians; every
        other factor is linearized at the estimate, as gtsam's LM does.
        """
        est = self.smoother.calculateEstimate()
        keys = [key for k in self.window for key in self._kf_keys(k)]
        H = self._hessian(self._graph(), est, keys)
        N = nullspace_gtsam(est, keys)
        lam = np.linalg.eigvalsh(H)[-1]
        return np.array([n @ H @ n / (n @ n * lam) for n in N.T])

    def _factor_indices(self):
        """id(factor) -> slot in the smoother's graph (pybind returns our own wrapper objects)."""
        graph = self.smoother.getFactors()
        return {id(graph.at(i)): i for i in range(graph.size()) if graph.exists(i)}

    def _row(self, k, est, cov):
        T, v, b = est.atPose3(X(k)), est.atVector(V(k)), est.atConstantBias(B(k))
        to_world = pose_tangent_to_world(T.rotation().matrix())
        return (self.times[k], T.translation() + self.origin, T.rotation().toQuaternion(), v, b.gyroscope(),
                b.accelerometer(), to_world @ cov @ to_world.T)

    def _covariance(self, k, est):
        """Marginal covariance of X(k) in gtsam's Pose3 tangent.

        For ``batch`` it is the X(k) block of the inverse of the window's dense
        Hessian at ``est`` (what gtsam.Marginals computes, but gtsam's Cholesky
        rejects this window as ill-conditioned, see the module notes; a dense
        inverse of a 150 x 150 matrix with condition number ~1e9 is accurate).
        """
        try:
            if self.variant == "isam2":
                return self.smoother.marginalCovariance(X(k))
            keys = [key for j in self.window if est.exists(X(j)) for key in self._kf_keys(j)]
            cached = self._cov_cache
            # the graph only changes in update(), which also replaces the estimate object
            if cached is None or cached[0] is not est or cached[1] != keys:
                cached = self._cov_cache = (est, keys, np.linalg.inv(self._hessian(self._graph(), est, keys)))
            i = sum(key_dim(key) for key in keys[:keys.index(X(k))])
            return cached[2][i:i + 6, i:i + 6]
        except (RuntimeError, np.linalg.LinAlgError):
            self.counters["gtsam_exceptions"] += 1
            return np.full((6, 6), np.nan)

    def run(self):
        for k, (t, ids, uv) in enumerate(self.schedule):
            t0 = time.perf_counter()
            new, theta, stamps, remove = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, []
            if k == 0:
                prior, x0 = initial_prior_factor(self.initial, self.opts.nullspace_free_prior)
                new.add(prior)
                theta = x0
            else:
                kp = self.window[-1]
                T, v, b = (self.estimate.atPose3(X(kp)), self.estimate.atVector(V(kp)),
                           self.estimate.atConstantBias(B(kp)))
                pim = self.imu.preintegrate(self.times[kp], t, b)
                nav = pim.predict(gtsam.NavState(T, v), b)
                theta.insert(X(k), nav.pose())
                theta.insert(V(k), nav.velocity())
                theta.insert(B(k), b)
                new.add(gtsam.CombinedImuFactor(X(kp), V(kp), X(k), V(k), B(kp), B(k), pim))
            if self.mag_fit is not None:
                # the world field M(k) with the magnetic factors from kp (gtsam marginalizes them
                # with the keyframes they touch)
                prev = None if k == 0 else (kp, self.times[kp], self.estimate.atPose3(X(kp)),
                                            self.estimate.atVector(V(kp)), self.estimate.atConstantBias(B(kp)))
                M_k, added = magnetic_factors(self.mag_fit, self.opts, self.imu, self.ds.calibration.gravity, k, t,
                                              theta.atPose3(X(k)), prev)
                theta.insert(M(k), M_k)
                for _, f in added:
                    new.add(f)
            for key in self._kf_keys(k):
                stamps[key] = t
            self.window.append(k)
            self.times[k] = t
            leaving = self.window[0] if len(self.window) > self.opts.lag else None
            # track -> (track, its factor in gtsam's graph or None); a track can change twice here
            touched = {}
            drop = leaving is not None and self.opts.drop_leaving_views
            for tr, old in (self.tracks.drop_keyframe(leaving) if drop else []) + \
                    self.tracks.add_frame(k, ids, uv):
                touched.setdefault(id(tr), (tr, old))
            slots = self._factor_indices() if any(old is not None for _, old in touched.values()) else {}
            for tr, old in touched.values():
                if old is not None:
                    if id(old) not in slots:
                        raise RuntimeError("a replaced smart factor is missing from gtsam's graph")
                    remove.append(slots[id(old)])
                if tr.factor is not None:
                    new.add(tr.factor)
            self.tracks.end_tracks(k)
            if leaving is not None:
                self.smoothed[leaving] = self._row(leaving, self.estimate, self._covariance(leaving, self.estimate))
            t1 = time.perf_counter()
            try:
                self.smoother.update(new, theta, stamps, remove)
            except RuntimeError as exc:
                self.counters["gtsam_exceptions"] += 1
                from ..errors import DivergenceError
                words = " ".join(str(exc).split())
                brief = words.split(" Thrown when")[0]          # gtsam appends a long explanation
                raise DivergenceError(f"gtsam:{self.variant} failed at keyframe {k} (t={t:.3f} s): {brief}") from None
            self.estimate = self.smoother.calculateEstimate()
            t2 = time.perf_counter()
            if leaving is not None:
                if not self.opts.drop_leaving_views:        # gtsam has marginalized them
                    self.tracks.forget(self.tracks.absorb(leaving))
                self.window.pop(0)
            self.online.append(self._row(k, self.estimate, self._covariance(k, self.estimate)))
            t3 = time.perf_counter()
            self.timing["build"].append(t1 - t0)
            self.timing["optimize"].append(t2 - t1)
            self.timing["marginalize"].append(t3 - t2)
        for k in self.window:
            self.smoothed[k] = self._row(k, self.estimate, self._covariance(k, self.estimate))
        self.counters["dropped_observations"] = self.tracks.dropped_observations
        return self
