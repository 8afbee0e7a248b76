"""A simulator that ends without ``close()`` exits, service up or killed, and its sessions are released.

Each case runs a small script in a child process that opens a session,
steps it and ends without closing anything. Issue 15 item 5: the process
used to hang for ever in ``threading._shutdown`` (a Zenoh callback thread of
the session's liveliness subscriber was not a daemon). Every wait is bounded
(the bounds are generous: the tests assert behaviour, never timings).
"""

from __future__ import annotations

import signal
import subprocess
import textwrap

import pytest

from aerorom_client import connect

from .service_helpers import PY, ROOT, ServiceProcess, wait_until

pytestmark = pytest.mark.slow

EXIT_BOUND = 20.0  # s: only a bound on the wait, far above the few tenths of a second an exit takes

# argv: endpoint, ROM id. Prints "stepped <sid>", then (with a third argument) waits for a line on stdin.
SYNC = """
import sys
from aerorom_client import connect
service = connect(sys.argv[1], timeout=10)
session = service.open(sys.argv[2])
r = session.step(q=[1.0, 0.0, 0.0], mach=8.0)
assert r.seq == 1
print("stepped", session.id, flush=True)
if len(sys.argv) > 3:
    sys.stdin.readline()
"""

SYNC_RPC_AND_RUN = """
import sys
from aerorom_client import connect
service = connect(sys.argv[1], timeout=10)
a = service.open(sys.argv[2], rpc=True)
b = service.open(sys.argv[2])
a.step(q=[1.0, 0.0, 0.0], mach=8.0)
b.run({"q": [[1.0, 0.0, 0.0]] * 20, "mach": 8.0})
print("stepped", a.id, b.id, flush=True)
if len(sys.argv) > 3:
    sys.stdin.readline()
"""

AIO = """
import asyncio, sys
from aerorom_client import aio

async def main():
    service = await aio.connect(sys.argv[1], timeout=10)
    session = await service.open(sys.argv[2])
    r = await session.step(q=[1.0, 0.0, 0.0], mach=8.0)
    assert r.seq == 1
    await session.run({"q": [[1.0, 0.0, 0.0]] * 10, "mach": 8.0})
    print("stepped", session.id, flush=True)

asyncio.run(main())
if len(sys.argv) > 3:
    sys.stdin.readline()
"""

# a daemon thread of the simulator still stepping (or blocked waiting for a reply) when the main thread ends
DAEMON_STEPPING = """
import sys, threading, time
from aerorom_client import connect
service = connect(sys.argv[1], timeout=10)
session = service.open(sys.argv[2])
session.step(q=[1.0, 0.0, 0.0], mach=8.0)

def loop():
    try:
        while True:
            session.step(q=[1.0, 0.0, 0.0], mach=8.0)
    except Exception:
        pass

threading.Thread(target=loop, daemon=True).start()
time.sleep(0.3)
print("stepped", session.id, flush=True)
if len(sys.argv) > 3:
    sys.stdin.readline()
"""

SCRIPTS = {"sync": SYNC, "sync-rpc-and-run": SYNC_RPC_AND_RUN, "aio": AIO, "daemon-thread-stepping": DAEMON_STEPPING}


def _child(script: str, endpoint: str, rom: str, wait_stdin: bool) -> subprocess.Popen:
    args = [PY, "-c", textwrap.dedent(script), endpoint, rom] + (["wait"] if wait_stdin else [])
    return subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)


def _finish(child: subprocess.Popen, stdin: str = "") -> tuple[int, str, str]:
    try:
        out, err = child.communicate(stdin, timeout=EXIT_BOUND)
    except subprocess.TimeoutExpired:
        child.kill()
        out, err = child.communicate(timeout=10)
        pytest.fail(f"the client process did not exit within {EXIT_BOUND} s\nstdout: {out}\nstderr: {err[-3000:]}")
    return child.returncode, out, err


def _sessions(endpoint: str) -> int:
    with connect(endpoint, timeout=10) as service:
        return sum(cat["sessions"] for cat in service.instances().values())


@pytest.mark.parametrize("kind", sorted(SCRIPTS))
def test_a_client_that_never_closes_exits_and_the_service_releases_its_sessions(served_rom_file, hypersonic_small,
                                                                                kind):
    rom = hypersonic_small[0].name
    with ServiceProcess([served_rom_file], extra=["--max-sessions", "2"]) as svc:
        child = _child(SCRIPTS[kind], svc.endpoint, rom, wait_stdin=False)
        code, out, err = _finish(child)
        assert code == 0, err[-3000:]
        assert out.startswith("stepped "), (out, err[-3000:])
        sids = out.split()[1:]
        # released on the service: none left, and the quota of 2 can be filled again at once
        wait_until(lambda: _sessions(svc.endpoint) == 0, timeout=20, what="the service releasing the sessions")
        with connect(svc.endpoint, timeout=10) as service:
            again = [service.open(rom), service.open(rom)]
            assert again[1].step(q=[1.0, 0.0, 0.0], mach=8.0).seq == 1
        for sid in sids:
            wait_until(lambda: f"closed session {sid}" in svc.log(), timeout=10, what=f"session {sid} closed")


@pytest.mark.parametrize("kind", sorted(SCRIPTS))
def test_a_client_that_never_closes_exits_after_the_service_was_killed(served_rom_file, hypersonic_small, kind):
    rom = hypersonic_small[0].name
    svc = ServiceProcess([served_rom_file])
    try:
        child = _child(SCRIPTS[kind], svc.endpoint, rom, wait_stdin=True)
        line = child.stdout.readline()  # bounded: the child's connect and step time out after 10 s each
        assert line.startswith("stepped "), (line, child.poll())
        svc.signal(signal.SIGKILL)
        svc.proc.wait(timeout=10)
        code, out, err = _finish(child, "go\n")
        assert code == 0, err[-3000:]
    finally:
        svc.stop()
