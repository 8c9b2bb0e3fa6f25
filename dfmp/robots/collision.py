"""Arm–arm and arm–table clearance of a robot, with coal (the collision library pin brings) on capsules.

Each URDF link's collision geometry (the STL meshes and boxes pin reads through coal) is wrapped in one
or two bounding **capsules** (:func:`bounding_capsule`: the vertices' principal axis, the radius their
largest distance from it, end points pulled in as far as the hemispherical caps still hold every vertex;
:func:`fit_capsules` splits an L-shaped link in two when that saves a quarter of the volume). Fingers
on joints the reduced model locks are inflated by half the gripper stroke (they open); an arm whose URDF
has no gripper (UR5) gets a tool capsule from the flange to the TCP as wide as the open gripper.

All arms are appended into one pin model (each at its mount), the capsules become ``coal.Capsule``
geometry objects, and one ``pinocchio.computeDistances`` call (forward kinematics, placements, every pair,
in C++) gives each checked pair's distance::

    clearance_m = distance of the two capsules             (every pair of links on different arms)
    clearance_m = height of a link's capsule above the table top        (each arm link vs the table)

A capsule holds its mesh, so it is never farther than the meshes: the check is conservative.
``geometry="mesh"`` checks the URDF meshes themselves (exact, and ~15x dearer: ``python -m dfmp.bench
bimanual`` measures both per target). The table check skips an arm's base links (on the base or its
first two joints: they stand on the table, and a UR5's upper arm rests just above it at home) and its
end-effector links (on its last joint: a hand reaches the table to grasp). Self-collision of one arm is
not checked.

    cc = CollisionChecker(get_robot_spec("panda_bimanual"), arm_margin_m=0.03)
    c = cc.clearance(q)               # q (n_total,) [rad] -> Clearance(slack_m, distance_m, what)
    q_ok, c = cc.sweep(q_from, q_to)  # the furthest safe point of the straight joint-space move
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from dfmp.robots.errors import RobotError

if TYPE_CHECKING:
    from dfmp.robots.spec import ArmSpec, RobotSpec

TABLE_HALF_SIZE_M = (2.0, 2.0, 0.1)
"""The table as a coal box: large enough that no arm reaches its edge, its top at the table height."""


@dataclass(frozen=True)
class Clearance:
    """The tightest spot of one configuration.

    Attributes:
        slack_m: distance minus its margin [m], the minimum over every checked pair (< 0: too close).
        distance_m: that pair's distance [m] (<= 0: touching or overlapping).
        what: the pair, e.g. ``"left/panda_hand – right/panda_link7"`` or ``"left/panda_link4 – table"``.
    """

    slack_m: float
    distance_m: float
    what: str

    @property
    def ok(self) -> bool:
        return self.slack_m >= 0.0

    @property
    def margin_m(self) -> float:
        """The margin this pair is held to [m] (the arm margin, or the table margin for a table pair)."""
        return self.distance_m - self.slack_m


def bounding_capsule(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The capsule (end points a (3,), b (3,) [m], radius [m]) along the principal axis of ``points``
    (k, 3) [m] that holds every point."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = p.mean(axis=0)
    if len(p) == 1:
        return c.copy(), c.copy(), 0.0
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    u = vt[0]
    t = (p - c) @ u
    perp = np.linalg.norm((p - c) - np.outer(t, u), axis=1)
    r = float(perp.max())
    cap = np.sqrt(np.maximum(r * r - perp * perp, 0.0))
    # each point must lie in the cap around its nearer end: lo <= t + cap and hi >= t - cap; the point
    # farthest from the axis (cap 0) lies between them, so lo <= hi always
    lo, hi = float(np.min(t + cap)), float(np.max(t - cap))
    return c + lo * u, c + hi * u, r


def _volume(r: float, a: np.ndarray, b: np.ndarray) -> float:
    return float(np.pi * r * r * np.linalg.norm(b - a) + 4.0 / 3.0 * np.pi * r**3)


def fit_capsules(points: np.ndarray, max_capsules: int = 2) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """One or two bounding capsules for ``points`` (k, 3) [m]: an L-shaped link (a joint housing beside
    its tube) is split in two (by the best of 9 planes across each principal axis) when that cuts the
    enclosed volume by a quarter or more; every point lies in one of the capsules returned."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    one = bounding_capsule(p)
    if max_capsules < 2 or len(p) < 8:
        return [one]
    c = p.mean(axis=0)
    best, best_vol = [one], 0.75 * _volume(one[2], one[0], one[1])
    for u in np.linalg.svd(p - c, full_matrices=False)[2]:  # cut planes across each principal axis
        t = (p - c) @ u
        for cut in np.quantile(t, np.linspace(0.1, 0.9, 9)):
            side = t <= cut
            if side.sum() < 4 or (~side).sum() < 4:
                continue
            two = [bounding_capsule(p[side]), bounding_capsule(p[~side])]
            vol = sum(_volume(r, a, b) for a, b, r in two)
            if vol < best_vol:
                best, best_vol = two, vol
    return best


