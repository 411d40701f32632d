"""``offline:batch``: every keyframe at once, every factor, GTSAM's Levenberg-Marquardt on the sparse graph.

Offline trajectory optimization, the full-batch counterpart of the fixed-lag
smoother (same factor stream, :mod:`.problem`):

* one ``CombinedImuFactor`` between consecutive keyframes, the joint initial
  prior on keyframe 0 (:func:`.baselines.initial_prior_factor`), and the
  zero-motion factors of the keyframes the fixed-lag smoother found static;
* one smart projection factor per track with **all** its observations (no
  window, so no track is split);
* the start is ``init_method``'s fixed-lag smoothed estimate
  (``estimate_smoothed``: every keyframe as it left the window);
* GTSAM's ``LevenbergMarquardtOptimizer`` on the whole graph, iterated until
  the relative decrease of the error falls below ``offline_rel_tol``, with a
  progress bar on long runs;
* marginal covariances from ``gtsam.Marginals`` at the optimum (the file's
  world-frame pose convention), or, where gtsam 4.3's Cholesky refuses the
  graph, the same blocks from a sparse LU (counted as
  ``marginals_sparse_fallback``);
* with ``magnetometer=true``, the world field M(k) at every keyframe with the
  smoother's magnetic factors (:mod:`factors.magnetic`, by ``mag_samples``),
  M(k) starting from the fit seen at the start pose.

Options (``--set``): ``offline_iterations`` (100), ``offline_rel_tol`` (1e-6),
``init_method`` (``smoother:invariant``); every ``smoother:*`` option also
applies (to the start and to the factors: thresholds, lag of the start).
"""
from __future__ import annotations

import sys

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, M, V, X

from factors.invariant_prior import pose_tangent_to_world
from factors.zero_velocity import body_velocity_factor, zero_motion_factor

from ..errors import ConfigError, DivergenceError
from ..estimators import RunConfig, RunResult, register, resolve_initial, run_method
from ..magnetic import field_fit_for
from . import rows_to_estimate
from .baselines import initial_prior_factor
from .problem import ImuStream, Options, TrackBook, anchored, imu_params, key_dim, keyframe_schedule, magnetic_factors

OFFLINE_DEFAULTS = {"offline_iterations": 100, "offline_rel_tol": 1e-6, "init_method": "smoother:invariant",
                    "offline_landmarks": "explicit"}
PROGRESS_KEYFRAMES = 300          # a progress bar from this many keyframes on
MARGINAL_CHUNK = 50


@register("offline", ["batch"])
class OfflineBatch:
    def __init__(self, variant):
        self.variant = variant

    def run(self, dataset, config):
        options = dict(config.options)
        own = {k: options.pop(k, v) for k, v in OFFLINE_DEFAULTS.items()}
        try:
            iterations, rel_tol = int(own["offline_iterations"]), float(own["offline_rel_tol"])
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad offline option value ({exc})") from None
        if not own["init_method"].startswith(("smoother:", "gtsam:")):
            raise ConfigError(f"init_method must be a smoother:* or gtsam:* method, got {own['init_method']!r}")
        initial = resolve_initial(dataset, config)
        start = run_method(own["init_method"], dataset, RunConfig(initial=initial, options=options))
        opts = Options.from_dict(options)
        if own["offline_landmarks"] not in ("smart", "explicit"):
            raise ConfigError(f"offline_landmarks must be smart or explicit, got {own['offline_landmarks']!r}")
        graph, values, times, fit = build_graph(dataset, initial, opts, start, own["offline_landmarks"])
        result, info = optimize(graph, values, iterations, rel_tol, progress=len(times) >= PROGRESS_KEYFRAMES)
        estimate, fallback = to_estimate(graph, result, times, anchored(dataset, initial)[2])
        info.update(marginals_sparse_fallback=int(fallback), start_method=own["init_method"],
                    start_real_time_factor=start.info.get("real_time_factor"), keyframes=len(times), factors=graph.size(),
                    static_keyframes=len(start.info.get("static_keyframes", [])), **(fit.counters if fit else {}))
        return RunResult(estimate, {"counters": info, "options": {**own, **options}},
                         extra={"estimate_start": start.extra.get("estimate_smoothed", start.estimate)})


