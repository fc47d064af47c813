"""The RMR stage: fast matrices against the published 51-solve construction, the frame problem
against cvxpy and against the seed solver, and regression against the published MATLAB
solutions on short slices of one trial of each task (one loaded)."""

import dataclasses
import json
import math

import cvxpy as cp
import numpy as np
import pytest

from pipeline import catalogue
from pipeline.runner import resources, run as runner
from pipeline.kernels import rmr
from pipeline.recording import Recording
from stages import kinematics
from stages import rmr as rmr_stage

from conftest import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def reference_kinematics(ingested, tmp_path_factory):
    """ABD01, FLX21 (2 kg), SHRUG01 with the published IK, filtered as published."""
    folder = tmp_path_factory.mktemp("rmr")
    from pipeline.sources import seth2019
    recs = {}
    for trial in ("ABD01", "FLX21", "SHRUG01"):
        path, _ = seth2019.ingest(trial, folder)
        runner.run(path, [kinematics.STAGE.with_overrides({"source": "reference"})])
        recs[trial] = Recording.open(path)
    return recs


def _frames(rec):
    return [rec.read(s.topic).values for s in (catalogue.Q, catalogue.QD, catalogue.QDD)]


def _loop(rec, p=rmr.Params()):
    """The frame loop on the recording's model prepared for the solve, as the stage gets it."""
    meta = rec.recording_metadata
    return rmr.RmrFrameLoop(meta.get("arm_hanging") == "true", p, resources.provide("rmr_model", meta))


@pytest.mark.parametrize("trial, frames", [("ABD01", (0, 420, 700)), ("FLX21", (300, 500)), ("SHRUG01", (150, 260))])
def test_fast_matrices_equal_the_published_construction(reference_kinematics, trial, frames):
    rec = reference_kinematics[trial]
    q, qd, _ = _frames(rec)
    loop = _loop(rec)
    fd = loop.fd
    for k in frames:
        fd.set_frame(k * 0.01, q[k], qd[k])
        fast = fd.fast_matrices()
        slow = fd.slow_matrices(*fd.muscle_multipliers())
        for name, a, b in zip(("udot0", "A_acc", "F0", "A_f"), fast, slow):
            rel = np.abs(a - b).max() / np.abs(b).max()
            assert rel <= 1e-9, (trial, k, name, rel)
        # The constraint leaves 14 independent acceleration rows.
        assert np.linalg.matrix_rank(fast[1], tol=1e-9 * np.abs(fast[1]).max()) == 14


def test_theta_max_comes_from_the_glenoid_markers(reference_kinematics):
    loop = _loop(reference_kinematics["ABD01"])
    assert math.degrees(loop.theta_max) == pytest.approx(19.0338, abs=1e-4)
    assert _loop(reference_kinematics["ABD01"], rmr.Params(theta_max_deg=20.0)).theta_max \
        == pytest.approx(math.radians(20.0))


def test_activation_bounds_follow_first_order_dynamics():
    a = np.array([0.0, 0.2, 1.0])
    lower, upper = rmr.activation_bounds(a, 0.002, 0.010, 0.040)
    assert lower == pytest.approx([0.0, 0.2 - 0.2 * 0.8 * 0.05, 1.0 - 2.0 * 0.05])
    assert upper == pytest.approx([0.002 / (0.01 * 0.5), 0.2 + 0.8 * 0.002 / (0.01 * 0.8), 1.0])
    lower, upper = rmr.activation_bounds(a, 0.01, 0.010, 0.040)
    assert upper[0] == 1.0 and lower[2] == pytest.approx(0.5)  # clipped to [0, 1]


def _cvxpy_solution(loop, q, qd, qdd, lower, upper, gh):
    fd = loop.fd
    fd.set_frame(0.0, q, qd)
    active, passive = fd.muscle_multipliers()
    udot0, A, F0, A_f = fd.slow_matrices(active, passive)  # independent of the fast path too
    rows = loop.rows
    target = qdd[rows] - udot0[rows]
    # Reachable part of the target: least squares on the rows, then exact equality of A x to it.
    x = cp.Variable(fd.n_x)
    reach = A[rows] @ np.linalg.lstsq(A[rows], target, rcond=None)[0]
    cons = [A[rows] @ x == reach, x[: fd.n_muscles] >= lower, x[: fd.n_muscles] <= upper]
    if gh:
        d = fd.glenoid_axis()
        d /= np.linalg.norm(d)
        F = F0 + A_f @ x
        cons.append(loop.cos_theta * cp.norm(F) <= d @ F)
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(loop.w, cp.square(x)))), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    return x.value, prob.value


