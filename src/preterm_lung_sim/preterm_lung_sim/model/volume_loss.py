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


DRIVE_EI = 0
DRIVE_EE = 1
DRIVE_MID = 2
DRIVES = {"ei": DRIVE_EI, "ee": DRIVE_EE, "mid": DRIVE_MID}


@njit(cache=True)
def driving_pressure(drive: int, p_el_ei: float, p_el_ee: float) -> float:
    """P_el at which the open fraction entering Brown's proportion is read."""
    if drive == DRIVE_EE:
        return p_el_ee
    if drive == DRIVE_MID:
        return 0.5 * (p_el_ei + p_el_ee)
    return p_el_ei


CLOSURE_NEWLY_CLOSED = 0
CLOSURE_ALL_CLOSED = 1
CLOSURE_BASES = {"newly_closed": CLOSURE_NEWLY_CLOSED, "all_closed": CLOSURE_ALL_CLOSED}


@njit(cache=True)
def permanent_closure(gamma: float, f_rec_ei: float, prev_f_rec_ei: float,
                      permanent_fraction: float, basis: int) -> float:
    """gamma_next = gamma (1 - %permanent * F_closed) (section "Progressive volume loss").

    ``newly_closed`` (default): F_closed = (F_rec|EI,previous - F_rec|EI)/gamma,
    the recruitable fraction that closed during this breath, so 10% of what
    closes becomes permanent; with %permanent = 100% gamma tracks F_rec|EI ("F_rec|EI
    becomes the new gamma"). ``all_closed``: F_closed = 1 - F_rec|EI/gamma, every
    breath again (compounds: 10% of the whole closed fraction per breath).
    The first breath (no previous value, ``prev_f_rec_ei`` < 0) uses gamma as
    the previous value, where both readings agree. docs/model.md compares them.
    """
    if gamma <= 0.0 or permanent_fraction == 0.0:
        return gamma
    prev = gamma if (basis == CLOSURE_ALL_CLOSED or prev_f_rec_ei < 0.0) else prev_f_rec_ei
    closed = min(max((prev - f_rec_ei) / gamma, 0.0), 1.0)
    return gamma * (1.0 - permanent_fraction * closed)


@njit(cache=True)
def shifted_recruitment(
    c_f: float, d_f: float, gamma: float, f_drive: float, f_rec_ei: float,
    prev_f_rec_ei: float, pip: float, rule: int, volume_ratio: float, gain: float,
    permanent_fraction: float, closure_basis: int = CLOSURE_NEWLY_CLOSED,
) -> tuple[float, float, float]:
    """(c_F, d_F, gamma) for the next breath.

    ``f_drive`` is the open fraction entering Brown's proportion (read at the
    driving point, ``volume_loss.drive``); gamma follows F_rec at EI.
    """
    open_fraction = min(max(f_drive, 0.0), 1.0)
    excess = gain * (brown_proportion(open_fraction, volume_ratio) - 1.0)
    if rule == RULE_BROWN_PIP:
        c_next = c_f + excess * max(pip, 0.0)
    else:
        c_next = c_f * (1.0 + excess)
    d_next = d_f if rule == RULE_BROWN_CF else d_f * (1.0 + excess)
    g_next = permanent_closure(gamma, f_rec_ei, prev_f_rec_ei, permanent_fraction,
                               closure_basis)
    if not math.isfinite(c_next):
        c_next = c_f
    return c_next, d_next, g_next
