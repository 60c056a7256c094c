"""State estimators: backend stages that map the sensors to an estimated :class:`quadjax.State`.

An estimator is a :class:`quadjax.Backend` whose output is a state, so it goes in front of a
controller with :func:`quadjax.backends.chain` (``chain(ekf(suite), NonlinearController())``):
the controller then flies on the estimate instead of the truth. Its backend state exposes the
estimate as ``.estimate`` (what :func:`quadjax.metrics.estimation_errors` compares with the truth).
"""

from quadjax.estimators.ekf import EkfMemory, EkfParams, EkfState, ekf

__all__ = ["ekf", "EkfParams", "EkfMemory", "EkfState"]
