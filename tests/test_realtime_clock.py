"""Clocks: the virtual clock, and capture timestamps disciplined against sound-card drift."""
import numpy as np
import pytest

from bodyformer.realtime.clock import CaptureClock, MonotonicClock, SampleTimeline, VirtualClock


def test_virtual_clock_moves_only_when_told():
    clock = VirtualClock(start_ns=1000)
    assert clock.now_ns() == 1000
    clock.sleep_until_ns(500)  # in the past: no change
    assert clock.now_ns() == 1000
    clock.sleep_until_ns(5000)
    assert clock.now_ns() == 5000
    assert clock.advance_ns(10) == 5010
    with pytest.raises(ValueError):
        clock.set_ns(0)


def test_monotonic_clock_is_monotone():
    clock = MonotonicClock()
    a = clock.now_ns()
    clock.sleep_until_ns(a + 1_000_000)
    assert clock.now_ns() >= a + 1_000_000


def _simulate(ppm, seconds, seed=0, sr=16000, chunk=320, latency_ns=3_000_000):
    """Callback times of a card whose sample clock runs `ppm` off, with one-sided jitter."""
    rng = np.random.default_rng(seed)
    n_chunks = int(seconds * sr / chunk)
    period_true_ns = 1e9 / sr * (1 + ppm * 1e-6)
    t0_ns = 5_000_000_000_000
    n_end = np.arange(1, n_chunks + 1) * chunk
    jitter_ns = rng.uniform(0, 4e6, n_chunks)
    stalls = rng.random(n_chunks) < 0.002
    jitter_ns[stalls] += 30e6  # the occasional scheduling stall
    callback_ns = t0_ns + n_end * period_true_ns + latency_ns + jitter_ns
    # a stalled callback delays the ones queued behind it: callbacks never overtake
    callback_ns = np.maximum.accumulate(callback_ns).astype(np.int64)
    true_first_ns = t0_ns + (n_end - chunk) * period_true_ns
    return callback_ns, true_first_ns


@pytest.mark.parametrize("ppm", [50.0, -50.0])
def test_capture_clock_tracks_drift_for_an_hour(ppm):
    callback_ns, true_first_ns = _simulate(ppm, seconds=3600, seed=1 if ppm > 0 else 2)
    cc = CaptureClock(16000, latency_ns=3_000_000)
    stamps = np.array([cc.stamp(320, int(t)) for t in callback_ns], dtype=np.int64)
    err_ms = (stamps - true_first_ns) / 1e6
    settled = err_ms[int(10 * 16000 / 320):]
    # the bound stated in CaptureClock's docstring
    assert np.max(np.abs(settled)) < 0.5, np.max(np.abs(settled))
    # monotone, and chunk spacing never jumps: within 500 ppm of 20 ms after warm-up
    steps = np.diff(stamps)
    assert np.all(steps > 0)
    assert np.all(np.abs(steps[int(5 * 16000 / 320):] - 20e6) <= 20e6 * 500e-6 + 2)
    assert abs(cc.rate_error_ppm - ppm) < 2.0
    # uncorrected, the nominal rate would be far off by the end
    naive_ms = (true_first_ns[0] + np.arange(len(stamps)) * 20e6 - true_first_ns) / 1e6
    assert abs(naive_ms[-1]) > 150


def test_capture_clock_fractional_indices_for_resampled_streams():
    cc = CaptureClock(48000)
    for i in range(1, 200):
        cc.observe(i * 960, 1_000_000_000 + i * 20_000_000)
    t_a = cc.time_of(48000.0)
    t_b = cc.time_of(48000.0 + 3.0)  # 16 kHz output sample one step later
    assert t_b - t_a == pytest.approx(62_500, abs=2)
    with pytest.raises(ValueError):
        cc.time_of(10.0)