def _vertices(go) -> np.ndarray:
    """A geometry object's vertices (k, 3) [m] in its parent joint's frame (meshes and boxes)."""
    g = go.geometry
    if hasattr(g, "vertices"):
        v = np.asarray(g.vertices(), dtype=np.float64)
    elif hasattr(g, "halfSide"):
        v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * np.asarray(g.halfSide)
    else:
        raise RobotError(f"collision geometry {go.name!r} is a {type(g).__name__}; only meshes and boxes are fitted")
    M = go.placement
    return v @ M.rotation.T + M.translation


def _capsule_object(name: str, joint: int, a: np.ndarray, b: np.ndarray, radius: float):
    """A pin GeometryObject holding a ``coal.Capsule`` with end points a, b (3,) [m] in joint ``joint``'s frame."""
    import coal
    import pinocchio as pin

    ax = b - a
    length = float(np.linalg.norm(ax))
    z = ax / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    v, cth = np.cross([0.0, 0.0, 1.0], z), float(z[2])
    s = float(np.linalg.norm(v))
    if s < 1e-9:
        R = np.eye(3) if cth > 0 else np.diag([1.0, -1.0, -1.0])
    else:  # Rodrigues: the rotation taking the capsule's local z onto its axis
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K * ((1 - cth) / s**2)
    return pin.GeometryObject(name, joint, 0, pin.SE3(R, 0.5 * (a + b)), coal.Capsule(radius, length))


_FITTED: dict[tuple, tuple] = {}
"""Fitted capsules (name, joint, a, b, radius) per arm description, joints, prefix and gripper stroke."""


