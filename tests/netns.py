"""Network namespaces as hosts, for tests/test_across_hosts.py.

:class:`Topology` makes one namespace per "host" and a router namespace
holding a bridge: each host gets a veth pair (``eth0`` in the host, ``v-<host>``
on the bridge), addresses from 198.18.0.0/24 (RFC 2544's benchmarking range),
``lo`` up, IPv6 off. Nothing is created in the caller's namespace (the veths
are made directly inside their namespaces), and :meth:`Topology.close` kills
every process it started (process groups: SIGTERM, then SIGKILL) and deletes
every namespace, whatever happened before.

Two programs run inside the namespaces (``python -m tests.netns ...``, cwd the
repository root):

* ``client``: an ``aerorom_client`` driver on stdin/stdout JSON lines
  (open, step, reopen, close), reporting every served float as ``float.hex``
  and every step's round trip in microseconds;
* ``delay``: a delay line on a device's egress, for kernels without
  ``sch_netem``: ``tc`` (clsact + u32 + mirred) redirects every frame the
  device sends to a tap device; this program (at real-time priority, asleep
  in ``select`` between frames) reads them, holds each for the delay and
  transmits it on the device through a packet socket that bypasses the qdisc
  layer (so it is not redirected again). The same effect on the wire as
  ``tc qdisc add dev DEV root netem delay D``, plus about 0.1 ms per frame.
"""

from __future__ import annotations

import argparse
import collections
import fcntl
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NET = "198.18.0"  # inside namespaces made here only
ROUTER_ADDR = f"{NET}.1"
CMD_TIMEOUT = 30.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=CMD_TIMEOUT, check=check)


def namespaces_unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"arprobe-{uuid.uuid4().hex[:8]}"
    try:
        p = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"cannot run ip netns add: {e}"
    if p.returncode != 0:
        return f"ip netns add failed: {p.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class NsProcess:
    """A process in a namespace, in its own process group, stdout/stderr collected by line readers."""

    def __init__(self, ns: str, cmd: list[str], *, stdin: bool = False, env: dict | None = None):
        from tools.service_process import LineReader

        self.ns, self.cmd = ns, cmd
        self.p = subprocess.Popen(["ip", "netns", "exec", ns, *cmd], cwd=ROOT, text=True, start_new_session=True,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.out, self.err = LineReader(self.p.stdout), LineReader(self.p.stderr)

    def wait_for(self, text: str, timeout: float) -> str:
        return self.out.wait_for(text, timeout)

    def log(self) -> str:
        return "".join(self.err.lines)

    def alive(self) -> bool:
        return self.p.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the whole process group (the process is its leader)."""
        try:
            os.killpg(self.p.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM to the group, SIGKILL after ``timeout``; returns the exit code."""
        if self.p.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        self.kill(signal.SIGKILL)  # whatever of the group is left
        try:
            self.p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        for f in (self.p.stdin, self.p.stdout, self.p.stderr):
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        return self.p.returncode


class Topology:
    """A router namespace with a bridge at 198.18.0.1 and one namespace per host, each on the bridge."""

    def __init__(self, hosts: list[str]):
        tag = uuid.uuid4().hex[:6]
        self.router = f"arx{tag}-router"
        self.ns = {h: f"arx{tag}-{h}" for h in hosts}
        self.addr = {h: f"{NET}.{10 + i}" for i, h in enumerate(hosts)}
        self.procs: list[NsProcess] = []
        self._made: list[str] = []
        try:
            self._build(hosts)
        except BaseException:
            self.close()
            raise

    def _add(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)
        _ip("-n", name, "link", "set", "lo", "up")
        for knob in ("all", "default"):  # IPv6 off: no link-local chatter, only the addresses given here
            self.sh(name, f"echo 1 > /proc/sys/net/ipv6/conf/{knob}/disable_ipv6")

    def _build(self, hosts: list[str]) -> None:
        r = self.router
        self._add(r)
        _ip("-n", r, "link", "add", "br0", "type", "bridge")
        _ip("-n", r, "addr", "add", f"{ROUTER_ADDR}/24", "dev", "br0")
        _ip("-n", r, "link", "set", "br0", "up")
        for h in hosts:
            ns = self.ns[h]
            self._add(ns)
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"v-{h}"[:15], "netns", r)
            _ip("-n", r, "link", "set", f"v-{h}"[:15], "master", "br0")
            _ip("-n", r, "link", "set", f"v-{h}"[:15], "up")
            _ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def names(self) -> list[str]:
        return list(self._made)

    def exec(self, ns: str, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", ns, *cmd], capture_output=True, text=True,
                              timeout=CMD_TIMEOUT, check=check)

    def sh(self, ns: str, script: str) -> subprocess.CompletedProcess:
        return self.exec(ns, "sh", "-c", script)

    def start(self, ns: str, cmd: list[str], **kw) -> NsProcess:
        p = NsProcess(ns, cmd, **kw)
        self.procs.append(p)
        return p

    def close(self) -> None:
        """Stop every process started here, then delete every namespace made here. Never raises."""
        for p in reversed(self.procs):
            try:
                p.stop(timeout=5.0)
            except Exception:  # noqa: BLE001 - teardown goes on
                pass
        for name in reversed(self._made):
            try:  # anything still inside (there should be nothing): killed by pid, then the namespace goes
                left = _ip("netns", "pids", name, check=False).stdout.split()
                for pid in left:
                    try:
                        os.kill(int(pid), signal.SIGKILL)
                    except (ProcessLookupError, ValueError):
                        pass
                _ip("netns", "del", name, check=False)
            except Exception:  # noqa: BLE001
                pass
        self._made.clear()

    def __enter__(self) -> "Topology":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the delay line (no sch_netem) ------------------------------------------------------------------
