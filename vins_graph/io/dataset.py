"""The Dataset: calibration, IMU samples, feature tracks and optional truth.

A dataset folder holds ``calibration.yaml``, ``imu.csv``, ``features.csv``
and, for simulated data, ``groundtruth.csv`` and ``landmarks.csv``.  The same
:class:`Dataset` object comes from a folder, the built-in EuRoC data, an ASL
folder or the simulator in memory; estimators only ever see this object.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..conventions import GRAVITY_G, STATE_COLUMNS, TIME_FMT, VALUE_FMT
from ..errors import DatasetError
from .atomic import atomic_path
from .mag import MagArray, MagData, MagFieldTruth, read_mag, read_magfield, write_mag, write_magfield
from .table import LINE, check_quaternions, check_times, read_csv_columns, write_csv

FORMAT_VERSION = 1


@dataclass
class Calibration:
    """Camera and IMU calibration.  ``T_IC`` is the camera pose in the IMU frame."""
    fx: float = 458.654
    fy: float = 457.296
    cx: float = 367.215
    cy: float = 248.375
    width: int = 752
    height: int = 480
    distortion_model: str = "none"          # "none" or "radtan"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))  # k1, k2, p1, p2
    distorted_measurements: bool = False    # features.csv pixels are distorted
    T_IC: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_rate_hz: float = 10.0
    pixel_noise_px: float = 1.0
    imu_rate_hz: float = 400.0
    gyro_noise_density: float = 1.6968e-04   # rad/s/sqrt(Hz)
    accel_noise_density: float = 2.0e-03     # m/s^2/sqrt(Hz)
    gyro_random_walk: float = 1.9393e-05     # rad/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-03       # m/s^3/sqrt(Hz)
    gravity: np.ndarray = field(default_factory=lambda: GRAVITY_G.copy())
    magnetometer: MagArray | None = None    # the array's geometry and noise, when the data has mag.csv

    @property
    def K(self):
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def normalize(self, uv):
        """Pixels of features.csv -> undistorted normalized image coordinates."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if self.distorted_measurements and self.distortion_model == "radtan":
            import cv2
            # OpenCV's default iteration count leaves ~0.5 px at the image edges
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
            return cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.distortion, R=np.eye(3), P=np.eye(3),
                                       criteria=criteria).reshape(-1, 2)
        return (uv - [self.cx, self.cy]) / [self.fx, self.fy]

    def to_dict(self):
        return {
            "format_version": FORMAT_VERSION,
            "camera": {
                "model": "pinhole", "width": int(self.width), "height": int(self.height),
                "intrinsics": [float(self.fx), float(self.fy), float(self.cx), float(self.cy)],
                "distortion_model": self.distortion_model,
                "distortion_coeffs": [float(x) for x in self.distortion],
                "measurements": "distorted" if self.distorted_measurements else "undistorted",
                "rate_hz": float(self.camera_rate_hz),
                "pixel_noise_px": float(self.pixel_noise_px),
                "T_IC": [[float(x) for x in row] for row in self.T_IC],
            },
            "imu": {
                "rate_hz": float(self.imu_rate_hz),
                "gyro_noise_density": float(self.gyro_noise_density),
                "accel_noise_density": float(self.accel_noise_density),
                "gyro_random_walk": float(self.gyro_random_walk),
                "accel_random_walk": float(self.accel_random_walk),
            },
            "gravity": [float(x) for x in self.gravity],
            **({} if self.magnetometer is None else {"magnetometer": self.magnetometer.to_dict()}),
        }

    @classmethod
    def from_dict(cls, d, path="calibration.yaml"):
        try:
            version = d["format_version"]
            if version != FORMAT_VERSION:
                raise DatasetError(path, f"unsupported format_version {version} (expected {FORMAT_VERSION})")
            cam, imu = d["camera"], d["imu"]
            fx, fy, cx, cy = (float(x) for x in cam["intrinsics"])
            T_IC = np.array(cam["T_IC"], dtype=float)
            if T_IC.shape != (4, 4):
                raise DatasetError(path, f"camera.T_IC must be 4x4, got shape {T_IC.shape}")
            calib = cls(
                fx=fx, fy=fy, cx=cx, cy=cy, width=int(cam["width"]), height=int(cam["height"]),
                distortion_model=str(cam.get("distortion_model", "none")),
                distortion=np.array(cam.get("distortion_coeffs", [0, 0, 0, 0]), dtype=float),
                distorted_measurements=cam.get("measurements", "undistorted") == "distorted",
                T_IC=T_IC, camera_rate_hz=float(cam["rate_hz"]),
                pixel_noise_px=float(cam.get("pixel_noise_px", 1.0)),
                imu_rate_hz=float(imu["rate_hz"]),
                gyro_noise_density=float(imu["gyro_noise_density"]),
                accel_noise_density=float(imu["accel_noise_density"]),
                gyro_random_walk=float(imu["gyro_random_walk"]),
                accel_random_walk=float(imu["accel_random_walk"]),
                gravity=np.array(d.get("gravity", GRAVITY_G), dtype=float),
                magnetometer=None if d.get("magnetometer") is None else MagArray.from_dict(d["magnetometer"], path),
            )
        except DatasetError:
            raise
        except KeyError as exc:
            raise DatasetError(path, f"missing key {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise DatasetError(path, f"bad value ({exc})") from None
        numbers = np.concatenate([[fx, fy, cx, cy], calib.distortion, T_IC.ravel(), calib.gravity])
        if not np.all(np.isfinite(numbers)):
            raise DatasetError(path, "NaN or Inf value")
        if calib.distortion_model not in ("none", "radtan"):
            raise DatasetError(path, f"unknown distortion_model {calib.distortion_model!r} (none, radtan)")
        if calib.distortion.shape != (4,):
            raise DatasetError(path, f"camera.distortion_coeffs must hold 4 numbers (k1, k2, p1, p2), "
                                     f"got {calib.distortion.size}")
        R_IC = T_IC[:3, :3]
        # loose enough for calibrations printed with 6 digits, tight enough to catch a wrong matrix
        if (np.abs(R_IC.T @ R_IC - np.eye(3)).max() > 1e-4 or np.linalg.det(R_IC) < 0
                or np.abs(T_IC[3] - [0, 0, 0, 1]).max() > 1e-9):
            raise DatasetError(path, "camera.T_IC is not a rigid transform (rotation block not orthonormal "
                                     "or last row not 0 0 0 1)")
        positive = {"intrinsics fx": fx, "intrinsics fy": fy, "width": calib.width, "height": calib.height,
                    "camera rate_hz": calib.camera_rate_hz, "imu rate_hz": calib.imu_rate_hz}
        bad = [k for k, v in positive.items() if not v > 0]
        if bad:
            raise DatasetError(path, f"{', '.join(bad)} must be positive")
        return calib


@dataclass
class ImuData:
    t: np.ndarray       # (N,) seconds
    gyro: np.ndarray    # (N, 3) rad/s, I frame
    accel: np.ndarray   # (N, 3) m/s^2 specific force, I frame

    def segment(self, ta, tb, eps=1e-9):
        """``(t, gyro, accel)`` spanning ``[ta, tb]``: the samples inside, and the ends interpolated
        linearly where no sample falls on them.  Both estimators integrate between consecutive
        rows with the midpoint of the two (second order in the step)."""
        t = self.t
        i0 = np.searchsorted(t, ta + eps, side="right")
        i1 = np.searchsorted(t, tb - eps, side="left")

        def at(x):
            k = int(np.clip(np.searchsorted(t, x), 1, len(t) - 1))
            if abs(t[k] - x) <= eps:
                return self.gyro[k], self.accel[k]
            if abs(t[k - 1] - x) <= eps:
                return self.gyro[k - 1], self.accel[k - 1]
            a = (x - t[k - 1]) / (t[k] - t[k - 1])
            return ((1 - a) * self.gyro[k - 1] + a * self.gyro[k],
                    (1 - a) * self.accel[k - 1] + a * self.accel[k])

        ga, aa = at(ta)
        gb, ab = at(tb)
        ts = np.concatenate([[ta], t[i0:i1], [tb]])
        return ts, np.vstack([ga, self.gyro[i0:i1], gb]), np.vstack([aa, self.accel[i0:i1], ab])


@dataclass
class Features:
    """Feature observations, one row each; rows sorted by time."""
    t: np.ndarray           # (M,)
    camera: np.ndarray      # (M,) int
    feature_id: np.ndarray  # (M,) int
    uv: np.ndarray          # (M, 2) pixels

    def frames(self):
        """List of (t, feature_ids, uv) per camera frame, in time order."""
        if len(self.t) == 0:
            return []
        cut = np.flatnonzero(np.diff(self.t) != 0) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [len(self.t)]])
        return [(self.t[a], self.feature_id[a:b], self.uv[a:b]) for a, b in zip(starts, ends)]


