"""softsense.sim.joint.step_frames: a run of dynamic steps in one compiled loop, against
``step`` frame by frame (the reference): the same states bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.robots import load_robot
from softsense.sim import joint as J


@pytest.fixture(scope="module")
def run():
    rb = load_robot("joint")
    model = rb.mechanics
    assert model.dynamics.enabled and model.dynamics.pendulum
    rng = np.random.default_rng(5)
    K = 240
    t = np.arange(K) / 100.0
    pr = np.clip(np.stack([30e3 * (1 + np.sin(2 * np.pi * (0.7 + 0.3 * k) * t + k)) for k in range(3)], 1), 0, 60e3)
    pr[100:103] = [60e3, 0.0, 0.0]  # a step
    # payload on and off: the pendulum starts swinging from where the link hung, and stops
    pay = np.where((t > 0.5) & (t < 1.2), 0.3, 0.0)
    pay[180:] = 0.45
    force = np.zeros((K, 3))
    force[60:90] = [1.5, -1.0, 0.0]  # a push
    fpt = np.array([0.0, 0.0, 0.03])
    dts = np.full(K, 0.01)
    dts[150:160] = 0.02  # a longer solve interval (more substeps)
    rest = J.joint_rest_state(model)
    st0 = J.step(model, rest, J.JointInputs(pr[0], 0.0, np.zeros(3), fpt), dt=0.0).state
    args = (pr[1:], pay[1:], force[1:], fpt, dts[1:])
    ref = J._step_frames_loop(model, st0, *(np.ascontiguousarray(a, dtype=np.float64) for a in args))
    return model, st0, args, ref, rng


def test_step_frames_equals_frame_by_frame(run):
    model, st0, args, ref, _ = run
    if J._fast_kernels() is None:
        pytest.skip("numba not installed: step_frames is the frame-by-frame loop")
    out = J.step_frames(model, st0, *args)
    assert ref.converged.all() and out.converged.all()
    np.testing.assert_array_equal(out.q, ref.q)
    np.testing.assert_array_equal(out.R, ref.R)
    a, b = ref.state, out.state
    for f in ("rotvec", "R", "p"):
        np.testing.assert_array_equal(getattr(b, f), getattr(a, f))
    assert b.cable_tension == a.cable_tension and b.cable_taut == a.cable_taut
    for f in a.hist._fields:
        np.testing.assert_array_equal(getattr(b.hist, f), getattr(a.hist, f), err_msg=f)
    for f in a.inputs._fields:
        np.testing.assert_array_equal(np.asarray(getattr(b.inputs, f)), np.asarray(getattr(a.inputs, f)))
    # split runs continue where the last one stopped
    h = 70
    one = J.step_frames(model, st0, *(x[:h] if i != 3 else x for i, x in enumerate(args)))
    two = J.step_frames(model, one.state, *(x[h:] if i != 3 else x for i, x in enumerate(args)))
    np.testing.assert_array_equal(np.concatenate([one.q, two.q]), ref.q)


def test_batched_markers_and_twists_equal_per_state(run):
    model, st0, args, ref, _ = run
    mk = J.joint_marker_positions_batch(model, ref.q, ref.R)
    tw = J.bellows_twists_batch(model, ref.q)
    for j in range(0, len(ref.q), 17):
        st = J.JointState(ref.q[j, :3].copy(), ref.R[j], ref.q[j, 3:].copy(), 0.0, False, st0.inputs)
        np.testing.assert_array_equal(mk[j], J.joint_marker_positions(model, st))
        np.testing.assert_array_equal(tw[j], J.bellows_twists(model, st))


def test_step_frames_refuses_bad_inputs_before_stepping(run):
    model, st0, args, _, _ = run
    pr = np.array(args[0])
    pr[30, 1] = 2 * model.burst_pressure
    with pytest.raises(ConfigError, match="burst"):
        J.step_frames(model, st0, pr, *args[1:])
    pay = np.array(args[1])
    pay[10] = model.payload_max + 1.0
    with pytest.raises(ConfigError, match="payload"):
        J.step_frames(model, st0, args[0], pay, *args[2:])


def test_step_frames_without_numba_is_the_loop(run, monkeypatch):
    model, st0, args, ref, _ = run
    monkeypatch.setattr(J, "_fast_kernels", lambda: None)
    out = J.step_frames(model, st0, *(a[:20] if i != 3 else a for i, a in enumerate(args)))
    assert out.converged.all() and out.q.shape == (20, 6)


def test_joint_sim_step_frames_equals_step(run):
    """robots.joint.JointSim.step_frames: converged, markers and table rows as step() + markers()."""
    from softsense.synth.tables import table_row

    model, st0, args, ref, _ = run
    rb = load_robot("joint")
    s1, s2 = rb.make_sim(), rb.make_sim()
    s1.state = s2.state = st0
    ok, mk, (tw, tops) = s1.step_frames(*(a[:40] if i != 3 else a for i, a in enumerate(args)))
    for j in range(40):
        assert s2.step(args[0][j], float(args[1][j]), args[2][j], args[3], float(args[4][j])) == ok[j]
        np.testing.assert_array_equal(mk[j], s2.markers())
        t_ref, top_ref = table_row(s2)
        np.testing.assert_array_equal(tw[j], t_ref)
        np.testing.assert_array_equal(tops[j], top_ref)
