"""Element-wise helpers taking Python floats or numpy arrays alike.

The simulator steps one world with plain floats (numpy is slow on single values); the batch
rollout steps many with one array entry per episode. Writing the shared rules (the contact test,
the wheel limits) with these helpers gives one function that serves both, with the same results
bit for bit. Each helper tests one argument's type (a float, numpy's float64 included, takes the plain path)
once, so the simulator's path stays cheap.
"""

from __future__ import annotations

import numpy as np


def unit_ratio(num, den):
    """``num / den`` clamped to [0, 1]; 0 where ``den`` is not positive."""
    if isinstance(den, float):
        if not den > 0.0:
            return 0.0
        s = num / den
        return 1.0 if s > 1.0 else 0.0 if s < 0.0 else s
    positive = den > 0.0
    return np.where(positive, np.minimum(np.maximum(num / np.where(positive, den, 1.0), 0.0), 1.0), 0.0)


def shrink3(a, b, c, limit):
    """The factor bringing the largest of ``|a|``, ``|b|``, ``|c|`` down to ``limit``; exactly 1 when within it."""
    if isinstance(a, float):
        peak = max(abs(a), abs(b), abs(c))
        return limit / peak if peak > limit else 1.0
    peak = np.maximum(np.maximum(np.abs(a), np.abs(b)), np.abs(c))
    over = peak > limit
    return np.where(over, limit / np.where(over, peak, 1.0), 1.0)