@dataclass
class GroundTruth:
    t: np.ndarray
    p_GI: np.ndarray        # (N, 3)
    q_GI: np.ndarray        # (N, 4) x, y, z, w
    v_GI: np.ndarray        # (N, 3)
    bg: np.ndarray          # (N, 3)
    ba: np.ndarray          # (N, 3)

    def at(self, t):
        """The ground truth at times ``t`` (clipped to its span), by :mod:`vins_graph.io.interpolate`."""
        from .interpolate import interpolate_states
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p, q, v, bg, ba = interpolate_states(self.t, t, self.p_GI, self.q_GI, self.v_GI, (self.bg, self.ba))
        return GroundTruth(np.clip(t, self.t[0], self.t[-1]), p, q, v, bg, ba)

    def state(self, t):
        """``(R_GI, p_GI, v_GI, b_g, b_a)`` at one time inside the ground truth's span."""
        from ..errors import ConfigError
        if t < self.t[0] - 1e-9 or t > self.t[-1] + 1e-9:
            raise ConfigError(f"time {t:.9f} is outside the ground truth ({self.t[0]:.3f}..{self.t[-1]:.3f} s)")
        g = self.at([t])
        from scipy.spatial.transform import Rotation
        return Rotation.from_quat(g.q_GI[0]).as_matrix(), g.p_GI[0], g.v_GI[0], g.bg[0], g.ba[0]


