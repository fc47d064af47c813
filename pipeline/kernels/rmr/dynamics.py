"""The per-frame linearisation of the RMR problem: accelerations and GH reaction affine in x.

For a frame (q, qd) and the decision vector x = [a (muscles), c (reserves)]:

    udot(x) = udot_0 + A_acc x          F_GH(x) = F_0 + A_f x        (F_GH in ground)

``udot_0`` and ``F_0`` come from one constrained dynamics realisation with every muscle at its
passive force and every reserve at zero. The columns come without further dynamics solves:
a muscle's generalized force per unit tension is its path's equivalent body forces mapped
through the system Jacobian transpose; a reserve's is its optimal force on its mobility; and
generalized forces become accelerations through the constrained response operator

    P = M^-1 - M^-1 G^T (G M^-1 G^T)^-1 G M^-1

(M the mass matrix, G the constraint Jacobian: the AC joint's point constraint). The GH
reaction follows from Newton's law for the bodies distal to the joint: the force of the
scapula on the humerus is sum_b m_b a_cm,b - sum_b (applied forces on b) - g sum_b m_b, with
a_cm,b affine in udot. F_GH is its opposite, the force of the humerus on the glenoid: the one
that must point into the glenoid for the joint to be stable.

:meth:`FrameDynamics.slow_matrices` builds the same matrices the published way, one dynamics
solve per actuator, as the reference that tests compare against and the seed solver uses.

:func:`frame_matrices` is what the frame loop, its worker processes and live mode's helper call:
one frame's :class:`FrameMatrices` from a :class:`FrameDynamics`. The model comes in prepared
(:func:`pipeline.models.model.load_for_rmr`, as the runner's ``rmr_model`` resource provides it); this
module opens nothing.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

GH_JOINT = "GlenoHumeral"
DISTAL_BODIES = ("humerus", "ulna", "radius", "hand")
GLENOID_CENTER, HUMHEAD_CENTER, GLENOID_EDGE = "Glenoid_Center", "HumHead_Center", "Glenoid_Edge"


class PreparedModel(Protocol):
    """A model as the kernels take it (what :class:`pipeline.runner.resources.LoadedModel` is): the
    OpenSim model and its default state, and the file and digest it was built from, which worker
    processes use to build the same model for themselves."""

    @property
    def file(self) -> Path: ...

    @property
    def sha256(self) -> str: ...

    @property
    def model(self) -> Any: ...

    @property
    def state(self) -> Any: ...

    @property
    def opensim(self) -> Any: ...  # the opensim module, as the models load it

    @property
    def rebuild(self) -> str: ...  # the dotted name of a (file, sha256) -> PreparedModel, for helper processes


class FrameMatrices(NamedTuple):
    """One frame's linearisation (coordinates in model order, forces in ground)."""

    udot0: np.ndarray  # (17,) accelerations at x = 0
    A_acc: np.ndarray  # (17, 50)
    F0: np.ndarray  # (3,) force of the humerus on the glenoid at x = 0
    A_f: np.ndarray  # (3, 50)
    glenoid_axis: np.ndarray  # (3,) glenoid centre minus humeral head centre


class SkeletonPart(NamedTuple):
    udot: np.ndarray  # (nu,) accelerations with every actuator off, mobility order
    F0: np.ndarray  # (3,) force of the humerus on the glenoid then
    P: np.ndarray  # (nu, nu) constrained response operator
    J_distal: np.ndarray  # (3, nu) mass-weighted COM Jacobian of the distal bodies


class MusclePart(NamedTuple):
    active: np.ndarray  # (n_muscles,) N at full activation
    passive: np.ndarray  # (n_muscles,) N
    R: np.ndarray  # (nu, n_muscles) generalized force per unit tension, mobility order
    F_distal: np.ndarray  # (3, n_muscles) force per unit tension on the distal bodies


