"""One range type for every limit of the model: parameters, commands, the apnea.

A :class:`Range` is declared where the value is declared (a parameter's
dataclass field, ``field(metadata={"range": Range(...)})`` in :mod:`.params`;
a command or the apnea length below) and checks a value with a one-line
:class:`ParameterError` naming the input, the value and the allowed range:
``CPAP_PRESSURE.check("cpap_pressure", 31.0)`` raises "cpap_pressure = 31.0
cmH2O is outside the allowed range [0, 30]", and with ``"5"`` "cpap_pressure =
'5' is not a number; must be a number in [0, 30] cmH2O".

:func:`all_ranges` lists every named limit (parameters, commands,
apnea) so callers outside the model check through the same objects and a
test can enumerate them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal


class ParameterError(ValueError):
    """A parameter or command is unknown, malformed or outside its allowed range."""


Kind = Literal["float", "int", "bool", "choice"]


@dataclass(frozen=True)
class Range:
    """Allowed values: a number interval (ends open or closed), true/false, or choices.

    ``unit`` is printed after the value and the interval; leave it empty when the
    name carries the unit (``breathing.a_mus_cmh2o``).
    """

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    unit: str = ""
    kind: Kind = "float"
    choices: tuple[str, ...] = ()

    @classmethod
    def boolean(cls) -> Range:
        return cls(kind="bool")

    @classmethod
    def choice(cls, *choices: str) -> Range:
        return cls(kind="choice", choices=tuple(choices))

    def interval(self) -> str:
        """``[0, 30]``, ``(0, 600]``: the numbers allowed, without the unit (an integer
        range's ends in full: ``[0, 2147483647]``)."""
        def end(x: float) -> str:
            return str(int(x)) if self.kind == "int" and math.isfinite(x) else f"{x:g}"

        return (f"{'(' if self.low_open else '['}{end(self.low)}, "
                f"{end(self.high)}{')' if self.high_open else ']'}")

    def describe(self) -> str:
        """The allowed values as text: ``[0, 30] cmH2O``, ``one of a, b``, ``true or false``."""
        if self.kind == "bool":
            return "true or false"
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        return self.interval() + (f" {self.unit}" if self.unit else "")

    def contains(self, number: float) -> bool:
        """``number`` (finite) lies inside the interval."""
        return (math.isfinite(number)
                and (number > self.low if self.low_open else number >= self.low)
                and (number < self.high if self.high_open else number <= self.high))

    def check(self, name: str, value: Any) -> Any:
        """``value`` coerced to the kind (float, int, bool, str); ParameterError otherwise."""
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise ParameterError(f"{name} = {value!r}: must be true or false")
            return value
        if self.kind == "choice":
            if not isinstance(value, str) or value not in self.choices:
                raise ParameterError(f"{name} = {value!r}: must be {self.describe()}")
            return value
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or math.isnan(value)):
            raise ParameterError(f"{name} = {value!r} is not a number; must be a number in "
                                 f"{self.describe()}")
        if not self.contains(value):
            unit = f" {self.unit}" if self.unit else ""
            raise ParameterError(f"{name} = {value!r}{unit} is outside the allowed range "
                                 f"{self.interval()}")
        if self.kind == "int":
            if value != int(value):
                raise ParameterError(f"{name} = {value!r} is not an integer; must be an "
                                     f"integer in {self.describe()}")
            return int(value)
        return float(value)


# ---- commands and the requested apnea (the parameters' ranges sit at their fields) ----

#: Airway-opening pressure P_ao (CPAP), the command and the parameters that set it
#: (``interventions.p_ao_cmh2o``, the trigger's ``interventions.cpap_trigger_pressure_cmh2o``):
#: continuous *positive* airway pressure, up to 30 cmH2O (docs/model.md, "Ranges").
CPAP_PRESSURE = Range(0.0, 30.0, unit="cmH2O")
#: Expiratory laminar upper-airway resistance R_u,m (the larynx command and
#: ``upper_airway.expiratory_r_u_m_cmh2o_s_l``): 20 normal, 200 braking (Table 3).
LARYNX_RESISTANCE = Range(1.0, 5000.0, unit="cmH2O s/L")
#: Length of one apnea (``Patient.start_apnea``, an ``apnea_s`` event and
#: ``breathing.apnea_duration_s``): longer than 0, at most 10 min.
APNEA_DURATION = Range(0.0, 600.0, low_open=True, unit="s")

#: Commands accepted at any instant, by the contract's topic names.
COMMANDS: dict[str, Range] = {
    "cpap_pressure": CPAP_PRESSURE,
    "larynx_resistance": LARYNX_RESISTANCE,
}
#: Name of the apnea length in :func:`all_ranges` (the event kind's name).
APNEA = "apnea_s"


def all_ranges() -> dict[str, Range]:
    """Every named limit of the model: parameters ('group.field'), commands, the apnea."""
    # Imported here, not at the top: params imports this module for Range (the
    # parameters declare their ranges at their fields), so the table is read late.
    from .params import PARAMETER_RANGES

    return {**PARAMETER_RANGES, **COMMANDS, APNEA: APNEA_DURATION}