TUNSETIFF = 0x400454CA
IFF_TAP, IFF_NO_PI = 0x0002, 0x1000
SOL_PACKET, PACKET_QDISC_BYPASS = 263, 20
ETH_P_ALL = 0x0003


def netem_delay(topo: Topology, ns: str, dev: str, delay_ms: float) -> tuple[str, NsProcess | None]:
    """``delay_ms`` on ``dev``'s egress in ``ns``: ``tc ... netem`` if the kernel has it, else the delay line.

    Returns (the command that did it, the delay-line process or None)."""
    netem = ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", f"{delay_ms:g}ms"]
    p = topo.exec(ns, *netem, check=False)
    if p.returncode == 0:
        return " ".join(netem), None
    proc = topo.start(ns, [sys.executable, "-m", "tests.netns", "delay", "--dev", dev, "--ms", f"{delay_ms:g}"])
    try:
        proc.wait_for("delay ready", 20.0)
    except (TimeoutError, RuntimeError) as e:
        raise RuntimeError(f"the delay line did not start: {e}; {proc.log()[-2000:]}") from None
    return (f"{' '.join(netem)} (refused: {p.stderr.strip()}); instead python -m tests.netns delay "
            f"--dev {dev} --ms {delay_ms:g}"), proc


def _delay_main(dev: str, delay_s: float, tap: str = "dly0") -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", tap.encode(), IFF_TAP | IFF_NO_PI))
    out = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    out.setsockopt(SOL_PACKET, PACKET_QDISC_BYPASS, 1)  # straight to the driver: not redirected again
    out.bind((dev, 0))
    out.setblocking(False)

    def run(*cmd: str) -> None:
        subprocess.run(list(cmd), check=True, capture_output=True, timeout=CMD_TIMEOUT)

    run("ip", "link", "set", tap, "up")
    run("tc", "qdisc", "add", "dev", dev, "clsact")
    run("tc", "filter", "add", "dev", dev, "egress", "protocol", "all", "u32", "match", "u32", "0", "0",
        "action", "mirred", "egress", "redirect", "dev", tap)
    try:  # a link does not wait for a CPU: real-time priority keeps the delay near its value on a loaded host
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # it sleeps in select between frames
    except (OSError, AttributeError):
        pass
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print(f"delay ready: {dev} egress +{delay_s * 1e3:g} ms (tap {tap})", flush=True)
    held: collections.deque = collections.deque()
    clock = time.monotonic
    while not stop:
        wait = 0.2 if not held else max(0.0, held[0][0] - clock())
        try:
            ready, _, _ = select.select([fd], [], [], wait)
        except InterruptedError:
            continue
        now = clock()
        if ready:
            for _ in range(64):  # drain what is there
                try:
                    frame = os.read(fd, 65536)
                except BlockingIOError:
                    break
                held.append((now + delay_s, frame))
                r, _, _ = select.select([fd], [], [], 0)
                if not r:
                    break
        now = clock()
        while held and held[0][0] <= now:
            _, frame = held.popleft()
            try:
                out.send(frame)
            except (BlockingIOError, OSError):
                pass  # a full driver queue: the frame is lost, as on a real link
    subprocess.run(["tc", "qdisc", "del", "dev", dev, "clsact"], capture_output=True, timeout=CMD_TIMEOUT)
    return 0