class FrameDynamics:
    """One prepared model and state, with everything the frame loop reuses."""

    def __init__(self, prepared: PreparedModel):
        osim = self.osim = prepared.opensim
        model = self.model = prepared.model
        self.state = osim.State(prepared.state)
        self.matter = model.getMatterSubsystem()
        self.coords = model.getCoordinateSet()
        self.n_coords = self.coords.getSize()
        self.coordinate_names = tuple(self.coords.get(i).getName() for i in range(self.n_coords))
        muscle_set = model.getMuscles()
        self.muscles = [osim.Muscle.safeDownCast(muscle_set.get(i)) for i in range(muscle_set.getSize())]
        self.n_muscles = len(self.muscles)
        forces = model.getForceSet()
        self.actuators = [osim.ScalarActuator.safeDownCast(forces.get(i)) for i in range(forces.getSize())]
        self.actuators = [a for a in self.actuators if a is not None]
        self.actuator_names = tuple(a.getName() for a in self.actuators)
        if self.actuator_names[: self.n_muscles] != tuple(m.getName() for m in self.muscles):
            raise ValueError("model actuators must list the muscles first")
        self.reserves = [osim.CoordinateActuator.safeDownCast(a) for a in self.actuators[self.n_muscles:]]
        self.reserve_coordinates = tuple(r.get_coordinate() for r in self.reserves)
        self.n_x = len(self.actuators)
        self.max_isometric = np.array([m.getMaxIsometricForce() for m in self.muscles])
        self.optimal_force = np.array([r.getOptimalForce() for r in self.reserves])

        self.nu = nu = self.state.getNU()
        self.q_index = self._index_of(lambda c, s, v: c.setValue(s, v, False), lambda s: s.getQ())
        self.u_index = self._index_of(lambda c, s, v: c.setSpeedValue(s, v), lambda s: s.getU())
        self.q_base = self.state.getQ().to_numpy().copy()

        # Reserve j acts on mobility u_index[coordinate]: its column of B is fixed.
        self.reserve_u = np.array([self.u_index[self.coordinate_names.index(c)] for c in self.reserve_coordinates])

        bodies = model.getBodySet()
        self.n_mobod = max(bodies.get(i).getMobilizedBodyIndex() for i in range(bodies.getSize())) + 1
        distal = [bodies.get(n) for n in DISTAL_BODIES]
        self.distal_index = [b.getMobilizedBodyIndex() for b in distal]
        self.distal_mass = np.array([b.getMass() for b in distal])
        self.distal_com = [b.getMassCenter() for b in distal]
        self.gravity = np.array([model.getGravity().get(i) for i in range(3)])
        self.gh = model.getJointSet().get(GH_JOINT)
        self._init_elbow_frame(model, bodies)
        markers = model.getMarkerSet()
        self.m_glenoid, self.m_head, self.m_edge = (markers.get(n) for n in (GLENOID_CENTER, HUMHEAD_CENTER, GLENOID_EDGE))

        self._zero_sv = osim.SpatialVec(osim.Vec3(0.0), osim.Vec3(0.0))
        self._body_forces = osim.VectorOfSpatialVec(self.n_mobod, self._zero_sv)
        # The bodies each muscle's path can push on (its points' and its wrap objects' bodies),
        # so that only those entries are read and reset in the frame loop.
        self.muscle_bodies = [self._path_bodies(m) for m in self.muscles]
        self.muscle_distal = [[b for b in bodies if b in self.distal_index] for bodies in self.muscle_bodies]
        self._mobility = osim.Vector(nu, 0.0)
        self._tau = osim.Vector(nu, 0.0)
        self._M = osim.Matrix()
        self._G = osim.Matrix()
        self._J = osim.Matrix()
        self._operators_key: Any = None
        self._operators: tuple[np.ndarray, np.ndarray] | None = None
        self._no_forces = np.zeros(self.n_x)
        # The fast path brings the muscles in through their columns, never through a dynamics
        # solve: switched off, they cost the solve nothing (their wrapped paths made up two
        # thirds of it) and change none of its numbers. The published construction switches
        # them on for its solves (muscles_applying).
        self._set_muscles_apply(False)

    def _set_muscles_apply(self, on: bool) -> None:
        for m in self.muscles:
            m.setAppliesForce(self.state, on)
        self._muscles_apply = on

    @contextlib.contextmanager
    def muscles_applying(self):
        """Muscles applying their (overridden) forces in dynamics solves, for the published
        construction and for checks that drive the whole model."""
        self._set_muscles_apply(True)
        try:
            yield
        finally:
            # The switch is a discrete state variable: the state drops to the Model stage and
            # is realised again, as set_frame left it.
            self._set_muscles_apply(False)
            self.model.realizeVelocity(self.state)

    def _init_elbow_frame(self, model, bodies) -> None:
        """The elbow frame, fixed in the humerus: origin at the elbow joint centre, x_el along the
        humerus (elbow centre towards the glenohumeral centre), z_el the humerus frame's z made
        perpendicular to x_el, y_el = z_el x x_el. The robot's interaction wrench acts there."""
        joints = model.getJointSet()
        humerus = bodies.get("humerus")
        self.humerus_index = humerus.getMobilizedBodyIndex()

        def origin_in_humerus(frame) -> np.ndarray:
            p = frame.findTransformInBaseFrame().p()
            return np.array([p.get(0), p.get(1), p.get(2)])

        elbow = origin_in_humerus(joints.get("elbow").getParentFrame())
        gh = origin_in_humerus(joints.get(GH_JOINT).getChildFrame())
        x = (gh - elbow) / np.linalg.norm(gh - elbow)
        z = np.array([0.0, 0.0, 1.0]) - x[2] * x
        z /= np.linalg.norm(z)
        self.elbow_center = elbow  # in the humerus frame
        self.elbow_axes = np.column_stack([x, np.cross(z, x), z])  # columns x_el, y_el, z_el
        self._elbow_station = self.osim.Vec3(*elbow)

    def elbow_wrench_in_ground(self, wrench: np.ndarray, axes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(force, torque) in ground of the elbow-frame wrench (force_y, force_z, torque_x);
        ``axes``: the elbow frame's axes in ground, when already known for this pose."""
        axes = self._elbow_axes_in_ground() if axes is None else axes
        return wrench[0] * axes[:, 1] + wrench[1] * axes[:, 2], wrench[2] * axes[:, 0]

    def elbow_wrench_effect(self, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Change of (udot_0, F_0) when the elbow wrench acts on the humerus: both are affine in
        the applied generalized forces, tau = J_elbow^T [torque; force] (Simbody frame Jacobian)."""
        return self._wrench_effect(self.elbow_wrench_in_ground(np.asarray(wrench, dtype=float)), *self._elbow_operators())

    def elbow_wrench_basis(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`elbow_wrench_effect` of each unit elbow-frame component (force_y, force_z,
        torque_x) as columns, (17, 3) and (3, 3): the effect is linear in the wrench, so a frame's
        matrices can be built before its wrench is known. The pose's axes and operators are
        taken once for the three."""
        axes, operators = self._elbow_axes_in_ground(), self._elbow_operators()
        cols = [self._wrench_effect(self.elbow_wrench_in_ground(e, axes), *operators) for e in np.eye(3)]
        return np.column_stack([c[0] for c in cols]), np.column_stack([c[1] for c in cols])

    def _elbow_axes_in_ground(self) -> np.ndarray:
        R = self.model.getBodySet().get("humerus").getTransformInGround(self.state).R()
        R = np.array([[R.get(i, j) for j in range(3)] for i in range(3)])
        return R @ self.elbow_axes

    def _elbow_operators(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """J_elbow^T, P and J_distal of the current pose."""
        self.matter.calcFrameJacobian(self.state, self.humerus_index, self._elbow_station, self._J)
        Jt = self._J.to_numpy().T
        return (Jt, *self._frame_operators())

    def _wrench_effect(self, force_torque, Jt: np.ndarray, P: np.ndarray, J_distal: np.ndarray):
        force, torque = force_torque
        dudot = P @ (Jt @ np.concatenate([torque, force]))
        # Newton for the distal bodies: the external force is one more applied force on them.
        dF = -(J_distal @ dudot) + force
        return dudot[self.u_index], dF

    def _frame_operators(self) -> tuple[np.ndarray, np.ndarray]:
        """The constrained response operator P and the distal bodies' mass-weighted COM Jacobian
        of the current pose, computed once per frame (fast_matrices and the wrench share them)."""
        key = (self.state.getTime(), self.state.getQ().to_numpy().tobytes())
        if self._operators_key == key and self._operators is not None:
            return self._operators
        s, matter = self.state, self.matter
        matter.calcM(s, self._M)
        matter.calcG(s, self._G)
        M, G = self._M.to_numpy(), self._G.to_numpy()
        Minv = np.linalg.inv(M)
        MinvGt = Minv @ G.T
        P = Minv - MinvGt @ np.linalg.solve(G @ MinvGt, MinvGt.T)
        J_distal = np.zeros((3, self.nu))
        for b, mass, com in zip(self.distal_index, self.distal_mass, self.distal_com):
            matter.calcStationJacobian(s, b, com, self._J)
            J_distal += mass * self._J.to_numpy()
        self._operators_key, self._operators = key, (P, J_distal)
        return P, J_distal

    def _path_bodies(self, muscle) -> list[int]:
        path = muscle.getGeometryPath()
        points, wraps = path.getPathPointSet(), path.getWrapSet()
        frames = [points.get(i).getParentFrame() for i in range(points.getSize())]
        frames += [wraps.get(i).getWrapObject().getFrame() for i in range(wraps.getSize())]
        cast = self.osim.PhysicalFrame.safeDownCast
        return sorted({cast(f.findBaseFrame()).getMobilizedBodyIndex() for f in frames})

    def _index_of(self, setter, getter) -> np.ndarray:
        probe = self.osim.State(self.state)
        for i in range(self.n_coords):
            setter(self.coords.get(i), probe, 1000.0 + i)
        values = getter(probe).to_numpy()
        return np.array([int(np.flatnonzero(values == 1000.0 + i)[0]) for i in range(self.n_coords)])

    # -- state -----------------------------------------------------------------------------

    def set_frame(self, time_s: float, q: np.ndarray, qd: np.ndarray) -> None:
        """Set the coordinates and speeds (model coordinate order) and realise to Velocity."""
        s = self.state
        s.setTime(time_s)
        qv = self.q_base.copy()
        qv[self.q_index] = q
        uv = np.zeros(self.nu)
        uv[self.u_index] = qd
        s.setQ(self.osim.Vector.createFromMat(qv))
        s.setU(self.osim.Vector.createFromMat(uv))
        self.model.realizeVelocity(s)

    def muscle_multipliers(self) -> tuple[np.ndarray, np.ndarray]:
        """Per muscle: active force at full activation and passive force (N, along the tendon).

        F_i(a_i) = a_i * Fmax fl fv cos(pennation) + Fmax fp cos(pennation).
        """
        s = self.state
        self.model.equilibrateMuscles(s)
        self.model.realizeVelocity(s)
        fl = np.array([m.getActiveForceLengthMultiplier(s) for m in self.muscles])
        fv = np.array([m.getForceVelocityMultiplier(s) for m in self.muscles])
        fp = np.array([m.getPassiveForceMultiplier(s) for m in self.muscles])
        cp = np.array([m.getCosPennationAngle(s) for m in self.muscles])
        return self.max_isometric * fl * fv * cp, self.max_isometric * fp * cp

    def glenoid_axis(self) -> np.ndarray:
        """d = glenoid centre - humeral head centre, in ground."""
        g = self.m_glenoid.getLocationInGround(self.state)
        h = self.m_head.getLocationInGround(self.state)
        return np.array([g.get(i) - h.get(i) for i in range(3)])

    def glenoid_cone_angle(self) -> float:
        """Angle (rad) between d and (glenoid edge - humeral head centre) in the current pose."""
        e = self.m_edge.getLocationInGround(self.state)
        h = self.m_head.getLocationInGround(self.state)
        edge = np.array([e.get(i) - h.get(i) for i in range(3)])
        d = self.glenoid_axis()
        return float(np.arccos(np.dot(d, edge) / (np.linalg.norm(d) * np.linalg.norm(edge))))

    # -- one dynamics solve --------------------------------------------------------------------

    def _apply(self, forces: np.ndarray) -> None:
        s = self.state
        for actuator, f in zip(self.actuators, forces.tolist()):
            actuator.setOverrideActuation(s, f)
        self.model.realizeAcceleration(s)

    def _udot(self) -> np.ndarray:
        return self.state.getUDot().to_numpy()[self.u_index]

    def _reaction(self) -> np.ndarray:
        """Force of the humerus on the glenoid (ground): minus the joint's reaction on its child."""
        f = self.gh.calcReactionOnChildExpressedInGround(self.state).get(1)
        return -np.array([f.get(0), f.get(1), f.get(2)])

    def scale(self, active: np.ndarray) -> np.ndarray:
        """Force (N or N m) per unit of each decision variable."""
        return np.concatenate([active, self.optimal_force])

    # -- the matrices ----------------------------------------------------------------------

    def skeleton_part(self) -> SkeletonPart:
        """What the frame's matrices need from the multibody alone (state set by set_frame):
        one dynamics solve with every actuator off, and the response operators."""
        assert not self._muscles_apply
        self._apply(self._no_forces)
        udot = self.state.getUDot().to_numpy().copy()  # mobility order
        P, J_distal = self._frame_operators()
        return SkeletonPart(udot, self._reaction(), P, J_distal)

    def muscle_part(self) -> MusclePart:
        """What they need from the muscles (state set by set_frame): force multipliers and, per
        unit tension, the generalized force and the force on the distal bodies. Independent of
        :meth:`skeleton_part`, so the live runner builds the two in two processes at once."""
        active, passive = self.muscle_multipliers()
        s, matter = self.state, self.matter
        nm = self.n_muscles
        R = np.empty((self.nu, nm))  # generalized force per unit tension, mobility order
        F_distal = np.zeros((3, nm))  # force of unit tension on the distal bodies (ground)
        body_forces, zero = self._body_forces, self._zero_sv
        for i, muscle in enumerate(self.muscles):
            self._mobility.setToZero()
            muscle.getGeometryPath().addInEquivalentForces(s, 1.0, body_forces, self._mobility)
            matter.multiplyBySystemJacobianTranspose(s, body_forces, self._tau)
            R[:, i] = self._tau.to_numpy() + self._mobility.to_numpy()
            for b in self.muscle_distal[i]:
                f = body_forces.get(b).get(1)
                F_distal[:, i] += (f.get(0), f.get(1), f.get(2))
            for b in self.muscle_bodies[i]:
                body_forces.set(b, zero)
        return MusclePart(active, passive, R, F_distal)

    def combine(self, skeleton: SkeletonPart, muscles: MusclePart):
        """(udot_0, A_acc, F_0, A_f), coordinates in model order. Accelerations and the GH
        reaction are affine in the applied forces, so the passive muscle forces enter udot_0 and
        F_0 through the same operators as the columns do."""
        P, J_distal = skeleton.P, skeleton.J_distal
        nm = self.n_muscles
        B = np.zeros((self.nu, self.n_x + 1))
        B[:, :nm] = muscles.R * muscles.active
        B[self.reserve_u, nm + np.arange(len(self.reserves))] = self.optimal_force
        B[:, -1] = muscles.R @ muscles.passive
        A_udot = P @ B  # mobility order; the last column is the passive forces' effect
        A_f = -(J_distal @ A_udot)
        A_f[:, :nm] += muscles.F_distal * muscles.active
        A_f[:, -1] += muscles.F_distal @ muscles.passive
        udot0 = (skeleton.udot + A_udot[:, -1])[self.u_index]
        F0 = skeleton.F0 + A_f[:, -1]
        return udot0, A_udot[self.u_index, :-1], F0, A_f[:, :-1]

    def fast_matrices(self):
        """(udot_0, A_acc, F_0, A_f) of the frame set by set_frame, with one dynamics solve."""
        return self.combine(self.skeleton_part(), self.muscle_part())

    def slow_matrices(self, active: np.ndarray, passive: np.ndarray):
        """The same, the published way: one constrained dynamics solve per actuator."""
        base = np.concatenate([passive, np.zeros(len(self.reserves))])
        unit = self.scale(active)
        with self.muscles_applying():
            self._apply(base)
            udot0, F0 = self._udot(), self._reaction()
            A_acc = np.empty((self.n_coords, self.n_x))
            A_f = np.empty((3, self.n_x))
            for j in range(self.n_x):
                forces = base.copy()
                forces[j] += unit[j]
                self._apply(forces)
                A_acc[:, j] = self._udot() - udot0
                A_f[:, j] = self._reaction() - F0
        return udot0, A_acc, F0, A_f

    def evaluate(self, x: np.ndarray, active: np.ndarray, passive: np.ndarray):
        """Accelerations and GH reaction of the model driven by x (one dynamics solve)."""
        forces = np.concatenate([passive, np.zeros(len(self.reserves))]) + self.scale(active) * x
        with self.muscles_applying():
            self._apply(forces)
            return self._udot(), self._reaction()


def frame_matrices(fd: FrameDynamics, t: float, q: np.ndarray, qd: np.ndarray, slow: bool = False,
                   wrench: np.ndarray | None = None) -> FrameMatrices:
    """The frame's linearisation at (t, q, qd): the fast construction, or the published one
    (``slow``); the elbow wrench (force_y, force_z, torque_x, elbow frame), when given and not
    zero, enters udot_0 and F_0."""
    fd.set_frame(t, q, qd)
    if slow:
        udot0, A_acc, F0, A_f = fd.slow_matrices(*fd.muscle_multipliers())
    else:
        udot0, A_acc, F0, A_f = fd.fast_matrices()
    if wrench is not None and np.any(wrench):
        dudot, dF = fd.elbow_wrench_effect(wrench)
        udot0, F0 = udot0 + dudot, F0 + dF
    return FrameMatrices(udot0, A_acc, F0, A_f, fd.glenoid_axis())
