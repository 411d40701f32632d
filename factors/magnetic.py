"""Magnetic factors: the world field M(k) at each keyframe, seen by the array and carried along the path.

``M(k)`` is a 3-vector variable (world frame, microtesla).  Every factor here is a
``gtsam.CustomFactor`` with analytic Jacobians under Pose3's body-side
retraction (``R Exp(w)``, ``p + R rho``, tangent order (w, rho)); the tests
check them against numerical derivatives through gtsam's own ``retract``.

Two ways to use the array (the smoother's option ``mag_samples``):

* ``all`` (default): :func:`mag_interval_factor` puts every array sample of a
  keyframe interval, and the field's change along it, into one factor on
  (X(k), V(k), M(k), M(k+1)); the first keyframe has a field factor.  The
  samples between keyframes carry the velocity: ``dB/dt = R G R^T v``.
* ``keyframes``: the fit at each keyframe only (10 Hz of the array's 100 Hz),
  a field factor each and the gradient factor between them (below).  On the
  60 s circle (seed 1, dipoles) it left ``smoother:invariant`` at 0.121 m
  against 0.054 m with every sample and ``mvins:ri``'s 0.057 m.

``mag_field_factor(X(k), M(k), z, cov)``: the array's fitted body field,
``r = R_k^T M_k - z``, so ``dr/dw = [R^T M]x``, ``dr/drho = 0``, ``dr/dM = R^T``.

``mag_gradient_factor(X(k), M(k), X(k+1), M(k+1), G_k, G_k1, cov)``: the field
change along the path, eq. (12) integrated by the trapezoid rule,

    r = R_k^T [(M_k+1 - M_k) - 1/2 (R_k G_k R_k^T + R_k+1 G_k+1 R_k+1^T)(p_k+1 - p_k)]

with ``G`` the body gradients of the two keyframes.  Written in body frame k,
it is unchanged by a rotation of the world about gravity and a translation, at
any linearization point.  With ``a = R_k^T dM``, ``b = R_k^T dp``,
``S = R_k^T R_k+1`` and ``c = R_k+1^T dp``, ``r = a - G_k b / 2 - S G_k+1 c / 2`` and

    dr/dw_k    = [a]x - G_k [b]x / 2 - [S G_k+1 c]x / 2
    dr/drho_k  = (G_k + S G_k+1 S^T) / 2
    dr/dw_k+1  = S ([G_k+1 c]x - G_k+1 [c]x) / 2
    dr/drho_k+1 = -(G_k S + S G_k+1) / 2
    dr/dM_k = -R_k^T,   dr/dM_k+1 = R_k^T

:func:`gradient_factor_covariance` gives its noise from the fits' gradient
covariances along the keyframes' displacement, each fit counted once per
factor as if held over the interval.
"""
import gtsam
import numpy as np

from .zero_velocity import body_vector_factor
from vins_graph.io.mag import gradient_design
from vins_graph.lie import SO3


def mag_field_factor(pose_key, field_key, z_I, cov):
    """The fitted body field ``z_I`` (3,) with its 3x3 covariance."""
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    return body_vector_factor(noise, pose_key, field_key, z_I)


def mag_gradient_residual(R0, p0, M0, R1, p1, M1, G0, G1, jacobians=False):
    """The gradient factor's residual (and its six 3x3 Jacobian blocks: w0, rho0, M0, w1, rho1, M1)."""
    dM, dp = M1 - M0, p1 - p0
    a, b = R0.T @ dM, R0.T @ dp
    S = R0.T @ R1
    c = R1.T @ dp
    SGc = S @ G1 @ c
    r = a - 0.5 * G0 @ b - 0.5 * SGc
    if not jacobians:
        return r
    J_w0 = SO3.hat(a) - 0.5 * G0 @ SO3.hat(b) - 0.5 * SO3.hat(SGc)
    J_r0 = 0.5 * (G0 + S @ G1 @ S.T)
    J_w1 = 0.5 * S @ (SO3.hat(G1 @ c) - G1 @ SO3.hat(c))
    J_r1 = -0.5 * (G0 @ S + S @ G1)
    return r, (J_w0, J_r0, -R0.T, J_w1, J_r1, R0.T)


