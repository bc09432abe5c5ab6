"""Kill a running recipe with SIGKILL at a chosen moment (the crash tests of collection and DAgger rounds)."""

import signal
import subprocess
import time
from collections.abc import Callable

import psutil
import pytest


def kill_when(proc: subprocess.Popen, ready: Callable[[], bool], what: str, timeout: float = 240.0,
              poll: float = 0.02) -> list[psutil.Process]:
    """SIGKILL ``proc`` as soon as ``ready()`` holds; fails the test if ``proc`` ends first (``what`` says what it
    was doing). Returns the processes it had started, for the caller to wait on."""
    deadline = time.time() + timeout
    try:
        while time.time() < deadline:
            if ready():
                break
            if proc.poll() is not None:
                pytest.fail(f"{what} ended before it could be killed: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(poll)
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return children
