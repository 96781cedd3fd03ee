"""``Service.run`` (what ``mocapd run`` serves in) sleeps in the main thread until a
SIGINT/SIGTERM or the loop's end wakes it: it does not wake on a timer while the daemon
runs (it woke 20 times a second before), and still stops at once on a signal, also one
the kernel hands to another thread, and returns 1 when the loop fails.

Each case is a child process whose main thread runs the daemon, as ``mocapd run``'s
does; its voluntary context switches (Linux's ``/proc``) are counted while the daemon
publishes 30 postures.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir(),
                                reason="counts context switches in Linux's /proc")

TESTS = Path(__file__).resolve().parents[1]

_CHILD = textwrap.dedent("""
    import os, signal, sys, threading, time
    sys.path.insert(0, sys.argv[2])
    from support.moving_clip import moving_clip_config
    from mocapd.daemon.config import parse_config
    from mocapd.daemon.service import Service

    how = sys.argv[1]
    main = threading.get_native_id()

    def switches():
        with open(f"/proc/self/task/{main}/status") as status:
            for line in status:
                if line.startswith("voluntary_ctxt_switches:"):
                    return int(line.split()[1])
        raise RuntimeError("no voluntary_ctxt_switches")

    class Failing:
        def __bool__(self):
            raise RuntimeError("the loop's check failed")

    def on_ready(service):
        def then():
            stats = service.loop.stats
            end = time.monotonic() + 60.0
            while stats.evaluations < 5 and time.monotonic() < end:
                time.sleep(0.01)
            before, first = switches(), stats.evaluations
            while stats.evaluations < first + 30 and time.monotonic() < end:
                time.sleep(0.01)
            print(stats.evaluations - first, switches() - before, flush=True)
            if how == "process":
                os.kill(os.getpid(), signal.SIGTERM)
            elif how == "loop-thread":
                signal.pthread_kill(service._thread.ident, signal.SIGTERM)
            else:
                service.loop._stop = Failing()
        threading.Thread(target=then, daemon=True).start()

    code = Service(parse_config(moving_clip_config())).run(on_ready)
    print("exit", code, flush=True)
    """)


def _run(how: str) -> tuple[int, int, str]:
    done = subprocess.run([sys.executable, "-c", _CHILD, how, str(TESTS)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    window, woke = done.stdout.splitlines()[0].split()
    return int(window), int(woke), done.stdout.splitlines()[-1]


@pytest.mark.parametrize("how", ["process", "loop-thread"])
def test_the_main_thread_sleeps_until_a_signal_stops_the_daemon(how):
    # "loop-thread": the signal goes to the loop's thread, not to the main one: the
    # handler still runs at once (its wake-up descriptor wakes the main thread)
    window, woke, last = _run(how)
    assert window >= 30
    assert woke <= 2  # 30 postures at 60 Hz: 10 wake-ups with the old 50 ms waits
    assert last == "exit 0"


def test_the_main_thread_wakes_when_the_loop_fails():
    window, _, last = _run("fail")
    assert window >= 30
    assert last == "exit 1"
