"""bench asr's own pieces: its audio conditions, word alignment, and the virtual real-time pacing."""
import numpy as np
import pytest

from bodyformer.realtime.asr import WordEvent
from bodyformer.model.errors import UserError
from bodyformer.realtime.bench_asr import CONDITIONS, SimClock, align_words, condition_audio, simulate

SR = 16000


def test_conditions_come_from_the_augmentation_module_and_unknown_ones_are_user_errors():
    audio = (0.1 * np.random.default_rng(0).standard_normal(SR)).astype(np.float32)
    assert condition_audio(audio, "clean") is not None
    for name in CONDITIONS:
        out = condition_audio(audio, name, seed=3)
        assert out.shape == audio.shape and out.dtype == np.float32
        assert np.array_equal(out, condition_audio(audio, name, seed=3))
    assert not np.allclose(condition_audio(audio, "noise10"), audio)
    with pytest.raises(UserError, match="unknown condition"):
        condition_audio(audio, "underwater")


def test_word_alignment_counts_errors_and_pairs_equal_words():
    errors, pairs = align_words("the cat sat on the mat".split(), "the bat sat on mat today".split())
    assert errors == 3  # cat->bat, 'the' deleted, 'today' inserted
    assert pairs == [(0, 0), (2, 2), (3, 3), (5, 4)]
    assert align_words([], ["x"]) == (1, [])
    assert align_words(["x"], []) == (1, [])


class _Slow:
    """Takes 'compute' CPU on every 10th chunk and emits one word for the chunk's audio."""
    name = "slow"

    def __init__(self, clock):
        self.clock = clock
        self.n = 0

    def feed(self, audio, capture_ns):
        self.n += 1
        if self.n % 10:
            return []
        end = capture_ns + len(audio) * 1_000_000_000 // SR
        x = 0.0
        for i in range(200_000):  # burn a little CPU, so the clock moves
            x += i
        return [WordEvent("w", capture_ns, end, True, self.clock.now_ns())]

    def flush(self):
        return []


def test_simulated_emission_is_after_the_audio_arrived_and_includes_compute():
    clock = SimClock()
    audio = np.zeros(3 * SR, np.float32)
    events, busy_ns, cpu_ns, dropped = simulate(_Slow(clock), clock, audio, 10**12, 0)
    assert len(events) == 8 and dropped == 0  # 3 s + 1 s of tail silence in 50 ms chunks: 80 chunks
    for e in events:
        assert e.emitted_ns > e.end_ns  # a chunk is processed only once it has all arrived
    assert cpu_ns > 0 and busy_ns >= 10**12 + 4 * 10**9


def test_clips_cuts_the_split_and_a_count_below_one_is_a_user_error(tmp_path, capsys):
    import json

    from bodyformer.realtime.bench_asr import split_clips
    from bodyformer.realtime.cli import main

    clips = [{"name": f"c{i}", "split": "test" if i % 2 else "train"} for i in range(6)]
    (tmp_path / "manifest.json").write_text(json.dumps({"clips": clips}))
    assert split_clips(tmp_path, "test") == ["c1", "c3", "c5"]
    assert split_clips(tmp_path, "test", 2) == ["c1", "c3"]
    for bad in (0, -1):
        with pytest.raises(UserError, match="--clips must be at least 1"):
            split_clips(tmp_path, "test", bad)
    # the command says so in one line and exits 2 (it once ran every clip for --clips 0)
    assert main(["bench", "asr", "--data", str(tmp_path), "--clips", "0", "--no-semantics"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and "--clips must be at least 1" in err