def mag_gradient_factor(pose0, field0, pose1, field1, G0, G1, cov):
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    G0, G1 = np.asarray(G0, dtype=float), np.asarray(G1, dtype=float)

    def error(this, values, jacobians):
        T0, T1 = values.atPose3(pose0), values.atPose3(pose1)
        args = (T0.rotation().matrix(), T0.translation(), values.atVector(field0),
                T1.rotation().matrix(), T1.translation(), values.atVector(field1), G0, G1)
        if jacobians is None:
            return mag_gradient_residual(*args)
        r, (J_w0, J_r0, J_M0, J_w1, J_r1, J_M1) = mag_gradient_residual(*args, jacobians=True)
        jacobians[0] = np.hstack([J_w0, J_r0])
        jacobians[1] = J_M0
        jacobians[2] = np.hstack([J_w1, J_r1])
        jacobians[3] = J_M1
        return r

    return gtsam.CustomFactor(noise, [pose0, field0, pose1, field1], error)


def gradient_factor_covariance(R0, R1, dp_G, C_g0, C_g1, floor_uT=1e-4):
    """Covariance of the gradient factor's residual from the two fits' gradient noise (5x5 each).

    ``r`` holds ``-1/2 (D(b) g0 + S D(c) g1)`` with ``b = R0^T dp``, ``c = R1^T dp`` and ``D`` the
    array model's design block.  Each keyframe's fit enters the factors on both its sides, so the
    factors are not independent; counting one gradient noise per factor, as if held over the
    interval (``g0 = g1``, covariance the mean of the two), gives the summed field change its
    right long-run variance, as the filter does (:mod:`vins_graph.magnav.filter`).  A small floor
    keeps it positive definite at rest."""
    b, c = R0.T @ dp_G, R1.T @ dp_G
    S = R0.T @ R1
    D = 0.5 * (gradient_design(b)[:, 3:] + S @ gradient_design(c)[:, 3:])
    return D @ (0.5 * (C_g0 + C_g1)) @ D.T + floor_uT ** 2 * np.eye(3)


def keyframe_magnetic_factors(fit, k, t, T, prev=None, samples=None):
    """What keyframe k (time t, pose T) adds: M(k)'s start value R z and its factors.

    ``fit`` is the array's :class:`vins_graph.magnetic.FieldFit`; ``prev = (kp, t_p, T_p)`` the
    keyframe before (None at the first).  With ``samples = (deltas, v_p, b_p, g_G)`` (``deltas`` the
    IMU stream's :meth:`deltas_at`, kp's velocity and bias estimates, gravity) every array sample
    after kp's time enters through one :func:`mag_interval_factor` on (X(kp), V(kp), M(kp), M(k)),
    and only the first keyframe gets a field factor of its own.  Without, the keyframe rule: a
    field factor at every keyframe and the trapezoid gradient factor from kp.

    Returns (M_start, [(oldest keyframe, factor), ...]), the oldest keyframe being where a fixed-lag
    window absorbs the factor.
    """
    from gtsam.symbol_shorthand import M, V, X
    z, G, C = fit.at(t)
    R = T.rotation().matrix()
    added = []
    if prev is None or samples is None:
        added.append((k, mag_field_factor(X(k), M(k), z, C[:3, :3])))
    if prev is not None:
        kp, t_p, T_p = prev
        if samples is not None:
            deltas, v_p, b_p, g_G = samples
            L, b = interval_information(fit, t_p, t, T_p.rotation().matrix(), v_p, b_p, g_G, deltas)
            added.append((kp, mag_interval_factor(X(kp), V(kp), M(kp), M(k), L, b, g_G)))
        else:
            _, Gp, Cp = fit.at(t_p)
            cov = gradient_factor_covariance(T_p.rotation().matrix(), R, T.translation() - T_p.translation(),
                                             Cp[3:, 3:], C[3:, 3:])
            added.append((kp, mag_gradient_factor(X(kp), M(kp), X(k), M(k), Gp, G, cov)))
    return R @ z, added


MAX_NODES = 128     # samples per interval factor: its cost grows as the cube of their number