def arm_geometry(arm: ArmSpec, geometry: Literal["capsule", "mesh"] = "capsule"):  # -> (Model, GeometryModel)
    """The arm's reduced pin model (its joints free, in spec order) and one collision object per URDF link:
    a bounding capsule, or (``"mesh"``) the URDF's own meshes and boxes. Names carry ``arm.prefix``."""
    import pinocchio as pin

    from dfmp.robots.description import robots_dir, urdf_path

    path = str(urdf_path(arm))
    full = pin.buildModelFromUrdf(path)
    geom = pin.buildGeomFromUrdf(full, path, pin.GeometryType.COLLISION, package_dirs=[str(robots_dir().parent.parent)])
    free = {full.getJointId(j) for j in arm.joint_names}
    lock = [full.getJointId(n) for n in list(full.names)[1:] if full.getJointId(n) not in free]
    locked_geoms = {go.name for go in geom.geometryObjects if go.parentJoint in lock}
    model, geom = pin.buildReducedModel(full, geom, lock, pin.neutral(full)) if lock else (full, geom)
    for i in range(1, model.njoints):
        model.names[i] = arm.prefix + model.names[i]
    for f in model.frames:
        f.name = arm.prefix + f.name
    out = pin.GeometryModel()
    if geometry == "mesh":
        for go in geom.geometryObjects:
            go.name = arm.prefix + go.name
            out.addGeometryObject(go)
    elif geometry == "capsule":
        key = (arm.description, arm.joint_names, arm.prefix, arm.gripper.open_m)
        if key not in _FITTED:  # the fit (~0.4 s an arm) is done once per process
            links: dict[str, tuple[int, list[np.ndarray], bool]] = {}
            for go in geom.geometryObjects:
                link = model.frames[go.parentFrame].name
                joint, pts, lk = links.get(link, (int(go.parentJoint), [], False))
                links[link] = (joint, [*pts, _vertices(go)], lk or go.name in locked_geoms)
            fitted = []
            for link, (joint, pts, lk) in links.items():
                for i, (a, b, r) in enumerate(fit_capsules(np.concatenate(pts))):
                    # a finger on a locked joint moves by up to half the stroke when it opens
                    fitted.append((link if i == 0 else f"{link}#{i + 1}", joint, a, b, r + (0.5 * arm.gripper.open_m if lk else 0.0)))
            _FITTED[key] = tuple(fitted)
        for name, joint, a, b, r in _FITTED[key]:
            out.addGeometryObject(_capsule_object(name, joint, a, b, r))
    else:
        raise RobotError(f"geometry must be 'capsule' or 'mesh', got {geometry!r}")
    if arm.description.tcp_parent is not None:  # the URDF has no gripper: the flange-to-TCP tool
        par = model.frames[model.getFrameId(arm.prefix + arm.description.tcp_parent)]
        a = par.placement.translation.copy()
        b = (par.placement * pin.SE3(np.eye(3), np.array(arm.description.tcp_offset_m, float))).translation
        out.addGeometryObject(_capsule_object(arm.prefix + "tool", int(par.parentJoint), a, b, 0.5 * arm.gripper.open_m + 0.02))
    return model, out


