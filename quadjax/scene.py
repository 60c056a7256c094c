"""MJCF scenes built from :class:`quadjax.Vehicle` parameters.

Each vehicle is one free body whose inertial properties are exactly the vehicle's (mass,
diagonal inertia at the body origin); its geoms are massless: one box for collisions (the
landing gear, with its bottom ``landing_height`` below the body origin, so the Iris spawned at
z = 0.07 stands on the ground) and visual-only rotor discs. The world holds an optional ground
plane and an optional walled room.

Force path (see :mod:`quadjax.physics`): no MuJoCo actuators are declared; the engine writes the
total rotor + drag wrench into ``xfrc_applied`` every step.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from quadjax.vehicle import GRAVITY, Vehicle

INTEGRATORS = ("Euler", "implicitfast", "RK4")


@dataclasses.dataclass(frozen=True)
class Scene:
    """What surrounds the vehicle, and MuJoCo solver options.

    Attributes
    ----------
    ground: add a ground plane at z = 0 (contacts with the vehicle's landing box).
    room: half-extent (m) of a square walled room centred at ``room_center``, or None.
    room_height: wall height (m).
    integrator: MuJoCo integrator, one of ``"Euler"`` (default, semi-implicit), ``"implicitfast"``,
        ``"RK4"``.
    solver_iterations, ls_iterations: MuJoCo constraint solver iterations (only matter with
        contacts).
    landing_height: distance from the body origin down to the bottom of the collision box (m).
    gravity: magnitude of gravity (m/s^2), along world -z.
    vehicle_contacts: in a scene with several vehicles, whether they collide with each other
        (they always collide with the ground and walls).
    """

    ground: bool = True
    room: float | None = None
    room_center: tuple[float, float] = (0.0, 0.0)
    room_height: float = 4.0
    integrator: str = "Euler"
    solver_iterations: int = 4
    ls_iterations: int = 4
    landing_height: float = 0.07
    gravity: float = GRAVITY
    vehicle_contacts: bool = True

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose one of {INTEGRATORS}")
        if self.room is not None and self.room <= 0:
            raise ValueError(f"room half-extent must be positive; got {self.room}")
        if self.landing_height <= 0:
            raise ValueError(f"landing_height must be positive; got {self.landing_height}")


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def vehicle_body_xml(vehicle: Vehicle, name: str = "vehicle", pos=(0.0, 0.0, 1.0),
                     landing_height: float = 0.07, collide_with_vehicles: bool = True) -> str:
    """The ``<body>`` element of one vehicle (free joint, exact inertia, massless geoms).

    Collision bits: the world's geoms have contype = conaffinity = 1. A vehicle that collides with
    other vehicles uses 1/1 too; one that does not uses contype 2, conaffinity 1, which still
    touches the world (2 & 1 fails but world contype 1 & vehicle conaffinity 1 holds) and never
    another such vehicle.
    """
    contype = 1 if collide_with_vehicles else 2
    r = np.asarray(vehicle.rotor_positions, dtype=float)
    span = max(float(np.max(np.abs(r[:, :2]))), 0.05)
    half = 0.5 * landing_height
    rotors = "\n".join(
        f'      <geom name="{name}_rotor{i}" type="cylinder" size="0.06 0.004" pos="{_fmt(ri)}" '
        f'mass="0" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.2 0.6"/>'
        for i, ri in enumerate(r)
    )
    return f"""    <body name="{name}" pos="{_fmt(pos)}">
      <freejoint name="{name}_root"/>
      <inertial pos="0 0 0" mass="{float(vehicle.mass):.10g}" diaginertia="{_fmt(vehicle.inertia)}"/>
      <geom name="{name}_frame" type="box" size="{0.6 * span:.6g} {0.6 * span:.6g} {half:.6g}"
            pos="0 0 {-half:.6g}" mass="0" contype="{contype}" conaffinity="1" rgba="0.1 0.3 0.8 1"/>
{rotors}
    </body>"""


def vehicle_names(count: int | None) -> list[str]:
    """Body names: ``"vehicle"`` for a one-vehicle scene, ``"vehicle0"``... for several."""
    return ["vehicle"] if count is None else [f"vehicle{i}" for i in range(count)]


def build_mjcf(vehicle: Vehicle | Sequence[Vehicle], scene: Scene = Scene(), dt: float = 1.0 / 250.0) -> str:
    """The MJCF text of a scene with one vehicle, or with each vehicle of a list."""
    if not dt > 0:
        raise ValueError(f"dt must be positive; got {dt}")
    world = []
    if scene.ground:
        world.append('    <geom name="ground" type="plane" size="0 0 0.05" rgba="0.3 0.5 0.8 1"/>')
    if scene.room is not None:
        L, H, (cx, cy) = scene.room, scene.room_height, scene.room_center
        t = 0.05
        for i, (px, py, sx, sy) in enumerate(
            [(cx + L + t, cy, t, L + 2 * t), (cx - L - t, cy, t, L + 2 * t),
             (cx, cy + L + t, L + 2 * t, t), (cx, cy - L - t, L + 2 * t, t)]
        ):
            world.append(
                f'    <geom name="wall{i}" type="box" pos="{px:.6g} {py:.6g} {H / 2:.6g}" '
                f'size="{sx:.6g} {sy:.6g} {H / 2:.6g}" rgba="0.8 0.8 0.8 0.3"/>'
            )
    vehicles = [vehicle] if isinstance(vehicle, Vehicle) else list(vehicle)
    names = vehicle_names(None if isinstance(vehicle, Vehicle) else len(vehicles))
    for k, (v, name) in enumerate(zip(vehicles, names)):
        world.append(vehicle_body_xml(v, name, pos=(0.0, 2.0 * k, 1.0), landing_height=scene.landing_height,
                                      collide_with_vehicles=scene.vehicle_contacts))
    body = "\n".join(world)
    return f"""<mujoco model="quadjax">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{dt:.10g}" gravity="0 0 {-scene.gravity:.10g}" integrator="{scene.integrator}"
          iterations="{scene.solver_iterations}" ls_iterations="{scene.ls_iterations}">
    <flag eulerdamp="disable"/>
  </option>
  <worldbody>
{body}
  </worldbody>
</mujoco>
"""
