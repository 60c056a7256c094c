"""MJCF scenes built from :class:`quadjax.Vehicle` parameters.

Each vehicle is one free body whose inertial properties are exactly the vehicle's (mass,
diagonal inertia at the body origin); its geoms are massless: one box for collisions (the
landing gear, with its bottom ``landing_height`` below the body origin, so the Iris spawned at
z = 0.07 stands on the ground) and visual-only rotor discs. The world holds an optional ground
plane and an optional walled room.

Force path (see :mod:`quadjax.engines.mjx`): no MuJoCo actuators are declared; the engine writes the
total rotor + drag wrench into ``xfrc_applied`` every step.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from quadjax.constants import DT, GRAVITY, LANDING_HEIGHT
from quadjax.vehicle import Vehicle

INTEGRATORS = ("Euler", "implicitfast", "RK4")
SOLVERS = ("Newton", "CG")
CONTACTS = ("auto", "pairs")
JACOBIANS = ("auto", "dense", "sparse")
CONES = ("pyramidal", "elliptic")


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
    solver_iterations, ls_iterations: MuJoCo constraint solver iterations and line-search
        iterations (only matter with contacts).
    solver: constraint solver, ``"Newton"`` or ``"CG"``.
    eulerdamp: MuJoCo's implicit joint damping in the Euler integrator (the vehicle has no joint
        damping, so it only costs time; off by default).
    contact: ``"auto"``: contacts from contype/conaffinity bits (world geoms 1/1, see
        :func:`vehicle_body_xml`); ``"pairs"``: every geom has contype = conaffinity = 0 and the
        scene lists explicit ``<pair>`` elements (ground and walls with each vehicle, vehicles with
        each other if ``vehicle_contacts``).
    jacobian: constraint Jacobian layout, ``"auto"``, ``"dense"`` or ``"sparse"``.
    cone: friction cone, ``"pyramidal"`` or ``"elliptic"``.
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
    solver_iterations: int = 2
    ls_iterations: int = 2
    landing_height: float = LANDING_HEIGHT
    gravity: float = GRAVITY
    vehicle_contacts: bool = True
    solver: str = "Newton"
    eulerdamp: bool = False
    contact: str = "auto"
    jacobian: str = "auto"
    cone: str = "pyramidal"

    def __post_init__(self):
        for name in ("ground", "vehicle_contacts", "eulerdamp"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"Scene.{name} must be True or False; got {v!r}")
        for name in ("room_height", "landing_height", "gravity"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(v):
                raise TypeError(f"Scene.{name} must be a finite number; got {v!r}")
        if self.room is not None and (isinstance(self.room, (bool, np.bool_)) or not isinstance(
                self.room, (int, float, np.integer, np.floating)) or not np.isfinite(self.room)):
            raise TypeError(f"Scene.room must be None or a finite half-extent in metres; got {self.room!r}")
        c = self.room_center
        if isinstance(c, str) or not hasattr(c, "__len__") or len(c) != 2 or not all(
                isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))
                and np.isfinite(x) for x in c):
            raise TypeError(f"Scene.room_center must be 2 finite numbers (x, y) in metres; got {c!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose one of {INTEGRATORS}")
        for name, allowed in (("solver", SOLVERS), ("contact", CONTACTS), ("jacobian", JACOBIANS),
                              ("cone", CONES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; choose one of {allowed}")
        for name in ("solver_iterations", "ls_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer; got {v!r}")
        if self.room is not None and self.room <= 0:
            raise ValueError(f"room half-extent must be positive; got {self.room}")
        if self.room_height <= 0:
            raise ValueError(f"room_height must be positive; got {self.room_height}")
        if self.landing_height <= 0:
            raise ValueError(f"landing_height must be positive; got {self.landing_height}")


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.atleast_1d(np.asarray(values, dtype=float)))


def vehicle_body_xml(vehicle: Vehicle, name: str = "vehicle", pos=(0.0, 0.0, 1.0),
                     landing_height: float = LANDING_HEIGHT, collide_with_vehicles: bool = True,
                     explicit_pairs: bool = False) -> str:
    """The ``<body>`` element of one vehicle (free joint, exact inertia, massless geoms).

    Collision bits: the world's geoms have contype = conaffinity = 1. A vehicle that collides with
    other vehicles uses 1/1 too; one that does not uses contype 2, conaffinity 1, which still
    touches the world (2 & 1 fails but world contype 1 & vehicle conaffinity 1 holds) and never
    another such vehicle. With ``explicit_pairs`` the box has contype = conaffinity = 0: it only
    collides through the scene's ``<pair>`` elements.
    """
    contype = 1 if collide_with_vehicles else 2
    conaffinity = 1
    if explicit_pairs:
        contype = conaffinity = 0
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
            pos="0 0 {-half:.6g}" mass="0" contype="{contype}" conaffinity="{conaffinity}" rgba="0.1 0.3 0.8 1"/>
{rotors}
    </body>"""


