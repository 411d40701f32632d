"""A magnetic scene: a uniform Earth field plus point dipoles, with analytic B and grad B.

Units: B in microtesla, positions in metres, dipole moments in A m^2.  The
gradient is ``G[i, j] = dB_i / dp_j`` in the world frame G.  Outside its
sources a static field is curl- and divergence-free, so ``G`` is symmetric
and traceless; the dipole formula below is, exactly.

A dipole with moment m at q gives, with r = p - q,

    B = c (3 r (m.r) / |r|^5 - m / |r|^3),           c = mu0 / (4 pi) = 0.1 uT m^3 / (A m^2)
    G = c (3 (m r^T + r m^T + (m.r) I) / |r|^5 - 15 (m.r) r r^T / |r|^7)

Scenes (``--mag-scene``)
    ``earth``    47 uT at 64 deg inclination, horizontal part towards +y: uniform, grad B = 0 (the
                 degenerate case, where velocity is not observable from the field).
    ``dipoles``  the Earth field plus 30 dipoles with moments of 1-50 A m^2 in random directions,
                 each placed 0.5-3 m from the path (no closer than 0.5 m to any point of it).
    FILE         a YAML file: ``earth_uT: [bx, by, bz]`` and ``dipoles: [{p: [x, y, z], m: [mx, my, mz]}]``
                 (the ``magscene.yaml`` a simulated dataset carries has this form).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import ConfigError, DatasetError

MU0_4PI_UT = 0.1          # mu0 / (4 pi) in uT m^3 / (A m^2)
EARTH_UT = 47.0
EARTH_INCLINATION_DEG = 64.0
DIPOLES = 30
DIPOLE_MOMENT = (1.0, 50.0)      # A m^2
DIPOLE_DISTANCE = (0.5, 3.0)     # m from the path
SCENES = ("earth", "dipoles")


def earth_field(strength_uT=EARTH_UT, inclination_deg=EARTH_INCLINATION_DEG):
    """The Earth field in G (z up): the horizontal part towards +y, the vertical part downwards."""
    inc = np.deg2rad(inclination_deg)
    return strength_uT * np.array([0.0, np.cos(inc), -np.sin(inc)])


@dataclass
class MagScene:
    earth_uT: np.ndarray = field(default_factory=earth_field)
    dipole_p: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # (K, 3) m
    dipole_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # (K, 3) A m^2
    name: str = "earth"

    def field_and_gradient(self, p, gradient=True):
        """``(B (N, 3), G (N, 3, 3))`` at world points ``p`` (N, 3); ``G`` None without ``gradient``."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        B = np.broadcast_to(self.earth_uT, p.shape).copy()
        G = np.zeros((len(p), 3, 3)) if gradient else None
        if len(self.dipole_p):
            r = p[:, None, :] - self.dipole_p[None]                       # (N, K, 3)
            d2 = np.einsum("nki,nki->nk", r, r)
            inv_d = 1.0 / np.sqrt(d2)
            inv3, inv5 = inv_d ** 3, inv_d ** 5
            m = self.dipole_m[None]
            mr = np.einsum("nki,nki->nk", r, np.broadcast_to(m, r.shape))
            B += MU0_4PI_UT * np.einsum("nk,nki->ni", 3 * mr * inv5, r) \
                - MU0_4PI_UT * np.einsum("nk,ki->ni", inv3, self.dipole_m)
            if gradient:
                sym = (np.einsum("nki,nkj->nkij", np.broadcast_to(m, r.shape), r)
                       + np.einsum("nki,nkj->nkij", r, np.broadcast_to(m, r.shape))
                       + mr[..., None, None] * np.eye(3))
                G += MU0_4PI_UT * (np.einsum("nk,nkij->nij", 3 * inv5, sym)
                                   - np.einsum("nk,nki,nkj->nij", 15 * mr * inv5 * inv_d ** 2, r, r))
        return B, G

    def field_at(self, p):
        """B (N, 3) alone: the array's sensors need no gradient (a fifth of the cost)."""
        return self.field_and_gradient(p, gradient=False)[0]

    def transformed(self, R_w, t_w):
        """The scene in a world moved by x' = R_w x + t_w (moments are vectors, they rotate)."""
        return MagScene(R_w @ self.earth_uT, self.dipole_p @ R_w.T + t_w, self.dipole_m @ R_w.T, self.name)

    def to_dict(self):
        return {"earth_uT": [float(x) for x in self.earth_uT],
                "dipoles": [{"p": [float(x) for x in p], "m": [float(x) for x in m]}
                            for p, m in zip(self.dipole_p, self.dipole_m)]}

    def write(self, path):
        from ..io.atomic import atomic_path
        with atomic_path(path) as tmp:
            tmp.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))


def dipole_scene(rng, path_G, n=DIPOLES, moment=DIPOLE_MOMENT, distance=DIPOLE_DISTANCE, earth_uT=None):
    """Earth field plus ``n`` dipoles placed ``distance`` from the sampled path ``path_G`` (M, 3)."""
    path_G = np.asarray(path_G, dtype=float)
    # the path thinned to ~5 cm steps is dense enough for the 0.5 m clearance test
    step = max(1, int(len(path_G) / max(1.0, _length(path_G) / 0.05)))
    dense = path_G[::step]
    ps, ms = [], []
    for _ in range(n):
        for _try in range(1000):
            u = _unit(rng)
            q = path_G[rng.integers(len(path_G))] + rng.uniform(*distance) * u
            if np.min(np.linalg.norm(dense - q, axis=1)) >= distance[0]:
                break
        else:
            raise ConfigError(f"cannot place a dipole {distance[0]} m or more from the path")
        ps.append(q)
        ms.append(rng.uniform(*moment) * _unit(rng))
    return MagScene(earth_field() if earth_uT is None else np.asarray(earth_uT, float),
                    np.array(ps).reshape(-1, 3), np.array(ms).reshape(-1, 3), "dipoles")


def read_scene(path) -> MagScene:
    """A scene file (see the module docs); problems name the file."""
    from ..io.dataset import read_yaml_mapping
    path = Path(path)
    d = read_yaml_mapping(path, "magnetic scene file not found (use --mag-scene earth, dipoles or a file)")
    if "earth_uT" not in d:
        raise DatasetError(path, "expected a mapping with earth_uT (and optionally dipoles)")
    try:
        earth = np.array(d["earth_uT"], dtype=float)
        dip = d.get("dipoles") or []
        p = np.array([x["p"] for x in dip], dtype=float).reshape(-1, 3)
        m = np.array([x["m"] for x in dip], dtype=float).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(path, f"bad scene entry ({exc}); each dipole needs p: [x, y, z] and m: [mx, my, mz]") \
            from None
    if earth.shape != (3,):
        raise DatasetError(path, f"earth_uT must hold 3 numbers, got {earth.size}")
    if not (np.all(np.isfinite(earth)) and np.all(np.isfinite(p)) and np.all(np.isfinite(m))):
        raise DatasetError(path, "NaN or Inf value")
    return MagScene(earth, p, m, path.stem)


def make_scene(spec, rng, path_G):
    """``earth``, ``dipoles`` or a scene file -> :class:`MagScene`."""
    if spec == "earth":
        return MagScene(name="earth")
    if spec == "dipoles":
        return dipole_scene(rng, path_G)
    return read_scene(spec)


def _unit(rng):
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _length(path_G):
    return float(np.linalg.norm(np.diff(path_G, axis=0), axis=1).sum())
