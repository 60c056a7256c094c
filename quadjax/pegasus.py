"""Pegasus' backend interface on quadjax's pure backends: ``update_sensor(sensor_type, data)``.

A Pegasus backend receives each new sensor sample through ``update_sensor(sensor_type, data)``,
the state through ``update_state(state)``, and returns rotor speeds from ``input_reference()``
after ``update(dt)``. :func:`from_pegasus` builds a quadjax :class:`quadjax.Backend` from the same
callbacks written as pure functions of an explicit ``memory`` (what the Pegasus class kept in
``self``)::

    def update_sensor(memory, sensor_type, data):     # data: Pegasus' dictionary for that sensor
        if sensor_type == "IMU":
            memory = memory.replace(gyro=data["angular_velocity"])
        return memory

    def update(memory, state, dt):                     # update_state + update + input_reference
        return rotor_speeds, memory

    backend = quadjax.pegasus.from_pegasus(init, update, update_sensor)

``update_sensor`` runs for new samples only (a ``lax.cond`` on the batch's schedule, as Pegasus
calls it only for new samples; inside the Pallas kernel both branches run and one is kept); the
branch on ``sensor_type`` is a Python ``if``:
it is resolved when the step is traced, so the backend stays jittable and vmappable.
:func:`sensor_data` gives Pegasus' dictionaries (keys, units and frames: FRD / NED, hPa, degrees)
from a :class:`quadjax.sensors.Sensors`.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from quadjax.backends import Backend
from quadjax.sensors import Sensors
from quadjax.sensors.base import when

Array = jax.Array

#: Pegasus' ``sensor_type`` strings.
SENSOR_TYPES = ("IMU", "GPS", "Barometer", "Magnetometer")


def sensor_data(sensors: Sensors) -> dict[str, tuple[Array, dict]]:
    """``{sensor_type: (new, data)}`` with Pegasus' ``data`` dictionaries, for each sensor the
    world carries (arrays; call it on the ``sensors`` a backend receives).

    * ``"IMU"``: ``orientation`` (quaternion [x, y, z, w] of FRD w.r.t. NED),
      ``angular_velocity`` (rad/s, FRD), ``linear_acceleration`` (specific force, m/s^2, FRD);
    * ``"GPS"``: ``latitude``, ``longitude`` (degrees), ``altitude`` (m), ``eph``, ``epv``,
      ``speed``, ``velocity_north`` / ``_east`` / ``_down`` (m/s), ``fix_type``, ``cog`` (course
      over ground, degrees; Pegasus reports 0), ``sattelites_visible`` (Pegasus' spelling; also
      ``satellites_visible``), ``latitude_gt``, ``longitude_gt`` (degrees; Pegasus: radians),
      ``altitude_gt``;
    * ``"Barometer"``: ``absolute_pressure`` (hPa), ``pressure_altitude`` (m), ``temperature`` (deg C);
    * ``"Magnetometer"``: ``magnetic_field`` (gauss, FRD).
    """
    out = {}
    if sensors.imu is not None:
        s = sensors.imu
        out["IMU"] = (s.new, dict(orientation=s.get_attitude_ned_frd(),
                                  angular_velocity=s.get_angular_velocity_frd(),
                                  linear_acceleration=s.get_linear_acceleration_frd()))
    if sensors.gps is not None:
        s = sensors.gps
        v = s.get_velocity_ned()
        out["GPS"] = (s.new, dict(latitude=s.latitude, longitude=s.longitude, altitude=s.altitude, eph=s.eph,
                                  epv=s.epv, speed=s.speed, velocity_north=v[..., 0], velocity_east=v[..., 1],
                                  velocity_down=v[..., 2], fix_type=s.fix_type, cog=s.get_course(),
                                  sattelites_visible=s.satellites_visible, satellites_visible=s.satellites_visible,
                                  latitude_gt=s.latitude_gt, longitude_gt=s.longitude_gt, altitude_gt=s.altitude_gt))
    if sensors.barometer is not None:
        s = sensors.barometer
        out["Barometer"] = (s.new, dict(absolute_pressure=0.01 * s.pressure, pressure_altitude=s.pressure_altitude,
                                        temperature=s.temperature))
    if sensors.magnetometer is not None:
        s = sensors.magnetometer
        out["Magnetometer"] = (s.new, dict(magnetic_field=s.get_magnetic_field_frd()))
    return out


def from_pegasus(init: Callable[[Any], Any], update: Callable[[Any, Any, Array], tuple[Array, Any]],
                 update_sensor: Callable[[Any, str, dict], Any] | None = None, name: str = "pegasus",
                 results_file: str | None = None) -> Backend:
    """A quadjax backend from Pegasus-style callbacks on an explicit ``memory`` pytree.

    ``init(vehicle) -> memory``; ``update_sensor(memory, sensor_type, data) -> memory`` for each
    new sample (:func:`sensor_data`'s dictionaries); ``update(memory, state, dt) -> (rotor_ref,
    memory)`` with the true :class:`quadjax.State` (Pegasus' ``update_state``), once per step,
    after the sensors.
    """

    def _update(state, sensors, memory, dt):
        if update_sensor is not None and isinstance(sensors, Sensors):
            for sensor_type, (new, data) in sensor_data(sensors).items():
                def fresh(memory=memory, sensor_type=sensor_type, data=data):
                    updated = update_sensor(memory, sensor_type, data)
                    if jax.tree_util.tree_structure(updated) != jax.tree_util.tree_structure(memory):
                        raise TypeError(f"{name}: update_sensor(memory, {sensor_type!r}, data) must return the "
                                        "memory with the same structure it was given")
                    return jax.tree_util.tree_map(lambda u, m: jnp.asarray(u, jnp.result_type(m)), updated, memory)

                memory = when(jnp.asarray(new), fresh, lambda memory=memory: memory)
        return update(memory, state, dt)

    return Backend(init=init, update=_update, name=name, results_file=results_file)
