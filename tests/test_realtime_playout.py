"""Playout under a virtual clock: exact send times, underruns, hold-last, interpolation."""
import numpy as np
import pytest

from bodyformer.model.motion.rotations import quat_normalize
from bodyformer.realtime.clock import VirtualClock
from bodyformer.realtime.playout import (FRAME_NS, HumanoidPose, PlayoutScheduler,
                                         interpolate_pose)

PTS0_NS = 7_000_000_000
DELAY_NS = 120_000_000


def _pose(k, angle_rad=None, root=None):
    """Bone 0 rotates about Y by `angle_rad` (default 0.1 rad per frame); root moves 1 cm/frame in x."""
    a = 0.1 * k if angle_rad is None else angle_rad
    quats = np.array([[0.0, np.sin(a / 2), 0.0, np.cos(a / 2)], [0.0, 0.0, 0.0, 1.0]])
    return HumanoidPose(k, PTS0_NS + k * FRAME_NS, root if root is not None else [0.01 * k, 0, 0], quats,
                        "SS")


def _run(sched, clock, frames_ready_at, until_ns):
    """Drive the scheduler as the engine would: wake at each due time, offer what is ready."""
    sent = []
    pending = sorted(frames_ready_at.items(), key=lambda kv: kv[1])
    while clock.now_ns() < until_ns:
        wake = [t for _, t in pending]
        nxt = sched.next_send_ns()
        candidates = [t for t in wake[:1]] + ([nxt] if nxt is not None else [])
        clock.sleep_until_ns(min(candidates) if candidates else until_ns)
        while pending and pending[0][1] <= clock.now_ns():
            sched.offer(_pose(pending.pop(0)[0]))
        for out in sched.poll(clock.now_ns()):
            sent.append((clock.now_ns(), out))
    return sent


def test_model_rate_sends_each_pose_at_pts_plus_delay_exactly():
    clock = VirtualClock(PTS0_NS)
    sched = PlayoutScheduler(DELAY_NS, out_fps=20)
    # each pose is ready 60 ms after its frame's pts (compute + lookahead), inside the delay
    ready = {k: PTS0_NS + k * FRAME_NS + 60_000_000 for k in range(20)}
    sent = _run(sched, clock, ready, PTS0_NS + 19 * FRAME_NS + DELAY_NS)
    assert [o.frame for _, o in sent] == list(range(20))
    for actual_ns, o in sent:
        assert o.send_ns == o.pose.pts_ns + DELAY_NS
        assert actual_ns == o.send_ns  # jitter is zero under virtual time
        assert not o.underrun and not o.interpolated
    assert sched.stats.underruns == 0 and sched.stats.sent == 20


def test_a_missing_pose_holds_the_last_and_counts_an_underrun_without_waiting():
    clock = VirtualClock(PTS0_NS)
    sched = PlayoutScheduler(DELAY_NS, out_fps=20)
    ready = {k: PTS0_NS + k * FRAME_NS + 60_000_000 for k in range(10)}
    ready[4] = PTS0_NS + 4 * FRAME_NS + DELAY_NS + 70_000_000  # frame 4 late by 70 ms
    sent = _run(sched, clock, ready, PTS0_NS + 9 * FRAME_NS + DELAY_NS)
    by_frame = {o.frame: o for _, o in sent}
    assert by_frame[4].underrun and by_frame[4].pose.frame == 3  # held
    assert by_frame[4].send_ns == PTS0_NS + 4 * FRAME_NS + DELAY_NS  # on time all the same
    assert by_frame[5].pose.frame == 5 and not by_frame[5].underrun
    assert sched.stats.underruns == 1 and sched.stats.late == 1
    assert [o.tick for _, o in sent] == list(range(10))  # never skips, never repeats a tick


def test_poses_all_later_than_the_delay_still_move_the_avatar_a_frame_behind():
    """A machine too slow for its delay (or a capture clock that jumped): every pose arrives 80 ms
    after its tick. Each tick is an underrun, and shows the newest pose that has come, not the
    first pose held for as long as it lasts."""
    clock = VirtualClock(PTS0_NS)
    sched = PlayoutScheduler(DELAY_NS, out_fps=20)
    ready = {k: PTS0_NS + k * FRAME_NS + DELAY_NS + 80_000_000 for k in range(30)}
    sent = _run(sched, clock, ready, PTS0_NS + 29 * FRAME_NS + DELAY_NS)
    shown = [o.pose.frame for _, o in sent if o.pose is not None]
    assert len(sent) >= 25 and all(o.underrun for _, o in sent[1:])
    assert len(set(shown)) >= 20, f"the avatar froze: it showed only frames {sorted(set(shown))}"
    assert shown == sorted(shown) and all(o.pose.frame <= o.frame for _, o in sent if o.pose is not None)
    assert [o.frame - o.pose.frame for _, o in sent[5:]] == [2] * len(sent[5:])   # 80 ms late: 2 frames


def test_sixty_fps_interpolates_with_one_more_frame_of_delay():
    clock = VirtualClock(PTS0_NS)
    sched = PlayoutScheduler(DELAY_NS, out_fps=60)
    assert sched.total_delay_ns == DELAY_NS + FRAME_NS
    ready = {k: PTS0_NS + k * FRAME_NS + 60_000_000 for k in range(8)}
    sent = _run(sched, clock, ready, PTS0_NS + 7 * FRAME_NS + sched.total_delay_ns)
    outs = [o for _, o in sent]
    assert len(outs) == 3 * 7 + 1
    for actual_ns, o in sent:
        expected = PTS0_NS + round(o.tick * FRAME_NS / 3) + DELAY_NS + FRAME_NS
        assert o.send_ns == expected == actual_ns
        assert not o.underrun
    mid = outs[4]  # u = 4/3: frame 1, a third of the way to frame 2
    assert mid.frame == 1 and mid.phase == pytest.approx(1 / 3) and mid.interpolated
    angle = 2 * np.arctan2(mid.pose.quats[0, 1], mid.pose.quats[0, 3])
    assert angle == pytest.approx(0.1 * (1 + 1 / 3), abs=1e-9)
    assert mid.pose.root_m[0] == pytest.approx(0.01 * (1 + 1 / 3))
    assert np.allclose(np.linalg.norm(mid.pose.quats, axis=1), 1.0)
    assert not outs[3].interpolated and outs[3].pose.frame == 1
    assert sched.stats.interpolated == sum(o.interpolated for o in outs) == 14


