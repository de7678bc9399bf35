"""Progressive volume loss: the breath-to-breath shift of F_rec (section "Progressive volume loss").

Brown (1973): alveoli that double their volume do so with a ~25% increase in
radius; if a fraction of them is closed, the open ones must take the whole
volume change, needing a larger radius change, and "the required distending
pressure increases proportionally". With the volume ratio ``r`` of that
example (2.0) and the open fraction ``F = F_rec|EI``::

    lambda  = r^(1/3)                         (radius ratio, all open)
    lambda' = (1 + (r - 1)/F)^(1/3)           (radius ratio, only F open)
    m       = (lambda' - 1)/(lambda - 1)      (Brown proportion, m >= 1)

Brown's example (r = 2, F = 2/3) gives m = 1.37 (the paper's "25% -> 35%").
How m acts on c_F and d_F is a modelling choice (docs/model.md, "Volume-loss
rule"): ``brown_ratio`` multiplies both by m, ``brown_pip`` shifts c_F right by
(m - 1)*PIP and scales d_F by m, ``brown_cf`` multiplies c_F only (d_F fixed).
``gain`` scales (m - 1).
"""

from __future__ import annotations

import math

from numba import njit

RULE_BROWN_RATIO = 0
RULE_BROWN_PIP = 1
RULE_BROWN_CF = 2
RULES = {"brown_ratio": RULE_BROWN_RATIO, "brown_pip": RULE_BROWN_PIP, "brown_cf": RULE_BROWN_CF}


@njit(cache=True)
def brown_proportion(open_fraction: float, volume_ratio: float) -> float:
    """Brown's radius proportion m for a given open (recruited) fraction."""
    f = min(max(open_fraction, 1e-6), 1.0)
    lam = volume_ratio ** (1.0 / 3.0)
    lam_open = (1.0 + (volume_ratio - 1.0) / f) ** (1.0 / 3.0)
    return (lam_open - 1.0) / (lam - 1.0)


@njit(cache=True)
def shifted_recruitment(
    c_f: float, d_f: float, gamma: float, f_rec_ei: float, pip: float,
    rule: int, volume_ratio: float, gain: float, permanent_fraction: float,
) -> tuple[float, float, float]:
    """(c_F, d_F, gamma) for the next breath from this breath's F_rec at EI.

    gamma_next = gamma (1 - %permanent * F_closed) with F_closed = 1 - F_rec|EI.
    """
    open_fraction = min(max(f_rec_ei, 0.0), 1.0)
    closed = 1.0 - open_fraction
    excess = gain * (brown_proportion(open_fraction, volume_ratio) - 1.0)
    if rule == RULE_BROWN_PIP:
        c_next = c_f + excess * max(pip, 0.0)
    else:
        c_next = c_f * (1.0 + excess)
    d_next = d_f if rule == RULE_BROWN_CF else d_f * (1.0 + excess)
    g_next = gamma * (1.0 - permanent_fraction * closed)
    if not math.isfinite(c_next):
        c_next = c_f
    return c_next, d_next, g_next
