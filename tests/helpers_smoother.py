"""The smoother's exactness check shared by the tests: the window against one batch solve of every factor."""
import gtsam
import numpy as np

from vins_graph.smoother.problem import key_dim
from vins_graph.smoother.window import Layout


def retraction(keys):
    """(values, delta) -> values (+) delta, delta stacked over ``keys`` in order, with GTSAM's retractions."""
    def plus(vals, delta):
        vv, o = gtsam.VectorValues(), 0
        for key in keys:
            vv.insert(key, delta[o:o + key_dim(key)])
            o += key_dim(key)
        return vals.retract(vv)
    return plus


def all_factors(sm):
    """Every factor the smoother used (``keep_factors``): those added, and the smart factors it absorbed
    (a smart factor is rebuilt in place, so the absorbed copy is the one that counted)."""
    smart = list(sm.tracks.factors())
    for ev in sm.history:
        if ev[0] == "marginalize":
            smart += [f for f in ev[2] if isinstance(f, gtsam.SmartProjectionPoseFactorCal3_S2)]
    return [e[1] for e in sm.history if e[0] == "factor"] + smart


def batch_gap(sm, factors):
    """(relative step error, relative covariance error) of the window against a batch solve of
    ``factors`` with the initial prior, all linearized at the truth (``ground_truth_linearization``)."""
    keys = [k for i in range(len(sm.schedule)) for k in sm._kf_keys(i)]
    lay = Layout(keys)
    wk = sm.window_keys()
    iw = lay.idx(wk)
    dw = np.concatenate([sm.delta[k] for k in wk])
    iw_last = Layout(sm.last_keys).idx(wk)
    Sw = np.linalg.inv(sm.last_H)[np.ix_(iw_last, iw_last)]
    graph = gtsam.NonlinearFactorGraph()
    for f in factors:
        graph.add(f)
    order = gtsam.Ordering()
    for k in keys:
        order.push_back(k)
    H, eta = graph.linearize(sm.truth).hessian(order)
    g = -eta.ravel()
    p0 = sm.prior0
    d, J = sm.mode.local(p0.keys, p0.ref, sm.truth)
    i = lay.idx(p0.keys)
    H[np.ix_(i, i)] += J.T @ p0.H @ J
    g[i] += J.T @ (p0.g + p0.H @ d)
    dx, Sigma = -np.linalg.solve(H, g), np.linalg.inv(H)
    rel = np.linalg.norm(dw - dx[iw]) / np.linalg.norm(dx[iw])
    rel_cov = np.linalg.norm(Sw - Sigma[np.ix_(iw, iw)]) / np.linalg.norm(Sigma[np.ix_(iw, iw)])
    return rel, rel_cov
