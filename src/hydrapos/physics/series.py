"""Restrictions in series, Eqs. (11), (14), (24), (26).

The same flow passes each restriction, so the drops add:
Δp = Σ Q²/k_i² = Q²/k², hence 1/k² = Σ 1/k_i².
"""

from __future__ import annotations

import numpy as np


def series_k(*k):
    """Combined flow coefficient of restrictions in series, Eqs. (11), (14), (24), (26).

    Parameters
    ----------
    *k : array_like
        Flow coefficients of the restrictions [m³/(s·√Pa)], any number ≥ 1,
        broadcast against each other.

    Returns
    -------
    ndarray
        k = (Σ k_i⁻²)^(−1/2) [m³/(s·√Pa)].
    """
    if not k:
        raise ValueError("series_k needs at least one flow coefficient")
    return 1.0 / np.sqrt(sum(1.0 / np.square(np.asarray(ki, dtype=float)) for ki in k))