def interval_information(fit, t_p, t, R_p, v_p, b_p, g_G, deltas, eps=1e-9, max_nodes=MAX_NODES):
    """:func:`whitened_information` of the interval (t_p, t]: nodes at t_p, every fit sample after it
    and t (a sample or interpolated), the IMU deltas from t_p at each.

    An interval longer than ``max_nodes`` samples (a keyframe period of more than a second at
    100 Hz, or frames missing) keeps ``max_nodes`` of them, evenly spread and the last included:
    Sigma is dense over the samples, so one of 10 s would take seconds and gigabytes."""
    from vins_graph.errors import DivergenceError
    i0 = int(np.searchsorted(fit.t, t_p + eps, side="left"))
    i1 = int(np.searchsorted(fit.t, t + eps, side="right"))
    inside = np.arange(i0, i1)
    if len(inside) > max_nodes:
        inside = inside[np.unique(np.round(np.linspace(len(inside) - 1, 0, max_nodes)).astype(int))]
    ends = [t_p] + ([] if len(inside) and abs(fit.t[inside[-1]] - t) <= eps else [t])   # not samples
    at_ends = [fit.at(te) for te in ends]
    z, G, C = (np.concatenate([at_ends[0][j][None], x[inside]] + [e[j][None] for e in at_ends[1:]])
               for j, x in enumerate((fit.B_I, fit.G_I, fit.cov)))
    node_t = np.r_[t_p, fit.t[inside], ends[1:]]
    measured = np.r_[False, np.ones(len(inside), dtype=bool), np.zeros(len(ends) - 1, dtype=bool)]
    dR, dp = deltas(node_t, b_p)
    W, y, Sigma = interval_model(node_t - t_p, dR, dp, z, G, C, measured, R_p.T @ np.asarray(v_p, dtype=float),
                                 R_p.T @ np.asarray(g_G, dtype=float))
    try:
        return whitened_information(W, y, Sigma)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise DivergenceError(f"the magnetometer samples of {t_p:.6f}..{t:.6f} s have no usable noise model "
                              f"({e}): the state estimate is not finite or far out of range") from None


# ---------------------------------------------------------------- every array sample of an interval
def interval_model(tau, dR, dp, z, G, C, measured, u, gamma, floor_uT=1e-4):
    """The array samples of one keyframe interval as a linear model ``y = W theta + e``, e ~ N(0, Sigma).

    The interval runs from keyframe k (tau = 0) to keyframe k+1; its nodes are k's time, every
    array sample after it, and k+1's time.  Per node i: ``tau`` (N,), the IMU's preintegrated
    ``dR`` (N, 3, 3) and ``dp`` (N, 3) from keyframe k, the fit's body field ``z`` (N, 3), gradient
    ``G`` (N, 3, 3) and 8x8 covariance ``C``; ``measured`` (N,) marks the nodes whose field is a
    row (the samples after k's time).  ``u``, ``gamma``: the current R_k^T v_k and R_k^T g, for the
    noise model's displacements only.

    ``theta = (R_k^T M_k, R_k^T v_k, R_k^T g, R_k^T M_k+1)``.  In body frame k the sample at tau_i
    is at ``d(tau) = u tau + gamma tau^2/2 + dp(tau)`` and sees ``dR_i^T f_i`` with ``f`` the field
    there.  Eq. (12) integrated node to node by the trapezoid rule with each node's own gradient,
    ``f_s = f_s-1 + (Gt_s-1 + Gt_s)/2 (d_s - d_s-1)``, ``Gt_i = dR_i G_i dR_i^T``, is linear in
    theta: ``f_s = m + A_s u + B_s gamma + c_s``.  Rows: each measured node ``dR_s z_s - c_s =
    m + A_s u + B_s gamma`` (noise the fit's field noise rotated, minus the integrated gradient
    noise), and the field at k+1, ``0 = m + A_N u + B_N gamma + c_N - m1`` (noise the integrated
    gradient noise).  Every node's 8 fit errors (field and gradient, correlated) are independent
    of the other nodes', as the filter's input noise is; a floor keeps Sigma positive definite.
    """
    n = len(tau)
    Gt = dR @ G @ np.swapaxes(dR, 1, 2)
    h = np.diff(tau)
    h2 = 0.5 * np.diff(tau ** 2)
    ddp = np.diff(dp, axis=0)
    Gbar = 0.5 * (Gt[:-1] + Gt[1:])                              # per segment
    A = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(Gbar * h[:, None, None], axis=0)])
    B = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(Gbar * h2[:, None, None], axis=0)])
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(np.einsum("sij,sj->si", Gbar, ddp), axis=0)])
    # d f_s / d(node i's 8 fit errors): the gradient part, through the segments on either side of i
    seg_d = u[None] * h[:, None] + gamma[None] * h2[:, None] + ddp            # (N-1, 3) body-k displacement
    dGd = np.zeros((n - 1, 2, 3, 5))                                          # segment s, its end (0: s-1, 1: s)
    for e, node in ((0, slice(0, n - 1)), (1, slice(1, n))):
        body = np.einsum("sji,sj->si", dR[node], seg_d)                       # dR_i^T d: in node i's body frame
        dGd[:, e] = 0.5 * dR[node] @ gradient_design(body).reshape(n - 1, 3, 8)[:, :, 3:]
    dF = np.zeros((n, 3, n, 8))                                               # d f_s / d noise_i
    for s in range(1, n):
        dF[s] = dF[s - 1]
        dF[s, :, s - 1, 3:] += dGd[s - 1, 0]
        dF[s, :, s, 3:] += dGd[s - 1, 1]
    rows = np.flatnonzero(measured)
    m = len(rows)
    W = np.zeros((3 * m + 3, 12))
    y = np.zeros(3 * m + 3)
    E = np.zeros((3 * m + 3, n, 8))                                           # rows' error / node noise
    for q, s in enumerate(rows):
        sl = slice(3 * q, 3 * q + 3)
        W[sl, :3], W[sl, 3:6], W[sl, 6:9] = np.eye(3), A[s], B[s]
        y[sl] = dR[s] @ z[s] - c[s]
        E[sl] = -dF[s]
        E[sl, s, :3] += dR[s]
    W[-3:, :3], W[-3:, 3:6], W[-3:, 6:9], W[-3:, 9:] = -np.eye(3), -A[-1], -B[-1], np.eye(3)
    y[-3:] = c[-1]
    E[-3:] = dF[-1]
    EC = np.einsum("rik,ikl->ril", E, C)                                      # the nodes' noise is block diagonal
    Sigma = EC.reshape(3 * m + 3, 8 * n) @ E.reshape(3 * m + 3, 8 * n).T + floor_uT ** 2 * np.eye(3 * m + 3)
    return W, y, Sigma