@pytest.mark.parametrize("gh", [True, False])
def test_frame_problem_matches_cvxpy_and_the_seed(reference_kinematics, gh):
    rec = reference_kinematics["ABD01"]
    q, qd, qdd = _frames(rec)
    ours = _loop(rec, rmr.Params(gh_constraint=gh))
    seed = _loop(rec, rmr.Params(gh_constraint=gh, solver="slsqp"))
    rng = np.random.default_rng(3)
    for k in (450, 620, 800):
        prev = rng.uniform(0.0, 0.3, 33)
        lower, upper = rmr.activation_bounds(prev, 0.01, 0.010, 0.040)
        x, result, residual, removed, F, d, rank = ours.frame(k * 0.01, q[k], qd[k], qdd[k], lower, upper, None)
        assert result.status == rmr.SOLVED and rank == 14
        x_ref, cost_ref = _cvxpy_solution(ours, q[k], qd[k], qdd[k], lower, upper, gh)
        assert float(ours.w @ x**2) == pytest.approx(cost_ref, rel=1e-5)
        assert np.abs(x[:33] - x_ref[:33]).max() < 1e-4  # the muscle part is unique
        assert np.all(x[:33] >= lower - 1e-7) and np.all(x[:33] <= upper + 1e-7)
        if gh:
            assert math.degrees(rmr.gh_angle(F, d)) <= math.degrees(ours.theta_max) + 1e-4
        # Only the projected-out part of the target is missed.
        assert np.abs(residual + removed).max() < 1e-4  # rad/s^2: the interior point tolerance
        xs, rs, *_ = seed.frame(k * 0.01, q[k], qd[k], qdd[k], lower, upper, x)
        assert rs.status == rmr.SOLVED and np.abs(xs[:33] - x[:33]).max() < 5e-3


@pytest.mark.parametrize("trial", ["ABD01", "FLX21", "SHRUG01"])
@pytest.mark.parametrize("gh", [True, False])
def test_matches_the_published_matlab_solution(reference_kinematics, trial, gh):
    rec = reference_kinematics[trial]
    q, qd, qdd = _frames(rec)
    n = 160
    start = {"ABD01": 300, "FLX21": 250, "SHRUG01": 100}[trial]  # in the movement, not at rest
    times = rec.read(catalogue.Q.topic).time
    sol = rmr.solve_frames(_loop(rec, rmr.Params(gh_constraint=gh)), times[:start + n],
                           q[:start + n], qd[:start + n], qdd[:start + n])
    ref = rec.read(f"/reference/rmr/{'with_gh' if gh else 'without_gh'}").values[:start + n, :33]
    err = np.abs(sol.x[start:, :33] - ref[start:])
    assert (sol.status[:, 0] == rmr.SOLVED).all()
    assert err.mean() <= 1e-3 and err.mean(axis=0).max() <= 3e-3, (err.mean(), err.mean(axis=0).max())


def test_stage_channels_and_an_infeasible_frame_is_recorded(reference_kinematics, tmp_path):
    src = reference_kinematics["ABD01"].path
    path = tmp_path / "ABD01.mcap"
    path.write_bytes(src.read_bytes())
    # Activations frozen after the first frame (time constants of 10^6 s) fix the GH force once
    # the accelerations are pinned; a 0.5 deg cone then cannot be met.
    stages = [kinematics.STAGE.with_overrides({"source": "reference", "frames": "60"}),
              rmr_stage.STAGE.with_overrides({"theta_max_deg": "0.5", "tau_act": "1e6", "tau_deact": "1e6"})]
    runner.run(path, runner.order(stages))
    rec = Recording.open(path)
    status = rec.read(catalogue.SOLVER.topic)
    codes = status.column("status")
    assert len(codes) == 60 and (codes != rmr.SOLVED).any()
    bad = codes != rmr.SOLVED
    assert np.isnan(rec.read(catalogue.ACTIVATION.topic).values[bad]).all()
    assert json.loads(status.attrs["status_codes"])[str(int(codes[bad][0]))] in ("infeasible", "failed")
    act = rec.read(catalogue.ACTIVATION.topic)
    assert act.names[0] == "TrapeziusScapula_M" and len(act.names) == 33 and "rmr" in catalogue.ACTIVATION.topic \
        and "activation" in catalogue.ACTIVATION.topic
    gh = rec.read(catalogue.GH_FORCE.topic)
    assert gh.column("limit") == pytest.approx(0.5)
    assert rec.read(catalogue.RESERVE_CONTROL.topic).names[-1] == "axial_rot_actuator"