def build_graph(dataset, initial, opts, start, landmarks="smart"):
    """The full factor graph, the start values, the keyframe times and the array fit (None without the
    magnetometer), in the smoother's anchored world."""
    ds, init, origin = anchored(dataset, initial)
    fit = field_fit_for(ds, "offline:batch with magnetometer=true", how="--mag-scene") if opts.magnetometer else None
    schedule = keyframe_schedule(ds, init.t, opts.keyframe_period_s)
    times = np.array([s[0] for s in schedule])
    est = start.extra.get("estimate_smoothed", start.estimate)
    index = {round(float(t), 6): i for i, t in enumerate(est.t)}
    rows = [index.get(round(float(t), 6)) for t in times]
    if any(r is None for r in rows):
        raise DivergenceError("offline:batch: the start estimate lacks keyframes (did the fixed-lag start stop early?)")
    values = gtsam.Values()
    for k, r in enumerate(rows):
        R = gtsam.Rot3.Quaternion(est.q_GI[r][3], *est.q_GI[r][:3])
        values.insert(X(k), gtsam.Pose3(R, np.asarray(est.p_GI[r]) - origin))
        values.insert(V(k), np.asarray(est.v_GI[r], dtype=float))
        values.insert(B(k), gtsam.imuBias.ConstantBias(np.asarray(est.ba[r]), np.asarray(est.bg[r])))
    graph = gtsam.NonlinearFactorGraph()
    imu = ImuStream(ds.imu, imu_params(ds.calibration), opts.max_imu_gap_s)
    prior, _ = initial_prior_factor(init)
    graph.add(prior)
    if fit is not None:
        # M(k) from the fit at the start poses; the magnetic factors of every interval
        for k in range(len(times)):
            prev = None if k == 0 else (k - 1, times[k - 1], values.atPose3(X(k - 1)), values.atVector(V(k - 1)),
                                        values.atConstantBias(B(k - 1)))
            M_k, added = magnetic_factors(fit, opts, imu, ds.calibration.gravity, k, times[k],
                                          values.atPose3(X(k)), prev)
            values.insert(M(k), M_k)
            for _, f in added:
                graph.add(f)
    for k in range(1, len(times)):
        pim = imu.preintegrate(times[k - 1], times[k], values.atConstantBias(B(k - 1)))
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
    z = opts.zupt
    for k in start.info.get("static_keyframes", []):
        dt = times[k] - times[k - 1]
        graph.add(zero_motion_factor(X(k - 1), X(k), z.zupt_vibration_gyro * dt, z.zupt_velocity_sigma * dt))
        graph.add(body_velocity_factor(X(k), V(k), z.zupt_velocity_sigma))
    book = TrackBook(ds.calibration, opts)
    for k, (_, ids, uv) in enumerate(schedule):
        book.add_frame(k, ids, uv, build=False)
    tracks = [tr for tr in book.tracks.values() if len(tr.keyframes) >= 2]
    if landmarks == "smart":
        for tr in tracks:
            graph.add(book._make_factor(tr))
    else:
        add_landmarks(graph, values, tracks, book, opts)
    return graph, values, times, fit


def add_landmarks(graph, values, tracks, book, opts):
    """Landmarks as variables L(j), one projection factor per view (Huber at ``outlier_px``).

    Each landmark starts at its multi-view triangulation from the start poses; tracks
    of fewer than three views, or whose point fails (behind a camera, farther than
    ``landmark_distance``), are left out.
    """
    from gtsam.symbol_shorthand import L

    from ..ekf.update import camera_poses, triangulate
    tracks = [tr for tr in tracks if len(tr.keyframes) >= 3]
    if not tracks:
        return
    calib = book.calib
    T_IC = np.asarray(calib.T_IC, dtype=float)
    counts = np.array([len(tr.keyframes) for tr in tracks])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    kf = np.concatenate([tr.keyframes for tr in tracks])
    uv = np.concatenate([np.asarray(tr.uv) for tr in tracks])
    poses = {k: values.atPose3(X(int(k))) for k in np.unique(kf)}
    R = np.array([poses[k].rotation().matrix() for k in kf])
    p = np.array([poses[k].translation() for k in kf])
    R_GC, p_GC = camera_poses(R, p, T_IC)
    xy = (uv - [calib.cx, calib.cy]) / [calib.fx, calib.fy]
    p_f, _, _, converged, depth = triangulate(R_GC, p_GC, xy, starts)
    owner = np.repeat(np.arange(len(tracks)), counts)
    ok = converged & np.isfinite(p_f).all(axis=1)
    ok &= np.minimum.reduceat(np.nan_to_num(depth, nan=-1.0), starts) > 0.05
    ok &= np.linalg.norm(p_f - p_GC[starts], axis=1) < opts.landmark_distance
    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(opts.outlier_px) / float(calib.pixel_noise_px))
    noise = gtsam.noiseModel.Robust.Create(huber, book.noise)
    for j in np.flatnonzero(ok):
        values.insert(L(int(j)), p_f[j])
    for i in np.flatnonzero(ok[owner]):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv[i], noise, X(int(kf[i])), L(int(owner[i])), book.K,
                                                       book.body_P_sensor))


