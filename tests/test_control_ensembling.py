"""Temporal ensembling weights and coverage, 30 Hz -> 1 kHz scheduling, deterministic latency."""

import math

import numpy as np
import pinocchio as pin
import pytest

from compliance.control import (
    ChunkScheduler,
    PolicyRunner,
    SchedulerConfig,
    TemporalEnsembler,
    UncoveredStepError,
    interpolate_action,
)


def const_chunk(value, H=8, D=12):
    return np.full((H, D), float(value))


@pytest.mark.parametrize("weighting", ["newest", "act"])
def test_weights_exact_small_example(weighting):
    ens = TemporalEnsembler(m=0.05, weighting=weighting, rotation_slice=None)
    for i, qs in enumerate([0, 3, 6]):
        ens.add_chunk(const_chunk(i), qs)
    qsteps, w = ens.weights(7)
    np.testing.assert_array_equal(qsteps, [0, 3, 6])
    raw = np.exp(-0.05 * np.array([7.0, 4.0, 1.0])) if weighting == "newest" else np.exp(-0.05 * np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(w, raw / raw.sum(), rtol=1e-15)
    if weighting == "newest":
        assert w[2] > w[1] > w[0]
    else:
        assert w[0] > w[1] > w[2]
    a = ens.query(7)
    np.testing.assert_allclose(a, np.full(12, raw @ [0.0, 1.0, 2.0] / raw.sum()), rtol=1e-14)
    # Step 9 is covered by the chunks from steps 3 and 6 only (the first ends at 8).
    qsteps, w = ens.weights(9)
    np.testing.assert_array_equal(qsteps, [3, 6])
    raw9 = np.exp(-0.05 * np.array([6.0, 3.0])) if weighting == "newest" else np.exp(-0.05 * np.array([0.0, 1.0]))
    np.testing.assert_allclose(ens.query(9), np.full(12, raw9 @ [1.0, 2.0] / raw9.sum()), rtol=1e-14)


def test_m_zero_is_plain_mean_and_single_chunk_is_identity():
    rng = np.random.default_rng(20)
    ens = TemporalEnsembler(m=0.0, rotation_slice=None)
    chunks = [rng.normal(size=(5, 4)) for _ in range(3)]
    for i, c in enumerate(chunks):
        ens.add_chunk(c, i)
    np.testing.assert_allclose(ens.query(2), (chunks[0][2] + chunks[1][1] + chunks[2][0]) / 3, rtol=1e-12)
    single = TemporalEnsembler(rotation_slice=None)
    single.add_chunk(chunks[0] * 0 + np.arange(4), 10)
    np.testing.assert_allclose(single.query(12), np.arange(4))


def test_coverage_and_uncovered_error():
    ens = TemporalEnsembler(rotation_slice=None)
    with pytest.raises(UncoveredStepError, match="no chunk buffered"):
        ens.query(0)
    ens.add_chunk(const_chunk(1.0, H=4), 2)
    ens.add_chunk(const_chunk(2.0, H=4), 10)
    np.testing.assert_array_equal(ens.covered_steps(), [2, 3, 4, 5, 10, 11, 12, 13])
    assert ens.covers(5) and not ens.covers(6) and not ens.covers(1) and ens.covers(13) and not ens.covers(14)
    with pytest.raises(UncoveredStepError, match=r"step 7: not covered .*\[2, 6\), \[10, 14\)"):
        ens.query(7)
    assert ens.prune(6) == 1 and ens.n_chunks == 1
    np.testing.assert_array_equal(ens.covered_steps(), [10, 11, 12, 13])
    with pytest.raises(ValueError, match="query_step: expected >= 10"):
        ens.add_chunk(const_chunk(0.0, H=4), 9)
    with pytest.raises(ValueError, match="actions: expected D = 12"):
        ens.add_chunk(np.zeros((4, 5)), 11)
    capped = TemporalEnsembler(max_chunks=2, rotation_slice=None)
    for i in range(4):
        capped.add_chunk(const_chunk(i), i)
    assert capped.n_chunks == 2
    np.testing.assert_array_equal(capped.weights(3)[0], [2, 3])


def test_new_chunk_invalidates_cached_blend():
    ens = TemporalEnsembler(rotation_slice=None)
    ens.add_chunk(const_chunk(0.0), 0)
    assert ens.query(4)[0] == 0.0
    ens.add_chunk(const_chunk(1.0), 3)
    w = np.exp(-0.05 * np.array([4.0, 1.0]))
    assert ens.query(4)[0] == pytest.approx(w[1] / w.sum(), rel=1e-14)


def test_rotation_vector_wrap_unwrap_and_quaternion_mean():
    # Two predictions 0.02 rad apart straddling the angle pi about z: opposite rotvec branches.
    axis = np.array([0.0, 0.0, 1.0])
    r_a = (math.pi - 0.01) * axis
    r_b = -(math.pi - 0.01) * axis  # = rotation by pi + 0.01 about z
    def chunk(r):
        c = np.zeros((4, 12))
        c[:, 3:6] = r
        return c

    truth_angle = math.pi  # weighted mean near pi, exactly pi for equal weights
    results = {}
    for mode, unwrap in [("rotvec", False), ("rotvec", True), ("quaternion", False)]:
        ens = TemporalEnsembler(m=0.0, rotation_mode=mode, unwrap=unwrap)
        ens.add_chunk(chunk(r_a), 0)
        ens.add_chunk(chunk(r_b), 1)
        results[(mode, unwrap)] = ens.query(2)[3:6]
    # Naive linear blending averages to (almost) no rotation at all: the documented caveat.
    assert np.linalg.norm(results[("rotvec", False)]) < 1e-9
    for key in [("rotvec", True), ("quaternion", False)]:
        R = pin.exp3(results[key])
        np.testing.assert_allclose(R, pin.exp3(truth_angle * axis), atol=1e-9)
    # Away from pi all three agree to second order in the spread.
    rng = np.random.default_rng(21)
    rs = pin.log3(pin.exp3(np.array([0.3, -0.2, 0.5]))) + rng.normal(0, 1e-3, (3, 3))
    outs = []
    for mode, unwrap in [("rotvec", False), ("rotvec", True), ("quaternion", False)]:
        ens = TemporalEnsembler(rotation_mode=mode, unwrap=unwrap)
        for i, r in enumerate(rs):
            ens.add_chunk(chunk(r), i)
        outs.append(ens.query(3))
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-12)
    np.testing.assert_allclose(outs[0], outs[2], atol=1e-5)


