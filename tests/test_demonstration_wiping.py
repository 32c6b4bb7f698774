"""Simulated demonstrations wipe until the instructed mark is clean, and record what they removed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from compliance.session import Phase, SessionKind, SessionSpec
from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
from hardware.mujoco_fr3.operator import CLEAN_FRACTION, PHASE_DURATIONS, RETRACT_MOVE_S, OperatorStyle, plan_demonstration
from hardware.recording import DEMONSTRATION_RESULT_EVENT, demonstration_result, mcap_sink_factory, read_session

DT = 1e-3


def spec(duration_s: float, seed: int = 4, manner: str = "firmly") -> SessionSpec:
    return SessionSpec(f"demo-op0-left-{manner}-{seed}", SessionKind.DEMONSTRATION, seed=seed, duration_s=duration_s,
                       operator="op0", referent="left", manner=manner, cameras=False)


@pytest.fixture(scope="module")
def rig():
    r = MujocoRig(MujocoRigConfig(cameras=[]))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def clean(rig, tmp_path_factory):
    """One firmly demonstration with room to finish (40 s limit), recorded to MCAP twice."""
    d = tmp_path_factory.mktemp("demo")
    summaries = [rig.record_session(spec(40.0), mcap_sink_factory(d / f"{i}.mcap")) for i in range(2)]
    return summaries, [d / f"{i}.mcap" for i in range(2)]


def test_wiping_ends_once_the_mark_is_clean(clean):
    summaries, paths = clean
    rec = read_session(paths[0])
    res = summaries[0]["demonstration"]
    assert res["ended_by"] == "clean"
    assert res["duration_s"] < 40.0 - 5.0  # the session ends well before its time limit
    assert rec.n_samples == summaries[0]["n_samples"] == round(res["duration_s"] / DT)
    phase = rec["phase"][:, 0]
    ink = rec["truth.ink_remaining"][:, 0]
    wiping = np.flatnonzero(phase == Phase.WIPING)
    # The wiping samples are exactly the recorded wiping interval.
    assert wiping[0] * DT == pytest.approx(res["wiping_start_s"], abs=1.5 * DT)
    assert len(wiping) * DT == pytest.approx(res["wiping_s"], abs=1.5 * DT)
    assert np.all(np.diff(wiping) == 1)
    # Seen clean during the last pass (not earlier), and the session ends with retract and a still hold.
    seen = res["seen_clean_s"]
    pass_s = res["wiping_s"] / res["passes"]
    last_pass_start = res["wiping_start_s"] + (res["passes"] - 1) * pass_s
    assert last_pass_start - 0.011 <= seen <= res["wiping_start_s"] + res["wiping_s"]
    assert ink[int(round(seen / DT))] < CLEAN_FRACTION <= ink[int(last_pass_start / DT) - 11]
    assert np.all(phase[wiping[-1] + 1:] == Phase.RETRACT)
    assert rec.n_samples - wiping[-1] - 1 == pytest.approx(PHASE_DURATIONS[Phase.RETRACT] / DT, abs=2)
    assert res["instructed_removal"] >= 1.0 - CLEAN_FRACTION
    assert res["instructed_removal"] == pytest.approx(1.0 - ink[-1])
    assert res["other_removal"] == 0.0 == 1.0 - rec["truth.ink_remaining"][-1, 1]
    # The leader is back near its start pose, moving slower than while wiping.
    start = rec["leader.pose"][0, :3]
    assert np.linalg.norm(rec["leader.pose"][-1, :3] - start) < 0.03
    assert np.abs(rec["leader.dq"][-200:]).max() < 0.5 * np.abs(rec["leader.dq"][wiping]).max()


def test_demonstration_result_is_the_last_event_and_reads_back(clean):
    summaries, paths = clean
    rec = read_session(paths[0])
    assert rec.events[-1][1] == DEMONSTRATION_RESULT_EVENT
    assert rec.events[-1][0] == pytest.approx(rec.t[-1] - rec.t[0], abs=1e-6)
    res = demonstration_result(rec)
    assert res.pop("source") == "event"
    assert res == summaries[0]["demonstration"]  # JSON keeps floats exactly
    # Without the event (an older recording), the channels give the same removal and timing.
    bare = dataclasses.replace(rec, events=[e for e in rec.events if e[1] != DEMONSTRATION_RESULT_EVENT])
    derived = demonstration_result(bare)
    assert derived["source"] == "channels" and derived["ended_by"] == "unknown"
    for key in ("instructed_removal", "other_removal"):
        assert derived[key] == pytest.approx(res[key], abs=1e-12)
    for key in ("wiping_start_s", "wiping_s", "duration_s"):
        assert derived[key] == pytest.approx(res[key], abs=2 * DT)


def test_rerecording_gives_the_same_bytes(clean):
    _, paths = clean
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_time_limit_ends_an_unfinished_wipe(rig):
    sink_events = []

    class Sink:
        def __init__(self, metadata, layout):
            self.metadata = metadata

        def write_state(self, t, sample):
            pass

        def write_frame(self, camera, t, rgb):
            pass

        def write_event(self, t, name, payload):
            sink_events.append((t, name, payload))

    summary = rig.record_session(spec(14.0, manner="normally"), Sink)
    res = summary["demonstration"]
    assert res["ended_by"] == "time_limit"
    assert res["duration_s"] <= 14.0
    assert res["instructed_removal"] < 1.0 - CLEAN_FRACTION
    assert sink_events[-1][1] == DEMONSTRATION_RESULT_EVENT and sink_events[-1][2] == res


def test_ending_the_wipe_keeps_the_rows_before_it():
    style = OperatorStyle.from_name("op1")
    args = (style, "right", "normally", (0.12, 0.0), (0.10, 0.06), np.array([0.0, -0.02, 0.10]), np.eye(3), 30.0, DT)
    full = plan_demonstration(*args, np.random.default_rng(9))
    cut = plan_demonstration(*args, np.random.default_rng(9))
    t_seen = full.wiping_start_s + 2.4 * full.pass_s  # during the third pass
    assert cut.end_wiping(t_seen)
    assert cut.n_passes == 3 and cut.wiping_s == pytest.approx(3 * full.pass_s)
    k_end = int(np.ceil((full.wiping_start_s + cut.wiping_s) / DT - 1e-9))  # first retract row
    assert cut.phase[k_end - 1] == Phase.WIPING and cut.phase[k_end] == Phase.RETRACT
    assert cut.n_steps - k_end == pytest.approx(PHASE_DURATIONS[Phase.RETRACT] / DT, abs=1)
    for name in ("intent_uvw", "K", "D", "force", "force_loop", "phase"):
        np.testing.assert_array_equal(getattr(cut, name)[:k_end], getattr(full, name)[:k_end], err_msg=name)
    np.testing.assert_allclose(cut.intent_vel[: k_end - 1], full.intent_vel[: k_end - 1], atol=1e-12)
    # The retract starts where the last pass ended (at rest, a turning point) and ends at the start.
    np.testing.assert_allclose(cut.intent_uvw[k_end] - cut.intent_uvw[k_end - 1], 0.0, atol=2e-4)
    start = np.array([0.0, -0.02, 0.10])
    hold = round((PHASE_DURATIONS[Phase.RETRACT] - RETRACT_MOVE_S) / DT)
    assert np.abs(cut.intent_uvw[-hold:] - start).max() < 3e-3  # back at the start, up to the tremor
    assert not cut.end_wiping(t_seen)  # the same pass again changes nothing
    assert not full.end_wiping(full.wiping_start_s + (full.n_passes - 0.5) * full.pass_s)  # the last pass anyway


def test_holdback_events_are_seeded_inside_the_wiping_and_apart():
    from hardware.mujoco_fr3.sessions import HOLDBACK_FRACTION, HOLDBACK_RELEASE_S, HOLDBACK_S, holdback_events

    ev = holdback_events(11, 0.5, 10.0, 30.0)
    assert ev == holdback_events(11, 0.5, 10.0, 30.0) and ev != holdback_events(12, 0.5, 10.0, 30.0)
    assert len(ev) >= 5  # about 30 s x 0.5 / s, less the events' own time
    for (t0, t1, f), nxt in zip(ev, ev[1:] + [None]):
        assert 10.0 <= t0 < t1 <= 40.0
        assert t1 - t0 <= HOLDBACK_S[1] + 1e-12 and (t1 - t0 >= HOLDBACK_S[0] - 1e-12 or t1 == 40.0)
        assert HOLDBACK_FRACTION[0] <= f <= HOLDBACK_FRACTION[1]
        if nxt is not None:
            assert nxt[0] >= t1 + HOLDBACK_RELEASE_S


def test_holdback_offsets_hold_back_a_fraction_of_the_motion_then_release():
    from hardware.mujoco_fr3.sessions import HOLDBACK_MAX_M, HOLDBACK_RELEASE_S, holdback_offsets

    dt = 1e-3
    v = np.zeros((3000, 2))
    v[:, 0] = 0.05  # 5 cm/s along u
    off, share = holdback_offsets([(0.5, 1.0, 0.8)], v, dt)
    i0, i1 = 500, 1000
    assert np.all(off[:i0] == 0.0)
    # exact answer: -0.8 of the motion since t0 (0.8 x 5 cm/s x 0.5 s = 2 cm at the end)
    assert np.allclose(off[i0:i1, 0], -0.8 * 0.05 * dt * np.arange(1, i1 - i0 + 1), atol=1e-12)
    assert off[i1 - 1, 0] == pytest.approx(-0.02, abs=1e-4) and np.all(off[:, 1] == 0.0)
    i2 = i1 + int(round(HOLDBACK_RELEASE_S / dt))
    assert np.all(np.diff(off[i1 - 1:i2, 0]) >= 0.0)  # released monotonically
    assert np.all(off[i2 - 1:] == 0.0)
    assert np.all(share[:i0] == 0.0) and np.all(share[i0:i1] == 0.8) and np.all(share[i2 - 1:] == 0.0)
    assert np.all(np.diff(share[i1 - 1:i2]) <= 0.0)
    fast, _ = holdback_offsets([(0.0, 2.0, 1.0)], v * 10, dt)  # 1 m of motion held back: capped
    assert np.linalg.norm(fast, axis=1).max() == pytest.approx(HOLDBACK_MAX_M)


def test_holdbacks_slow_the_follower_while_the_operator_wipes_on(rig, tmp_path):
    """Physical check on the rig: in the hold-backs the follower moves slower than the leader and
    falls behind it; without them (the paper's data) the program has no offset at all."""
    from hardware.mujoco_fr3.sessions import HOLDBACK_MAX_M

    plain = spec(40.0, seed=7, manner="normally")
    held = dataclasses.replace(plain, holdbacks_per_s=0.4)
    assert held.fingerprint() != plain.fingerprint()
    recs = {}
    for name, sp in (("plain", plain), ("held", held)):
        rig.record_session(sp, mcap_sink_factory(tmp_path / f"{name}.mcap"))
        recs[name] = read_session(tmp_path / f"{name}.mcap")
    assert "holdbacks" not in recs["plain"].metadata.extra["program"]
    events = recs["held"].metadata.extra["program"]["holdbacks"]
    assert len(events) >= 3

    def moved(rec):
        """Leader and follower displacement (m) summed over each hold-back's first 0.2 s (before the cap)."""
        xl, xf = rec["leader.pose"][:, :3], rec["follower.pose"][:, :3]
        wiping = rec["phase"][:, 0] == Phase.WIPING
        out = np.zeros(2)
        for t0, t1, _ in events:
            i0 = int(round(t0 / DT))
            i1 = min(i0 + 200, int(round(t1 / DT)))
            if i1 < rec.n_samples and wiping[i0:i1 + 1].all():  # events after an early end never act
                out += np.linalg.norm(xl[i1] - xl[i0]), np.linalg.norm(xf[i1] - xf[i0])
        return out

    lp, fp = moved(recs["plain"])
    lh, fh = moved(recs["held"])
    assert fp > 0.9 * lp  # the paper's data: the follower keeps up with the leader
    assert fh < 0.85 * lh  # held back: it falls behind
    rec = recs["held"]
    t = rec.t - rec.t[0]
    xl, xf = rec["leader.pose"][:, :3], rec["follower.pose"][:, :3]
    lead = np.linalg.norm(xl - xf, axis=1)
    wiping = rec["phase"][:, 0] == Phase.WIPING
    inside = np.zeros(t.shape, bool)
    for t0, t1, _ in events:
        inside |= (t >= t0) & (t < t1)
    inside &= wiping
    # behind by the offset on top of the coupling's own lag (p95 3.5 cm) and the operator's correction
    assert lead[inside].max() > 0.03 and lead[inside].max() < HOLDBACK_MAX_M + 0.05
    assert np.percentile(lead[inside], 90) > np.percentile(lead[wiping & ~inside], 90)
