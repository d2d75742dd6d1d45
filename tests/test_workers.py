"""Worker pools end with their parent, even when it is killed without a clean shutdown."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from wtfg.workers import process_pool

PARENT = """\
import os, signal
from wtfg.workers import process_pool

if __name__ == "__main__":
    pool = process_pool(2)
    list(pool.map(abs, range(4)))  # the workers are up
    print(" ".join(str(p.pid) for p in pool._processes.values()), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # no shutdown: what a killed trainer leaves behind
"""


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (an exited one awaiting its reaper counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path: Path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in proc.stdout.readline().split()]
    proc.wait(timeout=60)
    assert len(workers) == 2
    deadline = time.time() + 15
    while time.time() < deadline and any(_running(p) for p in workers):
        time.sleep(0.2)
    assert not any(_running(p) for p in workers), f"workers {workers} outlived their killed parent"


def test_a_pool_needs_a_worker():
    with pytest.raises(ValueError, match="at least 1"):
        process_pool(0)
