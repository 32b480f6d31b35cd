"""The simulator's GNSS receiver: a slow bias, white noise and occasional multipath jumps.

Error model (per horizontal axis; vertical twice as large), ``noise_m`` = the bias's RMS horizontal size:
- bias: first-order Gauss-Markov, ``b_k = phi b_{k-1} + w``, ``phi = exp(-dt / tau)``, stationary RMS
  ``noise_m`` (tau 60 s: a receiver's error wanders over a minute, as satellite geometry and
  atmosphere change);
- white noise: 0.5 m + 5 % of ``noise_m`` per fix;
- multipath: jumps start as a Poisson process (one a minute on average), last 2-8 s and displace the fix
  by 2-6 x ``noise_m`` in a random direction (urban canyons: a reflected signal replaces the direct one).

The covariance each fix reports is honest about what the receiver can know: the model's own 1-sigma
(bias and white noise together) and, during a jump, an inflated one (receivers see the degraded
geometry), but not the jump itself. ``noise_m`` 0 keeps the simulator's legacy small error (~1 m).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TAU_S = 60.0
JUMPS_PER_S = 1.0 / 60.0
JUMP_S = (2.0, 8.0)
JUMP_SIGMAS = (2.0, 6.0)


@dataclass
class GnssError:
    """A stateful error generator; call :meth:`step` once per fix in time order."""

    noise_m: float
    rng: np.random.Generator
    bias: np.ndarray = None  # (3,) m
    jump: np.ndarray = None  # (3,) m, zero outside a jump
    jump_left_s: float = 0.0
    last_s: float | None = None

    def __post_init__(self):
        per_axis = self.noise_m / math.sqrt(2.0)
        self.bias = self.rng.normal(0.0, per_axis, 3) * np.array([1.0, 1.0, 2.0]) if self.noise_m > 0 else np.zeros(3)
        self.jump = np.zeros(3)

    @property
    def white_m(self) -> float:
        return 0.5 + 0.05 * self.noise_m

    def step(self, t_s: float) -> tuple[np.ndarray, float]:
        """(3,) error (m, ENU) of the fix at time ``t_s`` and the horizontal 1-sigma it reports."""
        if self.noise_m <= 0:
            return self._legacy()
        dt = 0.1 if self.last_s is None else max(t_s - self.last_s, 1e-3)
        self.last_s = t_s
        per_axis = self.noise_m / math.sqrt(2.0)
        phi = math.exp(-dt / TAU_S)
        scale = np.array([1.0, 1.0, 2.0])
        self.bias = phi * self.bias + self.rng.normal(0.0, per_axis * math.sqrt(1 - phi * phi), 3) * scale
        if self.jump_left_s > 0:
            self.jump_left_s -= dt
            if self.jump_left_s <= 0:
                self.jump[:] = 0.0
        elif self.rng.random() < JUMPS_PER_S * dt:
            self.jump_left_s = float(self.rng.uniform(*JUMP_S))
            a = self.rng.uniform(0, 2 * math.pi)
            size = float(self.rng.uniform(*JUMP_SIGMAS)) * self.noise_m
            self.jump = np.array([size * math.cos(a), size * math.sin(a), 0.0])
        err = self.bias + self.jump + self.rng.normal(0.0, self.white_m, 3) * scale
        sigma = math.hypot(self.noise_m, self.white_m * math.sqrt(2.0)) / math.sqrt(2.0)
        return err, sigma * (3.0 if self.jump_left_s > 0 else 1.0)

    def _legacy(self) -> tuple[np.ndarray, float]:
        """The simulator's original error: a ~1 m wandering bias plus 0.5 m noise, reported as 1.5 m."""
        self.bias[:2] = 0.98 * self.bias[:2] + self.rng.normal(0.0, 0.15, 2)
        err = np.zeros(3)
        err[:2] = self.bias[:2] + self.rng.normal(0.0, 0.5, 2)
        return err, 1.5