# -- the client driver -------------------------------------------------------------------------------
def _client_main(args) -> int:
    from aerorom_client import connect
    from aerorom_client.errors import AeroromError

    tls = {"root_ca": args.root_ca, "certificate": args.certificate, "private_key": args.private_key}
    service = connect(args.endpoint, tls=tls, identity=args.identity, timeout=args.timeout)
    sessions: dict = {}
    print(json.dumps({"ready": True, "client": service.client_id}), flush=True)

    def fail(e: Exception, **more) -> dict:
        return {"ok": False, "error": type(e).__name__, "code": getattr(e, "code", None),
                "reason": getattr(e, "reason", None), "message": str(e), **more}

    for line in sys.stdin:
        cmd = json.loads(line)
        op, key = cmd["op"], cmd.get("key")
        t0 = time.monotonic()
        try:
            if op == "exit":
                break
            if op == "instances":  # id -> sessions held
                found = service.instances(timeout=cmd.get("timeout", 2.0))
                ans = {"ok": True, "instances": {i: m["sessions"] for i, m in sorted(found.items())}}
            elif op == "open":
                s = service.open(cmd["rom"], instance=cmd.get("instance"), timeout=cmd.get("timeout", 10.0))
                sessions[key] = s
                ans = {"ok": True, "session": s.id, "instance": s.instance}
            elif op == "reopen":
                s = sessions[key].reopen()
                sessions[key] = s
                ans = {"ok": True, "session": s.id, "instance": s.instance}
            elif op == "close":
                sessions.pop(key).close()
                ans = {"ok": True}
            elif op == "step":
                s, outs, rtt = sessions[key], [], []
                try:
                    for x in cmd["x"]:
                        a = time.perf_counter()
                        r = s.step(q=x[1:], mach=x[0], timeout=cmd.get("timeout", 10.0))
                        rtt.append((time.perf_counter() - a) * 1e6)
                        outs.append([v.hex() for v in r.message["outputs"]])
                    ans = {"ok": True, "outputs": outs, "rtt_us": rtt, "next_seq": s.next_seq}
                except AeroromError as e:
                    ans = fail(e, outputs=outs, rtt_us=rtt, completed=len(outs))
            else:
                ans = {"ok": False, "error": "BadCommand", "message": op}
        except AeroromError as e:
            ans = fail(e)
        ans["elapsed_s"] = time.monotonic() - t0
        print(json.dumps(ans), flush=True)
    service.close()
    return 0


class Client:
    """The test's side of a ``client`` driver running in a namespace."""

    def __init__(self, topo: Topology, ns: str, endpoint: str, tls: dict, identity: str, timeout: float = 20.0):
        self.identity = identity
        self.proc = topo.start(ns, [sys.executable, "-m", "tests.netns", "client", "--endpoint", endpoint,
                                    "--root-ca", str(tls["root_ca"]), "--certificate", str(tls["certificate"]),
                                    "--private-key", str(tls["private_key"]), "--identity", identity,
                                    "--timeout", f"{timeout:g}"], stdin=True)
        self.ready = json.loads(self.proc.wait_for('"ready"', timeout + 30.0))
        self._sent, self._base = 0, len(self.proc.out.lines)  # answers follow the ready line, one per command

    def send(self, **cmd) -> int:
        """Send one command (``op=...`` and its fields); returns the index of its answer line (see :meth:`answer`)."""
        n = self._sent
        self._sent += 1
        self.proc.p.stdin.write(json.dumps(cmd) + "\n")
        self.proc.p.stdin.flush()
        return n

    def answer(self, n: int, wait: float = 60.0) -> dict:
        """The answer to the ``n``-th command, waiting at most ``wait`` seconds."""
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if len(self.proc.out.lines) > self._base + n:
                return json.loads(self.proc.out.lines[self._base + n])
            if not self.proc.alive():
                raise RuntimeError(f"client {self.identity} died: {self.proc.log()[-3000:]}")
            time.sleep(0.005)
        raise TimeoutError(f"client {self.identity}: no answer to command {n} within {wait} s")

    def call(self, wait: float = 60.0, **cmd) -> dict:
        return self.answer(self.send(**cmd), wait)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.netns")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("delay", help="hold every frame DEV sends for MS milliseconds (no sch_netem)")
    d.add_argument("--dev", required=True)
    d.add_argument("--ms", type=float, required=True)
    c = sub.add_parser("client", help="an aerorom_client driver on stdin/stdout JSON lines")
    for a in ("--endpoint", "--root-ca", "--certificate", "--private-key", "--identity"):
        c.add_argument(a, required=True)
    c.add_argument("--timeout", type=float, default=20.0)
    args = p.parse_args(argv)
    if args.command == "delay":
        return _delay_main(args.dev, args.ms / 1e3)
    return _client_main(args)


if __name__ == "__main__":
    sys.exit(main())
