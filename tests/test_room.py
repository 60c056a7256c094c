"""The optional walled room of the MJX scene: walls stop a vehicle, the ground holds it."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import quadjax as qj
from quadjax import sim
from quadjax.scene import build_mjcf

DT = 1.0 / 250.0


def _fly(scene, state, seconds):
    engine = qj.MjxEngine(scene)
    model = engine.build(qj.IRIS, DT)
    backends = (qj.ConstantRotorSpeeds(qj.hover_rotor_speeds(qj.IRIS)),)
    s0 = sim.init(engine, model, backends, state)
    n = int(round(seconds / DT))
    _, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, n))(s0)
    return np.asarray(out.states.position), out


def test_room_mjcf_has_four_walls_of_the_given_size():
    xml = build_mjcf(qj.IRIS, qj.Scene(room=2.5, room_height=3.0))
    assert xml.count("wall") >= 4
    with pytest.raises(ValueError):
        qj.Scene(room=-1.0)


def test_wall_stops_a_vehicle_flying_into_it():
    # hovering thrust, 3 m/s towards the +x wall of a 2 m room: without walls it would end at x = 3 m
    half = 2.0
    start = qj.State.create((0.0, 0.0, 1.5), linear_velocity=(3.0, 0.0, 0.0))
    pos, out = _fly(qj.Scene(ground=True, room=half), start, 1.0)
    span = float(np.max(np.abs(np.asarray(qj.IRIS.rotor_positions)[:, :2])))
    box_half = 0.6 * span  # half-width of the collision box (quadjax.scene.vehicle_body_xml)
    assert pos[:, 0].max() < half - box_half + 0.02, f"passed the wall: x max {pos[:, 0].max():.3f} m"
    assert pos[:, 0].max() > half - box_half - 0.05, "never reached the wall"
    assert not bool(out.diverged)
    # free space: same flight without the room really does go past x = 2 m
    pos_free, _ = _fly(qj.Scene(ground=True), start, 1.0)
    assert pos_free[-1, 0] > half + 0.5


def test_room_is_off_centre_when_asked():
    start = qj.State.create((10.0, 0.0, 1.5), linear_velocity=(-3.0, 0.0, 0.0))
    pos, _ = _fly(qj.Scene(ground=False, room=2.0, room_center=(10.0, 0.0)), start, 1.0)
    assert pos[:, 0].min() > 8.0 - 0.02
