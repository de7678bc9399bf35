"""Synthetic (not physiological) patient recordings for tests and benchmarks.

Smooth sinusoidal breathing with a slowly declining recruited fraction, so
that a failure (volume loss >= 0.9) and CPAP changes can be exercised
without the physiology core.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .bag_writer import BagWriter
from .definitions import TOPIC_TYPES

NS = 1_000_000_000


def _stamp(ns: int) -> dict[str, Any]:
    return {"stamp": {"sec": ns // NS, "nanosec": ns % NS}, "frame_id": ""}


def state_dict(t: float, breath: int, period: float, f_rec: float, cpap: float) -> dict[str, Any]:
    """A RespiratoryState-like sample at simulated time ``t``."""
    phase = 2.0 * math.pi * ((t % period) / period)
    v_t = 6.0 * f_rec
    v_a = 30.0 * f_rec + 0.5 * v_t * (1.0 - math.cos(phase))
    p_el = cpap + 2.0 + 3.0 * (1.0 - math.cos(phase))
    flow = 0.5 * v_t * math.sin(phase) * 2.0 * math.pi / period
    return {
        "breath_index": breath,
        "p_ao_cmh2o": cpap,
        "p_a_cmh2o": cpap - 0.5 * math.sin(phase),
        "p_pl_cmh2o": -2.0 * (1.0 - math.cos(phase)),
        "p_el_cmh2o": p_el,
        "p_ve_cmh2o": 0.2 * math.sin(phase),
        "p_ldyn_cmh2o": p_el + 0.2 * math.sin(phase),
        "p_tm_cmh2o": 1.0 + 0.3 * math.sin(phase),
        "p_cw_cmh2o": 1.5 * (1.0 - math.cos(phase)),
        "p_mus_cmh2o": -4.0 * max(0.0, math.sin(phase)),
        "flow_ml_s": flow,
        "alveolar_flow_ml_s": 0.98 * flow,
        "v_a_ml": v_a,
        "v_c_ml": 1.2,
        "volume_ml": v_a + 1.2,
        "f_rec": f_rec,
        "r_u_cmh2o_s_l": 20.0 + 5.0 * abs(math.sin(phase)),
        "r_c_cmh2o_s_l": 30.0,
        "r_s_cmh2o_s_l": 15.0,
    }


def breath_dict(
    index: int, start: float, period: float, f_rec: float, cpap: float, larynx: float
) -> dict[str, Any]:
    """A BreathMetrics-like message for one breath."""
    v_t = 6.0 * f_rec
    eelv = 30.0 * f_rec + 1.2
    loss = 1.0 - f_rec
    return {
        "breath_index": index,
        "start_time_s": start,
        "duration_s": period,
        "rate_br_min": 60.0 / period,
        "apnea": False,
        "tidal_volume_ml": v_t,
        "eelv_ml": eelv,
        "eilv_ml": eelv + v_t,
        "pip_cmh2o": cpap + 8.0,
        "f_rec_ei": f_rec,
        "c_l_ml_cmh2o": v_t / 6.0,
        "c_w_ml_cmh2o": 4.0,
        "c_rs_ml_cmh2o": 1.0 / (6.0 / max(v_t, 1e-6) + 0.25),
        "r_rs_min_cmh2o_s_l": 60.0,
        "r_rs_max_cmh2o_s_l": 75.0,
        "minute_ventilation_ml_min": v_t * 60.0 / period,
        "c_f_cmh2o": 10.0,
        "d_f_cmh2o": 2.0,
        "gamma": 0.95,
        "volume_loss_fraction": loss,
        "p_ao_cmh2o": cpap,
        "larynx_resistance_cmh2o_s_l": larynx,
        "failed": loss >= 0.9,
    }


def write_synthetic_bag(
    bag_dir: str | Path,
    duration_s: float = 60.0,
    rate_hz: float = 100.0,
    period_s: float = 1.0,
    breaths: bool = True,
    floats: bool = True,
    clock: bool = True,
    commands: bool = True,
    cpap_schedule: tuple[tuple[float, float], ...] = ((0.0, 5.0),),
    decline_per_s: float = 0.0,
    metadata: dict | None = None,
    **writer_kwargs: Any,
) -> BagWriter:
    """Write a synthetic recording; returns the (closed) writer.

    ``f_rec`` declines linearly by ``decline_per_s`` from 1.0 (floored at 0.02),
    CPAP follows ``cpap_schedule`` ((time_s, cmH2O), ...).
    """
    writer = BagWriter(bag_dir, metadata=metadata, **writer_kwargs)
    with writer:
        for topic, msgtype in TOPIC_TYPES.items():
            if topic != "/diagnostics":
                writer.add_topic(topic, msgtype)
        _fill(
            writer,
            duration_s,
            rate_hz,
            period_s,
            breaths,
            floats,
            clock,
            commands,
            cpap_schedule,
            decline_per_s,
        )
    return writer


def _cpap_at(t: float, schedule: tuple[tuple[float, float], ...]) -> float:
    value = schedule[0][1]
    for start, cmh2o in schedule:
        if t >= start:
            value = cmh2o
    return value


def _fill(
    writer: BagWriter,
    duration_s: float,
    rate_hz: float,
    period_s: float,
    breaths: bool,
    floats: bool,
    clock: bool,
    commands: bool,
    schedule: tuple[tuple[float, float], ...],
    decline: float,
) -> None:
    n = round(duration_s * rate_hz)
    dt_ns = round(NS / rate_hz)
    cpap_prev = None
    for i in range(n):
        ns = i * dt_ns
        t = ns / NS
        f_rec = max(0.02, 1.0 - decline * t)
        cpap = _cpap_at(t, schedule)
        breath = int(t // period_s)
        if commands and cpap != cpap_prev:
            writer.write_dict("/cpap_pressure", ns, {"data": cpap})
            if cpap_prev is None:
                writer.write_dict("/larynx_resistance", ns, {"data": 0.0})
            cpap_prev = cpap
        if clock:
            writer.write_dict("/clock", ns, {"clock": {"sec": ns // NS, "nanosec": ns % NS}})
        state = state_dict(t, breath, period_s, f_rec, cpap)
        state["header"] = _stamp(ns)
        writer.write_dict("/state", ns, state)
        if floats:
            for topic, key in (
                ("/alveolar_pressure", "p_a_cmh2o"),
                ("/pleural_pressure", "p_pl_cmh2o"),
                ("/flow", "flow_ml_s"),
                ("/volume", "volume_ml"),
            ):
                writer.write_dict(topic, ns, {"data": state[key]})
        next_t = (i + 1) * dt_ns / NS
        if breaths and int(next_t // period_s) != breath:
            msg = breath_dict(breath, breath * period_s, period_s, f_rec, cpap, 0.0)
            msg["header"] = _stamp(ns)
            writer.write_dict("/breath", ns, msg)
