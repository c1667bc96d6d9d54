"""Helpers for closed-loop tests on the geometry-only bench (exact spot pixels)."""

from __future__ import annotations

import numpy as np

from servo.analysis import summarise_run
from servo.loop import LoopConfig, ServoLoop
from servo.sim import SimulatedBench


def random_move(rig, rng, *, min_px=20.0, max_px=1e9, limit_rad=0.07):
    """Start angles and a target (pixels per camera) both visible in both cameras."""
    while True:
        q0 = rng.uniform(-limit_rad, limit_rad, 2)
        qs = rng.uniform(-limit_rad, limit_rad, 2)
        s0 = SimulatedBench(rig, render=None, initial_rad=q0).ideal_spots()
        st = SimulatedBench(rig, render=None, initial_rad=qs).ideal_spots()
        if any(v is None for v in (*s0.values(), *st.values())):
            continue
        move = np.linalg.norm(s0["left"] - st["left"])
        if min_px <= move <= max_px:
            return q0, st


def closed_loop(rig, calibration, q0, target, *, mode, law, gain=10.0, seconds=1.6,
                mono_jacobian="adaptive"):
    bench = SimulatedBench(rig, render=None, initial_rad=q0)
    cfg = LoopConfig(mode=mode, law=law, gain=gain, mono_jacobian=mono_jacobian)
    loop = ServoLoop(bench, rig.steering, calibration=calibration, config=cfg)
    loop.set_target({c: target[c] for c in cfg.cameras})
    loop.start()
    tel = loop.run(int(seconds / cfg.period_s))
    return tel, summarise_run(tel, gain), bench
