"""What the vehicle measures, as backends receive it every step.

:class:`Sensors` is the typed pytree passed as the ``sensors`` argument of every backend's
``update``. It holds no measurement yet: the sensor models (IMU, GPS, barometer, magnetometer)
are a stage still to come, and each will add its sample and a "new sample" flag here. Backends
that fly on the true state ignore it.
"""

from __future__ import annotations

from quadjax._pytree import pytree_dataclass


@pytree_dataclass
class Sensors:
    """The measurements of one step (none yet: see the module docstring)."""