def test_scheduler_exact_step_mapping_and_replanning():
    sch = ChunkScheduler(SchedulerConfig(action_rate_hz=30.0, control_rate_hz=1000.0, replan_every=3))
    starts = [c for c in range(3000) if sch.is_step_start(c)]
    assert len(starts) == 90  # 30 steps per second over 3 s
    for n, c in enumerate(starts):
        assert sch.first_cycle(n) == c == math.ceil(n * 1000 / 30)
        assert sch.action_step(c) == n
        assert sch.phase(c)[1] == pytest.approx(c * 0.03 - n, abs=1e-12)
    queries = [c for c in range(3000) if sch.query_due(c)]
    assert len(queries) == 30  # about 10 Hz
    assert [sch.action_step(c) for c in queries] == list(range(0, 90, 3))
    for c in range(3000):
        n, alpha = sch.phase(c)
        assert 0.0 <= alpha < 1.0 and n == sch.action_step(c)
        assert sch.phase_and_query(c) == (n, alpha, sch.query_due(c))


def test_interpolation_linear_and_slerp():
    a0 = np.zeros(12)
    a1 = np.zeros(12)
    a0[:3], a1[:3] = [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]
    a0[3:6], a1[3:6] = [0.0, 0.0, 0.2], [0.0, 0.0, 1.0]
    a0[6:], a1[6:] = np.log(100.0), np.log(400.0)
    mid = interpolate_action(a0, a1, 0.5)
    np.testing.assert_allclose(mid[:3], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(mid[3:6], [0.0, 0.0, 0.6], atol=1e-12)
    np.testing.assert_allclose(np.exp(mid[6:]), 200.0)  # geometric mean in log K
    # Slerp follows the geodesic for a general pair; linear rotvec does not.
    b0, b1 = a0.copy(), a1.copy()
    b0[3:6], b1[3:6] = [0.8, 0.0, 0.0], [0.0, 0.9, 0.0]
    R0, R1 = pin.exp3(b0[3:6]), pin.exp3(b1[3:6])
    half = pin.exp3(0.5 * pin.log3(R0.T @ R1))
    np.testing.assert_allclose(pin.exp3(interpolate_action(b0, b1, 0.5)[3:6]), R0 @ half, atol=1e-12)
    lin = interpolate_action(b0, b1, 0.5, slerp=False)
    np.testing.assert_allclose(lin[3:6], [0.4, 0.45, 0.0])


def ramp_policy(calls):
    """A chunk whose row j is the action for step n + j equals n + j: the blend must be exactly t."""

    def policy(obs):
        n = obs
        calls.append(n)
        return np.tile(np.arange(n, n + 32, dtype=float)[:, None], (1, 12)) * np.r_[np.ones(3), np.zeros(3), np.ones(6)]

    return policy


@pytest.mark.parametrize("latency", [0, 50, 150])
def test_policy_runner_latency_and_interpolated_setpoints(latency):
    calls = []
    runner = PolicyRunner(ramp_policy(calls), SchedulerConfig(latency_cycles=latency), TemporalEnsembler())
    hold = np.full(12, -1.0)
    runner.reset(hold)
    outs = []
    for _ in range(2000):
        outs.append(runner.tick(lambda: runner.scheduler.action_step(runner.cycle)))
    assert runner.n_queries == 20 == len(calls)
    assert calls == list(range(0, 60, 3))
    starved = [o.cycle for o in outs if o.starved]
    assert starved == list(range(latency))  # only until the first chunk lands
    assert all(np.array_equal(outs[c].setpoint, hold) for c in starved)
    landed_at = [o.cycle for o in outs if o.landed]
    query_at = [o.cycle for o in outs if o.queried]
    assert landed_at[: len(query_at) - 2] == [c + latency for c in query_at][: len(query_at) - 2]
    for o in outs[latency:]:
        t = o.cycle * 30 / 1000  # the ramp: ensembled action for step n is n, linear in between
        assert o.setpoint[0] == pytest.approx(t, abs=1e-9)
        assert o.setpoint[6] == pytest.approx(t, abs=1e-9)
    # Chunks whose steps are all past are pruned.
    assert runner.ensembler.n_chunks <= 32 // 3 + 2


def test_policy_runner_blends_overlapping_chunks_like_the_ensembler():
    rng = np.random.default_rng(22)
    chunks = []

    def policy(_):
        c = rng.normal(size=(32, 12)) * 0.1
        chunks.append(c)
        return c

    runner = PolicyRunner(policy, SchedulerConfig(latency_cycles=0, rotation_interpolation="linear"))
    runner.reset(np.zeros(12))
    out = None
    for _ in range(400):  # through step 11 plus a bit; queries at steps 0, 3, 6, 9, 12
        out = runner.tick()
    ref = TemporalEnsembler()
    for i, c in enumerate(chunks):
        ref.add_chunk(c, 3 * i)
    n, alpha = runner.scheduler.phase(399)
    expected = ref.query(n) + alpha * (ref.query(n + 1) - ref.query(n))
    np.testing.assert_allclose(out.setpoint, expected, rtol=1e-12, atol=1e-12)


def test_runner_validation():
    runner = PolicyRunner(lambda _: np.zeros((4, 5)))
    with pytest.raises(RuntimeError, match="reset"):
        runner.tick()
    runner.reset(np.zeros(12))
    with pytest.raises(ValueError, match=r"policy output: expected shape \(H, 12\)"):
        runner.tick()
    with pytest.raises(ValueError, match="SchedulerConfig.replan_every"):
        ChunkScheduler(SchedulerConfig(replan_every=0))
    with pytest.raises(ValueError, match="weighting"):
        TemporalEnsembler(weighting="oldest")


def test_setpoint_rate_is_the_derivative_of_the_interpolated_setpoint():
    import pinocchio as pin

    rng = np.random.default_rng(5)
    v = np.array([0.003, -0.002, 0.001])  # m per action step
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)

    def policy(step):
        j = np.arange(32)[:, None] + step
        out = np.zeros((32, 12))
        out[:, :3] = j * v
        out[:, 3:6] = 0.4 * axis + (0.01 * j) * np.array([0.0, 0.0, 1.0])  # a turning orientation
        out[:, 6:] = np.log(200.0) + 0.01 * j
        return out

    runner = PolicyRunner(policy, SchedulerConfig(latency_cycles=5), TemporalEnsembler())
    runner.reset(np.zeros(12))
    outs = [runner.tick(lambda: runner.scheduler.action_step(runner.cycle)) for _ in range(400)]
    assert all(np.array_equal(o.setpoint_rate, np.zeros(12)) for o in outs if o.starved)
    for a, b in zip(outs[100:300], outs[101:301], strict=True):
        if a.action_step != b.action_step or a.starved:
            continue
        dt = 1e-3
        np.testing.assert_allclose(a.setpoint_rate[:3], (b.setpoint[:3] - a.setpoint[:3]) / dt, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.setpoint_rate[:3], v * 30.0, rtol=1e-9)
        np.testing.assert_allclose(a.setpoint_rate[6:], (b.setpoint[6:] - a.setpoint[6:]) / dt, rtol=1e-6)
        # angular velocity in the base frame: R_b = exp(w dt) R_a
        w_fd = pin.log3(pin.exp3(b.setpoint[3:6]) @ pin.exp3(a.setpoint[3:6]).T) / dt
        np.testing.assert_allclose(a.setpoint_rate[3:6], w_fd, rtol=1e-3, atol=1e-9)