def vehicle_names(count: int | None) -> list[str]:
    """Body names: ``"vehicle"`` for a one-vehicle scene, ``"vehicle0"``... for several."""
    return ["vehicle"] if count is None else [f"vehicle{i}" for i in range(count)]


def build_mjcf(vehicle: Vehicle | Sequence[Vehicle], scene: Scene = Scene(), dt: float = DT) -> str:
    """The MJCF text of a scene with one vehicle, or with each vehicle of a list."""
    if not dt > 0:
        raise ValueError(f"dt must be positive; got {dt}")
    world = []
    pairs = scene.contact == "pairs"
    bits = ' contype="0" conaffinity="0"' if pairs else ""
    static_geoms = []
    if scene.ground:
        world.append(f'    <geom name="ground" type="plane" size="0 0 0.05"{bits} rgba="0.3 0.5 0.8 1"/>')
        static_geoms.append("ground")
    if scene.room is not None:
        L, H, (cx, cy) = scene.room, scene.room_height, scene.room_center
        t = 0.05
        for i, (px, py, sx, sy) in enumerate(
            [(cx + L + t, cy, t, L + 2 * t), (cx - L - t, cy, t, L + 2 * t),
             (cx, cy + L + t, L + 2 * t, t), (cx, cy - L - t, L + 2 * t, t)]
        ):
            world.append(
                f'    <geom name="wall{i}" type="box" pos="{px:.6g} {py:.6g} {H / 2:.6g}" '
                f'size="{sx:.6g} {sy:.6g} {H / 2:.6g}"{bits} rgba="0.8 0.8 0.8 0.3"/>'
            )
            static_geoms.append(f"wall{i}")
    vehicles = [vehicle] if isinstance(vehicle, Vehicle) else list(vehicle)
    names = vehicle_names(None if isinstance(vehicle, Vehicle) else len(vehicles))
    for k, (v, name) in enumerate(zip(vehicles, names)):
        world.append(vehicle_body_xml(v, name, pos=(0.0, 2.0 * k, 1.0), landing_height=scene.landing_height,
                                      collide_with_vehicles=scene.vehicle_contacts, explicit_pairs=pairs))
    body = "\n".join(world)
    contact = ""
    if pairs:
        frames = [f"{name}_frame" for name in names]
        pair_list = [(g, f) for f in frames for g in static_geoms]
        if scene.vehicle_contacts:
            pair_list += [(a, b) for i, a in enumerate(frames) for b in frames[i + 1:]]
        if pair_list:
            contact = "  <contact>\n" + "\n".join(
                f'    <pair geom1="{a}" geom2="{b}"/>' for a, b in pair_list) + "\n  </contact>\n"
    flags = "" if scene.eulerdamp else '\n    <flag eulerdamp="disable"/>\n  '
    option_close = f">{flags}</option>" if flags else "/>"
    return f"""<mujoco model="quadjax">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{dt:.10g}" gravity="0 0 {-scene.gravity:.10g}" integrator="{scene.integrator}"
          solver="{scene.solver}" iterations="{scene.solver_iterations}" ls_iterations="{scene.ls_iterations}"
          jacobian="{scene.jacobian}" cone="{scene.cone}"{option_close}
  <worldbody>
{body}
  </worldbody>
{contact}</mujoco>
"""


def overlapping_vehicles(vehicles: Sequence[Vehicle], positions: np.ndarray,
                         landing_height: float = LANDING_HEIGHT) -> list[tuple[int, int]]:
    """The pairs ``(i, j)`` of vehicles whose collision boxes (:func:`vehicle_body_xml`, level)
    overlap at ``positions`` ((N, 3), m)."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    half = []
    for v in vehicles:
        r = np.asarray(v.rotor_positions, dtype=float)
        half.append(0.6 * max(float(np.max(np.abs(r[:, :2]))), 0.05))
    pairs = []
    for i in range(len(positions)):
        for j in range(i + 1, len(positions)):
            d = np.abs(positions[i] - positions[j])
            reach = half[i] + half[j]
            if d[0] < reach and d[1] < reach and d[2] < landing_height:
                pairs.append((i, j))
    return pairs
