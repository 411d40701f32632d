"""Prior modes: where the smoother linearizes and how it stores its prior.

One smoother, five strategies (chosen by name):

``std``        the prior is a linear factor frozen at the estimate of the
               marginalization (``gtsam.LinearContainerFactor`` semantics,
               coordinates ``x (-) x_ref`` with GTSAM's local coordinates and
               Jacobian I); every other factor is relinearized at the current
               estimate.
``fej``        as ``std``, but every variable that enters a prior keeps its
               linearization point (its first estimate) and every factor that
               touches it takes its Jacobian there; residuals are at the
               current estimate.  A keyframe enters the prior one
               Gauss-Newton step after it was predicted, and those first
               estimates get the 6 cm keyframe baseline wrong by 20-36 %:
               on the simulated circle this mode gains spurious information
               along the weakly observable scale (along-track speed NEES 188
               against 1.6 for the other modes, ``scripts/fej_scale_check.py``).
``fejt``       ``fej`` whose frozen poses all move with each step's mean
               translation of the poses not yet in a prior (an unobservable
               shift; see :class:`FejTMode`).
``oc``         as ``std``, but the prior's Jacobian is the minimal (Frobenius-norm)
               correction of I that maps the four unobservable directions at
               the estimate onto those at the prior's reference, the
               observability constraint of OC-EKF (Hesch et al.) applied to
               the prior (see :class:`OcMode`).
``invariant``  the prior lives on the right-invariant SE_2(3) error
               ``xi = Log(X X_ref^-1)`` of each keyframe (biases additive) with
               Jacobian ``M(X)`` (:mod:`factors.invariant_prior`), so its
               unobservable directions are the same at every estimate; the
               other factors are relinearized at the current estimate.  With the
               magnetometer the keyframe's field M joins the group (SE_3(3)):
               ``xi_M = Jl^-1 (M - R R_ref^T M_ref)``, so yaw stays ``(g, 0, ...)``.

A prior is ``cost(x) = 1/2 d^T H d + g^T d`` with ``d = local(x_ref, x)``;
its Gauss-Newton contribution at x is ``J^T H J`` and ``J^T (g + H d)`` with
``J = dd/dx`` in GTSAM's tangent at x.
"""
from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from factors.invariant_prior import (world_error_to_gtsam,
                                     world_error_to_invariant)
from vins_graph.conventions import UP_G
from vins_graph.lie import SO3

from .problem import key_dim, key_kind

_UP_HAT = SO3.hat(UP_G)                 # g x a = _UP_HAT @ a, a matrix product (np.cross is slow on 3-vectors)


def _kind(key):
    s = gtsam.Symbol(key)
    return chr(s.chr()), s.index()


def gtsam_local(key, ref, cur):
    """GTSAM's local coordinates of cur's value at key, seen from ref's."""
    kind = key_kind(key)
    if kind == "x":
        return ref.atPose3(key).localCoordinates(cur.atPose3(key))
    if kind in ("v", "m"):
        return cur.atVector(key) - ref.atVector(key)
    return cur.atConstantBias(key).vector() - ref.atConstantBias(key).vector()


def nullspace_gtsam(values, keys):
    """The four directions in GTSAM's tangent at ``values``, stacked over ``keys``."""
    N = np.zeros((sum(key_dim(key) for key in keys), 4))
    o = 0
    for key in keys:
        kind = key_kind(key)
        if kind == "x":
            T = values.atPose3(key)
            R_T = T.rotation().matrix().T
            N[o + 3:o + 6, 0:3] = R_T                        # p + R rho = p + e_i
            N[o:o + 3, 3] = R_T @ UP_G                       # R Exp(omega) = Exp(g) R
            N[o + 3:o + 6, 3] = R_T @ (_UP_HAT @ T.translation())
        elif kind in ("v", "m"):                               # velocity and the world field rotate
            N[o:o + 3, 3] = _UP_HAT @ values.atVector(key)
        o += key_dim(key)
    return N


