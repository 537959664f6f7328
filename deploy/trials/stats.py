"""Success rates with 95 % confidence intervals (Wilson score interval)."""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate; (0, 1) when ``n`` is 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in 0..{n}, got {successes}")
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # the interval always holds p itself (rounding can put p = 1 a hair above centre + half)
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def rate_with_interval(successes: int, n: int) -> dict[str, float | int]:
    """``{"rate", "ci95_low", "ci95_high", "n", "successes"}`` as fractions."""
    lo, hi = wilson_interval(successes, n)
    return {
        "successes": int(successes),
        "n": int(n),
        "rate": successes / n if n else 0.0,
        "ci95_low": lo,
        "ci95_high": hi,
    }


def format_rate(successes: int, n: int) -> str:
    """``"97.5 % (116/119, 95 % CI 92.8-99.1)"``."""
    if not n:
        return "- (0 attempted)"
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f} % ({successes}/{n}, 95 % CI {100 * lo:.1f}-{100 * hi:.1f})"
