"""Multirotor parameters, the rotor thrust curve and the control allocation.

Everything a physics engine or a controller needs to know about an airframe lives in
:class:`Vehicle`, a pytree with one row per rotor, so any rotor count works (see
:data:`HEXACOPTER`) and every number can be batched with ``vmap`` or differentiated.

The thrust curve (Pegasus' ``QuadraticThrustCurve``), for rotor ``i`` with speed ``omega_i``
clipped to ``[min_rotor_speed_i, max_rotor_speed_i]``::

    F_i   = thrust_coefficient_i * omega_i**2            along body +z, applied at rotor_positions[i]
    M_z   = sum_i moment_coefficient_i * omega_i**2 * rotor_directions_i
    F_drag = -diag(drag) @ v_body                         (linear drag, body frame, at the COM)

:func:`body_wrench` turns rotor speeds into the body-frame force and torque, and
:func:`force_and_torques_to_velocities` inverts it (Pegasus' allocation).

Non-smooth points and their gradients (chosen on purpose; see ``docs/gradients.md``):

* speed clipping (:func:`clip_rotor_speeds`): gradient 1 inside the closed range
  ``[min, max]`` (a speed exactly at a limit passes its gradient), 0 outside;
* the allocation's ``max(omega**2, 0)``: gradient 0 for negative entries, and the square root of a
  zero rotor speed (:func:`safe_sqrt`) has gradient 0 instead of ``inf``/NaN;
* the ratio-preserving saturation: exact by default (the gradient of the active branch; the
  largest-ratio rotor gets the gradient at ties, as ``jnp.max`` gives it), or an optional smooth
  variant (``Allocation.from_vehicle(vehicle, saturation="smooth")``, :func:`allocate`) with
  softplus / log-sum-exp corners of width ``1 / sharpness`` in units of ``omega_max**2``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import linalg
from quadjax.aerodynamics import HUMMINGBIRD_AERODYNAMICS, Aerodynamics, parasitic_drag, rotor_terms
from quadjax._pytree import dtype_of, pytree_dataclass, static_field, to_jax
from quadjax import constants as C
from quadjax.constants import GRAVITY

Array = jax.Array



def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


@pytree_dataclass
class Vehicle:
    """Physical parameters of a multirotor with ``n`` rotors (all SI units, body frame FLU).

    Build it with :meth:`Vehicle.create`, which validates the values and broadcasts scalars to one
    entry per rotor; the constructor itself does no checking (so it can run inside ``jit``).
    The presets hold exact float64 numpy values, which JAX uses in its default precision
    (float32 unless ``jax_enable_x64`` is on); ``quadjax.astype(vehicle, dtype)`` fixes a dtype.

    Attributes
    ----------
    mass: scalar, kg.
    inertia: (3,) principal moments about the body axes at the COM (the body origin), kg m^2.
    rotor_positions: (n, 3) rotor hub positions in FLU, m.
    rotor_directions: (n,) spin directions, +1 or -1 (sign of each rotor's yaw moment).
    thrust_coefficient: (n,) ``k_T`` in N / (rad/s)^2.
    moment_coefficient: (n,) ``k_M`` in N m / (rad/s)^2.
    min_rotor_speed, max_rotor_speed: (n,) rad/s; commanded speeds are clipped to this range.
    drag: (3,) linear drag coefficients along body x, y, z, N / (m/s).
    rotor_time_constant: scalar first-order rotor lag, s; 0 means rotors reach the commanded
        speed instantly (Pegasus' model).
    aero: the aerodynamic effects beyond linear drag (:class:`quadjax.aerodynamics.Aerodynamics`:
        rotor drag, induced inflow, flapping, translational lift, parasitic drag, ground effect,
        downwash); None (default) for none of them, Pegasus' model.
    """

    mass: Array
    inertia: Array
    rotor_positions: Array
    rotor_directions: Array
    thrust_coefficient: Array
    moment_coefficient: Array
    min_rotor_speed: Array
    max_rotor_speed: Array
    drag: Array
    rotor_time_constant: Array
    aero: Aerodynamics | None = None

    @property
    def num_rotors(self) -> int:
        return self.rotor_positions.shape[-2]

    @classmethod
    def create(
        cls,
        *,
        mass: float,
        inertia: Sequence[float],
        rotor_positions: Sequence[Sequence[float]],
        rotor_directions: Sequence[float],
        thrust_coefficient: float | Sequence[float],
        moment_coefficient: float | Sequence[float],
        max_rotor_speed: float | Sequence[float],
        min_rotor_speed: float | Sequence[float] = 0.0,
        drag: Sequence[float] = (0.0, 0.0, 0.0),
        rotor_time_constant: float = 0.0,
        aero: Aerodynamics | None = None,
        dtype=None,
    ) -> "Vehicle":
        """Validate and build a vehicle; scalar rotor constants are shared by every rotor.

        Raises
        ------
        ValueError
            With a message naming the offending parameter (negative mass, rotor arrays of
            different lengths, spin directions other than +-1, ...).
        TypeError
            Naming the parameter, for a value that is not numbers (``mass="heavy"``).
        """
        def floats(name: str, value: Any) -> np.ndarray:
            try:
                return np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise TypeError(f"Vehicle.create: {name} must be a number or numbers; got {value!r}") from None

        mass, inertia, rotor_directions, thrust_coefficient, moment_coefficient, max_rotor_speed, \
            min_rotor_speed, drag, rotor_time_constant = (floats(k, x) for k, x in (
                ("mass", mass), ("inertia", inertia), ("rotor_directions", rotor_directions),
                ("thrust_coefficient", thrust_coefficient), ("moment_coefficient", moment_coefficient),
                ("max_rotor_speed", max_rotor_speed), ("min_rotor_speed", min_rotor_speed), ("drag", drag),
                ("rotor_time_constant", rotor_time_constant)))
        # Without a dtype the values are kept as exact float64 numpy arrays: JAX converts them to
        # the default precision where they are used (float32, or float64 under jax_enable_x64).
        cast = (lambda x: np.asarray(x, dtype=float)) if dtype is None else (lambda x: jnp.asarray(x, dtype))
        positions = floats("rotor_positions", rotor_positions)
        if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] < 1:
            raise ValueError(
                f"rotor_positions must have shape (n_rotors, 3); got shape {positions.shape}"
            )
        n = positions.shape[0]

        def per_rotor(name: str, value: Any) -> np.ndarray:
            arr = np.asarray(value, dtype=float)
            if arr.ndim == 0:
                return np.full((n,), float(arr))
            if arr.shape != (n,):
                raise ValueError(
                    f"rotor count mismatch: rotor_positions has {n} rotors but {name} has "
                    f"{arr.size} entries (shape {arr.shape})"
                )
            return arr

        directions = np.asarray(rotor_directions, dtype=float)
        if directions.shape != (n,):
            raise ValueError(
                f"rotor count mismatch: rotor_positions has {n} rotors but rotor_directions has "
                f"{directions.size} entries"
            )
        if not np.all(np.isin(directions, (-1.0, 1.0))):
            raise ValueError(f"rotor_directions must be +1 or -1 for every rotor; got {directions.tolist()}")
        k_t = per_rotor("thrust_coefficient", thrust_coefficient)
        k_m = per_rotor("moment_coefficient", moment_coefficient)
        w_max = per_rotor("max_rotor_speed", max_rotor_speed)
        w_min = per_rotor("min_rotor_speed", min_rotor_speed)
        inertia_arr = np.asarray(inertia, dtype=float)
        drag_arr = np.asarray(drag, dtype=float)
        vehicle = cls(
            mass=cast(mass),
            inertia=cast(inertia_arr),
            rotor_positions=cast(positions),
            rotor_directions=cast(directions),
            thrust_coefficient=cast(k_t),
            moment_coefficient=cast(k_m),
            min_rotor_speed=cast(w_min),
            max_rotor_speed=cast(w_max),
            drag=cast(drag_arr),
            rotor_time_constant=cast(rotor_time_constant),
            aero=aero if aero is None or dtype is None else jax.tree_util.tree_map(cast, aero),
        )
        validate(vehicle)
        return vehicle


def validate(vehicle: Vehicle) -> Vehicle:
    """Check a vehicle's values (skipped for traced values); returns it unchanged.

    Raises ``ValueError`` naming the problem: non-positive or non-finite mass or inertia,
    inconsistent rotor array lengths, spin directions other than +-1, negative thrust or speed
    limits, negative drag or lag.
    """
    aero = vehicle.aero
    if aero is not None and not isinstance(aero, Aerodynamics):
        raise TypeError(f"vehicle parameter aero must be a quadjax.aerodynamics.Aerodynamics or None; got "
                        f"{type(aero).__name__}")
    fields = {f: getattr(vehicle, f) for f in vehicle.__dataclass_fields__ if f != "aero"}
    if not all(_is_concrete(v) for v in fields.values()):
        return vehicle
    v = {k: np.asarray(x, dtype=float) for k, x in fields.items()}
    show = lambda x: str(np.asarray(x).tolist())  # noqa: E731  (arrays in one line)
    for k, x in v.items():
        if not np.all(np.isfinite(x)):
            raise ValueError(f"vehicle parameter {k} contains NaN or inf: {show(x)}")
    if v["mass"].shape != ():
        raise ValueError(f"mass must be a scalar; got shape {v['mass'].shape}")
    if v["mass"] <= 0:
        raise ValueError(f"mass must be positive; got {float(v['mass'])} kg")
    if v["inertia"].shape != (3,):
        raise ValueError(
            f"inertia must be the 3 principal moments (Ixx, Iyy, Izz); got shape {v['inertia'].shape}"
        )
    if np.any(v["inertia"] <= 0):
        raise ValueError(f"inertia must be positive; got {show(v['inertia'])} kg m^2")
    i = v["inertia"]
    if i[0] + i[1] < i[2] or i[1] + i[2] < i[0] or i[0] + i[2] < i[1]:
        raise ValueError(f"inertia {show(i)} violates the triangle inequality (not a physical body)")
    if v["rotor_positions"].ndim != 2 or v["rotor_positions"].shape[1] != 3:
        raise ValueError(
            f"rotor_positions must have shape (n_rotors, 3); got {v['rotor_positions'].shape}"
        )
    n = v["rotor_positions"].shape[0]
    for k in ("rotor_directions", "thrust_coefficient", "moment_coefficient", "min_rotor_speed",
              "max_rotor_speed"):
        if v[k].shape != (n,):
            raise ValueError(
                f"rotor count mismatch: rotor_positions has {n} rotors but {k} has shape {v[k].shape}"
            )
    if not np.all(np.isin(v["rotor_directions"], (-1.0, 1.0))):
        raise ValueError(f"rotor_directions must be +1 or -1 for every rotor; got {show(v['rotor_directions'])}")
    if np.any(v["thrust_coefficient"] <= 0):
        raise ValueError(f"thrust_coefficient must be positive; got {show(v['thrust_coefficient'])}")
    if np.any(v["moment_coefficient"] < 0):
        raise ValueError(f"moment_coefficient must be non-negative; got {show(v['moment_coefficient'])}")
    if np.any(v["min_rotor_speed"] < 0) or np.any(v["max_rotor_speed"] <= v["min_rotor_speed"]):
        raise ValueError(
            "rotor speed limits must satisfy 0 <= min_rotor_speed < max_rotor_speed; got "
            f"min {show(v['min_rotor_speed'])}, max {show(v['max_rotor_speed'])}"
        )
    if v["drag"].shape != (3,) or np.any(v["drag"] < 0):
        raise ValueError(f"drag must be 3 non-negative coefficients (body x, y, z); got {show(v['drag'])}")
    if v["rotor_time_constant"].shape != () or v["rotor_time_constant"] < 0:
        raise ValueError(
            f"rotor_time_constant must be a non-negative scalar; got {show(v['rotor_time_constant'])}"
        )
    return vehicle


# --------------------------------------------------------------------------------- presets
#: The Pegasus Iris (3DR Iris), with exactly the values of Pegasus' model files.
IRIS = Vehicle.create(
    mass=C.IRIS_MASS,
    inertia=C.IRIS_INERTIA,
    rotor_positions=C.IRIS_ROTOR_POSITIONS,
    rotor_directions=C.IRIS_ROTOR_DIRECTIONS,
    thrust_coefficient=C.IRIS_THRUST_COEFFICIENT,
    moment_coefficient=C.IRIS_MOMENT_COEFFICIENT,
    min_rotor_speed=0.0,
    max_rotor_speed=C.IRIS_MAX_ROTOR_SPEED,
    drag=C.IRIS_DRAG,
    rotor_time_constant=0.0,
)


def _hexacopter() -> Vehicle:
    # A generic 550 mm-class hexacopter in "X" layout: rotors every 60 degrees at 0.275 m,
    # alternating spin, Iris-like propellers. Not a Pegasus vehicle; it exists to show that
    # nothing assumes four rotors.
    angles = np.deg2rad(30.0 + 60.0 * np.arange(6))
    radius = 0.275
    positions = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(6, 0.02)], -1)
    return Vehicle.create(
        mass=2.4,
        inertia=(0.06, 0.06, 0.11),
        rotor_positions=positions,
        rotor_directions=(1.0, -1.0, 1.0, -1.0, 1.0, -1.0),
        thrust_coefficient=C.IRIS_THRUST_COEFFICIENT,
        moment_coefficient=C.IRIS_MOMENT_COEFFICIENT,
        max_rotor_speed=C.IRIS_MAX_ROTOR_SPEED,
        drag=(0.4, 0.4, 0.0),
    )


#: A six-rotor vehicle (not from Pegasus) that proves the rotor count is not hard-coded.
HEXACOPTER = _hexacopter()

#: RotorPy's AscTec Hummingbird (``rotorpy/vehicles/hummingbird_params.py``) with its aerodynamics
#: (:data:`quadjax.aerodynamics.HUMMINGBIRD_AERODYNAMICS`): no linear drag (RotorPy's parasitic drag
#: is quadratic), 5 ms rotor lag, rotors at 45 degrees on 0.17 m arms in RotorPy's order.
HUMMINGBIRD = Vehicle.create(
    mass=0.500,
    inertia=(3.65e-3, 3.68e-3, 7.03e-3),
    rotor_positions=0.17 * np.array([[1.0, 1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 0.0], [-1.0, 1.0, 0.0]])
    / np.sqrt(2.0),
    rotor_directions=(1.0, -1.0, 1.0, -1.0),
    thrust_coefficient=5.57e-06,
    moment_coefficient=1.36e-07,
    min_rotor_speed=0.0,
    max_rotor_speed=1500.0,
    drag=(0.0, 0.0, 0.0),
    rotor_time_constant=0.005,
    aero=HUMMINGBIRD_AERODYNAMICS,
)


# --------------------------------------------------------------------------- thrust curve
def clip(x: Array, lo: Array, hi: Array) -> Array:
    """``clip(x, lo, hi)`` whose gradient w.r.t. ``x`` is 1 on the closed range ``[lo, hi]``.

    ``jnp.clip`` gives ``1/2`` at a value exactly on a limit (the two-sided ``max``/``min``
    convention); here a value on the limit is "inside", so a rotor commanded exactly at its
    maximum speed (which the saturating allocation produces) passes its gradient, and the
    gradients w.r.t. ``lo`` / ``hi`` are 1 only strictly outside. Values equal ``jnp.clip``'s.
    """
    return linalg.clip(x, lo, hi)


# ------------------------------------------------------------- the stages, in component form
# Written on components (quadjax.linalg): each rotor array a tuple of n scalars, each vector a
# tuple of 3. These are the functions every loop runs (generic, fused and kernel); the array
# functions below wrap them.
def lag(vehicle: Vehicle, omega, omega_ref, dt):
    """Rotor speeds after ``dt`` of first-order lag towards the clipped command (components).

    With time constant ``tau > 0`` the exact discretisation of ``d omega/dt = (ref - omega)/tau``;
    ``tau = 0`` is instantaneous (Pegasus' rotors).
    """
    lo, hi = linalg.split(vehicle.min_rotor_speed), linalg.split(vehicle.max_rotor_speed)
    tau = vehicle.rotor_time_constant
    lagged = tau > 0
    alpha = jnp.where(lagged, jnp.exp(-dt / jnp.where(lagged, tau, 1.0)), 0.0)
    out = []
    for i in range(len(omega)):
        target = linalg.clip(omega_ref[i], lo[i], hi[i])
        out.append(target + alpha * (omega[i] - target))
    return tuple(out)


def wrench(vehicle: Vehicle, omega, v_body, w_body=None, rotor_heights=None, efficiency=None):
    """``(force, torque)`` on the body in FLU from rotor speeds and body velocity (components).

    Rotor thrusts ``k_T omega^2`` along body +z at the rotor positions (their moment gives roll
    and pitch torque), the rotors' drag moments ``k_M omega^2 dir`` the yaw torque, and linear drag
    ``-diag(d) v_body`` at the COM. Speeds are clipped to each rotor's range first.

    With ``vehicle.aero`` (:mod:`quadjax.aerodynamics`) the rotor drag, induced inflow, flapping,
    translational lift and parasitic drag are added; they need the body rates ``w_body`` (None:
    zero) and, for the ground effect, each hub's height above the ground ``rotor_heights`` (None:
    no ground). ``efficiency`` (n scalars, None: all 1) multiplies each rotor's thrust, drag moment
    and aerodynamic forces: 1 nominal, 0 a rotor out (:mod:`quadjax.faults`). ``v_body`` is the
    air-relative velocity. Without aerodynamics and efficiencies the arithmetic is exactly
    Pegasus' model.
    """
    lo, hi = linalg.split(vehicle.min_rotor_speed), linalg.split(vehicle.max_rotor_speed)
    k_t, k_m = linalg.split(vehicle.thrust_coefficient), linalg.split(vehicle.moment_coefficient)
    spin, r = linalg.split(vehicle.rotor_directions), linalg.split(vehicle.rotor_positions)
    d = linalg.split(vehicle.drag)
    n = len(omega)
    speed = [linalg.clip(omega[i], lo[i], hi[i]) for i in range(n)]
    om2 = [s**2 for s in speed]
    thrust = [k_t[i] * om2[i] for i in range(n)]
    yaw = [k_m[i] * om2[i] * spin[i] for i in range(n)]
    aero = vehicle.aero
    hub = flap = None
    if aero is not None:
        thrust, hub, flap = (list(x) for x in rotor_terms(aero, speed, thrust, v_body, w_body, r, rotor_heights))
    if efficiency is not None:
        e = linalg.split(efficiency)
        thrust = [e[i] * thrust[i] for i in range(n)]
        yaw = [e[i] * yaw[i] for i in range(n)]
        if hub is not None:
            hub = [linalg.vscale(e[i], hub[i]) for i in range(n)]
            flap = [linalg.vscale(e[i], flap[i]) for i in range(n)]
    total, tx, ty, tz = thrust[0], r[0][1] * thrust[0], -r[0][0] * thrust[0], yaw[0]
    for i in range(1, n):
        total = total + thrust[i]
        tx = tx + r[i][1] * thrust[i]
        ty = ty - r[i][0] * thrust[i]
        tz = tz + yaw[i]
    force = (-d[0] * v_body[0], -d[1] * v_body[1], total - d[2] * v_body[2])
    torque = (tx, ty, tz)
    if hub is not None:
        force = linalg.vadd(linalg.vadd(force, parasitic_drag(aero, v_body)),
                            tuple(linalg.vsum(tuple(h[k] for h in hub)) for k in range(3)))
        torque = linalg.vadd(torque, tuple(linalg.vsum(tuple(linalg.vcross(r[i], hub[i])[k] + flap[i][k]
                                                                  for i in range(n))) for k in range(3)))
    return force, torque


def clip_rotor_speeds(vehicle: Vehicle, omega: Array) -> Array:
    """Clip rotor speeds to each rotor's ``[min_rotor_speed, max_rotor_speed]`` (see :func:`clip`)."""
    return clip(omega, vehicle.min_rotor_speed, vehicle.max_rotor_speed)


def rotor_thrusts(vehicle: Vehicle, omega: Array) -> Array:
    """Per-rotor thrust ``k_T * omega**2`` (N) of the clipped rotor speeds."""
    omega = clip_rotor_speeds(vehicle, omega)
    return vehicle.thrust_coefficient * omega**2


def rotor_lag(vehicle: Vehicle, omega: Array, omega_ref: Array, dt: Array) -> Array:
    """Rotor speeds after ``dt`` of first-order lag towards the clipped command (:func:`lag`)."""
    return linalg.join(lag(vehicle, linalg.split(omega), linalg.split(omega_ref), dt))


def body_wrench(vehicle: Vehicle, omega: Array, linear_body_velocity: Array, angular_velocity: Array | None = None,
                rotor_heights: Array | None = None, efficiency: Array | None = None) -> tuple[Array, Array]:
    """Total force and torque on the body, both in FLU, from rotor speeds and body velocity
    (:func:`wrench` on arrays; ``angular_velocity`` the body rates, ``rotor_heights`` and
    ``efficiency`` one per rotor, each optional)."""
    opt = lambda x: None if x is None else linalg.split(x)  # noqa: E731
    force, torque = wrench(vehicle, linalg.split(omega), linalg.split(linear_body_velocity), opt(angular_velocity),
                           opt(rotor_heights), opt(efficiency))
    return linalg.join(force), linalg.join(torque)


# ------------------------------------------------------------------------------ allocation
def allocation_matrix(vehicle: Vehicle) -> Array:
    """The 4 x n matrix ``A`` with ``[F, tau_x, tau_y, tau_z] = A @ omega**2``.

    Rows: ``k_T``, ``y_i k_T``, ``-x_i k_T``, ``k_M rot_dir_i``.
    """
    k_t = vehicle.thrust_coefficient
    r = vehicle.rotor_positions
    xp = np if all(isinstance(x, np.ndarray) for x in (k_t, r, vehicle.moment_coefficient)) else jnp
    return xp.stack(
        [k_t, r[:, 1] * k_t, -r[:, 0] * k_t, vehicle.moment_coefficient * vehicle.rotor_directions]
    )


#: Saturation modes of :func:`allocate`.
SATURATION_MODES = ("exact", "smooth")


@pytree_dataclass
class Allocation:
    """Precomputed allocation: ``pinv(A)`` (n x 4) and the per-rotor speed limits.

    ``saturation`` (static) is ``"exact"`` (Pegasus' rule, the default) or ``"smooth"`` (a
    differentiable everywhere approximation, see :func:`allocate`); ``sharpness`` (static) sets
    the smooth variant's corner width, ``1 / sharpness`` in units of ``max_rotor_speed**2``.

    Fault-tolerant allocation (``Allocation.from_vehicle(vehicle, fault_tolerant=True)``,
    ``docs/faults.md``): ``fault_pinv[k]`` (n x 4; a tuple of n tables) is the pseudo-inverse with
    rotor ``k`` out (its row zero); ``yaw_bound[k]`` (3,) and ``yaw_sign[k]`` (+1, -1, or 0 for no
    bound) keep the one rotor whose thrust the wrench alone determines with rotor ``k`` out (on an
    alternating-spin hexacopter the opposite one, which is at zero thrust in hover) from being
    asked for a negative thrust, by limiting the yaw torque to the side it can make:
    ``sign * tau_z >= sign * yaw_bound[k] . (F, tau_x, tau_y)``. All None: the nominal allocation
    only (the default).
    """

    pinv: Array
    max_rotor_speed: Array
    saturation: str = static_field(default="exact")
    sharpness: float = static_field(default=100.0)
    fault_pinv: Array | None = None
    yaw_bound: Array | None = None
    yaw_sign: Array | None = None

    def __post_init__(self):
        if self.saturation not in SATURATION_MODES:
            raise ValueError(
                f"unknown saturation {self.saturation!r}; choose one of {SATURATION_MODES}"
            )
        if not (isinstance(self.sharpness, (int, float)) and np.isfinite(self.sharpness)
                and self.sharpness > 0):
            raise ValueError(f"sharpness must be a positive number; got {self.sharpness!r}")

    @property
    def fault_tolerant(self) -> bool:
        """Whether the allocation carries the rotor-out table (:func:`fault_table`)."""
        return self.fault_pinv is not None

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle, saturation: str = "exact",
                     sharpness: float = 100.0, fault_tolerant: bool = False) -> "Allocation":
        """The allocation of ``vehicle`` (``saturation``, ``sharpness``: see the class).

        For concrete (untraced) parameters the pseudo-inverse is computed in float64 numpy and
        kept exact: a float32 ``pinv`` leaves a torque imbalance of ~1e-6 N m that tips an
        open-loop hover over within seconds. Traced parameters (vmapped, differentiated) use
        :func:`quadjax.linalg.pinv` in the working precision (no LAPACK or cuSOLVER call: a
        flight that builds each world's allocation has no custom kernel).

        ``fault_tolerant``: also precompute the allocation with each single rotor out
        (:func:`fault_table`), which :func:`allocate_components` uses when it is told of a failed
        rotor (``rotor_efficiency``); without that it allocates exactly as the nominal one.
        """
        leaves = (vehicle.thrust_coefficient, vehicle.rotor_positions, vehicle.moment_coefficient,
                  vehicle.rotor_directions)
        table = None
        if all(_is_concrete(x) for x in leaves):
            rotors = vehicle.replace(**{f: _as_float64(getattr(vehicle, f)) for f in (
                "thrust_coefficient", "rotor_positions", "moment_coefficient", "rotor_directions")})
            dtype = dtype_of(vehicle.thrust_coefficient)
            pinv = to_jax(_pinv64(rotors), dtype)
            if fault_tolerant:
                table = tuple(to_jax(x, dtype) for x in fault_table(
                    np.asarray(allocation_matrix(rotors), np.float64), np))
        else:
            pinv = linalg.pinv(allocation_matrix(vehicle))
            if fault_tolerant:
                table = fault_table(allocation_matrix(vehicle), jnp)
        fault_pinv, yaw_bound, yaw_sign = (None, None, None) if table is None else table
        return cls(pinv=pinv, max_rotor_speed=to_jax(vehicle.max_rotor_speed, pinv.dtype),
                   saturation=saturation, sharpness=float(sharpness), fault_pinv=fault_pinv,
                   yaw_bound=yaw_bound, yaw_sign=yaw_sign)


#: The weight of the yaw torque against thrust, roll and pitch in the rotor-out table's
#: pseudo-inverse (:func:`fault_table`; it matters only where the rotors left cannot make all four).
YAW_WEIGHT = 1e-3

#: A rotor whose reported efficiency (``rotor_efficiency`` of :func:`allocate_components`) is
#: below this is allocated as out (the rotor-out table); above it, its share is divided by it.
ROTOR_OUT_EFFICIENCY = 0.5


def fault_table(A: Any, xp: Any = np) -> tuple:
    """The rotor-out allocations of the 4 x n allocation matrix ``A``: ``(fault_pinv, yaw_bound,
    yaw_sign)``: n tables of shape (n, 4), then (n, 3) and (n,) (see :class:`Allocation`); ``xp`` is
    ``np`` (concrete, float64) or ``jnp`` (traced).

    ``fault_pinv[k] = pinv(W A_k) W``, ``A_k`` = ``A`` with column ``k`` zeroed and ``W`` a
    diagonal that scales each row of ``A`` to 1 (times ``YAW_WEIGHT`` on the yaw row with three
    rotors left): the minimum-norm rotor speeds squared that make the wrench with rotor ``k`` out
    (row ``k`` is zero) where the rotors left can make all four components (then ``W`` changes
    nothing), else thrust, roll and pitch exactly and the yaw torque as it falls. With ``n - 1 >= 4`` rotors left the
    solutions form a family ``pinv w + null space``; a rotor ``j`` whose entry of the null-space
    projector ``I - P A_k`` is zero has the same thrust in every solution: the wrench alone fixes
    it, and no choice of the others can keep it non-negative if ``P[j] . w < 0``. Of those, the
    one with the smallest hover share is kept non-negative through the yaw torque (the least
    important axis): ``P[j] . w >= 0`` solved for ``tau_z``, ``yaw_bound = -P[j, :3] / P[j, 3]``
    and ``yaw_sign = sign(P[j, 3])`` (0 where no rotor is so fixed or yaw does not move it).
    On the alternating-spin hexacopter that rotor is the one opposite the failed one, at exactly
    zero thrust in hover: with one rotor out it has yaw authority to one side only.
    """
    A = xp.asarray(A)
    n = A.shape[1]
    eye = xp.eye(n, dtype=A.dtype)
    # each row scaled to 1 (the thrust, torque and yaw rows differ by orders of magnitude: scaled,
    # a float32 pseudo-inverse of traced parameters stays accurate), and with 3 rotors left (a
    # quadrotor) the yaw row weighted down: the least-squares fit that makes thrust, roll and
    # pitch exactly and gives up the yaw torque. With n - 1 >= 4 rotors left (A_k of full row
    # rank) the scaled pseudo-inverse is pinv(A_k) itself.
    weight = 1.0 / xp.max(xp.abs(A), axis=1)
    if n - 1 < 4:
        weight = weight * xp.asarray([1.0, 1.0, 1.0, YAW_WEIGHT], A.dtype)
    pinvs, bounds, signs = [], [], []
    for k in range(n):
        Ak = A * (1.0 - eye[k])[None, :]
        P = _pinv_of(xp)(Ak * weight[:, None]) * weight[None, :] * (1.0 - eye[k])[:, None]  # (n, 4), row k zero
        free = 1.0 - xp.diagonal(P @ Ak)  # diagonal of the null-space projector I - P A_k
        hover = P[:, 0] / xp.max(xp.abs(P[:, 0]))
        fixed = (xp.abs(free) < 1e-4) & (xp.arange(n) != k)
        score = xp.where(fixed, hover, xp.inf)
        j = xp.argmin(score)
        row = P[j]
        scale = xp.max(xp.abs(row))
        usable = xp.any(fixed) & (xp.abs(row[3]) > 1e-6 * scale) & (n - 1 >= 4)  # 3 left: no yaw at all
        safe = xp.where(usable, row[3], 1.0)
        bounds.append(xp.where(usable, -row[:3] / safe, 0.0))
        signs.append(xp.where(usable, xp.sign(row[3]), 0.0))
        pinvs.append(P)
    # the pseudo-inverses as a tuple of (n, 4) tables, each small enough to ride the fused loops
    # carry as components (quadjax.sim.split_tree)
    return tuple(pinvs), xp.stack(bounds), xp.stack(signs)


def _pinv_of(xp: Any):
    """numpy's pseudo-inverse (the float64 reference) or, traced, :func:`quadjax.linalg.pinv`."""
    return np.linalg.pinv if xp is np else linalg.pinv


def _as_float64(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _pinv64(vehicle: Vehicle) -> np.ndarray:
    """``pinv(A)`` of concrete rotor parameters, in float64 numpy."""
    return np.linalg.pinv(np.asarray(allocation_matrix(vehicle), np.float64))


def safe_sqrt(x: Array) -> Array:
    """``sqrt(max(x, 0))`` whose gradient is 0 (not inf or NaN) at and below zero.

    The inner ``where`` keeps ``sqrt`` away from 0 so that its derivative, which reverse mode
    evaluates on both branches, is never ``inf * 0 = NaN``.
    """
    return linalg.safe_sqrt(x)


def safe_norm(v: Array, axis: int = -1) -> Array:
    """Euclidean norm along ``axis`` with gradient 0 (not NaN) at ``v = 0``."""
    return safe_sqrt(jnp.sum(v * v, axis=axis))


def softplus(x: Array, sharpness: float) -> Array:
    """``log(1 + exp(sharpness x)) / sharpness``: a smooth ``max(x, 0)`` (:func:`quadjax.linalg.softplus`)."""
    return linalg.softplus(x, sharpness)


def allocate(allocation: Allocation, force: Array, torque: Array, rotor_efficiency: Array | None = None) -> Array:
    """Rotor speeds (rad/s) that produce the body thrust ``force`` (scalar, N) and ``torque``.

    Pegasus' rule: ``omega**2 = pinv(A) @ [F, tau]``; negative entries become 0; if any rotor
    would exceed its maximum speed, all ``omega**2`` are divided by the largest ratio
    ``omega_i**2 / max_i**2`` (this keeps the ratios between rotors); ``omega = sqrt(omega**2)``.

    With ``allocation.saturation == "smooth"`` every corner is rounded, in the normalised
    ``u_i = omega_i**2 / max_i**2``: ``max(u, 0)`` becomes ``softplus(u)``, the largest ratio a
    log-sum-exp over rotors, and the division by ``max(ratio, 1)`` a division by
    ``1 + softplus(ratio - 1)`` (all with ``allocation.sharpness``). The result is smooth
    everywhere, stays ratio-preserving and below the limits, and differs from the exact rule by at
    most about ``log(n_rotors) / sharpness`` near the corners (about 1e-6 relative at hover).

    ``rotor_efficiency`` (n,; with a fault-tolerant allocation only, else ignored): what the
    allocation is told of each rotor (1 healthy; :func:`allocate_components`).

    Gradients of the exact rule: see the module docstring; the ``where`` guards keep both
    branches finite so that reverse mode never multiplies ``0 * inf``.
    """
    efficiency = None if rotor_efficiency is None else linalg.split(jnp.asarray(rotor_efficiency))
    return linalg.join(allocate_components(allocation, force, linalg.split(jnp.reshape(torque, (3,))),
                                           efficiency))


def _fault_tolerant_raw(allocation: Allocation, wrench: tuple, efficiency) -> list:
    """``omega**2`` before saturation of the fault-tolerant allocation (components): the
    rotor-out table's entry for the first rotor reported below :data:`ROTOR_OUT_EFFICIENCY`
    (its yaw limited so that the rotor the wrench alone fixes stays >= 0), each other rotor's share
    divided by its reported efficiency (a right inverse of ``A diag(e)``: the wrench is exact)."""
    n = len(efficiency)
    out = [efficiency[i] < ROTOR_OUT_EFFICIENCY for i in range(n)]
    pinv = linalg.split(allocation.pinv)
    table = tuple(linalg.split(P) for P in allocation.fault_pinv)
    bounds, signs = linalg.split(allocation.yaw_bound), linalg.split(allocation.yaw_sign)
    zero = jnp.zeros_like(wrench[0])
    bound, sign = (zero, zero, zero), zero
    for k in reversed(range(n)):  # the lowest-numbered rotor out wins
        pinv = tuple(tuple(jnp.where(out[k], table[k][i][c], pinv[i][c]) for c in range(4)) for i in range(n))
        bound = tuple(jnp.where(out[k], bounds[k][c], bound[c]) for c in range(3))
        sign = jnp.where(out[k], signs[k], sign)
    force, tx, ty, tz = wrench
    floor = bound[0] * force + bound[1] * tx + bound[2] * ty
    tz = jnp.where(sign != 0, sign * jnp.maximum(sign * tz, sign * floor), tz)
    wrench = (force, tx, ty, tz)
    raw = []
    for i in range(n):
        share = linalg.vdot(pinv[i], wrench) / jnp.maximum(efficiency[i], ROTOR_OUT_EFFICIENCY)
        raw.append(jnp.where(out[i], jnp.zeros_like(share), share))
    return raw


def allocate_components(allocation: Allocation, force, torque, rotor_efficiency=None, demand: bool = False):
    """:func:`allocate` on components: ``force`` a scalar, ``torque`` 3 scalars; n rotor speeds.

    ``demand=True``: return ``(speeds, demand)``, ``demand`` the largest ``omega_i**2 /
    max_i**2`` the wrench asked for *before* saturation (the exact rule's divisor: above 1 the
    rotors saturate and every ``omega**2`` is divided by it). It is the same number whatever the
    saturation rule, and it keeps growing (with a gradient) past the limit, where the clipped
    speeds do not: what the tuning loss's saturation-margin term reads
    (:func:`quadjax.metrics.tracking_losses`).

    ``rotor_efficiency`` (n scalars, or None): what a fault-tolerant allocation
    (``Allocation.fault_tolerant``) is told of each rotor, e.g. the ESC telemetry of
    :mod:`quadjax.faults` (``Sensors.rotors``): 1 healthy, below :data:`ROTOR_OUT_EFFICIENCY` out
    (the rotor-out table: thrust, roll and pitch exact, the yaw torque limited to what the
    remaining rotors can make without a negative thrust), in between a loss of efficiency (that
    rotor's share divided by it). Ignored by a nominal allocation, and None allocates nominally.
    """
    wrench = (force,) + tuple(torque)
    limit = linalg.split(allocation.max_rotor_speed)
    n = len(limit)
    if rotor_efficiency is not None and allocation.fault_pinv is not None:
        raw = _fault_tolerant_raw(allocation, wrench, linalg.split(rotor_efficiency))
    else:
        pinv = linalg.split(allocation.pinv)
        raw = [linalg.vdot(pinv[i], wrench) for i in range(n)]
    sq = [jnp.maximum(x, 0.0) for x in raw]
    ratio = linalg.vmax(tuple(sq[i] / limit[i] ** 2 for i in range(n)))  # the demand
    if allocation.saturation == "smooth":
        k = allocation.sharpness
        limit_sq = [limit[i] ** 2 for i in range(n)]
        u = [softplus(raw[i] / limit_sq[i], k) for i in range(n)]
        top = jax.lax.stop_gradient(linalg.vmax(tuple(k * x for x in u)))
        smooth_ratio = (top + jnp.log(linalg.vsum(tuple(jnp.exp(k * x - top) for x in u)))) / k
        shrink = 1.0 + softplus(smooth_ratio - 1.0, k)
        speeds = tuple(linalg.safe_sqrt(u[i] / shrink * limit_sq[i]) for i in range(n))
    else:
        saturated = ratio >= 1.0
        div = jnp.where(saturated, ratio, 1.0)
        speeds = tuple(linalg.safe_sqrt(jnp.where(saturated, s / div, s)) for s in sq)
    return (speeds, ratio) if demand else speeds


def force_and_torques_to_velocities(vehicle: Vehicle, force: Array, torque: Array) -> Array:
    """Pegasus' name for :func:`allocate`, computing the allocation from ``vehicle``.

    In a hot loop, build :class:`Allocation` once (``Allocation.from_vehicle``) and call
    :func:`allocate`; the controllers do that.
    """
    return allocate(Allocation.from_vehicle(vehicle), force, torque)


def equal_share_hover_speed(vehicle: Vehicle, gravity: float = GRAVITY) -> Array:
    """The speed at which every rotor carries an equal share of the weight, one per rotor:
    ``sqrt(m g / sum_i k_T,i)`` (the reference of the tuning loss's effort term). Unlike
    :func:`hover_rotor_speeds` it ignores the torque balance (which differs per rotor).

    A vehicle whose ``thrust_coefficient`` is a tuple of per-rotor scalars (the component form the
    fused loops and the Pallas kernel run on, :mod:`quadjax.linalg`) gives a tuple of speeds."""
    kt = vehicle.thrust_coefficient
    if isinstance(kt, tuple):
        speed = jnp.sqrt(vehicle.mass * gravity / linalg.vsum(kt))
        return tuple(speed for _ in kt)
    speed = jnp.sqrt(vehicle.mass * gravity / linalg.total(kt))
    return speed * jnp.ones_like(jnp.asarray(kt))


def hover_rotor_speeds(vehicle: Vehicle, gravity: float = GRAVITY) -> Array:
    """Rotor speeds that hold the vehicle still: thrust ``m g`` and zero torque.

    For concrete parameters the result is computed in float64 numpy (exact to the last bit of
    the working precision); traced parameters go through :func:`allocate`.
    """
    leaves = (vehicle.mass, vehicle.thrust_coefficient, vehicle.rotor_positions,
              vehicle.moment_coefficient, vehicle.rotor_directions)
    if all(isinstance(x, np.ndarray) for x in leaves):
        wrench = np.array([float(vehicle.mass) * gravity, 0.0, 0.0, 0.0])
        return np.sqrt(np.maximum(_pinv64(vehicle) @ wrench, 0.0))
    return allocate(Allocation.from_vehicle(vehicle), vehicle.mass * gravity, jnp.zeros(3))
