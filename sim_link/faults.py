"""Seeded fault injection: the link (loss per direction, latency and jitter, cuts) and the
vehicle (estimator loss, position reset, loss of thrust authority).

All random draws come from one ``numpy.random.Generator`` per direction, seeded from the vehicle's
seed, so that a run is reproducible given the same traffic. Times are simulated seconds since boot.
"""

from __future__ import annotations

import numpy as np

from sim_link.config import FaultConfig


def _in(intervals, t: float) -> bool:
    return any(a <= t < b for a, b in intervals)


class LinkFaults:
    """Decides, per datagram, whether it is dropped and how long it is delayed (wall seconds are
    the simulated ones divided by the speed factor; the server does that conversion)."""

    def __init__(self, cfg: FaultConfig, seed: int):
        self.cfg = cfg
        ss = np.random.SeedSequence([int(seed), 0x51A1])
        rx, tx = ss.spawn(2)
        self._rng = {"rx": np.random.default_rng(rx), "tx": np.random.default_rng(tx)}

    def cut(self, t: float) -> bool:
        return _in(self.cfg.link_cut, t)

    def drop(self, direction: str, t: float) -> bool:
        if self.cut(t):
            return True
        p = self.cfg.loss_rx if direction == "rx" else self.cfg.loss_tx
        return bool(p > 0 and self._rng[direction].random() < p)

    def delay(self, direction: str) -> float:
        """Added one-way latency (s) of the next datagram: latency +- uniform jitter."""
        if self.cfg.latency <= 0:
            return 0.0
        j = self.cfg.jitter
        return float(self.cfg.latency + (self._rng[direction].uniform(-j, j) if j > 0 else 0.0))


class VehicleFaults:
    """Estimator and actuator faults on the simulated clock."""

    def __init__(self, cfg: FaultConfig):
        self.cfg = cfg
        self._resets = sorted(cfg.position_reset, key=lambda r: r.t)
        self._next_reset = 0
        self._thrust = sorted((e.t, e.scale) for e in cfg.thrust_loss)
        self._estimator_loss = list(cfg.estimator_loss)

    def estimator_lost(self, t: float) -> bool:
        return _in(self._estimator_loss, t)

    def lose_estimator(self, t: float, seconds: float) -> None:
        """The estimator is lost from t for ``seconds`` (the control hook's fault, now)."""
        self._estimator_loss.append((t, t + seconds))

    def lose_thrust(self, t: float, scale: float) -> None:
        """From t on, every rotor gives ``scale`` of its commanded thrust."""
        self._thrust = sorted([*self._thrust, (t, scale)])

    def due_resets(self, t: float) -> list[np.ndarray]:
        """Position resets (ENU offsets) that fall due at or before t, each returned once."""
        out = []
        while self._next_reset < len(self._resets) and self._resets[self._next_reset].t <= t:
            out.append(np.asarray(self._resets[self._next_reset].offset, dtype=float))
            self._next_reset += 1
        return out

    def thrust_scale(self, t: float) -> float:
        scale = 1.0
        for t_e, s_e in self._thrust:
            if t_e <= t:
                scale = s_e
        return scale
