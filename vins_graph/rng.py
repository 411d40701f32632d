"""Seeded random streams, one generator per purpose.

One ``--seed`` derives independent streams through ``numpy.random.SeedSequence``
so that changing how one stream is used leaves the others unchanged.
"""
import numpy as np

# appended streams leave the earlier ones unchanged (SeedSequence children are numbered)
STREAMS = ("map", "imu", "pixel", "init", "trajectory", "magscene", "mag")


def streams(seed):
    """{name: Generator} for the map, IMU noise, pixel noise, initial-state draw, seeded trajectories, the
    magnetic scene (dipole placement) and the magnetometer noise."""
    children = np.random.SeedSequence(int(seed)).spawn(len(STREAMS))
    return {name: np.random.Generator(np.random.PCG64(c)) for name, c in zip(STREAMS, children)}


def stream(seed, name):
    return streams(seed)[name]
