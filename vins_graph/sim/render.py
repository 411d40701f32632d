"""Synthetic image sequences in the EuRoC ASL layout, for testing the front end.

The scene is a closed room, an axis-aligned box whose six faces carry a
procedural texture (blurred random noise at two scales: blobs with corners at
every distance).  Each image is rendered by ray casting: every pixel centre
``(u, v)`` (integers, OpenCV's convention) is undistorted once to a normalized
ray ``(x, y, 1)`` in the camera frame (radtan, iterated to 1e-12), rotated into
the world with the true camera pose ``T_GC = T_GI T_IC``, intersected with the
box from inside, and the face's texture is sampled bilinearly at the hit point.
A point ``X`` on a face is therefore seen exactly at the distorted pixel whose
ray passes through ``X``: the "true projection" a tracker must follow.

:func:`write_asl` writes ``mav0/`` with ``imu0/``, ``cam0/`` (PNG images,
``data.csv``, ``sensor.yaml``) and ``state_groundtruth_estimate0/`` from a
:class:`~vins_graph.io.Dataset` with ground truth, e.g. the simulator's;
:func:`render_sequence` does the whole chain from a ``SimConfig``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ConfigError
from ..frontend.klt import undistort_pixels
from ..io.atomic import atomic_dir
from ..io.dataset import Calibration
from ..rng import stream

@dataclass
class Room:
    """Axis-aligned box ``lo <= x <= hi`` with one texture per face.

    Face ``f``: axis ``f // 2`` at ``lo`` (even f) or ``hi`` (odd f); its texture
    coordinates are the other two axes, in increasing order, in texels from ``lo``.
    """
    lo: np.ndarray
    hi: np.ndarray
    texel_m: float
    textures: list     # six float32 arrays (rows along the second in-plane axis)

    @classmethod
    def around(cls, positions, margin=(2.5, 2.5, 1.5), texel_m=None, seed=0):
        """A room enclosing ``positions`` (N, 3) with ``margin`` metres to every wall.

        The default texel keeps the fine blobs (2.5 texels) at about 1.2 px or more
        on the farthest wall of a 458 px focal length camera: no aliasing.
        """
        positions = np.atleast_2d(positions)
        margin = np.broadcast_to(np.asarray(margin, dtype=float), (3,))
        lo, hi = positions.min(axis=0) - margin, positions.max(axis=0) + margin
        if texel_m is None:
            texel_m = max(0.01, 1.2 * float(np.linalg.norm(hi - lo)) / 458.0 / 2.5)
        return cls.make(lo, hi, texel_m, seed)

    @classmethod
    def make(cls, lo, hi, texel_m=0.01, seed=0):
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if np.any(hi - lo <= 0):
            raise ConfigError(f"room bounds must satisfy lo < hi, got {lo} .. {hi}")
        rng = stream(seed, "map")
        textures = []
        for f in range(6):
            a, b = _in_plane(f // 2)
            shape = (int(np.ceil((hi[b] - lo[b]) / texel_m)) + 2, int(np.ceil((hi[a] - lo[a]) / texel_m)) + 2)
            textures.append(_texture(rng, shape))
        return cls(lo, hi, float(texel_m), textures)

    def intersect(self, p_G, d_G):
        """First hit of rays ``p_G + s d_G`` (s > 0) with the walls, from inside: (points, face)."""
        p_G = np.asarray(p_G, dtype=float)
        d = np.atleast_2d(np.asarray(d_G, dtype=float))
        if np.any(p_G <= self.lo) or np.any(p_G >= self.hi):
            raise ConfigError(f"camera at {np.round(p_G, 3)} is outside the room {self.lo} .. {self.hi}")
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (np.where(d > 0, self.hi, self.lo) - p_G) / d
        s[~(s > 0)] = np.inf      # d = 0 along an axis: that pair of walls is never hit
        axis = np.argmin(s, axis=1)
        rows = np.arange(len(d))
        s_hit = s[rows, axis]
        face = 2 * axis + (d[rows, axis] > 0)
        return p_G + s_hit[:, None] * d, face

    def sample(self, X, face):
        """Texture values at points ``X`` on faces ``face`` (bilinear)."""
        out = np.empty(len(X), np.float32)
        for f in range(6):
            m = face == f
            if not m.any():
                continue
            a, b = _in_plane(f // 2)
            tex = self.textures[f]
            col = (X[m, a] - self.lo[a]) / self.texel_m
            row = (X[m, b] - self.lo[b]) / self.texel_m
            out[m] = _bilinear(tex, row, col)
        return out


def _in_plane(axis):
    return [k for k in range(3) if k != axis]


def _texture(rng, shape):
    """Blurred noise at two scales (about 2.5 and 12 texels), contrast 20..235."""
    fine = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 2.5)
    coarse = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 12.0)
    tex = fine / fine.std() + 0.7 * coarse / coarse.std()
    lo, hi = np.percentile(tex, [1, 99])
    return np.clip(20 + 215 * (tex - lo) / (hi - lo), 0, 255).astype(np.float32)


def _bilinear(img, row, col):
    r0 = np.clip(np.floor(row).astype(int), 0, img.shape[0] - 2)
    c0 = np.clip(np.floor(col).astype(int), 0, img.shape[1] - 2)
    fr, fc = row - r0, col - c0
    top = img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc
    bottom = img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc
    return top * (1 - fr) + bottom * fr


class Renderer:
    """Ray-cast images of a :class:`Room` with the camera of ``calib``."""

    def __init__(self, calib: Calibration, room: Room):
        self.calib, self.room = calib, room
        u, v = np.meshgrid(np.arange(calib.width, dtype=float), np.arange(calib.height, dtype=float))
        uv = np.column_stack([u.ravel(), v.ravel()])
        xy = undistort_pixels(calib, uv)
        self.rays_C = np.column_stack([xy, np.ones(len(xy))])

    def render(self, R_GC, p_GC, noise_sigma=0.0, rng=None):
        """uint8 image seen by a camera at ``(R_GC, p_GC)``; optional Gaussian pixel noise."""
        X, face = self.room.intersect(p_GC, self.rays_C @ np.asarray(R_GC).T)
        img = self.room.sample(X, face)
        if noise_sigma > 0:
            img = img + noise_sigma * rng.standard_normal(img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(self.calib.height, self.calib.width)

    def world_point(self, R_GC, p_GC, uv_undistorted):
        """Wall points seen at undistorted pixels ``uv`` from ``(R_GC, p_GC)`` (the tracker's output)."""
        c = self.calib
        xy = (np.atleast_2d(uv_undistorted) - [c.cx, c.cy]) / [c.fx, c.fy]
        return self.room.intersect(p_GC, np.column_stack([xy, np.ones(len(xy))]) @ np.asarray(R_GC).T)[0]


def project_undistorted(calib, R_GC, p_GC, X_G):
    """Undistorted pixels ``K x_C / z_C`` of world points, and their depth."""
    x_C = (np.atleast_2d(X_G) - p_GC) @ np.asarray(R_GC)
    z = x_C[:, 2]
    return x_C[:, :2] / z[:, None] * [calib.fx, calib.fy] + [calib.cx, calib.cy], z


# -------------------------------------------------------------- ASL output

def camera_poses(dataset, times):
    """True camera poses ``(R_GC, p_GC)`` at ``times`` from the dataset's ground truth."""
    gt = dataset.groundtruth
    if gt is None:
        raise ConfigError("rendering images needs a dataset with ground truth")
    at = gt.at(times)
    R_GI, p_GI = Rotation.from_quat(at.q_GI).as_matrix(), at.p_GI
    T_IC = dataset.calibration.T_IC
    return R_GI @ T_IC[:3, :3], p_GI + R_GI @ T_IC[:3, 3]


def write_asl(out, dataset, room: Room | None = None, noise_sigma=0.0, seed=0, progress=False):
    """Render ``dataset``'s camera frames and write an ASL ``mav0`` folder at ``out``.

    Times are written as integer nanoseconds, ``round(t * 1e9)``.  Returns the
    :class:`Room` used (its geometry is the true scene).
    """
    times = np.asarray(dataset.frame_times, dtype=float)
    R_GC, p_GC = camera_poses(dataset, times)
    room = room or Room.around(p_GC, seed=seed)
    renderer = Renderer(dataset.calibration, room)
    rng = stream(seed, "pixel")
    ns = np.rint(times * 1e9).astype(np.int64)
    out = Path(out)
    iterator = zip(ns, R_GC, p_GC)
    if progress:
        from tqdm import tqdm
        iterator = tqdm(iterator, total=len(ns), desc="render", unit="frame")
    with atomic_dir(out) as tmp:
        (tmp / "cam0" / "data").mkdir(parents=True)
        for k, R, p in iterator:
            cv2.imwrite(str(tmp / "cam0" / "data" / f"{k}.png"), renderer.render(R, p, noise_sigma, rng))
        (tmp / "cam0" / "data.csv").write_text(
            "#timestamp [ns],filename\n" + "".join(f"{k},{k}.png\n" for k in ns))
        _write_sensor_yamls(tmp, dataset.calibration)
        _write_imu(tmp / "imu0" / "data.csv", dataset.imu)
        _write_groundtruth(tmp / "state_groundtruth_estimate0" / "data.csv", dataset.groundtruth)
    return room


def _yaml_matrix(T):
    return "  cols: 4\n  rows: 4\n  data: [" + ", ".join(f"{x:.15g}" for x in np.asarray(T).ravel()) + "]\n"


def _write_sensor_yamls(root, c: Calibration):
    dist = c.distortion if c.distortion_model == "radtan" else np.zeros(4)
    (root / "cam0" / "sensor.yaml").write_text(
        "# General sensor definitions.\nsensor_type: camera\ncomment: rendered by vins_graph.sim.render\n\n"
        "# Sensor extrinsics wrt. the body-frame.\nT_BS:\n" + _yaml_matrix(c.T_IC) +
        f"\n# Camera specific definitions.\nrate_hz: {c.camera_rate_hz:g}\nresolution: [{c.width}, {c.height}]\n"
        f"camera_model: pinhole\nintrinsics: [{c.fx:.15g}, {c.fy:.15g}, {c.cx:.15g}, {c.cy:.15g}] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: [{', '.join(f'{x:.15g}' for x in dist)}]\n")
    (root / "imu0").mkdir(parents=True, exist_ok=True)
    (root / "imu0" / "sensor.yaml").write_text(
        "# General sensor definitions.\nsensor_type: imu\ncomment: rendered by vins_graph.sim.render\n\n"
        "# Sensor extrinsics wrt. the body-frame.\nT_BS:\n" + _yaml_matrix(np.eye(4)) +
        f"rate_hz: {c.imu_rate_hz:g}\n\n# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {c.gyro_noise_density:.6g}     # [ rad / s / sqrt(Hz) ]\n"
        f"gyroscope_random_walk: {c.gyro_random_walk:.6g}       # [ rad / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_noise_density: {c.accel_noise_density:.6g}  # [ m / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_random_walk: {c.accel_random_walk:.6g}    # [ m / s^3 / sqrt(Hz) ]\n")


def _write_imu(path, imu):
    path.parent.mkdir(parents=True, exist_ok=True)
    ns = np.rint(np.asarray(imu.t) * 1e9).astype(np.int64)
    head = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
    rows = "".join(f"{k}," + ",".join(f"{x:.17g}" for x in (*w, *a)) + "\n" for k, w, a in zip(ns, imu.gyro, imu.accel))
    path.write_text(head + rows)


def _write_groundtruth(path, gt):
    if gt is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    from ..io.estimate import EUROC_LONG
    ns = np.rint(np.asarray(gt.t) * 1e9).astype(np.int64)
    q = np.asarray(gt.q_GI)
    data = np.column_stack([gt.p_GI, q[:, 3], q[:, :3], gt.v_GI, gt.bg, gt.ba])
    path.write_text("#" + ",".join(EUROC_LONG) + "\n" +
                    "".join(f"{k}," + ",".join(f"{x:.17g}" for x in row) + "\n" for k, row in zip(ns, data)))


def euroc_like_sim_config(**kw):
    """A SimConfig with EuRoC's rates, intrinsics, radtan coefficients and IMU noise (circle, 10 s)."""
    from . import SimConfig
    base = dict(trajectory="circle", duration=10.0, imu_rate_hz=200.0, camera_rate_hz=20.0, distortion=True)
    base.update(kw)
    return SimConfig(**base)


def render_sequence(out, sim_config=None, noise_sigma=0.0, seed=None, progress=False):
    """Simulate with ``vins_graph.sim.simulate`` (EuRoC-like calibration) and write its ASL folder.

    Returns ``(dataset, room)``: the simulated dataset (its IMU and ground truth
    are the ones written) and the rendered room.
    """
    from . import simulate
    sim_config = sim_config or euroc_like_sim_config()
    ds = simulate(sim_config)
    seed = ds.meta.get("seed", 0) if seed is None else seed
    return ds, write_asl(out, ds, noise_sigma=noise_sigma, seed=int(seed or 0), progress=progress)
