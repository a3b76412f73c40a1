"""Live-area fixtures: loopback UDP receivers, short WAVs and a PulseAudio null sink.

``udp_receiver`` binds 127.0.0.1 on a free port and collects (arrival time, datagram)
pairs on a thread. ``pulse_null_sink`` starts a private PulseAudio daemon with a null
sink ``vmic`` (DESIGN section 5), yields its environment (``PULSE_SOURCE=vmic.monitor``)
and always stops the daemon by its pid; it skips cleanly where pulseaudio, paplay or
PortAudio are missing.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest


class UdpReceiver:
    """Collects datagrams sent to ``127.0.0.1:port``."""

    def __init__(self, port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.packets: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            self.packets.append((time.monotonic(), data))

    def wait_for(self, n: int, timeout: float = 2.0) -> list[bytes]:
        """Wait until ``n`` datagrams arrived (or timeout); returns all datagrams."""
        end = time.monotonic() + timeout
        while len(self.packets) < n and time.monotonic() < end:
            time.sleep(0.005)
        return [p for _, p in self.packets]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()


@pytest.fixture
def udp_receiver():
    """A running loopback UDP receiver (closed after the test)."""
    r = UdpReceiver()
    yield r
    r.close()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 with no listener (bound then released)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def write_test_wav(path: Path, seconds: float, sr: int = 48000, channels: int = 1,
                   seed: int = 0) -> Path:
    """A deterministic speech-like WAV: 180 Hz harmonics in syllable bursts, quiet gaps."""
    import soundfile as sf

    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * sr)) / sr
    voice = sum(np.sin(2 * np.pi * 180 * k * t) / k for k in range(1, 6))
    env = (np.sin(2 * np.pi * 3.0 * t) > 0.2).astype(np.float64)
    x = 0.2 * voice * env + 0.001 * rng.standard_normal(len(t))
    data = np.repeat(x[:, None], channels, axis=1) if channels > 1 else x
    sf.write(str(path), data.astype(np.float32), sr, subtype="PCM_16")
    return path


@pytest.fixture
def live_wav(tmp_path) -> Path:
    """A 2 s mono 48 kHz speech-like WAV."""
    return write_test_wav(tmp_path / "live.wav", 2.0)


class PulseServer:
    """A private PulseAudio daemon with a null sink ``vmic`` (DESIGN section 5)."""

    def __init__(self, root: Path):
        self.exe = shutil.which("pulseaudio")
        runtime = root / "pulse-runtime"
        runtime.mkdir(exist_ok=True)
        self.socket = runtime / "native"
        self.env = dict(os.environ)
        self.env.update({"PULSE_RUNTIME_PATH": str(runtime), "XDG_RUNTIME_DIR": str(runtime),
                         "PULSE_STATE_PATH": str(runtime / "state"), "HOME": str(root),
                         "PULSE_SOURCE": "vmic.monitor", "PULSE_SINK": "vmic"})
        self.proc: subprocess.Popen | None = None

    def start(self) -> bool:
        """Start the daemon; False (with :attr:`why`) if it did not come up in 10 s."""
        cmd = [self.exe, "--daemonize=no", "--exit-idle-time=-1", "--system=false",
               "--disallow-exit", "-n", "--use-pid-file=no",
               "--load=module-null-sink sink_name=vmic",
               "--load=module-native-protocol-unix", "--load=module-always-sink"]
        self.proc = subprocess.Popen(cmd, env=self.env, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        end = time.monotonic() + 10
        while not self.socket.exists() and self.proc.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        if self.socket.exists():
            time.sleep(0.2)  # modules finish loading just after the socket appears
            return True
        err = self.proc.stderr.read().decode(errors="replace")[-300:] if self.proc.poll() is not None else ""
        self.why = err.strip() or "timeout"
        self.stop()
        return False

    def stop(self) -> None:
        """Stop the daemon by its pid (idempotent)."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        if self.socket.exists():
            self.socket.unlink()

    def play(self, wav: Path) -> subprocess.Popen:
        """Play a file into the null sink (returns the paplay process)."""
        return subprocess.Popen([shutil.which("paplay"), "-d", "vmic", str(wav)], env=self.env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture
def pulse_null_sink(tmp_path):
    """A running :class:`PulseServer`; skips when pulseaudio/paplay/PortAudio are missing.

    The daemon is always stopped by its pid afterwards.
    """
    if not shutil.which("pulseaudio") or not shutil.which("paplay"):
        pytest.skip("needs pulseaudio and paplay (Debian: pulseaudio pulseaudio-utils)")
    try:
        import sounddevice  # noqa: F401
    except (ImportError, OSError):
        pytest.skip("needs PortAudio (libportaudio2) and sounddevice")
    server = PulseServer(tmp_path)
    try:
        if not server.start():
            pytest.skip(f"pulseaudio did not start: {server.why}")
        yield server
    finally:
        server.stop()