@dataclass
class Dataset:
    calibration: Calibration
    imu: ImuData
    features: Features
    groundtruth: GroundTruth | None = None
    landmarks: dict | None = None   # {"id": (L,), "p_G": (L, 3)}
    camera_times: np.ndarray | None = None  # frame times, including frames with no features
    meta: dict = field(default_factory=dict)  # name, seed, source, ...
    mag: MagData | None = None                # magnetometer array samples (mag.csv)
    magfield: MagFieldTruth | None = None     # true world field and gradient at the IMU (magfield.csv)
    magscene: object | None = None            # the simulated scene (sim.magfield.MagScene, magscene.yaml)

    @property
    def frame_times(self):
        if self.camera_times is not None:
            return self.camera_times
        return np.unique(self.features.t)

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)

    def transformed_world(self, R_w, t_w):
        """The same recording in a world moved by x' = R_w x + t_w.

        ``R_w`` must be a rotation about gravity.  IMU and camera measurements
        live in the body frames and do not change, so the noise is the same.
        """
        gt, lm = self.groundtruth, self.landmarks
        if gt is not None:
            from scipy.spatial.transform import Rotation
            q = (Rotation.from_matrix(R_w) * Rotation.from_quat(gt.q_GI)).as_quat()
            gt = GroundTruth(gt.t, gt.p_GI @ R_w.T + t_w, q, gt.v_GI @ R_w.T, gt.bg, gt.ba)
        if lm is not None:
            lm = {"id": lm["id"], "p_G": np.asarray(lm["p_G"]) @ R_w.T + t_w}
        # the array measures in the body frames, so mag.csv does not change with the field's world
        truth = None if self.magfield is None else self.magfield.transformed(R_w)
        scene = None if self.magscene is None else self.magscene.transformed(R_w, t_w)
        return self.replace(groundtruth=gt, landmarks=lm, magfield=truth, magscene=scene)


# ---------------------------------------------------------------- writing

def write_dataset(ds: Dataset, out):
    """Write a dataset folder; each file is written atomically."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    calib = ds.calibration.to_dict()
    if ds.meta:
        calib["dataset"] = _plain(ds.meta)
    if ds.camera_times is not None:
        calib["camera"]["frame_times_file"] = "frames.csv"
        write_csv(out / "frames.csv", ["t"], [ds.camera_times], [TIME_FMT])
    with atomic_path(out / "calibration.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(calib, sort_keys=False))
    imu = ds.imu
    write_csv(out / "imu.csv", ["t", "wx", "wy", "wz", "ax", "ay", "az"],
              [imu.t, *imu.gyro.T, *imu.accel.T], [TIME_FMT] + [VALUE_FMT] * 6)
    f = ds.features
    write_csv(out / "features.csv", ["t", "camera", "feature_id", "u", "v"],
              [f.t, f.camera, f.feature_id, *f.uv.T], [TIME_FMT, "%d", "%d", "%.6f", "%.6f"])
    if ds.groundtruth is not None:
        write_groundtruth(out / "groundtruth.csv", ds.groundtruth)
    if ds.landmarks is not None:
        lm = ds.landmarks
        write_csv(out / "landmarks.csv", ["feature_id", "x", "y", "z"],
                  [lm["id"], *np.asarray(lm["p_G"]).T], ["%d"] + [VALUE_FMT] * 3)
    if ds.mag is not None:
        write_mag(out / "mag.csv", ds.mag)
    if ds.magfield is not None:
        write_magfield(out / "magfield.csv", ds.magfield)
    if ds.magscene is not None:
        ds.magscene.write(out / "magscene.yaml")


def write_groundtruth(path, gt: GroundTruth):
    write_csv(path, STATE_COLUMNS,
              [gt.t, *gt.p_GI.T, *gt.q_GI.T, *gt.v_GI.T, *gt.bg.T, *gt.ba.T],
              [TIME_FMT] + [VALUE_FMT] * 16)


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


# ---------------------------------------------------------------- reading

def read_yaml_mapping(path, missing="file not found"):
    """A YAML file that must hold a mapping; problems are DatasetErrors naming the file (and line)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, missing)
    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        raise DatasetError(path, "malformed YAML", row=None if line is None else line + 1) from None
    if not isinstance(d, dict):
        raise DatasetError(path, "expected a YAML mapping")
    return d


