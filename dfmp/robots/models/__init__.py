"""One module per robot: its spec (limits with sources), URDF description, real driver and leader defaults.

Each module calls :func:`dfmp.robots.spec.register_robot` on a factory returning its
:class:`~dfmp.robots.spec.RobotSpec`; :data:`dfmp.robots.spec.ROBOTS` imports every module here on first
lookup. Adding a robot is one new module here (or, from another distribution, a module named in the
``dfmp.robots`` entry-point group). May import ``dfmp`` (spine) and ``dfmp.robots`` only.
"""
