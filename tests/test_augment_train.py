"""train --augment: the mel columns of a crop change, deterministically; words, modes and poses do not."""
import numpy as np

from bodyformer.model.speech.mel import log_mel
from bodyformer.model.data.cache import TrainingData
from bodyformer.model.data.crops import crop_dataset


def _data():
    rng = np.random.default_rng(0)
    clips = []
    for k in range(3):
        t = np.arange(16000 * 10) / 16000
        audio = 0.1 * np.sin(2 * np.pi * (150 + 20 * k) * t) * ((t % 1.0) < 0.6) + 1e-4 * rng.standard_normal(t.size)
        mel = log_mel(audio)
        T = len(mel)
        speech = np.concatenate([mel, rng.standard_normal((T, 32)).astype(np.float32)], axis=1)
        clips.append({"name": f"c{k}", "speech": speech, "modes": np.ones(T, np.int64),
                      "tprime": np.minimum(np.arange(T), 200), "pose": rng.standard_normal((T, 9)).astype(np.float32),
                      "has_speech": True, "has_pose": True})
    return TrainingData(clips, np.zeros(9), np.ones(9), np.zeros(59), np.ones(59))


def test_augmented_crops_differ_in_the_mel_only_and_repeat_for_a_seed():
    data = _data()
    plain = crop_dataset(data, data.clips, 80, seed=3)
    aug = crop_dataset(data, data.clips, 80, seed=3, augment=1.0)
    again = crop_dataset(data, data.clips, 80, seed=3, augment=1.0)
    changed = 0
    for i in range(len(plain)):
        a, b, c = plain[i], aug[i], again[i]
        assert np.array_equal(b["speech"], c["speech"])
        assert np.array_equal(a["speech"][:, 27:], b["speech"][:, 27:])
        for key in ("pose", "prev_pose", "modes", "tprime", "valid"):
            assert np.array_equal(a[key], b[key])
        changed += not np.allclose(a["speech"][:, :27], b["speech"][:, :27])
        assert np.isfinite(b["speech"]).all()
    assert changed >= len(plain) * 0.6      # most draws switch at least one step on
    aug.set_epoch(1)
    assert any(not np.array_equal(aug[i]["speech"], again[i]["speech"]) for i in range(len(aug)))