@pytest.mark.regression  # 8-20 s: make regression, to keep make test under 10 minutes
def test_validate_matlab_and_bench_interfaces(reference_kinematics, tmp_path):
    folder = reference_kinematics["FLX21"].path.parent
    result = run_cli("validate", "matlab", "--gh", "off", "--trial", "FLX21", "--json", "--recordings", str(folder))
    report = json.loads(result.stdout)
    row = report["settings"]["without_gh"]["trials"]["FLX21"]
    assert row["mae"] <= 1e-3 and row["worst_muscle_mae"] <= 3e-3 and row["unsolved_frames"] == 0
    assert result.returncode == 0 and report["pass"]

    result = run_cli("bench", "rmr", "--trial", "FLX21", "--frames", "15", "--repeat", "1", "--json", "--recordings", str(folder))
    assert result.returncode == 0, result.stderr
    bench = json.loads(result.stdout)
    for side in ("ours", "seed"):
        assert bench[side]["fps"] > 0 and bench[side]["p50_ms"] <= bench[side]["p99_ms"] <= bench[side]["max_ms"]
        assert bench[side]["solved"] == 15
    assert bench["ratio"] == pytest.approx(bench["ours"]["fps"] / bench["seed"]["fps"])
    assert_one_line_error(run_cli("run", str(folder / "FLX21.mcap"), "--set", "rmr.solver=ipopt"), "unknown solver 'ipopt'")


def test_worker_processes_give_the_same_numbers(reference_kinematics):
    rec = reference_kinematics["FLX21"]
    q, qd, qdd = _frames(rec)
    times = rec.read(catalogue.Q.topic).time
    sl = slice(200, 260)
    serial = rmr.solve_frames(_loop(rec), times[sl], q[sl], qd[sl], qdd[sl], workers=0)
    pooled = rmr.solve_frames(_loop(rec), times[sl], q[sl], qd[sl], qdd[sl], workers=2)
    assert np.array_equal(serial.x, pooled.x) and np.array_equal(serial.gh, pooled.gh)


def test_a_matrix_worker_that_dies_is_a_one_line_error_and_the_next_pool_is_new(reference_kinematics):
    from pipeline.errors import PipelineError

    rec = reference_kinematics["FLX21"]
    q, qd, _ = _frames(rec)
    times = rec.read(catalogue.Q.topic).time
    prepared = resources.provide("rmr_model", rec.recording_metadata)
    pool = rmr.MatrixWorkers.shared(prepared, 2)
    assert len(list(pool.frames(times[:3], q[:3], qd[:3]))) == 3
    pool.workers[1].kill()
    with pytest.raises(PipelineError, match=r"^stage rmr: a matrix worker died .* on frame \d+$"):
        list(pool.frames(times[:5], q[:5], qd[:5]))
    assert not pool.alive() and rmr.MatrixWorkers.shared(prepared, 2) is not pool


