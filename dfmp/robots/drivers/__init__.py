"""Driver backends (dense targets at the backend's own rate); put :class:`dfmp.robots.driver.SafeDriver` in front.

Importing this package registers every backend (``sim``, ``ur5``, ``franka``, ``kinematic``, ``composite``) with
:func:`dfmp.robots.driver.register_driver`. No hardware client library (ur-rtde, panda-python) is
imported here: each backend imports its library in ``connect()``.
"""

from dfmp.robots.drivers import composite, franka, kinematic, sim, ur5

__all__ = ["composite", "franka", "kinematic", "sim", "ur5"]