def whitened_information(W, y, Sigma, rel_tol=1e-10):
    """The least-squares cost 1/2 |y - W theta|^2_Sigma as a whitened residual ``L theta - b``.

    ``Lambda = W^T Sigma^-1 W = V diag(l) V^T``; ``L = diag(sqrt l) V^T`` over the directions with
    l above ``rel_tol`` of the largest and ``b = diag(1/sqrt l) V^T W^T Sigma^-1 y``: the same cost
    up to a constant, less the dropped directions' information.  The weakest directions are those of
    ``gamma = R_k^T g`` (seen only through ``G tau^2 / 2``, 1e-11 to 5e-10 of the largest on the
    simulated scenes), so a factor keeps 9 to 12 rows; the information dropped is negligible."""
    from scipy.linalg import cho_factor, cho_solve
    cf = cho_factor(Sigma, lower=True)
    Lam = W.T @ cho_solve(cf, W)
    eta = W.T @ cho_solve(cf, y)
    lam, V = np.linalg.eigh(0.5 * (Lam + Lam.T))
    keep = lam > rel_tol * lam[-1]
    lam, V = lam[keep], V[:, keep]
    return np.sqrt(lam)[:, None] * V.T, (V.T @ eta) / np.sqrt(lam)


def mag_interval_factor(pose, vel, field0, field1, L, b, g_G):
    """The interval's samples on (X(k), V(k), M(k), M(k+1)): ``r = L theta(X) - b``, unit noise,
    ``theta = R_k^T (M_k, v_k, g, M_k+1)`` (:func:`interval_model`)."""
    L, b, g_G = np.asarray(L, dtype=float), np.asarray(b, dtype=float), np.asarray(g_G, dtype=float)
    noise = gtsam.noiseModel.Unit.Create(len(b))

    def error(this, values, jacobians):
        R = values.atPose3(pose).rotation().matrix()
        vecs = np.stack([values.atVector(field0), values.atVector(vel), g_G, values.atVector(field1)])
        body = vecs @ R                                        # rows R^T a
        r = L @ body.ravel() - b
        if jacobians is not None:
            J_w = np.vstack([SO3.hat(a) for a in body])        # d(R^T a)/dw = [R^T a]x
            jacobians[0] = np.hstack([L @ J_w, np.zeros((len(b), 3))])
            jacobians[1] = L[:, 3:6] @ R.T
            jacobians[2] = L[:, :3] @ R.T
            jacobians[3] = L[:, 9:] @ R.T
        return r

    return gtsam.CustomFactor(noise, [pose, vel, field0, field1], error)
