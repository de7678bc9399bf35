"""The device observation model: what a CPAP device can measure (pure numpy).

Imports only :mod:`preterm_lung_sim.model` and :mod:`preterm_lung_sim.interface`
(no ROS, no runner): the in-process loop (:mod:`preterm_lung_sim.control.loop`)
and the ``sensor_node`` over DDS feed it the same samples and get the same
observations.  See :mod:`.device`.
"""

from __future__ import annotations

from .device import (
    DEVICE_FIELDS,
    SENSOR_PARAM_BY_NAME,
    SENSOR_PARAMETERS,
    Device,
    SensorConfig,
)

__all__ = ["DEVICE_FIELDS", "SENSOR_PARAMETERS", "SENSOR_PARAM_BY_NAME", "Device",
           "SensorConfig"]
