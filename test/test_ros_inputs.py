"""Input validation at the node's boundary (NodeCore, no DDS): every bad input is rejected
or repaired with a counter, the handlers never raise, and no output is ever non-finite."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from contact_deform.ros import meshmsg
from contact_deform.ros.core import NodeCore
from contact_deform.ros.driver import joint_state_cdr, pose_stamped_cdr
from contact_deform.ros.inputs import InputRejected, parse_pose_stamped, validate_pose
from contact_deform.ros.params import NodeConfig

T0 = 2 * 10**18  # [ns] a clock far from zero
DT = 10**9 // 90


@pytest.fixture(scope="module")
def jelly_sim():
    from contact_deform.dynamics.simulator import Simulator
    return Simulator.from_scene_name("jelly", "small", models=None)


@pytest.fixture(scope="module")
def hand_sim():
    from contact_deform.dynamics.simulator import Simulator
    return Simulator.from_scene_name("hand", "small", models=None)


def make_core(sim, **kw):
    sim.reset()
    # a core's catch-up changes the simulator's config while behind: every core here starts
    # from the fixture's own settings
    if not hasattr(sim, "_own_config"):
        sim._own_config = sim.config
    sim.config = sim._own_config
    logs = []
    cfg = NodeConfig(scene="jelly", variant="small", models="none",
                     colliders=["sphere", "star=/custom/star"], **kw)
    core = NodeCore(sim, cfg, log=lambda level, msg: logs.append((level, msg)))
    return core, logs


def pose(t_ns=T0, frame="world", p=(0.0, 0.0, 0.2), q=(0.0, 0.0, 0.0, 1.0)):
    return pose_stamped_cdr(t_ns, frame, p, q)


def assert_outputs_finite(core, outs):
    for topic, data in outs:
        if topic.endswith("mesh/points"):
            assert np.all(np.isfinite(meshmsg.read_pointcloud_xyz(data)[1]))
        elif topic.endswith("mesh/marker"):
            assert np.all(np.isfinite(meshmsg.read_marker_points(data)[1]))
    assert np.all(np.isfinite(core.last_vertices))


def test_collider_topics_and_unknown_collider_is_a_config_error(jelly_sim):
    core, _ = make_core(jelly_sim)
    assert core.input_topics() == {"/contact_deform/sphere/pose": "geometry_msgs/msg/PoseStamped",
                                   "/custom/star": "geometry_msgs/msg/PoseStamped"}
    from contact_deform.errors import ConfigError
    with pytest.raises(ConfigError, match=r"\['cube'\] are not in scene"):
        NodeCore(jelly_sim, NodeConfig(scene="jelly", colliders=["cube"]))


def test_wrong_frame_is_rejected_naming_both_frames(jelly_sim):
    core, logs = make_core(jelly_sim)
    assert not core.on_pose("sphere", pose(frame="camera"), T0)
    assert core.counters["wrong_frame"] == 1
    assert "'camera'" in logs[-1][1] and "'world'" in logs[-1][1]


@pytest.mark.parametrize("bad", [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf)])
def test_non_finite_positions_rejected(jelly_sim, bad):
    core, _ = make_core(jelly_sim)
    assert not core.on_pose("sphere", pose(p=bad), T0)
    assert core.counters == {"non_finite": 1}


def test_quaternions_normalised_near_unit_rejected_otherwise(jelly_sim):
    core, _ = make_core(jelly_sim, quat_tolerance=0.05)
    q = np.array([0.0, 0.0, 0.6, 0.8]) * 1.03
    assert core.on_pose("sphere", pose(q=tuple(q)), T0)
    R = core.colliders["sphere"].target.R
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(core.colliders["sphere"].target.quat(), [0, 0, 0.6, 0.8], atol=1e-12)
    for q in [(0, 0, 0, 0), (0, 0, 0.3, 0.4), (0, 0, 0, 2.0)]:
        assert not core.on_pose("sphere", pose(t_ns=T0 + 1, q=q), T0)
    assert core.counters["bad_quaternion"] == 3
    p = parse_pose_stamped(pose(q=(0, 0, 0, 0)))
    with pytest.raises(InputRejected, match="norm 0"):
        validate_pose(p, "world", 0.05)


def test_stamps_backwards_and_future_rejected_zero_stamp_accepted(jelly_sim):
    core, _ = make_core(jelly_sim, max_future=0.5)
    assert core.on_pose("sphere", pose(t_ns=T0), T0)
    assert not core.on_pose("sphere", pose(t_ns=T0 - 1), T0)
    assert not core.on_pose("sphere", pose(t_ns=T0 + 2 * 10**9), T0)
    assert core.on_pose("sphere", pose(t_ns=0), T0)  # unstamped: taken as now
    assert core.counters["stamp_backwards"] == 1 and core.counters["future_stamp"] == 1


def test_malformed_bytes_are_counted_not_raised(jelly_sim):
    core, _ = make_core(jelly_sim)
    good = pose()
    for data in [b"", b"\x00\x01\x00\x00", good[:20], b"\x01\x00" + good[2:]]:
        assert not core.on_pose("sphere", data, T0)
        assert not core.on_joint_state(data, T0)
    assert core.counters["malformed"] == 8


def test_teleport_is_counted_and_approached_at_bounded_speed(jelly_sim):
    core, logs = make_core(jelly_sim, max_collider_speed=1.0)
    core.on_pose("sphere", pose(p=(0.0, 0.0, 0.3)), T0)
    core.step(T0)
    assert np.allclose(core.colliders["sphere"].applied.t, [0, 0, 0.3])
    core.on_pose("sphere", pose(t_ns=T0 + DT, p=(0.0, 0.0, 0.1)), T0 + DT)
    assert core.counters["teleport"] == 1 and "jumped 0.200 m" in logs[-1][1]
    for k in range(3):
        core.step(T0 + (k + 2) * DT)
    # three steps at 1 m/s and 90 Hz: 3/90 m of the 0.2 m jump
    np.testing.assert_allclose(core.colliders["sphere"].applied.t[2], 0.3 - 3 / 90, atol=1e-12)


def test_stale_input_is_held_and_flagged(jelly_sim):
    core, _ = make_core(jelly_sim, stale_timeout=0.1)
    core.on_pose("sphere", pose(p=(0.0, 0.0, 0.3)), T0)
    core.step(T0)
    assert not core.colliders["sphere"].stale
    core.step(T0 + 2 * 10**8)
    assert core.colliders["sphere"].stale and core.counters["stale"] == 1
    np.testing.assert_allclose(core.colliders["sphere"].applied.t, [0, 0, 0.3])


def test_joint_state_rules(hand_sim):
    hand_sim.reset()
    logs = []
    core = NodeCore(hand_sim, NodeConfig(scene="hand", variant="small", models="none"),
                    log=lambda level, msg: logs.append(msg))
    names = core.joint_names
    assert not core.on_joint_state(joint_state_cdr(T0, names[:2], [0.1]), T0)
    assert core.counters["length_mismatch"] == 1 and "2 names and 1 positions" in logs[-1]
    assert not core.on_joint_state(joint_state_cdr(T0, [], []), T0)
    assert core.counters["empty"] == 1
    assert not core.on_joint_state(joint_state_cdr(T0, names[:1], [math.nan]), T0)
    assert core.counters["non_finite"] == 1
    for k in range(3):  # unknown names: ignored, warned once
        assert core.on_joint_state(joint_state_cdr(T0 + k, ["bogus", names[4]], [1.0, 0.5]), T0 + k)
    assert core.counters["unknown_joint"] == 1 and sum("bogus" in m for m in logs) == 1
    i = names.index(names[4])
    assert hand_sim.angles[i] == 0.5
    # a later message without that joint holds its last value
    assert core.on_joint_state(joint_state_cdr(T0 + 5, [names[5]], [0.2]), T0 + 5)
    assert hand_sim.angles[i] == 0.5 and hand_sim.angles[names.index(names[5])] == 0.2


def test_throttled_logging(jelly_sim):
    core, logs = make_core(jelly_sim, log_throttle=2.0)
    for k in range(100):
        core.on_pose("sphere", pose(frame="map"), T0 + k * 10**7)  # 1 s of bad poses
    assert core.counters["wrong_frame"] == 100 and len(logs) == 1
    core.on_pose("sphere", pose(frame="map"), T0 + 3 * 10**9)
    assert len(logs) == 2


def test_diagnostics_carry_counters_and_contact_state(jelly_sim):
    from rclpy.serialization import deserialize_message
    from diagnostic_msgs.msg import DiagnosticArray
    core, _ = make_core(jelly_sim, diagnostics_rate=90.0)
    core.on_pose("sphere", pose(frame="map"), T0)
    outs = dict(core.step(T0))
    d = deserialize_message(outs["/diagnostics"], DiagnosticArray)
    by = {s.name: {kv.key: kv.value for kv in s.values} for s in d.status}
    assert by["contact_deform: inputs"]["wrong_frame"] == "1"
    assert by["contact_deform: contact sphere"]["active"] == "false"
    assert "step_ms_median" in by["contact_deform: simulation"]
    assert d.header.stamp.sec * 10**9 + d.header.stamp.nanosec == T0 + DT


finite = st.floats(allow_nan=True, allow_infinity=True, width=64)
small = st.floats(-0.2, 0.2)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=st.tuples(st.one_of(small, finite), st.one_of(small, finite), st.one_of(small, finite)),
       q=st.tuples(finite, finite, finite, finite),
       frame=st.sampled_from(["world", "map", ""]),
       dt=st.integers(-10**9, 10**9),
       junk=st.binary(max_size=80))
def test_fuzz_pose_handler_never_raises_never_publishes_non_finite(jelly_sim, p, q, frame, dt, junk):
    core, _ = make_core(jelly_sim, mesh_rate=90.0, marker_rate=90.0)
    core.on_pose("sphere", pose(t_ns=T0 + dt, frame=frame, p=p, q=q), T0)
    core.on_pose("star", junk, T0)
    core.on_joint_state(junk, T0)
    assert_outputs_finite(core, core.step(T0))
    assert_outputs_finite(core, core.step(T0 + DT))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(names=st.lists(st.sampled_from(["wrist_flex", "index_mcp_flex", "x", ""]), max_size=5),
       pos=st.lists(finite, max_size=5))
def test_fuzz_joint_handler(hand_sim, names, pos):
    hand_sim.reset()
    core = NodeCore(hand_sim, NodeConfig(scene="hand", variant="small", models="none",
                                         colliders=["cube"]))
    core.on_joint_state(joint_state_cdr(T0, names, pos), T0)
    assert np.all(np.isfinite(hand_sim.angles))
    assert_outputs_finite(core, core.step(T0))


def test_catch_up_coarsens_newton_only_while_behind_the_clock(jelly_sim):
    """NodeConfig.catch_up_tolerance: more than two steps behind the clock a step solves to
    the coarser Newton tolerance (counted); on time it uses the simulator's own again. A
    tolerance the simulator cannot take is refused at start. SimConfig.catch_up_spacing
    likewise thins the contact rows only while behind (their set built at start)."""
    own = jelly_sim.config.newton_step_tolerance
    own_sp = jelly_sim.config.contact_spacing
    make_core(jelly_sim)  # the fixture's own settings, kept by make_core
    jelly_sim._own_config = jelly_sim.config.replace(catch_up_spacing=0.02)
    core, _ = make_core(jelly_sim, catch_up_tolerance=1e-4)
    assert 0.02 in jelly_sim._contact_sets  # built at start, not in the first late step
    seen, seen_sp, rows = [], [], []
    real_step = jelly_sim.step

    def spy():
        seen.append(jelly_sim.config.newton_step_tolerance)
        seen_sp.append(jelly_sim.config.contact_spacing)
        rows.append(int(jelly_sim.contact_mask.sum()))
        return real_step()

    jelly_sim.step = spy
    try:
        # the last state's stamp is t0 + steps dt; behind: now more than 2 dt past it
        for now in (T0, T0 + 2 * DT,  # the first step sets t0 = T0; then lag 1 dt: on time
                    T0 + 6 * DT,  # lag 4 dt: behind
                    T0 + 7 * DT, T0 + 7 * DT,  # steps back to back: lag 4, then 3 dt
                    T0 + 7 * DT):  # lag 2 dt: caught up
            core.step(now)
    finally:
        del jelly_sim.step
        jelly_sim.config = jelly_sim._own_config = jelly_sim.config.replace(
            newton_step_tolerance=own, contact_spacing=own_sp, catch_up_spacing=0.0)
    assert seen == [own, own, 1e-4, 1e-4, 1e-4, own] and core.counters["catch_up_steps"] == 3
    assert seen_sp == [own_sp, own_sp, 0.02, 0.02, 0.02, own_sp]
    n_all = len(jelly_sim.rest_vertices)
    assert rows[0] == rows[1] == rows[5] == n_all and 0 < rows[2] < 0.9 * n_all
    # the thinned rows carry the whole surface's area
    mask, areas = jelly_sim.contact_set(0.02)
    assert np.isclose(areas[mask].sum(), jelly_sim.areas.sum()) and not areas[~mask].any()
    core, _ = make_core(jelly_sim, catch_up_tolerance=0.0)  # off: never changed
    core.step(T0)
    core.step(T0 + 10 * DT)
    assert jelly_sim.config.newton_step_tolerance == own and "catch_up_steps" not in core.counters
    assert jelly_sim.config.contact_spacing == own_sp
    from contact_deform.errors import ConfigError
    with pytest.raises(ConfigError, match="catch_up_tolerance"):
        make_core(jelly_sim, catch_up_tolerance=1.0)


def test_catch_up_drops_the_fields_only_when_far_behind_until_caught_up(jelly_sim):
    """NodeConfig.catch_up_fieldless_lag: further behind than it, catch-up steps also leave
    the learned fields out (SimConfig.use_fields false, counted) and keep them out until the
    node is back within 2 dt (no switching on the way); a step without fields is not a
    fallback."""
    lag = 5 * DT * 1e-9  # [s]
    core, _ = make_core(jelly_sim, catch_up_tolerance=1e-4, catch_up_fieldless_lag=lag)
    seen = []
    real_step = jelly_sim.step

    def spy():
        seen.append((jelly_sim.config.use_fields, jelly_sim.config.newton_step_tolerance))
        res = real_step()
        assert not res.fallback
        return res

    own = jelly_sim.config.newton_step_tolerance
    jelly_sim.step = spy
    try:
        # lag before each step = now - (t0 + steps dt); t0 = T0
        for now in (T0,  # first step: lag 0
                    T0 + 5 * DT,  # lag 4 dt: level 1
                    T0 + 8 * DT,  # lag 6 dt: level 2
                    T0 + 8 * DT,  # lag 5 dt: still level 2 (until caught up)
                    T0 + 8 * DT,  # lag 4 dt: still level 2
                    T0 + 8 * DT,  # lag 3 dt: still level 2
                    T0 + 8 * DT):  # lag 2 dt: caught up, the fields back
            core.step(now)
    finally:
        del jelly_sim.step
        jelly_sim.config = jelly_sim.config.replace(use_fields=True, newton_step_tolerance=own,
                                                    contact_spacing=0.0)
    assert [u for u, _ in seen] == [True, True, False, False, False, False, True]
    assert [t for _, t in seen] == [own, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4, own]
    assert core.counters["catch_up_fieldless_steps"] == 4 and core.counters["catch_up_steps"] == 5
    core, _ = make_core(jelly_sim, catch_up_tolerance=1e-4, catch_up_fieldless_lag=0.0)
    core.step(T0)
    core.step(T0 + 20 * DT)  # far behind, but level 2 is off
    assert jelly_sim.config.use_fields and "catch_up_fieldless_steps" not in core.counters


def test_a_step_awaits_only_colliders_streaming_at_the_sim_rate(jelly_sim):
    """NodeCore.awaiting (NodeConfig.input_gather): after one collider's fresh pose, the step
    waits for another that streams at the simulation rate; not for one that streams slower,
    has stopped, or has sent its pose already; a step takes every fresh pose."""
    core, _ = make_core(jelly_sim)
    t = T0
    assert not core.awaiting(t)  # nothing fresh, nothing known
    # both stream at 90 Hz (the sphere's pose first, the star's 0.1 ms after it)
    for k in range(4):
        t = T0 + k * DT
        assert core.on_pose("sphere", pose(t), t)
        # the star streams at the sim rate: waited for once its rate is known (two poses)
        assert core.awaiting(t + 50_000) == (k >= 2)
        assert core.on_pose("star", pose(t), t + 100_000)
        assert not core.awaiting(t + 100_000)  # every streaming collider is fresh
        core.step(t + 200_000)
        assert not core.awaiting(t + 200_000)  # the step took both
    assert core.colliders["star"].period == pytest.approx(DT, rel=1e-6)
    # the star stops: once its last pose is older than 1.5 of its periods, no waiting
    t = T0 + 4 * DT
    core.on_pose("sphere", pose(t), t)
    assert core.awaiting(t)
    late = T0 + 3 * DT + 100_000 + int(1.6 * DT)
    assert not core.awaiting(late)
    core.step(late)
    # a collider streaming at a third of the sim rate is never waited for
    core2, _ = make_core(jelly_sim)
    for k in range(4):
        core2.on_pose("star", pose(T0 + 3 * k * DT), T0 + 3 * k * DT)
    core2.on_pose("sphere", pose(T0 + 9 * DT + 1000), T0 + 9 * DT + 1000)
    assert core2.colliders["star"].period == pytest.approx(3 * DT, rel=1e-6)
    assert not core2.awaiting(T0 + 9 * DT + 2000)


def test_between_steps_refreshes_the_elastic_hessian_ahead(jelly_sim):
    """NodeCore.between_steps (called after the outputs are out): the simulator's elastic
    Hessian refresh runs there (counted), about once per elastic_hessian_every steps of a
    press, and never raises -- a failing refresh is logged and the step refreshes itself."""
    core, logs = make_core(jelly_sim)
    every = jelly_sim.config.elastic_hessian_every
    for k in range(4 * every + 1):
        core.on_pose("sphere", pose(T0 + k * DT, p=(0.0, 0.0, 0.09 - 0.001 * k)), T0 + k * DT)
        core.step(T0 + k * DT)
        core.between_steps()
    n = core.counters.get("hessian_refreshes_ahead", 0)
    assert 3 <= n <= 4
    real = jelly_sim.refresh_ahead
    jelly_sim.refresh_ahead = lambda: 1 / 0
    try:
        core.between_steps()
    finally:
        del jelly_sim.refresh_ahead
    assert any("ZeroDivisionError" in m for lv, m in logs if lv == "error")
    assert jelly_sim.refresh_ahead == real
