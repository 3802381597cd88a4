"""27-band log-mel features at 20 fps, offline and streaming (DESIGN Decision 5).

Recipe (the project's contract, see docs/ARCHITECTURE.md):

- Input: mono audio at 16 kHz. Frame k covers samples [800k, 800k + 800).
- Frame k's analysis window is the ``WINDOW_SAMPLES`` = 1,024 samples that END at the frame's end,
  i.e. samples [800(k+1) - 1024, 800(k+1)), zeros before the start of the clip. Nothing is centred
  and nothing comes from the future, so a frame can be computed the moment its 800 samples are in.
- A clip of N samples has ceil(N / 800) frames; the last partial frame is padded with silence.
- Periodic Hann window, FFT size 2,048 (the 1,024 windowed samples zero-padded), power spectrum
  |X|^2 (no normalisation by the window or FFT length).
- 27 mel bands from 0 to 8,000 Hz on the **HTK mel scale** (mel = 2595 log10(1 + f/700)), triangular
  filters with peak 1 (no area normalisation), evaluated at the FFT bin frequencies.
- log(max(power, 1e-10)), natural log.

Computation is in float64 and the result is float32, so streaming and offline agree to float32
rounding whatever the chunking.
"""

from __future__ import annotations

import numpy as np

from bodyformer.model.speech.audio import SAMPLE_RATE_HZ, SAMPLES_PER_FRAME

N_MELS = 27
WINDOW_SAMPLES = 1024
N_FFT = 2048
HOP_SAMPLES = SAMPLES_PER_FRAME  # 800
F_MIN_HZ = 0.0
F_MAX_HZ = 8000.0
LOG_FLOOR = 1e-10

_HISTORY = WINDOW_SAMPLES - HOP_SAMPLES  # samples of the previous frames each window reaches back


def hz_to_mel(f_hz):
    """HTK mel scale."""
    return 2595.0 * np.log10(1.0 + np.asarray(f_hz, dtype=np.float64) / 700.0)


def mel_to_hz(mel):
    return 700.0 * (10.0 ** (np.asarray(mel, dtype=np.float64) / 2595.0) - 1.0)


def mel_filterbank(n_mels: int = N_MELS, n_fft: int = N_FFT, sr_hz: int = SAMPLE_RATE_HZ,
                   f_min_hz: float = F_MIN_HZ, f_max_hz: float = F_MAX_HZ) -> np.ndarray:
    """(n_mels, n_fft // 2 + 1) triangular filters, peak 1, edges equally spaced in HTK mel."""
    bin_hz = np.arange(n_fft // 2 + 1) * sr_hz / n_fft
    edges_hz = mel_to_hz(np.linspace(hz_to_mel(f_min_hz), hz_to_mel(f_max_hz), n_mels + 2))
    lower, centre, upper = edges_hz[:-2, None], edges_hz[1:-1, None], edges_hz[2:, None]
    rising = (bin_hz[None, :] - lower) / (centre - lower)
    falling = (upper - bin_hz[None, :]) / (upper - centre)
    return np.maximum(0.0, np.minimum(rising, falling))


_FILTERBANK = mel_filterbank()
_HANN = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(WINDOW_SAMPLES) / WINDOW_SAMPLES)


def n_frames_for(n_samples: int) -> int:
    """Frames in a clip of n_samples at 16 kHz: ceil(n / 800)."""
    return -(-int(n_samples) // HOP_SAMPLES)


def _log_mel_of_windows(windows: np.ndarray) -> np.ndarray:
    """(F, 1024) float64 windows -> (F, 27) float32 log-mel."""
    if windows.shape[0] == 0:
        return np.zeros((0, N_MELS), np.float32)
    spectrum = np.fft.rfft(windows * _HANN, n=N_FFT, axis=1)
    power = spectrum.real ** 2 + spectrum.imag ** 2
    mel = power @ _FILTERBANK.T
    return np.log(np.maximum(mel, LOG_FLOOR)).astype(np.float32)


def log_mel(audio_16k: np.ndarray) -> np.ndarray:
    """(ceil(N/800), 27) float32 log-mel of mono 16 kHz audio."""
    audio = np.asarray(audio_16k, dtype=np.float64).reshape(-1)
    n_frames = n_frames_for(audio.size)
    padded = np.zeros(_HISTORY + n_frames * HOP_SAMPLES)
    padded[_HISTORY:_HISTORY + audio.size] = audio
    starts = np.arange(n_frames) * HOP_SAMPLES
    windows = padded[starts[:, None] + np.arange(WINDOW_SAMPLES)[None, :]]
    return _log_mel_of_windows(windows)


class StreamingMel:
    """Log-mel frames from audio pushed in chunks of any size.

    ``push`` returns (n_new_frames, 27): each frame as soon as its 800 samples are in.
    ``flush`` returns the last partial frame padded with silence ((1, 27)), or (0, 27) if the
    samples pushed so far fill whole frames; afterwards the extractor starts a new clip.
    Concatenated, the outputs equal ``log_mel`` of the whole audio.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._buffer = np.zeros(_HISTORY)  # history of the previous window, then pending samples
        self.frames_emitted = 0

    def push(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64).reshape(-1)
        buffer = np.concatenate([self._buffer, chunk]) if chunk.size else self._buffer
        n_new = (buffer.size - _HISTORY) // HOP_SAMPLES
        if n_new == 0:
            self._buffer = buffer
            return np.zeros((0, N_MELS), np.float32)
        starts = np.arange(n_new) * HOP_SAMPLES
        windows = buffer[starts[:, None] + np.arange(WINDOW_SAMPLES)[None, :]]
        self._buffer = buffer[n_new * HOP_SAMPLES:].copy()
        self.frames_emitted += n_new
        return _log_mel_of_windows(windows)

    def frames_pending(self) -> int:
        """How many frames `flush` would give now (the padded last partial frame: 0 or 1)."""
        return int(self._buffer.size - _HISTORY > 0)

    def flush(self) -> np.ndarray:
        pending = self._buffer.size - _HISTORY
        if pending <= 0:
            self.reset()
            return np.zeros((0, N_MELS), np.float32)
        window = np.zeros(WINDOW_SAMPLES)
        window[: self._buffer.size] = self._buffer
        out = _log_mel_of_windows(window[None, :])
        self.reset()
        return out