class CollisionChecker:
    """Clearance of a robot's arms from each other and from the table, per configuration.

    Args:
        spec: the robot (its arms' URDFs, mounts and joint layout).
        arm_margin_m: smallest allowed distance between links of different arms [m].
        table_z_m: height of the table top in the robot frame [m] (None: no table check).
        table_margin_m: smallest allowed height of a checked arm link above the table [m].
        geometry: ``"capsule"`` (bounding capsules, the default) or ``"mesh"`` (the URDF meshes).
    """

    def __init__(self, spec: RobotSpec, arm_margin_m: float = 0.03, table_z_m: float | None = 0.0,
                 table_margin_m: float = 0.01, geometry: Literal["capsule", "mesh"] = "capsule") -> None:
        import coal
        import pinocchio as pin

        from dfmp.robots.kinematics import mount_transform

        for name, v in (("arm_margin_m", arm_margin_m), ("table_margin_m", table_margin_m)):
            if not (np.isfinite(v) and 0.0 <= v < 0.5):
                raise RobotError(f"{name} must be in [0, 0.5) m, got {v!r}")
        if table_z_m is not None and not np.isfinite(table_z_m):
            raise RobotError(f"table_z_m must be finite (or None: no table), got {table_z_m!r}")
        self._pin = pin
        self.spec = spec
        self.geometry = geometry
        self.arm_margin_m, self.table_margin_m = float(arm_margin_m), float(table_margin_m)
        self.table_z_m = None if table_z_m is None else float(table_z_m)
        model, geom = pin.Model(), pin.GeometryModel()
        arm_of: list[int] = []
        table_ok: list[bool] = []
        for k, arm in enumerate(spec.arms):
            m, g = arm_geometry(arm, geometry)
            last = m.njoints - 1
            arm_of += [k] * g.ngeoms
            table_ok += [3 <= go.parentJoint < last for go in g.geometryObjects]
            T = mount_transform(arm)
            model, geom = pin.appendModel(model, m, geom, g, 0, pin.SE3(T[:3, :3], T[:3, 3]))
        if model.nq != spec.n_joints:
            raise RobotError(f"{spec.name}: the collision model has {model.nq} joints, the spec {spec.n_joints}")
        n_links = geom.ngeoms
        self._lift = 0.0
        if self.table_z_m is not None:  # one margin for all pairs: the table top is raised by the margins' difference
            self._lift = self.table_margin_m - self.arm_margin_m
            hx, hy, hz = TABLE_HALF_SIZE_M
            top = self.table_z_m + self._lift
            geom.addGeometryObject(pin.GeometryObject("table", 0, 0, pin.SE3(np.eye(3), np.array([0.0, 0.0, top - hz])),
                                                      coal.Box(2 * hx, 2 * hy, 2 * hz)))
        pairs = [(i, j) for i in range(n_links) for j in range(i + 1, n_links) if arm_of[i] != arm_of[j]]
        self.n_arm_pairs = len(pairs)
        if self.table_z_m is not None:
            pairs += [(i, n_links) for i in range(n_links) if table_ok[i]]
        for i, j in pairs:
            geom.addCollisionPair(pin.CollisionPair(i, j))
        self.model, self.geom = model, geom
        self._data, self._gdata = model.createData(), pin.GeometryData(geom)
        self.names = tuple(go.name for go in geom.geometryObjects)
        self.checks = 0

    @property
    def n_pairs(self) -> int:
        """Pairs checked per configuration: links of different arms + arm links against the table."""
        return len(self.geom.collisionPairs)

    def clearance(self, q: np.ndarray) -> Clearance:
        """The tightest inter-arm or arm–table spot of configuration q (n_total,) [rad]."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self.spec.n_joints,) or not np.all(np.isfinite(q)):
            raise RobotError(f"clearance needs {self.spec.n_joints} finite joint positions, got {q.tolist()}")
        self.checks += 1
        k = self._pin.computeDistances(self.model, self._data, self.geom, self._gdata, q)
        d = float(self._gdata.distanceResults[k].min_distance)
        pair = self.geom.collisionPairs[k]
        a, b = self.names[pair.first], self.names[pair.second]
        if b == "table":
            return Clearance(d - self.arm_margin_m, d + self._lift, f"{a} – table")
        return Clearance(d - self.arm_margin_m, d, f"{a} – {b}")

    def sweep(self, q_from: np.ndarray, q_to: np.ndarray, max_step_rad: float = 0.05) -> tuple[np.ndarray, Clearance | None]:
        """Walk the straight joint-space move ``q_from`` → ``q_to`` (n_total,) [rad] in steps of at most
        ``max_step_rad`` per joint; return the furthest point reached before the first unsafe one and that
        unsafe :class:`Clearance` (None when the whole move is clear: the first item is then ``q_to``).

        A point is unsafe when its slack is negative *and* smaller than the start's: from a configuration
        already inside a margin (after a reset), moves that do not bring the links closer stay allowed.
        """
        q0 = np.asarray(q_from, dtype=np.float64)
        q1 = np.asarray(q_to, dtype=np.float64)
        n = max(1, int(np.ceil(float(np.max(np.abs(q1 - q0))) / max_step_rad - 1e-9)))
        start: float | None = None
        prev = q0
        for i in range(1, n + 1):
            q = q0 + (q1 - q0) * (i / n)
            c = self.clearance(q)
            if c.slack_m < 0.0:
                if start is None:
                    start = self.clearance(q0).slack_m
                if c.slack_m < start - 1e-9:
                    return prev, c
            prev = q
        return q1, None

    def __repr__(self) -> str:
        return (f"CollisionChecker({self.spec.name}, {self.geometry}, {len(self.names)} objects, {self.n_pairs} pairs, "
                f"arm margin {self.arm_margin_m} m, table z {self.table_z_m} m)")
