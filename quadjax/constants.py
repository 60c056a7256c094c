"""Defaults shared by every module: one fact, one place.

Nothing else in quadjax writes these numbers; engines, controllers, the CLI and the workflows
import them from here.
"""

#: Physics (and control) step, s: Pegasus' 250 Hz.
DT = 1.0 / 250.0

#: Magnitude of gravity, m/s^2 (acting along world -z, ENU).
GRAVITY = 9.81

#: The geometric controller's default gains (the seed's diagonal entries; each sets all three axes).
DEFAULT_GAINS = {"Kp": 10.0, "Kd": 8.5, "Ki": 1.5, "Kr": 3.5, "Kw": 0.5}

#: Height of the body origin above the ground when the vehicle stands on it, m (the Iris'
#: landing gear; :class:`quadjax.Scene` places the collision box's bottom this far down).
LANDING_HEIGHT = 0.07

# ------------------------------------------------------------------ the Pegasus Iris (3DR Iris)
# Exactly the values of Pegasus' Iris model files; :data:`quadjax.IRIS` is built from them.

#: Mass, kg.
IRIS_MASS = 1.5
#: Principal moments of inertia about body x, y, z (FLU), kg m^2.
IRIS_INERTIA = (0.029125, 0.029125, 0.055225)
#: Rotor hub positions in the body frame (FLU), m, in Pegasus' rotor order.
IRIS_ROTOR_POSITIONS = (
    (0.13799, -0.20672, 0.023),
    (-0.12511, 0.21875, 0.023),
    (0.13800, 0.20258, 0.023),
    (-0.12415, -0.22235, 0.023),
)
#: Spin directions (sign of each rotor's yaw moment).
IRIS_ROTOR_DIRECTIONS = (-1.0, -1.0, 1.0, 1.0)
#: Thrust coefficient k_T, N / (rad/s)^2.
IRIS_THRUST_COEFFICIENT = 8.54858e-6
#: Yaw moment coefficient k_M, N m / (rad/s)^2.
IRIS_MOMENT_COEFFICIENT = 1e-6
#: Rotor speed limit, rad/s.
IRIS_MAX_ROTOR_SPEED = 1100.0
#: Linear drag coefficients along body x, y, z, N / (m/s).
IRIS_DRAG = (0.50, 0.30, 0.0)
#: Maximum total thrust, N: every rotor at its speed limit (about 41.4 N).
IRIS_MAX_THRUST = len(IRIS_ROTOR_POSITIONS) * IRIS_THRUST_COEFFICIENT * IRIS_MAX_ROTOR_SPEED**2