def optimize(graph, values, iterations, rel_tol, progress=False):
    """Levenberg-Marquardt to convergence; (result, counters)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(1)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    error0 = error = graph.error(values)
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=iterations, desc="offline:batch", unit="it", file=sys.stderr, leave=False,
                       disable=not sys.stderr.isatty())
        except ImportError:
            bar = None
    done = 0
    try:
        for done in range(1, iterations + 1):
            optimizer.iterate()
            new = optimizer.error()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(error=f"{new:.4g}")
            if error - new <= rel_tol * error:
                error = min(error, new)
                break
            error = new
    finally:
        if bar is not None:
            bar.close()
    return optimizer.values(), {"iterations": done, "initial_error": float(error0), "final_error": float(error),
                                "lambda": float(optimizer.lambda_())}


def to_estimate(graph, values, times, origin):
    """(estimate, fallback): rows with marginal pose covariances in the file's world-frame convention.

    gtsam.Marginals first; where gtsam 4.3's Cholesky refuses the graph (its pivot test, as
    for iSAM2: :mod:`.baselines`), the same marginals from a sparse LU of the Jacobi-scaled
    information matrix (:func:`sparse_pose_covariances`).
    """
    keys = [X(k) for k in range(len(times))]
    try:
        return _rows(gtsam_pose_covariances(graph, values, keys), values, times, origin), False
    except RuntimeError:
        return _rows(sparse_pose_covariances(graph, values, keys), values, times, origin), True


def _rows(covs, values, times, origin):
    rows = []
    for k, t in enumerate(times):
        T, v, b = values.atPose3(X(k)), values.atVector(V(k)), values.atConstantBias(B(k))
        M = pose_tangent_to_world(T.rotation().matrix())
        rows.append((float(t), T.translation() + origin, T.rotation().toQuaternion(), v, b.gyroscope(),
                     b.accelerometer(), M @ covs[X(k)] @ M.T))
    return rows_to_estimate(rows)


def gtsam_pose_covariances(graph, values, keys):
    """{key: 6x6 marginal covariance} from gtsam.Marginals (RuntimeError where it refuses the graph)."""
    marginals = gtsam.Marginals(graph, values)
    covs = {}
    # one joint marginal per chunk of keyframes: a query per key walks the Bayes tree each time
    # (0.4 s apiece on 20 s of the circle), a chunk of 50 costs about the same as one key
    for a in range(0, len(keys), MARGINAL_CHUNK):
        chunk = keys[a:a + MARGINAL_CHUNK]
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector(chunk))
        covs.update({key: joint.at(key, key) for key in chunk})
    return covs


def sparse_pose_covariances(graph, values, keys):
    """{key: 6x6 marginal covariance}: blocks of the inverse information matrix A^T A, by a sparse LU.

    The columns of gtsam's sparse Jacobian follow the sorted keys; the matrix is scaled to a unit
    diagonal first (the window mixes information of 1e10 and 1), so that the LU's rounding is relative
    to each variable's own scale.
    """
    import scipy.sparse
    import scipy.sparse.linalg
    gfg = graph.linearize(values)
    order = sorted(gfg.keys())
    dims = [key_dim(k) for k in order]
    offset = dict(zip(order, np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(int)))
    n = int(sum(dims))
    i, j, v = gfg.sparseJacobian_()
    a = j <= n                                         # the last column is b
    A = scipy.sparse.csr_matrix((v[a], (i[a].astype(int) - 1, j[a].astype(int) - 1)), shape=(int(i.max()), n))
    H = (A.T @ A).tocsc()
    d = 1.0 / np.sqrt(H.diagonal())
    lu = scipy.sparse.linalg.splu((scipy.sparse.diags(d) @ H @ scipy.sparse.diags(d)).tocsc())
    covs = {}
    for c in range(0, len(keys), MARGINAL_CHUNK):
        chunk = keys[c:c + MARGINAL_CHUNK]
        cols = np.concatenate([offset[k] + np.arange(6) for k in chunk])
        E = np.zeros((n, len(cols)))
        E[cols, np.arange(len(cols))] = d[cols]
        Y = d[:, None] * lu.solve(E)                   # columns of H^-1
        for m, k in enumerate(chunk):
            blk = Y[offset[k] + np.arange(6)][:, 6 * m:6 * m + 6]
            covs[k] = 0.5 * (blk + blk.T)
    return covs
