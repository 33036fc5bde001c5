"""The privacy accountant: (ε, δ) of S rounds of the Gaussian mechanism, full participation.

Every vehicle takes part in every round (no subsampling, so no amplification), and each
round releases the sum of clipped updates plus N(0, (z·C)²): a Gaussian mechanism of
sensitivity C and noise multiplier z (:mod:`federated.federation.privacy`).

- **RDP** (Mironov 2017): one release is (α, α/(2z²))-Rényi-DP for every order α > 1;
  S releases compose additively, ρ(α) = S·α/(2z²). Converted to (ε, δ) by
  ε = min_α [ρ(α) + log((α−1)/α) − (log δ + log α)/(α−1)] (Canonne, Kamath & Steinke
  2020, Prop. 12; Balle et al. 2020), over the orders of Google's ``dp_accounting``
  (:data:`ORDERS`), so the value equals its ``RdpAccountant``'s. This is the number
  drivefed reports.
- **Exact** (Balle & Wang 2018, analytic Gaussian mechanism; Dong, Roth & Su 2019): S
  Gaussian releases of the same sensitivity are one Gaussian with μ = √S/z, whose tight
  δ(ε) = Φ(−ε/μ + μ/2) − e^ε Φ(−ε/μ − μ/2); solved for ε. A lower bound the RDP value
  must stay above, reported beside it.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq
from scipy.stats import norm

#: RDP orders α, as dp_accounting's DEFAULT_RDP_ORDERS.
ORDERS = np.array([1 + x / 10.0 for x in range(1, 100)] + list(range(11, 64)) + [128, 256, 512, 1024], dtype=np.float64)
ACCOUNTANT = ("RDP of the Gaussian mechanism (Mironov 2017), S full-participation rounds composed, "
              "converted to (epsilon, delta) by Canonne-Kamath-Steinke 2020 Prop. 12")


def gaussian_rdp(noise_multiplier: float, rounds: int, orders: np.ndarray = ORDERS) -> np.ndarray:
    """ρ(α) = S·α/(2z²): Rényi DP of S Gaussian releases with noise multiplier z."""
    if not noise_multiplier > 0 or rounds < 0:
        raise ValueError(f"need noise_multiplier > 0 and rounds >= 0, got {noise_multiplier}, {rounds}")
    return rounds * np.asarray(orders, dtype=np.float64) / (2.0 * noise_multiplier ** 2)


def rdp_to_epsilon(rdp: np.ndarray, delta: float, orders: np.ndarray = ORDERS) -> float:
    """The smallest ε over the orders with (ε, δ)-DP from ρ(α) (the conversion above)."""
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    a = np.asarray(orders, dtype=np.float64)
    eps = np.asarray(rdp) + np.log1p(-1.0 / a) - (math.log(delta) + np.log(a)) / (a - 1.0)
    return float(max(0.0, np.min(eps)))


def epsilon_rdp(noise_multiplier: float, rounds: int, delta: float) -> float:
    """ε at δ after ``rounds`` Gaussian releases with noise multiplier z (RDP, reported)."""
    return rdp_to_epsilon(gaussian_rdp(noise_multiplier, rounds), delta)


def gaussian_delta(epsilon: float, mu: float) -> float:
    """Tight δ(ε) of a Gaussian mechanism with μ = sensitivity/σ (Balle & Wang 2018, Thm. 8)."""
    return float(norm.cdf(-epsilon / mu + mu / 2) - math.exp(epsilon) * norm.cdf(-epsilon / mu - mu / 2))


def epsilon_exact(noise_multiplier: float, rounds: int, delta: float) -> float:
    """The tight ε at δ of S full-participation Gaussian releases (μ = √S/z)."""
    mu = math.sqrt(rounds) / noise_multiplier
    if gaussian_delta(0.0, mu) <= delta:
        return 0.0
    hi = 1.0
    while gaussian_delta(hi, mu) > delta:
        hi *= 2
    return float(brentq(lambda e: gaussian_delta(e, mu) - delta, 0.0, hi, xtol=1e-10))