class PriorMode:
    name = "base"
    freeze_linearization = False
    identity_jacobian = True         # local()'s J is I: the window skips multiplying by it

    def local(self, keys, ref, cur):
        """(d, J): the prior coordinates of cur against ref and dd/d(tangent at cur)."""
        d = np.concatenate([gtsam_local(k, ref, cur) for k in keys])
        return d, np.eye(len(d))

    def inverse(self, keys, J):
        """J^-1 of :meth:`local`'s Jacobian."""
        return np.linalg.inv(J)

    def reference_jacobian(self, keys, ref):
        """:meth:`local`'s Jacobian at ``cur = ref`` (where d = 0): what a new prior is mapped with."""
        return np.eye(sum(key_dim(k) for k in keys))

    _ref_cache = None        # (id(ref), keys), ref itself (kept alive: its id cannot be reused), value

    def _per_reference(self, ref, keys, compute):
        """``compute()`` once per reference and key list: a prior keeps both while the window iterates."""
        key = (id(ref), tuple(keys))
        if self._ref_cache is None or self._ref_cache[0] != key:
            self._ref_cache = (key, ref, compute())
        return self._ref_cache[2]

    def congruence(self, keys, J, H):
        """J^T H J for a Jacobian (or inverse Jacobian) of :meth:`local` on ``keys``."""
        return J.T @ H @ J

    def first_estimate_shift(self, free, before, after):
        """World translation for every frozen pose after a step from ``before`` to ``after`` (None: none).

        ``free`` are the window's pose keys that are in no prior, linearized where they are.
        """
        return None

    def initial_transform(self, R0, p0, v0):
        """World error (theta, p, v, bg, ba) at x0 -> this mode's prior coordinates on (X0, V0, B0)."""
        return world_error_to_gtsam(R0)

    def nullspace(self, keys, values):
        """The four unobservable directions in this mode's prior coordinates at ``values``."""
        return nullspace_gtsam(values, keys)


class StdMode(PriorMode):
    name = "std"


class FejMode(PriorMode):
    name = "fej"
    freeze_linearization = True


class FejTMode(FejMode):
    """FEJ whose frozen poses follow each step's translation of the poses still at their current estimate.

    Moving every frozen pose by one world translation ``d`` is an unobservable
    transformation: at ``(R, p + d)`` the yaw direction in GTSAM's body
    tangent is the one at ``(R, p)`` plus the translation ``g x d``, rotations
    and velocities unchanged, so the prior (built at its own reference, which
    does not move) and the factors still annihilate one four-dimensional
    subspace.  Every factor mixes frozen poses with the poses not yet in a
    prior (in steady state the newest keyframe), which are linearized where
    they are; ``fej`` leaves the optimizer's shifts of the window out of the
    frozen poses but not out of those, and the smart factors then see
    baselines off by 20-36 % of 6 cm on the circle (9 % with this rule).
    Moving the frozen poses by the mean translation of the free poses' step
    keeps the two sets together.  On four 30 s runs of the circle with a 1 s
    window (before the rule below) the position NEES was 194 for ``fej``,
    169 following the frozen poses' own mean step, 10.2 following the newest
    keyframe alone (wrong while several poses are free, in the first second)
    and 2.75 with this rule.

    Not before the first marginalization: until then the only frozen pose is
    keyframe 0, which the initial prior holds where it is, while the free
    poses' steps correct the shape of the whole start (a velocity error moves
    each pose by ``dv t``), so their mean is no common shift.  Following it
    there moved keyframe 0's first estimate 2-10 cm off its estimate and made
    one or two runs in ten blow up at the 2 s window (realistic suite,
    position NEES 22.8, 27.2 and 52.8 on circle, sine3d and figure8; 3.93,
    2.41 and 3.09 without the shift there).
    """
    name = "fejt"

    def first_estimate_shift(self, free, before, after):
        if not free:                  # every pose of the window is in a prior: nothing to follow
            return None
        return np.mean([after.atPose3(k).translation() - before.atPose3(k).translation() for k in free], axis=0)


class OcMode(PriorMode):
    """``std`` whose prior Jacobian keeps the unobservable directions exactly (Hesch's OC, on the prior).

    Every factor but the prior is linearized at the estimate x, where it
    annihilates ``N(x)``, the four directions of :func:`nullspace_gtsam`.  The
    prior ``1/2 d^T H d + g^T d`` with ``d = local(x_ref, x)`` has
    information along ``N(x_ref)`` (what P0 and the data say about yaw and
    position) and none along the rest of the nullspace of its
    marginalization; ``std`` evaluates it with ``J = I`` and so gives
    information to ``N(x) - N(x_ref)``, which is what makes it overconfident.
    ``oc`` takes ``J = I - (N(x) - N(x_ref)) N(x)^+``, the smallest change of
    I with ``J N(x) = N(x_ref)`` (OC-EKF's ``A* = A - (A u - w)(u^T u)^-1 u^T``
    with ``A = I``, ``u = N(x)``, ``w = N(x_ref)``).  The prior then sees a
    move along ``N(x)`` as the same move along ``N(x_ref)`` and adds no
    information there.  A world rotation about gravity and a translation
    turn both bases into ``T N M`` with one 4 x 4 column mix M (the yaw
    column gains translations) and T rotating the world-frame velocity
    tangents, so J becomes ``T J T^-1``: the mode is exactly invariant.  At
    ``x = x_ref`` (a new prior) J = I.
    """
    name = "oc"
    identity_jacobian = False

    def local(self, keys, ref, cur):
        d, I = super().local(keys, ref, cur)
        N_cur, N_ref = nullspace_gtsam(cur, keys), self._per_reference(ref, keys, lambda: nullspace_gtsam(ref, keys))
        return d, I - (N_cur - N_ref) @ np.linalg.pinv(N_cur)

    def reference_jacobian(self, keys, ref):
        return np.eye(sum(key_dim(k) for k in keys))      # N(x) = N(x_ref): J = I


