"""Trajectories as SE(3) B-splines: built-in shapes and trajectory files.

Built-ins (times from 0, world z up, body x forward unless stated):

``circle``
    Radius 5 m at 0.6 m/s (counter-clockwise), height ``1 + 0.1 sin(2 pi t / 10)`` m,
    body level.  The body yaw is chosen so that the camera's optical axis
    (through ``T_IC``) points at the centre (``camera_facing="inward"``, as in
    the OC-VINS simulations) or away from it (``"outward"``).
``sine3d``
    An ellipse (5 m x 3 m) with a vertical sine (0.5 m, three periods per lap),
    yaw along the velocity and a roll/pitch wobble of 10 and 5 degrees.
``figure8``
    A lemniscate (5 m x 2.5 m) with gentle height change, yaw along the
    velocity and a 5 degree roll wobble.

A trajectory file holds ``timestamp tx ty tz qx qy qz qw`` per line (TUM
order, ``T_GI`` of the body, space or comma separated, ``#`` lines skipped,
extra columns ignored).  Its poses are resampled uniformly in time (slerp and
linear interpolation) and used as the control poses, so the spline is a
smoothed version of the file (the cubic B-spline weights neighbours 1:4:1);
times are shifted so that the simulation starts at 0.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import ConfigError, DatasetError
from ..io.estimate import read_tum
from ..lie import SE3
from .bspline import SE3Spline

BUILTIN = ("circle", "sine3d", "figure8")

CIRCLE_RADIUS = 5.0
CIRCLE_SPEED = 0.6


def _ypr(yaw, pitch, roll):
    return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()


def _heading(v):
    return np.arctan2(v[:, 1], v[:, 0])


def circle_poses(t, R_IC, facing="inward"):
    w = CIRCLE_SPEED / CIRCLE_RADIUS
    th = w * t
    p = np.column_stack([CIRCLE_RADIUS * np.cos(th), CIRCLE_RADIUS * np.sin(th),
                         1.0 + 0.1 * np.sin(2 * np.pi * t / 10.0)])
    axis_I = R_IC[:, 2]
    if np.hypot(axis_I[0], axis_I[1]) < 0.3:
        raise ConfigError("camera_facing needs a camera that looks sideways; the optical axis of T_IC is "
                          "nearly vertical")
    axis_yaw = np.arctan2(axis_I[1], axis_I[0])
    if facing == "inward":
        target = th + np.pi
    elif facing == "outward":
        target = th
    else:
        raise ConfigError(f"unknown camera_facing {facing!r} (inward, outward)")
    return _ypr(target - axis_yaw, np.zeros_like(t), np.zeros_like(t)), p


def sine3d_poses(t):
    w = 0.15
    p = np.column_stack([5 * np.cos(w * t), 3 * np.sin(w * t), 1.0 + 0.5 * np.sin(3 * w * t)])
    v = np.column_stack([-5 * w * np.sin(w * t), 3 * w * np.cos(w * t), 1.5 * w * np.cos(3 * w * t)])
    return _ypr(_heading(v), np.deg2rad(5) * np.sin(0.7 * t), np.deg2rad(10) * np.sin(0.5 * t)), p


def figure8_poses(t):
    w = 0.12
    p = np.column_stack([5 * np.sin(w * t), 2.5 * np.sin(2 * w * t), 1.0 + 0.2 * np.sin(w * t)])
    v = np.column_stack([5 * w * np.cos(w * t), 5 * w * np.cos(2 * w * t), 0.2 * w * np.cos(w * t)])
    return _ypr(_heading(v), np.zeros_like(t), np.deg2rad(5) * np.sin(2 * w * t)), p


def builtin_spline(name, duration, R_IC, facing="inward", knot_dt=0.1):
    """Spline of a built-in trajectory covering ``[0, duration]``."""
    n = int(np.ceil(duration / knot_dt)) + 3
    tau = (np.arange(n) - 1) * knot_dt
    if name == "circle":
        R, p = circle_poses(tau, R_IC, facing)
    elif name == "sine3d":
        R, p = sine3d_poses(tau)
    elif name == "figure8":
        R, p = figure8_poses(tau)
    else:
        raise ConfigError(f"unknown trajectory {name!r}: use one of {', '.join(BUILTIN)} or a trajectory file")
    return SE3Spline(R, p, 0.0, knot_dt)


def read_trajectory_file(path):
    """``(t, q_xyzw, p)`` of a ``timestamp tx ty tz qx qy qz qw`` file, validated.

    The TUM reader of :mod:`vins_graph.io` raises :class:`DatasetError` naming
    the file and line for malformed lines, NaN/Inf, non-increasing times and
    zero-norm quaternions; a spline also needs at least four poses.
    """
    traj = read_tum(path)
    if len(traj.t) < 4:
        raise DatasetError(path, f"a trajectory needs at least 4 poses, found {len(traj.t)}")
    return traj.t, traj.q_GI, traj.p_GI


def file_spline(path, knot_dt=0.1):
    """Spline that follows a trajectory file; returns ``(spline, t_offset, file_span)``.

    Spline time 0 is the file's first timestamp ``t_offset``.  The control
    poses are the file's poses resampled at the knots; one control pose is
    extrapolated at each end (``C_{-1} = C_0 Exp(-Log(C_0^-1 C_1))``) so the
    spline covers the whole file.
    """
    t, q, p = read_trajectory_file(path)
    t0 = t[0]
    t = t - t0
    span = t[-1]
    n_seg = int(np.floor(span / knot_dt + 1e-9))
    if n_seg < 1:
        raise DatasetError(path, f"trajectory spans {span:.3f} s, shorter than one knot interval ({knot_dt} s)")
    if span > 1e6:
        raise DatasetError(path, f"trajectory spans {span:.3g} s; timestamps must be seconds (nanoseconds?)")
    tau = np.arange(n_seg + 2) * knot_dt  # knots 0 .. n_seg+1 (the last may pass the end: clamp)
    tau_c = np.minimum(tau, span)
    R_knot = Slerp(t, Rotation.from_quat(q))(tau_c).as_matrix()
    p_knot = np.column_stack([np.interp(tau_c, t, p[:, i]) for i in range(3)])
    if tau[-1] > span:
        # extrapolate the last knot linearly instead of clamping (keeps the velocity)
        R_knot[-1], p_knot[-1] = _extrapolate(R_knot[-3], p_knot[-3], R_knot[-2], p_knot[-2])
    R_first, p_first = _extrapolate(R_knot[1], p_knot[1], R_knot[0], p_knot[0])
    R_ctrl = np.concatenate([R_first[None], R_knot])
    p_ctrl = np.concatenate([p_first[None], p_knot])
    return SE3Spline(R_ctrl, p_ctrl, 0.0, knot_dt), float(t0), float(span)


def _extrapolate(R_a, p_a, R_b, p_b):
    """The pose one step beyond b along the a -> b increment: C_b Exp(Log(C_a^-1 C_b))."""
    d = SE3.log(SE3.make(R_a.T @ R_b, R_a.T @ (p_b - p_a)))
    T = SE3.make(R_b, p_b) @ SE3.exp(d)
    return T[:3, :3], T[:3, 3]