def test_the_ahead_helper_builds_the_frame_matrices_bit_for_bit(reference_kinematics):
    """Live mode's helper: the pose's matrices as frame_matrices gives them here, and the elbow
    wrench's share per unit component (the wrench's effect is linear in it)."""
    rec = reference_kinematics["ABD01"]
    q, qd, _ = _frames(rec)
    loop = _loop(rec)
    helper = rmr.AheadWorker(loop.rmr_model, loop.fd.n_coords, loop.fd.n_x)
    try:
        assert helper.ready() and helper.proc.pid
        got = {}
        for k in (450, 451, 700):
            helper.submit(k * 0.01, q[k], qd[k])
            got[k] = helper.result()
        helper.submit(0.0, q[0], qd[0])
        helper.submit(8.0, q[800], qd[800])  # the older pose's reply is dropped
        got[800] = helper.result()
        assert helper.in_flight == 0
    finally:
        helper.close()
    wrench = np.array([12.0, -5.0, 0.8])
    for k, (udot0, A_acc, F0, A_f, E_udot, E_F, axis) in got.items():
        here = rmr.frame_matrices(loop.fd, k * 0.01, q[k], qd[k])
        assert all(np.array_equal(a, b) for a, b in zip((udot0, A_acc, F0, A_f, axis), here)), k
        pushed = rmr.frame_matrices(loop.fd, k * 0.01, q[k], qd[k], wrench=wrench)
        assert np.abs(udot0 + E_udot @ wrench - pushed.udot0).max() <= 1e-9 * np.abs(E_udot @ wrench).max()
        assert np.abs(F0 + E_F @ wrench - pushed.F0).max() <= 1e-9 * np.abs(E_F @ wrench).max()


def test_elbow_wrench_acts_as_an_opensim_prescribed_force(reference_kinematics):
    """The analytic effect of the elbow wrench equals OpenSim's own dynamics with the same
    wrench applied to the humerus as a PrescribedForce."""
    from pipeline.models.model import opensim

    osim = opensim()

    from pipeline.models import model

    rec = reference_kinematics["ABD01"]
    q, qd, _ = _frames(rec)
    k, wrench = 500, np.array([15.0, -8.0, 1.5])
    prepared = resources.provide("rmr_model", rec.recording_metadata)
    path = prepared.file
    fd = rmr.FrameDynamics(prepared)
    fd.set_frame(5.0, q[k], qd[k])
    base = fd.fast_matrices()
    dudot, dF = fd.elbow_wrench_effect(wrench)
    force, torque = fd.elbow_wrench_in_ground(wrench)
    assert np.linalg.norm(force) == pytest.approx(np.hypot(15.0, 8.0)) and np.linalg.norm(torque) == pytest.approx(1.5)

    other = model.load_private(path)
    for i in range(other.getMuscles().getSize()):
        other.getMuscles().get(i).set_ignore_tendon_compliance(True)
        other.getMuscles().get(i).set_ignore_activation_dynamics(True)
    pf = osim.PrescribedForce("robot", other.getBodySet().get("humerus"))
    pf.setPointIsInGlobalFrame(False)
    pf.setForceIsInGlobalFrame(True)
    pf.setForceFunctions(*[osim.Constant(float(v)) for v in force])
    pf.setPointFunctions(*[osim.Constant(float(v)) for v in fd.elbow_center])
    pf.setTorqueFunctions(*[osim.Constant(float(v)) for v in torque])
    other.addForce(pf)
    state2 = other.initSystem()
    for i in range(other.getForceSet().getSize()):
        actuator = osim.ScalarActuator.safeDownCast(other.getForceSet().get(i))
        if actuator is not None:
            actuator.overrideActuation(state2, True)
    fd2 = rmr.FrameDynamics(dataclasses.replace(prepared, model=other, state=state2, rebuild=""))
    fd2.set_frame(5.0, q[k], qd[k])
    with_force = fd2.fast_matrices()
    assert np.abs(base[0] + dudot - with_force[0]).max() <= 1e-9 * np.abs(with_force[0] - base[0]).max()
    assert np.abs(base[2] + dF - with_force[2]).max() <= 1e-9 * np.abs(with_force[2] - base[2]).max()