def _frame_arrays(values, xs, vs, has_v):
    """(R (n, 3, 3), p (n, 3), v (n, 3)) of the poses xs and velocities vs (zeros where has_v is False)."""
    T = [values.atPose3(x) for x in xs]
    R = np.array([t.rotation().matrix() for t in T])
    p = np.array([t.translation() for t in T])
    v = np.array([values.atVector(vk) if h else np.zeros(3) for vk, h in zip(vs, has_v)])
    return R, p, v


class InvariantMode(PriorMode):
    """Right-invariant keyframe error; a keyframe's V only ever appears in a prior with its X.

    :meth:`local` is vectorized over the prior's keyframes; J is block diagonal (a 9 x 9 block
    per keyframe's X and V, the identity on the biases).
    """
    name = "invariant"
    identity_jacobian = False

    def __init__(self):
        self._layouts = {}

    def _layout(self, keys):
        """Index arrays of a prior's key list (cached: a prior keeps its keys)."""
        key_t = tuple(keys)
        if key_t not in self._layouts:
            if len(self._layouts) > 64:
                self._layouts.clear()
            offsets, o = [], 0
            for key in keys:
                offsets.append(o)
                o += key_dim(key)
            kinds = [_kind(key) for key in keys]
            pose = {k: off for (kind, k), off in zip(kinds, offsets) if kind == "x"}
            vel = {k: off for (kind, k), off in zip(kinds, offsets) if kind == "v"}
            mag = {k: off for (kind, k), off in zip(kinds, offsets) if kind == "m"}
            if (set(vel) | set(mag)) - set(pose):
                raise ValueError("invariant prior on a velocity or field without its pose")
            frames = sorted(pose, key=lambda k: pose[k])
            bias = [off for (kind, _), off in zip(kinds, offsets) if kind == "b"]
            self._layouts[key_t] = (o, frames, np.array([pose[k] for k in frames], dtype=int),
                                    np.array([vel.get(k, -1) for k in frames], dtype=int),
                                    [keys[i] for i, (kind, _) in enumerate(kinds) if kind == "b"],
                                    np.array(bias, dtype=int),
                                    np.array([mag.get(k, -1) for k in frames], dtype=int))
        return self._layouts[key_t]

    def local(self, keys, ref, cur):
        dim, frames, xo, vo, bkeys, bo, mo = self._layout(keys)
        d = np.zeros(dim)
        R = p = v = None
        if frames:
            xs = [gtsam.symbol("x", k) for k in frames]
            vs = [gtsam.symbol("v", k) for k in frames]
            has_v = vo >= 0
            R, p, v = _frame_arrays(cur, xs, vs, has_v)
            R0, p0, v0 = self._ref_arrays(keys, ref)
            R_E = R @ np.transpose(R0, (0, 2, 1))
            phi = SO3.log_batch(R_E)
            Ji = SO3.Jl_inv_batch(phi)
            xi_p = np.einsum("nij,nj->ni", Ji, p - np.einsum("nij,nj->ni", R_E, p0))
            xi_v = np.einsum("nij,nj->ni", Ji, v - np.einsum("nij,nj->ni", R_E, v0))
            r3 = np.arange(3)
            d[xo[:, None] + r3] = phi
            d[xo[:, None] + 3 + r3] = xi_p
            w = np.flatnonzero(has_v)
            d[vo[w][:, None] + r3] = xi_v[w]
            for i in np.flatnonzero(mo >= 0):
                # the field shares the keyframe's group (SE_3(3)): M = Exp(xi_th) M0 + Jl xi_M
                Mk = cur.atVector(gtsam.symbol("m", frames[i]))
                M0 = ref.atVector(gtsam.symbol("m", frames[i]))
                d[mo[i]:mo[i] + 3] = Ji[i] @ (Mk - R_E[i] @ M0)
        for key, off in zip(bkeys, bo):
            d[off:off + 6] = gtsam_local(key, ref, cur)
        return d, self._jacobian(keys, cur, R, p, v)

    def _ref_arrays(self, keys, ref):
        """The reference keyframes' (R, p, v), read once per prior."""
        _, frames, _, vo, _, _, _ = self._layout(keys)
        return self._per_reference(ref, keys, lambda: _frame_arrays(
            ref, [gtsam.symbol("x", k) for k in frames], [gtsam.symbol("v", k) for k in frames], vo >= 0))

    def reference_jacobian(self, keys, ref):
        R = p = v = None
        if self._layout(keys)[1]:
            R, p, v = self._ref_arrays(keys, ref)      # also what local() will read of this prior
        return self._jacobian(keys, ref, R, p, v)

    def _jacobian(self, keys, cur, R, p, v):
        """M(X) at the keyframes' current (R, p, v): block diagonal, the identity on the biases."""
        dim, frames, xo, vo, _, bo, mo = self._layout(keys)
        J = np.zeros((dim, dim))
        if frames:
            r3 = np.arange(3)
            # M(X): rows (xi_theta, xi_p) on (omega, rho); rows xi_v on (omega, dv)
            rows, cols = xo[:, None, None] + r3[:, None], xo[:, None, None] + r3[None, :]
            J[rows, cols] = R
            J[rows + 3, cols] = SO3.hat_batch(p) @ R
            J[rows + 3, cols + 3] = R
            has_v = vo >= 0
            if has_v.any():
                w = np.flatnonzero(has_v)
                vr = vo[w][:, None, None] + r3[:, None]
                J[vr, xo[w][:, None, None] + r3[None, :]] = SO3.hat_batch(v[w]) @ R[w]
                J[vr, vo[w][:, None, None] + r3[None, :]] = np.eye(3)
            for i in np.flatnonzero(mo >= 0):
                Mk = cur.atVector(gtsam.symbol("m", frames[i]))
                o = mo[i]
                J[o:o + 3, xo[i]:xo[i] + 3] = SO3.hat(Mk) @ R[i]
                J[o:o + 3, o:o + 3] = np.eye(3)
        for off in bo:
            J[off:off + 6, off:off + 6] = np.eye(6)
        return J

    def congruence(self, keys, J, H):
        """J^T H J block by block (J is block diagonal: two dense 200 x 200 products cost 0.7 ms)."""
        blocks = self._blocks(keys)
        if blocks is None:
            return J.T @ H @ J
        Y = H.copy()
        for sl in blocks:
            Y[:, sl] = H[:, sl] @ J[sl, sl]
        Z = Y.copy()
        for sl in blocks:
            Z[sl, :] = J[sl, sl].T @ Y[sl, :]
        return Z

    def _blocks(self, keys):
        """Slices of J's non-identity diagonal blocks (X, or X then V, per keyframe); None if J is not
        block diagonal in the key order (a field M, or V apart from its X)."""
        dim, frames, xo, vo, _, _, mo = self._layout(keys)
        if (mo >= 0).any() or np.any((vo >= 0) & (vo != xo + 6)):
            return None
        return [slice(int(o), int(o) + (9 if v >= 0 else 6)) for o, v in zip(xo, vo)]

    def inverse(self, keys, J):
        """Block by block: one (X, V) block per keyframe, the identity on the biases."""
        dim, frames, xo, vo, _, bo, mo = self._layout(keys)
        if (mo >= 0).any():
            return np.linalg.inv(J)
        Ji = np.zeros_like(J)
        for size in (6, 9):
            sel = np.flatnonzero((vo >= 0) == (size == 9))
            if not len(sel):
                continue
            idx = xo[sel][:, None] + np.arange(size)          # X then V, adjacent in the key order
            if size == 9 and not np.all(vo[sel] == xo[sel] + 6):
                return np.linalg.inv(J)
            blocks = J[idx[:, :, None], idx[:, None, :]]
            Ji[idx[:, :, None], idx[:, None, :]] = np.linalg.inv(blocks)
        for off in bo:
            Ji[off:off + 6, off:off + 6] = np.eye(6)
        return Ji

    def initial_transform(self, R0, p0, v0):
        return world_error_to_invariant(p0, v0)

    def nullspace(self, keys, values):
        rows = []
        for key in keys:
            kind, _ = _kind(key)
            n = np.zeros((key_dim(key), 4))
            if kind == "x":
                n[0:3, 3] = UP_G
                n[3:6, 0:3] = np.eye(3)
            rows.append(n)
        return np.vstack(rows)


def initial_information(mode, initial, keys, ref, nullspace_free=False):
    """P0 mapped into ``mode``'s prior coordinates on ``keys`` at ``ref``, inverted.

    ``nullspace_free`` projects the information onto the complement of the
    four unobservable directions (the nullspace test).
    """
    T = mode.initial_transform(initial.R_GI, initial.p_GI, initial.v_GI)
    P = T @ initial.P0 @ T.T
    info = np.linalg.inv(0.5 * (P + P.T))
    if nullspace_free:
        N = mode.nullspace(keys, ref)
        Q = np.eye(len(info)) - N @ np.linalg.pinv(N)
        info = Q @ info @ Q
    return info


MODES = {"std": StdMode, "fej": FejMode, "fejt": FejTMode, "oc": OcMode, "invariant": InvariantMode}


def make_mode(name):
    return MODES[name]()
