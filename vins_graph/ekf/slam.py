"""SLAM features: long tracks kept in the EKF state instead of being marginalized.

A track still alive when it spans the full clone window takes a free slot (at most
``slam_features`` of them); the other tracks stay MSCKF features.  With ``msckf=false``
there is no MSCKF update and no cap: every track that spans the window enters the
state (EKF V-SLAM), shorter ones are dropped.

State layout: the IMU block (15), the clones (6 each), then the features (3 each), in
the variant's feature coordinates (:mod:`vins_graph.ekf.variants`: additive world,
the IMU state's group, or an anchor clone's group).

Delayed initialization (from the clones, no hand-set covariance): triangulate, stack
the whitened observations ``r = H_x dx + H_f df + n`` and split with a QR of ``H_f``::

    Q^T H_f = [R_1; 0],   r_1 = H_x1 dx + R_1 df + n_1,   r_2 = H_x2 dx + n_2

The first three rows determine the feature: ``df = R_1^-1 (r_1 - H_x1 dx - n_1)``, hence
``P_fx = -R_1^-1 H_x1 P_xx`` and ``P_ff = R_1^-1 (H_x1 P_xx H_x1^T + I) R_1^-T``; the others
are an ordinary MSCKF update (gated with chi-square first: a track that fails it is not
initialized).  Afterwards the feature is updated in every frame that sees it (each
observation chi-square gated) and marginalized when its track ends.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DivergenceError
from ..lie import SO3
from .update import camera_poses, observation_blocks, project, screen, triangulate

TH_I = slice(0, 3)


@dataclass
class SlamFeature:
    id: int
    p: np.ndarray             # current estimate (world)
    p_first: np.ndarray       # the variant's first estimate: where FEJ, OC and DRI-FEJ keep the Jacobians
    anchor: int               # clone id whose frame anchors the error (anchored coordinates)
    p_true: np.ndarray        # ground truth (ideal), NaN when unknown


class SlamMap:
    """The SLAM features of one filter and the operations on their part of the state."""

    def __init__(self, filt, max_features, msckf):
        self.f = filt
        self.max = max_features
        self.msckf = msckf
        self.features: list[SlamFeature] = []
        self.counts = dict.fromkeys(("slam_initialized", "slam_init_rejected", "slam_observations",
                                     "slam_rejected_chi2", "slam_marginalized", "slam_removed_behind",
                                     "slam_anchor_changes"), 0)

    # ------------------------------------------------------------ layout

    @property
    def offset(self):
        """First column of the features."""
        return 15 + 6 * len(self.f.clones)

    def cols(self, j):
        o = self.offset + 3 * j
        return np.arange(o, o + 3)

    def ids(self):
        return {ft.id for ft in self.features}

    def free(self):
        return np.inf if (not self.msckf and self.max == 0) else self.max - len(self.features)

    def _clone_slots(self):
        """Clone id -> its slot in the window."""
        return {c.id: i for i, c in enumerate(self.f.clones)}

    def _theta_cols(self, ft, slots=None):
        """Columns of the rotation error that the feature's error shares, or None.

        ``slots``: :meth:`_clone_slots`, when the caller asks for many features at once."""
        owner = self.f.variant.feature_coords.theta_owner(ft)
        if owner is None:
            return None
        if owner == "imu":
            return np.arange(0, 3)
        slot = (slots if slots is not None else self._clone_slots())[owner]
        return np.arange(15 + 6 * slot, 18 + 6 * slot)

    # ------------------------------------------------------------ propagation

    def propagation_coupling(self, Phi, Q):
        """(cols, Phi_fI, Q_fI, Q_ff) of the features whose error propagation moves, or None.

        With the feature in the IMU state's group, ``rho_f = dp_f + [p_f]x theta`` and theta
        changes by ``(Phi_theta - E_theta) dx_I + w_theta`` over the interval.
        """
        if not self.features or not self.f.variant.feature_coords.couples_imu:
            return None
        point = self.f.variant.coupling_point
        Hx = SO3.hat_batch(np.stack([point(ft) for ft in self.features])).reshape(-1, 3)   # (3l, 3)
        D = Phi[TH_I].copy()
        D[:, TH_I] -= np.eye(3)
        cols = np.arange(self.offset, self.offset + 3 * len(self.features))
        return cols, Hx @ D, Hx @ Q[TH_I], Hx @ Q[TH_I, TH_I] @ Hx.T

    # ------------------------------------------------------------ observation model

    def _rows(self, obs, feats, p_f_cur, p_f_first):
        """Whitened Jacobians of observations at the variant's points, in its coordinates.

        ``obs``: list of (clone slot, index into ``feats``).  Returns (m, 2, 6) clone blocks,
        (m, 2, 3) feature blocks and the (m, 2, 3) block ``-H_f [p_f]x`` that goes to the rotation
        the feature's error shares (the IMU's or its anchor's), if its coordinates have one.
        """
        f, var = self.f, self.f.variant
        slots = np.array([s for s, _ in obs])
        fi = np.array([k for _, k in obs])
        pts = [var.slam_point(f.clones[s], feats[k], feats[k].p_true) for s, k in obs]
        R_lin = np.stack([a for a, _, _ in pts])
        p_lin = np.stack([b for _, b, _ in pts])
        pf_lin = np.stack([c for _, _, c in pts])
        H_th, H_p, H_f = observation_blocks(R_lin, p_lin, pf_lin, f.calib.T_IC)
        p_N = np.stack([f.clones[s].p_first for s in slots])
        H_th, H_p, H_f = var.correct_H_slam(H_th, H_p, H_f, p_N, p_f_first[fi], p_lin, pf_lin)
        p_cur = np.stack([f.clones[s].p for s in slots])
        H_th, H_p = f.coords.H_blocks(H_th, H_p, var.map_point(p_cur, p_lin), R_c=f._clone_coord_rotations()[slots])
        extra = -H_f @ SO3.hat_batch(var.map_point(p_f_cur[fi], pf_lin))   # d(world dp_f)/d(theta) = -[p_f]x
        w = (1.0 / f.sigma_n)[None, :, None]
        return np.concatenate([H_th, H_p], axis=2) * w, H_f * w, extra * w

    def _residuals(self, obs, p_f_cur, uv):
        f = self.f
        slots = np.array([s for s, _ in obs])
        fi = np.array([k for _, k in obs])
        R = np.stack([f.clones[s].R for s in slots])
        p = np.stack([f.clones[s].p for s in slots])
        R_GC, p_GC = camera_poses(R, p, f.calib.T_IC)
        p_C = project(R_GC, p_GC, p_f_cur[fi])
        return ((uv - p_C[:, :2] / p_C[:, 2:3]) / f.sigma_n).reshape(-1), p_C[:, 2]

    # ------------------------------------------------------------ per-frame update

    def update(self, seen):
        """Update with every SLAM feature seen in the newest frame (``seen``: id -> normalized uv).

        A feature that is (or an update puts) closer than ``min_depth_m`` to, or behind, the camera
        that sees it is removed from the state and counted (``slam_removed_behind``).
        """
        self._remove_behind(seen)
        f = self.f
        idx = [j for j, ft in enumerate(self.features) if ft.id in seen]
        if not idx:
            return
        slot = len(f.clones) - 1
        feats = [self.features[j] for j in idx]
        p_cur = np.stack([ft.p for ft in feats])
        p_first = np.stack([ft.p_first for ft in feats])
        obs = [(slot, k) for k in range(len(feats))]
        uv = np.array([seen[ft.id] for ft in feats])
        r, _ = self._residuals(obs, p_cur, uv)
        Hc, Hf, Hx = self._rows(obs, feats, p_cur, p_first)
        n = len(f.P)
        H = np.zeros((2 * len(feats), n))
        c0 = 15 + 6 * slot
        slots = self._clone_slots()
        for k, j in enumerate(idx):
            rows = slice(2 * k, 2 * k + 2)
            H[rows, c0:c0 + 6] = Hc[k]
            H[rows, self.cols(j)] = Hf[k]
            tc = self._theta_cols(self.features[j], slots)
            if tc is not None:
                H[rows, tc] += Hx[k]
        # one chi-square test per observation (2 dof), on the 2x2 innovation covariance; the update reuses H P
        HP = H @ f.P
        S = np.einsum("kij,kjl->kil", HP.reshape(len(feats), 2, n), H.reshape(len(feats), 2, n).transpose(0, 2, 1))
        S += np.eye(2)
        rr = r.reshape(-1, 2)
        d2 = np.einsum("ki,ki->k", rr, np.linalg.solve(S, rr[:, :, None])[:, :, 0])
        ok = d2 < f._threshold(2)
        self.counts["slam_rejected_chi2"] += int((~ok).sum())
        self.counts["slam_observations"] += int(ok.sum())
        if not ok.any():
            return
        keep = np.repeat(ok, 2)
        H, r = H[keep], r[keep]
        if f.recorder:
            f.recorder.update(H)
        if len(H) > n:
            f._kalman(*f._compress(H, r), counter="slam_updates")
        else:
            f._kalman(H, r, counter="slam_updates", HP=HP[keep])
        self._remove_behind(seen)

    def _remove_behind(self, seen):
        idx = [j for j, ft in enumerate(self.features) if ft.id in seen]
        if not idx:
            return
        slot = len(self.f.clones) - 1
        p_cur = np.stack([self.features[j].p for j in idx])
        _, depth = self._residuals([(slot, k) for k in range(len(idx))], p_cur, np.zeros((len(idx), 2)))
        behind = {self.features[j].id for j, d in zip(idx, depth) if not d > self.f.opts["min_depth_m"]}
        if behind:
            self.marginalize(behind, counter="slam_removed_behind")

    # ------------------------------------------------------------ initialization

    def initialize(self, tracks):
        """Delayed initialization of tracks (fid, observations) into free slots; returns the ids taken."""
        taken = []
        for fid, obs_list in tracks:
            if self.free() <= 0:
                break
            if self._initialize_one(fid, obs_list):
                taken.append(fid)
        return taken

    def _initialize_one(self, fid, obs_list):
        f, o = self.f, self.f.opts
        slot_of = {c.id: i for i, c in enumerate(f.clones)}
        obs = np.array(obs_list)
        slots = np.array([slot_of[int(c)] for c in obs[:, 0]])
        uv = obs[:, 1:3]
        R = np.stack([f.clones[s].R for s in slots])
        p = np.stack([f.clones[s].p for s in slots])
        R_GC, p_GC = camera_poses(R, p, f.calib.T_IC)
        starts = np.array([0])
        p_f, r, parallax, converged, depth = triangulate(R_GC, p_GC, uv, starts, o["triangulation_iterations"])
        poor, failed = screen(p_f, r, parallax, converged, depth, starts, o)
        if poor[0] or failed[0]:
            self.counts["slam_init_rejected"] += 1
            return False
        p_f = p_f[0]
        truth = f.truth.landmarks([fid])[0] if f.truth else np.full(3, np.nan)
        p_first = f.variant.feature_point(p_f[None], np.array([fid]), f.truth, [f.clones[slots[0]]])[0]
        if not np.isfinite(p_first).all():
            p_first = p_f
        ft = SlamFeature(fid, p_f, p_first, f.clones[-1].id, truth)
        m = len(slots)
        pair = [(int(s), 0) for s in slots]
        Hc, Hf, Hx = self._rows(pair, [ft], p_f[None], p_first[None])
        n = len(f.P)
        H_x = np.zeros((2 * m, n))
        for k, s in enumerate(slots):
            H_x[2 * k:2 * k + 2, 15 + 6 * s:21 + 6 * s] = Hc[k]
        tc = self._theta_cols(ft)
        if tc is not None:
            H_x[:, tc] += Hx.reshape(2 * m, 3)
        H_f = Hf.reshape(2 * m, 3)
        res = (r / f.sigma_n).reshape(-1)
        Q = np.linalg.qr(H_f, mode="complete")[0]
        Q1, Q2 = Q[:, :3], Q[:, 3:]
        R1 = Q1.T @ H_f
        H1, r1 = Q1.T @ H_x, Q1.T @ res
        H2, r2 = Q2.T @ H_x, Q2.T @ res
        if len(r2):
            S = H2 @ f.P @ H2.T + np.eye(len(r2))
            if r2 @ np.linalg.solve(S, r2) >= f._threshold(len(r2)):
                self.counts["slam_init_rejected"] += 1
                return False
        # the new feature's rows: df = R1^-1 (r1 - H1 dx - n1)
        A = np.linalg.solve(R1, H1)                        # (3, n)
        P_fx = -A @ f.P
        Rinv = np.linalg.inv(R1)
        P_ff = A @ f.P @ A.T + Rinv @ Rinv.T
        P = np.zeros((n + 3, n + 3))
        P[:n, :n] = f.P
        P[n:, :n] = P_fx
        P[:n, n:] = P_fx.T
        P[n:, n:] = 0.5 * (P_ff + P_ff.T)
        f.P = P
        ft.p = f.variant.feature_coords.inject(ft.p, Rinv @ r1, np.zeros(3))
        self.features.append(ft)
        self.counts["slam_initialized"] += 1
        if f.recorder:
            # the transition chain carries the yaw direction of the unshifted first estimates (the shifts
            # are translations it does not see), so the feature's block is taken there too
            f.recorder.add_feature(f.variant.feature_basis(ft.p_first - f.first_shift_total, ft.p_true))
        if len(r2):
            H2 = np.concatenate([H2, np.zeros((len(r2), 3))], axis=1)
            if f.recorder:
                f.recorder.update(H2)
            f._kalman(*f._compress(H2, r2))
        return True

    # ------------------------------------------------------------ leaving the state

    def marginalize(self, fids, counter="slam_marginalized"):
        f = self.f
        drop = [j for j, ft in enumerate(self.features) if ft.id in fids]
        if not drop:
            return
        gone = np.concatenate([self.cols(j) for j in drop])
        keep = np.setdiff1d(np.arange(len(f.P)), gone)
        f.P = f.P[np.ix_(keep, keep)]
        if f.recorder:
            f.recorder.drop(gone)
        self.features = [ft for j, ft in enumerate(self.features) if j not in set(drop)]
        self.counts[counter] += len(drop)

    def reanchor(self, old_id):
        """Move the features anchored to clone ``old_id`` onto the newest clone (DRI eq. 41).

        ``dp_f1 = dp_f0 - [p_f]x dtheta_c0 + [p_f]x dtheta_c1``: the estimate stays, ``P <- J P J^T``.
        """
        f = self.f
        if not f.variant.feature_coords.anchored:
            return
        moved = [j for j, ft in enumerate(self.features) if ft.anchor == old_id]
        if not moved:
            return
        new_id = f.clones[-1].id
        c0 = self._theta_cols(self.features[moved[0]])
        slot1 = len(f.clones) - 1
        c1 = np.arange(15 + 6 * slot1, 18 + 6 * slot1)
        rows = np.concatenate([self.cols(j) for j in moved])
        Hx = np.concatenate([SO3.hat(self.features[j].p) for j in moved])     # (3k, 3)
        A = np.concatenate([-Hx, Hx], axis=1)                                  # on (theta_c0, theta_c1)
        src = np.concatenate([c0, c1])
        if f.recorder:
            J = np.eye(len(f.P))
            J[np.ix_(rows, src)] += A
            f.recorder.transform(J)
        f.P = _apply_rows(f.P, rows, src, A)
        for j in moved:
            block = f.P[np.ix_(self.cols(j), self.cols(j))]
            if not np.all(np.isfinite(block)) or np.linalg.eigvalsh(block)[0] <= 0:
                raise DivergenceError(f"ekf:{f.variant.name} diverged at t={f.t:.6f}: the covariance of SLAM "
                                      f"feature {self.features[j].id} is not positive definite after its anchor "
                                      f"change (min eigenvalue {np.linalg.eigvalsh(block)[0]:.3g})")
        for j in moved:
            self.features[j].anchor = new_id
        self.counts["slam_anchor_changes"] += len(moved)

    # ------------------------------------------------------------ estimate

    def inject(self, dx):
        coords = self.f.variant.feature_coords
        slots = self._clone_slots()
        for j, ft in enumerate(self.features):
            tc = self._theta_cols(ft, slots)
            theta = dx[tc] if tc is not None else np.zeros(3)
            ft.p = coords.inject(ft.p, dx[self.cols(j)], theta)

    def shift_first_estimates(self, shift):
        for ft in self.features:
            ft.p_first = ft.p_first + shift


def _apply_rows(P, rows, src, A):
    """``J P J^T`` for ``J = I + E_rows A E_src^T`` (rows and src disjoint), touching O(n) entries per row."""
    P = P.copy()
    Ps = P[src, :].copy()
    P[rows, :] += A @ Ps
    Pc = P[:, src].copy()
    P[:, rows] += Pc @ A.T
    return 0.5 * (P + P.T)
