"""The data of one run: the simulator called with the study's settings and the run's seed."""
from __future__ import annotations

import dataclasses
import importlib
import json

import numpy as np

from ..errors import ConfigError


def sim_config(config, seed):
    """The :class:`vins_graph.sim.SimConfig` of run seed ``seed``."""
    from ..sim import SimConfig
    known = {f.name for f in dataclasses.fields(SimConfig)}
    unknown = sorted(set(config.sim_options) - known)
    if unknown:
        raise ConfigError(f"unknown simulator option(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    kwargs = dict(trajectory=config.trajectory, duration=config.duration, seed=int(seed),
                  pixel_noise_px=config.pixel_noise_px, max_features=config.max_features, fov_deg=config.fov_deg)
    kwargs.update(config.sim_options)
    return SimConfig(**kwargs)


def make_dataset(config, seed):
    """Simulate run seed ``seed``; cached, so that the methods of one run share one simulation."""
    from ..sim import simulate
    key = (json.dumps(config.defining(), sort_keys=True, default=str), int(seed))
    if key not in _CACHE:
        _CACHE.clear()      # one run at a time per process: keep memory flat
        _CACHE[key] = simulate(sim_config(config, seed))
    return _CACHE[key]


_CACHE: dict = {}


def import_plugins(modules):
    """Import the modules that register extra estimator families."""
    for name in modules or ():
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"--import {name}: {exc}") from None
