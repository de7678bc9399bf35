"""Which parameters a recording informs: local sensitivities, ranking, collinearity.

The method is Brun, Reichert & Kuensch (2001), "Practical identifiability
analysis of large environmental simulation models", Water Resour. Res. 37(4),
1015-1030, the practice of the seed paper's group for this model:

* scaled local sensitivities ``s_ij = (Delta theta_j / sc_i) d y_i / d theta_j``
  of every fitted sample y_i to every candidate theta_j, with Delta theta_j
  the prior uncertainty (50% for positive parameters: the derivative is taken
  in ln theta, times ln 1.5) and sc_i the channel's measured standard
  deviation;
* the importance ranking by ``delta_msqr_j = sqrt(mean_i s_ij^2)``;
* the collinearity index of a subset K,
  ``gamma_K = 1 / sqrt(min eig(S~_K' S~_K))`` with S~ the columns of S scaled
  to unit length: gamma_K = 10 means a change of one parameter can be
  compensated to 10% by the others;
* forward selection in ranking order: the forced coordinates (A_mus, rate and
  the time offset) first, then each candidate joins if the subset's gamma stays
  <= :data:`GAMMA_MAX` = 20 (Brun et al. suggest 10-15 as a rule of thumb; 20 is
  the upper end used in practice, see docs/fitting.md for why) **and** the recording
  determines it better than the prior does: its standard error within the
  subset, from the Fisher information at the recording's noise level,
  must be below :data:`SE_FRACTION` of its prior uncertainty.

The second condition is the noise-aware complement of Brun's
delta_msqr cut-off (their threshold is a fraction of the largest
delta_msqr; ours asks whether the effect is large *against the noise*, which
is what a confidence interval needs). Parameters that fail either test stay at
their prior value and are reported as such, with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Largest collinearity index of the selected subset.
GAMMA_MAX = 20.0
#: A parameter is informed when its standard error (x units) is below this
#: fraction of its prior uncertainty Delta x.
SE_FRACTION = 0.5


@dataclass(frozen=True)
class Ranked:
    """One candidate's identifiability."""

    name: str
    delta_msqr: float
    rank: int  # 1 = most important
    selected: bool
    forced: bool
    reason: str  # why selected or left at the prior
    gamma_with: float  # collinearity index of the subset when it was tried
    se_x: float  # its standard error in x when tried (inf: not estimable)


@dataclass(frozen=True)
class Identifiability:
    ranked: list[Ranked]
    gamma_selected: float

    @property
    def selected(self) -> list[str]:
        return [r.name for r in self.ranked if r.selected]

    @property
    def at_prior(self) -> list[str]:
        return [r.name for r in self.ranked if not r.selected]

    def to_dict(self) -> dict[str, object]:
        return {"method": "Brun, Reichert & Kuensch 2001 (delta_msqr ranking, collinearity "
                          "index, forward selection)",
                "gamma_max": GAMMA_MAX, "se_fraction": SE_FRACTION,
                "gamma_selected": self.gamma_selected,
                "parameters": [r.__dict__ for r in self.ranked]}


def collinearity_index(s: np.ndarray) -> float:
    """gamma_K of the columns of ``s`` (unit-normalised)."""
    if s.shape[1] == 0:
        return 1.0
    norms = np.linalg.norm(s, axis=0)
    if np.any(norms == 0.0):
        return float("inf")
    sn = s / norms
    lam = np.linalg.eigvalsh(sn.T @ sn)
    return float(1.0 / np.sqrt(max(lam[0], 1e-300)))


def standard_errors(jw: np.ndarray) -> np.ndarray:
    """sqrt(diag((J_w' J_w)^-1)) of a weighted (noise-unit) Jacobian; inf if singular."""
    fim = jw.T @ jw
    try:
        cov = np.linalg.inv(fim)
    except np.linalg.LinAlgError:
        return np.full(jw.shape[1], np.inf)
    d = np.diag(cov)
    return np.where(d > 0, np.sqrt(np.abs(d)), np.inf)


def select(names: list[str], dy_dx: np.ndarray, weights: np.ndarray, scales: np.ndarray,
           prior_dx: np.ndarray, forced: list[str], inflation: float = 1.0,
           gamma_max: float = GAMMA_MAX, se_fraction: float = SE_FRACTION) -> Identifiability:
    """Rank and select (see the module docstring).

    :param dy_dx: (n samples, n candidates) output derivatives in x.
    :param weights: 1/sigma per sample (noise units).
    :param scales: sc_i per sample (the channel's measured standard deviation).
    :param prior_dx: Delta x per candidate.
    :param inflation: variance factor for correlated residuals (>= 1).
    """
    s = dy_dx * prior_dx[None, :] / scales[:, None]
    delta = np.sqrt(np.mean(s * s, axis=0))
    jw = dy_dx * weights[:, None]
    order = [i for i in np.argsort(-delta, kind="stable")]
    rank = {int(i): r + 1 for r, i in enumerate(order)}
    idx = {n: i for i, n in enumerate(names)}
    chosen = [idx[n] for n in forced if n in idx]
    info: dict[int, tuple[bool, str, float, float]] = {}
    for i in chosen:
        info[i] = (True, "always fitted", float("nan"), float("nan"))
    for i in order:
        if i in chosen:
            continue
        trial = chosen + [i]
        gamma = collinearity_index(s[:, trial])
        se = float(standard_errors(jw[:, trial])[-1] * np.sqrt(inflation))
        if delta[i] == 0.0:
            info[i] = (False, "no effect on the recorded signals", gamma, se)
        elif gamma > gamma_max:
            info[i] = (False, f"collinear (gamma {gamma:.3g} > {gamma_max:g})", gamma, se)
        elif not se < se_fraction * prior_dx[i]:
            info[i] = (False, f"effect below the noise (SE {se:.3g} >= "
                              f"{se_fraction:g} x prior {prior_dx[i]:.3g})", gamma, se)
        else:
            chosen.append(i)
            info[i] = (True, f"informed (gamma {gamma:.1f}, SE {se:.3g})", gamma, se)
    se_final = standard_errors(jw[:, chosen]) * np.sqrt(inflation)
    se_of = dict(zip(chosen, se_final, strict=True))
    ranked = []
    for i in order:
        sel, why, gamma, se = info[i]
        ranked.append(Ranked(names[i], float(delta[i]), rank[i], sel, names[i] in forced, why,
                             gamma, float(se_of.get(i, se))))
    return Identifiability(ranked, collinearity_index(s[:, chosen]))