def read_calibration(path):
    d = read_yaml_mapping(path)
    return Calibration.from_dict(d, path), d


def read_imu(path):
    c = read_csv_columns(path, ["t", "wx", "wy", "wz", "ax", "ay", "az"])
    check_times(path, c["t"], c[LINE], what="IMU timestamp")
    return ImuData(c["t"], np.column_stack([c["wx"], c["wy"], c["wz"]]),
                   np.column_stack([c["ax"], c["ay"], c["az"]]))


def read_features(path):
    c = read_csv_columns(path, ["t", "feature_id", "u", "v"], optional=["camera"])
    check_times(path, c["t"], c[LINE], strict=False, what="feature timestamp")
    cam = c.get("camera", np.zeros_like(c["t"])).astype(int)
    fid = c["feature_id"].astype(np.int64)
    # a feature id may appear once per frame
    key = np.stack([c["t"], cam, fid], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    if len(first) != len(fid):
        dup = np.setdiff1d(np.arange(len(fid)), first)[0]
        raise DatasetError(path, f"feature {fid[dup]} observed twice at t={c['t'][dup]:.9f}", row=int(c[LINE][dup]))
    return Features(c["t"], cam, fid, np.column_stack([c["u"], c["v"]]))


def read_groundtruth(path):
    c = read_csv_columns(path, STATE_COLUMNS[:8], optional=STATE_COLUMNS[8:])
    check_times(path, c["t"], c[LINE])
    q = check_quaternions(path, np.column_stack([c[k] for k in ("qx", "qy", "qz", "qw")]), c[LINE])
    n = len(c["t"])

    def block(names):
        return np.column_stack([c[k] for k in names]) if all(k in c for k in names) else np.zeros((n, 3))
    return GroundTruth(c["t"], np.column_stack([c["px"], c["py"], c["pz"]]), q,
                       block(["vx", "vy", "vz"]), block(["bgx", "bgy", "bgz"]), block(["bax", "bay", "baz"]))


def read_dataset(folder) -> Dataset:
    """Read a dataset folder written by :func:`write_dataset` (or by hand)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(folder, "dataset folder not found")
    calib, raw = read_calibration(folder / "calibration.yaml")
    imu = read_imu(folder / "imu.csv")
    feats = read_features(folder / "features.csv")
    gt = read_groundtruth(folder / "groundtruth.csv") if (folder / "groundtruth.csv").exists() else None
    lm = None
    if (folder / "landmarks.csv").exists():
        c = read_csv_columns(folder / "landmarks.csv", ["feature_id", "x", "y", "z"])
        lm = {"id": c["feature_id"].astype(np.int64), "p_G": np.column_stack([c["x"], c["y"], c["z"]])}
    cam_times = None
    frames_file = raw.get("camera", {}).get("frame_times_file")
    if frames_file:
        c = read_csv_columns(folder / frames_file, ["t"])
        check_times(folder / frames_file, c["t"], c[LINE], what="frame timestamp")
        cam_times = c["t"]
    meta = dict(raw.get("dataset") or {})
    meta.setdefault("source", str(folder))
    mag = read_mag(folder / "mag.csv", calib.magnetometer) if (folder / "mag.csv").exists() else None
    truth = read_magfield(folder / "magfield.csv") if (folder / "magfield.csv").exists() else None
    scene = None
    if (folder / "magscene.yaml").exists():
        from ..sim.magfield import read_scene
        scene = read_scene(folder / "magscene.yaml")
    return Dataset(calib, imu, feats, gt, lm, cam_times, meta, mag, truth, scene)
