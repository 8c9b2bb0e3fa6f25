"""Robot specs (UR5, Panda), kinematics (pin), IK (mink), the driver interface, drivers, safety.

May import: the spine (`dfmp`). Never `sim`, `train`, `collect` or `deploy`.
"""