def test_after_lost_samples_a_resync_catches_the_clock_up_in_seconds_not_minutes():
    """The driver loses 100 ms of input at 20 s (an overflow): from then every sample was captured
    100 ms later than its count says. Told at the overflow's callback, the clock is within 1 ms
    again 5 s later; untold, its 500 ppm slew would still be ~97 ms early then."""
    callback_ns, true_first_ns = _simulate(0.0, seconds=40, seed=3)
    lost_at = int(20 * 16000 / 320)
    callback_ns[lost_at:] += 100_000_000
    true_first_ns[lost_at:] += 100_000_000
    settled = lost_at + int(5 * 16000 / 320)

    def stamps(resync):
        cc = CaptureClock(16000, latency_ns=3_000_000)
        out = []
        for i, t in enumerate(callback_ns):
            if resync and i == lost_at:
                cc.resync(cc.n_observed)
            out.append(cc.stamp(320, int(t)))
        return np.array(out, dtype=np.int64)

    told_ns, untold_ns = stamps(True), stamps(False)
    told, untold = (told_ns - true_first_ns) / 1e6, (untold_ns - true_first_ns) / 1e6
    assert np.max(np.abs(told[settled:])) < 1.0, np.max(np.abs(told[settled:]))
    assert np.min(np.abs(untold[settled:settled + 50])) > 80       # what the overflow did before
    assert np.all(np.diff(told_ns) > 0)                             # still monotone


def test_the_microphone_reader_resyncs_its_clock_at_the_overflows_callback():
    """sources.observe_callbacks, the MicSource reader's timing step: callback records in rings, an
    overflow at callback 1000 of 2000 (100 ms lost before it). The clock it feeds reads the samples
    after the loss 100 ms later; fed without the overflow it would not have moved yet."""
    from bodyformer.realtime.sources import observe_callbacks

    callback_ns, true_first_ns = _simulate(0.0, seconds=40, seed=4)
    lost_at = 1000
    callback_ns[lost_at:] += 100_000_000
    true_first_ns[lost_at:] += 100_000_000
    n_end = np.arange(1, callback_ns.size + 1) * 320

    check = lost_at + 256                                    # 5 s after the loss
    late, truth = int(n_end[check]) - 320, true_first_ns[check]

    def clock_after(overflow):
        cc = CaptureClock(16000, latency_ns=3_000_000)
        times_n, times_ns = np.zeros(64, np.int64), np.zeros(64, np.int64)
        for first in range(0, check, 16):                  # the reader wakes every 16 callbacks
            end = first + 16
            times_n[np.arange(first, end) % 64] = n_end[first:end]
            times_ns[np.arange(first, end) % 64] = callback_ns[first:end]
            seen = overflow if overflow is not None and first <= overflow[0] < end else None
            observe_callbacks(cc, times_n, times_ns, first, end, seen)
            cc.time_of(float(n_end[first]) - 320)           # the reader stamps its chunks as it goes
        return cc

    told = clock_after((lost_at, int(n_end[lost_at - 1])))
    untold = clock_after(None)
    assert abs(told.time_of(late) - truth) < 1_000_000
    assert abs(untold.time_of(late) - truth) > 80_000_000


def test_the_sample_timeline_maps_both_ways_through_a_jump_and_a_drifting_card():
    """20 ms chunks from a card 50 ppm fast, and an overflow at 10 s that lost 100 ms (the capture
    times jump, the stream's sample index runs on): a capture time goes back to its own sample."""
    def capture_ns(sample):
        return 10 ** 12 + int(sample * 1e9 / 16000 / (1 + 50e-6)) + (100_000_000 if sample >= 160_000 else 0)

    timeline = SampleTimeline(keep_chunks=10 ** 6)
    for first in range(0, 3600 * 16000, 320):
        timeline.add(first, capture_ns(first))
    for sample in (0, 3200.5, 159_999, 160_000, 160_170, 60 * 16000, 3599 * 16000 + 17):
        assert timeline.to_sample(timeline.to_ns(sample)) == pytest.approx(sample, abs=0.01)
        assert timeline.to_sample(capture_ns(int(sample))) == pytest.approx(int(sample), abs=1)
    # a time inside the 100 ms the clock jumped over is the first sample after the jump
    assert timeline.to_sample(capture_ns(159_680) + 50_000_000) == 160_000
    # before the first chunk: the first sample, extrapolated back
    assert timeline.to_sample(capture_ns(0) - 1_000_000) == pytest.approx(-16, abs=0.01)
    assert SampleTimeline().to_sample(5) == 0.0 and SampleTimeline().to_ns(5) == 0
