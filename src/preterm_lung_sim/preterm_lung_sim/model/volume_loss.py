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
What the paper leaves open is a named option each (``volume_loss.*``,
docs/model.md "Volume-loss rule"): how m acts (``rule``: ``brown_ratio``
multiplies c_F and d_F by 1 + gain (m - 1), ``brown_pip`` shifts c_F by
gain (m - 1) PIP, ``brown_cf`` moves c_F only), where F is read (``drive``:
EI, EE, mid-tidal), what F is (``open_fraction``: F_rec or F_rec/gamma), how
gamma follows (``gamma_update``), d_F's relative rate (``d_f_rate``) and the
step size (``gain``). Default: brown_ratio, EI, F_rec, follows_closed,
d_f_rate 1, one fitted gain.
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


OPEN_F_REC = 0
OPEN_F_REC_OVER_GAMMA = 1
OPEN_FRACTIONS = {"f_rec": OPEN_F_REC, "f_rec_over_gamma": OPEN_F_REC_OVER_GAMMA}


@njit(cache=True)
def open_fraction(f_drive: float, gamma: float, normalisation: int) -> float:
    """The open fraction F entering Brown's proportion (``volume_loss.open_fraction``).

    ``f_rec``: F = F_rec at the driving point, the fraction of the whole lung
    open (permanently closed units count as closed, the literal "number of
    collapsed alveoli"). ``f_rec_over_gamma``: F = F_rec/gamma, the open part
    of the still-recruitable lung. Clamped to [0, 1].
    """
    f = f_drive / gamma if (normalisation == OPEN_F_REC_OVER_GAMMA and gamma > 0.0) else f_drive
    return min(max(f, 0.0), 1.0)


CLOSURE_NEWLY_CLOSED = 0
CLOSURE_ALL_CLOSED = 1
CLOSURE_FOLLOWS_CLOSED = 2
GAMMA_UPDATES = {"newly_closed": CLOSURE_NEWLY_CLOSED, "follows_closed": CLOSURE_FOLLOWS_CLOSED,
                 "all_closed": CLOSURE_ALL_CLOSED}


@njit(cache=True)
def permanent_closure(gamma: float, f_rec_ei: float, prev_f_rec_ei: float,
                      permanent_fraction: float, basis: int, gamma0: float = 1.0) -> float:
    """gamma_next = gamma (1 - %permanent * F_closed) (section "Progressive volume loss").

    The paper leaves open what F_closed is and which gamma multiplies it
    (``volume_loss.gamma_update``):

    * ``newly_closed``: F_closed = (F_rec|EI,previous - F_rec|EI)/gamma, clamped
      at 0: the recruitable fraction that closed during this breath, so 10% of
      what closes becomes permanent and re-opening never un-closes.
    * ``follows_closed``: gamma_next = gamma_0 (1 - %permanent (1 - F_rec|EI/gamma_0)):
      F_closed is the fraction closed at this EI, and gamma follows it, so
      units re-opened by CPAP become recruitable again.
    * ``all_closed``: F_closed = 1 - F_rec|EI/gamma with gamma_current, counted
      again every breath (compounds: 10% of the whole deficit per breath).

    With %permanent = 100% all three give "F_rec|EI becomes the new gamma"
    on the first breath; with 0% gamma stays. The first breath (no previous
    value, ``prev_f_rec_ei`` < 0) uses gamma as the previous value.
    """
    if gamma <= 0.0 or permanent_fraction == 0.0:
        return gamma
    if basis == CLOSURE_FOLLOWS_CLOSED:
        closed = min(max(1.0 - f_rec_ei / gamma0, 0.0), 1.0)
        return gamma0 * (1.0 - permanent_fraction * closed)
    prev = gamma if (basis == CLOSURE_ALL_CLOSED or prev_f_rec_ei < 0.0) else prev_f_rec_ei
    closed = min(max((prev - f_rec_ei) / gamma, 0.0), 1.0)
    return gamma * (1.0 - permanent_fraction * closed)


@njit(cache=True)
def shifted_recruitment(
    c_f: float, d_f: float, gamma: float, f_drive: float, f_rec_ei: float,
    prev_f_rec_ei: float, pip: float, rule: int, volume_ratio: float, gain: float,
    permanent_fraction: float, closure_basis: int = CLOSURE_NEWLY_CLOSED,
    normalisation: int = OPEN_F_REC, d_f_rate: float = 1.0, gamma0: float = 1.0,
) -> tuple[float, float, float]:
    """(c_F, d_F, gamma) for the next breath.

    ``f_drive`` is F_rec at the driving point (``volume_loss.drive``); the open
    fraction F of Brown's proportion is it, or it over gamma (``normalisation``).
    With excess = gain (m(F) - 1): c_F <- c_F (1 + excess) (``brown_ratio``,
    ``brown_cf``) or c_F + excess PIP (``brown_pip``); d_F <- d_F (1 + d_f_rate
    excess) (``brown_cf``: d_F fixed). gamma follows F_rec at EI
    (:func:`permanent_closure`).
    """
    f_open = open_fraction(f_drive, gamma, normalisation)
    excess = gain * (brown_proportion(f_open, volume_ratio) - 1.0)
    if rule == RULE_BROWN_PIP:
        c_next = c_f + excess * max(pip, 0.0)
    else:
        c_next = c_f * (1.0 + excess)
    d_next = d_f if rule == RULE_BROWN_CF else d_f * (1.0 + d_f_rate * excess)
    g_next = permanent_closure(gamma, f_rec_ei, prev_f_rec_ei, permanent_fraction,
                               closure_basis, gamma0)
    if not math.isfinite(c_next):
        c_next = c_f
    return c_next, d_next, g_next