def test_thirty_fps_ticks_and_slerp_midpoint_takes_the_short_arc():
    sched = PlayoutScheduler(0, out_fps=30)
    for k in range(4):
        sched.offer(_pose(k))
    outs = sched.poll(PTS0_NS + 3 * FRAME_NS + FRAME_NS)
    u = [round(o.frame + o.phase, 6) for o in outs]
    assert u == [0, round(2 / 3, 6), round(4 / 3, 6), 2, round(8 / 3, 6)]  # u <= 3 is due
    # slerp midpoint between q and -q' (same rotation, opposite sign) is that rotation
    p0 = _pose(0, angle_rad=0.4)
    p1 = _pose(1, angle_rad=0.8)
    p1.quats = -p1.quats
    mid = interpolate_pose(p0, p1, 0.5)
    expected = quat_normalize(np.array([0, np.sin(0.3), 0, np.cos(0.3)]))
    assert np.allclose(np.abs(mid.quats[0] @ expected), 1.0)


def test_drift_corrected_pts_are_followed_not_extrapolated():
    sched = PlayoutScheduler(DELAY_NS, out_fps=20)
    p0 = _pose(0)
    p1 = _pose(1)
    p1.pts_ns += 7  # the capture clock moved frame 1 by 7 ns
    sched.offer(p0)
    assert sched.send_ns_of_tick(1) == PTS0_NS + FRAME_NS + DELAY_NS  # extrapolated
    sched.offer(p1)
    assert sched.next_send_ns() == PTS0_NS + DELAY_NS
    sched.poll(PTS0_NS + DELAY_NS)
    assert sched.next_send_ns() == PTS0_NS + FRAME_NS + 7 + DELAY_NS


def test_nothing_is_sent_before_the_first_pose_and_a_late_poll_catches_up_in_order():
    sched = PlayoutScheduler(DELAY_NS)
    assert sched.next_send_ns() is None and sched.poll(10**18) == []
    for k in range(5):
        sched.offer(_pose(k))
    outs = sched.poll(PTS0_NS + 4 * FRAME_NS + DELAY_NS)
    assert [o.frame for o in outs] == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError):
        PlayoutScheduler(DELAY_NS, out_fps=25)


def test_the_suggested_delay_covers_the_p99_only_when_underruns_were_many():
    from bodyformer.realtime.playout import suggested_delay_ms
    assert suggested_delay_ms(336.3, 150, underruns=262, ticks=314) == 350      # p99 + 10 ms, up to 10
    assert suggested_delay_ms(140.0, 150, underruns=262, ticks=314) is None     # the delay was enough
    assert suggested_delay_ms(336.3, 150, underruns=3, ticks=314) is None       # under 1 %: no advice
    assert suggested_delay_ms(None, 150, underruns=10, ticks=20) is None        # nothing measured
    assert suggested_delay_ms(200.0, 150, underruns=0, ticks=0) is None


def test_at_thirty_fps_the_tick_after_an_odd_last_frame_shows_that_pose_not_an_underrun():
    sched = PlayoutScheduler(0, out_fps=30)
    for k in range(4):                      # frames 0-3: frame 3 gets no tick of its own at 30 fps
        sched.offer(_pose(k))
    sched.end_at(3)
    outs = sched.poll(PTS0_NS + 4 * FRAME_NS + FRAME_NS // 2)   # u <= 10/3 is due
    assert [round(o.frame + o.phase, 6) for o in outs][-2:] == [round(8 / 3, 6), round(10 / 3, 6)]
    last = outs[-1]
    assert last.frame == 3 and last.pose is not None and last.pose.frame == 3
    assert not last.underrun and not last.interpolated
    np.testing.assert_array_equal(last.pose.quats, _pose(3).quats)
    assert sched.stats.underruns == 0


def test_without_an_end_the_tick_after_the_newest_frame_waits_for_the_next_one():
    sched = PlayoutScheduler(0, out_fps=30)
    for k in range(4):
        sched.offer(_pose(k))
    outs = sched.poll(PTS0_NS + 4 * FRAME_NS + FRAME_NS // 2)   # u <= 10/3 is due
    assert outs[-1].frame == 3 and outs[-1].underrun          # frame 4 may still come


def test_while_poses_stay_late_the_schedule_follows_their_drift_corrected_pts():
    """Poses late by more than the delay never enter the in-time table; the schedule of the ticks
    to come is extrapolated from the newest of them, so a capture clock's correction still counts."""
    sched = PlayoutScheduler(DELAY_NS, out_fps=20)
    sched.offer(_pose(0))
    sched.poll(PTS0_NS + 10 * FRAME_NS + DELAY_NS)       # ticks 0-10 went out: frames 1-10 are late
    late = _pose(10)
    late.pts_ns += 3_000_000                              # the capture clock moved it by 3 ms
    sched.offer(late)
    assert sched.next_send_ns() == late.pts_ns + FRAME_NS + DELAY_NS