def test_stage_applies_the_elbow_wrench_channel(reference_kinematics, tmp_path):
    from pipeline.recording import append, Provenance

    src = reference_kinematics["ABD01"].path
    results = {}
    for name, force_y in (("absent", None), ("zero", 0.0), ("push", 40.0)):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(src.read_bytes())
        rec = Recording.open(path)
        n = 40
        if force_y is not None:
            q = rec.read(catalogue.Q.topic)
            wrench = catalogue.ELBOW_WRENCH.channel(q.log_time_ns, np.tile([force_y, 0.0, 0.0], (len(q), 1)))
            append(rec, [wrench], Provenance("test.robot", "1", {}, "0" * 16, {}, {}))
        stages = [kinematics.STAGE.with_overrides({"source": "reference", "frames": str(n)}), rmr_stage.STAGE]
        runner.run(path, runner.order(stages))
        results[name] = Recording.open(path).read(catalogue.ACTIVATION.topic).values
    assert np.array_equal(results["absent"], results["zero"])
    assert np.abs(results["push"] - results["absent"]).max() > 0.01


def test_upward_elbow_force_unloads_the_deltoid_and_loads_pectoralis(reference_kinematics):
    """The thesis' appendix A check: at PE, SE, AR = 0, 90, 60 deg a growing force along +Y
    (ground) at the elbow lowers deltoid and raises pectoralis major activations."""
    loop = _loop(reference_kinematics["ABD01"])
    fd = loop.fd
    q = np.array([fd.coords.get(i).getDefaultValue() for i in range(fd.n_coords)])
    for name, deg in (("plane_elv", 0.0), ("shoulder_elv", 90.0), ("axial_rot", 60.0)):
        q[fd.coordinate_names.index(name)] = math.radians(deg)
    rest = np.zeros(fd.n_coords)
    deltoid = [fd.actuator_names.index(n) for n in ("DeltoideusClavicle_A", "DeltoideusScapula_M", "DeltoideusScapula_P")]
    pectoralis = [fd.actuator_names.index(n) for n in ("PectoralisMajorClavicle_S", "PectoralisMajorThorax_M")]
    a, levels = None, []
    for force in (0.0, 20.0, 50.0, 100.0, 200.0):
        for _ in range(20):  # 0.2 s per step: the activation bounds limit each step's change
            lower, upper = (np.zeros(33), np.ones(33)) if a is None else rmr.activation_bounds(a, 0.01, 0.010, 0.040)
            fd.set_frame(0.0, q, rest)
            axes = np.array([[fd.model.getBodySet().get("humerus").getTransformInGround(fd.state).R().get(i, j)
                              for j in range(3)] for i in range(3)]) @ fd.elbow_axes
            up = np.array([0.0, force, 0.0])
            wrench = np.array([axes[:, 1] @ up, axes[:, 2] @ up, 0.0])
            x, result, *_ = loop.frame(0.0, q, rest, rest, lower, upper, None, loop.matrices(0.0, q, rest, wrench))
            assert result.status == rmr.SOLVED
            a = x[:33]
        levels.append((x[deltoid].sum(), x[pectoralis].sum()))
    deltoid_sum, pectoralis_sum = np.array(levels).T
    assert (np.diff(deltoid_sum) < 0).all() and deltoid_sum[-1] < 0.1 * deltoid_sum[0]
    assert (np.diff(pectoralis_sum) >= 0).all() and pectoralis_sum[-1] > 0.2


def test_a_frame_whose_dynamics_are_not_finite_is_unsolved_and_the_next_one_is_solved(reference_kinematics):
    # A perturbed model's IK once reached a pose where one actuator's column of the acceleration
    # matrix was NaN (draw 22 of the seed-1 study, ABD03 at 4.9 s): that frame is "failed", not
    # the whole trial's solve.
    rec = reference_kinematics["ABD01"]
    q, qd, qdd = _frames(rec)
    loop = _loop(rec)
    mats = [loop.matrices(0.01 * k, q[k], qd[k]) for k in range(3)]
    udot0, A_acc, F0, A_f, d = mats[1]
    A_acc = A_acc.copy()
    A_acc[:, 5] = np.nan
    mats[1] = type(mats[1])(udot0, A_acc, F0, A_f, d)  # a FrameMatrices (named tuple)
    results = [loop.frame(0.01 * k, q[k], qd[k], qdd[k], np.zeros(33), np.ones(33), None, mats[k]) for k in range(3)]
    assert [r[1].status for r in results] == [rmr.SOLVED, rmr.FAILED, rmr.SOLVED]
    assert np.isnan(results[1][0]).all() and np.isfinite(results[2][0]).all()
