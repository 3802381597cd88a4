"""The microphone disappears mid-stream (the PulseAudio server of the virtual microphone is killed).

What sounddevice/PortAudio does then (seen here): the ALSA "pulse" device's poll fails, PortAudio
ends the stream by itself (`finished_callback` runs, `stream.active` turns False) and no callback
comes any more. MicSource notices (stream ended, or more than 1 s without a callback once audio
flowed) and raises MicrophoneLost; `bodyformer live` then says one sentence, keeps the recording and
the log valid, and exits 2. With --reconnect it feeds silence (the avatar idles), retries every
second, and resumes when the microphone is back.
"""
from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bodyformer.model.errors import FormatError
from bodyformer.model.motion.bvh import read_bvh
from bodyformer.model.speech.audio import read_wav, write_wav
from conftest_pulse import pulse_audio  # noqa: F401  (the fixture)

BIN = Path(sys.executable).parent / "bodyformer"


def start_pulse_again(pa) -> None:
    """The same virtual microphone as conftest_pulse's fixture, started again in its runtime dir."""
    for _ in range(20):                 # a daemon still exiting makes --daemonize fail: try again
        started = subprocess.run(["pulseaudio", "--daemonize=yes", "--exit-idle-time=-1", "-n",
                                  "--load=module-native-protocol-unix", "--load=module-null-sink sink_name=vsink",
                                  "--load=module-remap-source source_name=vmic master=vsink.monitor"],
                                 env=pa.env, capture_output=True, text=True, timeout=30)
        if started.returncode == 0:
            break
        time.sleep(0.25)
    for _ in range(100):
        if subprocess.run(["pactl", "info"], env=pa.env, capture_output=True, timeout=10).returncode == 0:
            break
        time.sleep(0.1)
    pa.run("pactl", "set-default-source", "vmic")
    pa.run("pactl", "set-default-sink", "vsink")


def kill_pulse(pa) -> None:
    """Stop the daemon and wait (bounded) until it is gone, so a restart does not meet the old one."""
    subprocess.run(["pulseaudio", "--kill"], env=pa.env, capture_output=True, timeout=30)
    for _ in range(100):
        if subprocess.run(["pulseaudio", "--check"], env=pa.env, capture_output=True, timeout=10).returncode != 0:
            return
        time.sleep(0.1)


class StderrLines:
    """The stderr of a process, line by line, on a thread (so waits are bounded)."""

    def __init__(self, proc):
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc):
        for line in proc.stderr:
            self.lines.append(line)
            self._q.put(line)

    def wait_for(self, needle: str, timeout_s: float = 90.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if needle in line:
                return line
        raise AssertionError(f"{needle!r} never appeared on stderr: {''.join(self.lines)[-2000:]}")


def counted_frames(path: Path) -> int:
    try:
        return read_bvh(path).num_frames
    except FormatError:
        return 0


def wait_frames(path: Path, n: int, proc, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while counted_frames(path) < n:
        assert proc.poll() is None, "bodyformer live ended early"
        assert time.monotonic() < deadline, f"fewer than {n} frames were recorded"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def speech(tiny_dataset, tmp_path_factory):
    audio, sr = read_wav(tiny_dataset / "wav" / "clip01.wav")
    path = tmp_path_factory.mktemp("mic") / "two.wav"
    write_wav(path, audio[: 2 * sr], sr)
    return path


def _live(pa, ckpt, tmp_path, *extra):
    return subprocess.Popen([str(BIN), "live", "--input", "mic", "--device", "pulse", "--checkpoint", str(ckpt),
                             "--asr", "none", "--no-ws", "--no-vmc", "--record", str(tmp_path / "mic.bvh"),
                             "--log", str(tmp_path / "mic.jsonl"), "--summary-json", str(tmp_path / "s.json"),
                             *extra],
                            env=pa.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_lost_microphone_ends_in_one_sentence_and_keeps_the_recording(pulse_audio, tiny_checkpoint,
                                                                       speech, tmp_path):
    proc = _live(pulse_audio, tiny_checkpoint, tmp_path)
    err = StderrLines(proc)
    try:
        err.wait_for("listening to microphone")
        pulse_audio.play(speech)
        wait_frames(tmp_path / "mic.bvh", 20, proc)
        kill_pulse(pulse_audio)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.2)
    text = "".join(err.lines)
    assert proc.returncode == 2, text
    ours = [line for line in err.lines if line.startswith("bodyformer: error:")]
    assert len(ours) == 1 and "stopped delivering audio" in ours[0] and "--reconnect" in ours[0], text
    assert "Traceback" not in text
    rec = read_bvh(tmp_path / "mic.bvh")          # closed cleanly: every frame made is there
    assert rec.num_frames >= 20
    log = [json.loads(line) for line in (tmp_path / "mic.jsonl").read_text().splitlines()]
    assert log and [r["frame"] for r in log] == list(range(len(log)))
    assert len(log) <= rec.num_frames


def test_with_reconnect_the_engine_waits_for_the_microphone_and_resumes(pulse_audio, tiny_checkpoint,
                                                                       speech, tmp_path):
    # No --duration-s: the silence fed while the microphone is away counts as audio, so a fixed
    # duration could run out while a slow machine is still restarting PulseAudio. SIGTERM ends the
    # run instead, once frames made after the resume are on disk (it stops like the end of input).
    proc = _live(pulse_audio, tiny_checkpoint, tmp_path, "--reconnect")
    err = StderrLines(proc)
    try:
        err.wait_for("listening to microphone")
        pulse_audio.play(speech)
        wait_frames(tmp_path / "mic.bvh", 20, proc)
        kill_pulse(pulse_audio)
        err.wait_for("waiting for it to come back")
        before = counted_frames(tmp_path / "mic.bvh")
        wait_frames(tmp_path / "mic.bvh", before + 20, proc)     # silence keeps the avatar going
        start_pulse_again(pulse_audio)
        err.wait_for("is back; resuming")
        resumed = counted_frames(tmp_path / "mic.bvh")
        pulse_audio.play(speech)
        wait_frames(tmp_path / "mic.bvh", resumed + 40, proc)    # the microphone feeds the engine again
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.2)
    text = "".join(err.lines)
    assert proc.returncode == 0, text
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["mic_losses"] == 1 and summary["frames"] >= resumed + 40, summary
    assert read_bvh(tmp_path / "mic.bvh").num_frames == summary["frames"]
