"""Several "hosts" on one machine: Linux network namespaces, each joined by a veth pair to one bridge (the
test's own host, at .1), each with only its loopback and its address on the bridge. Needs root."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from pathlib import Path


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    def __init__(self, names: list[str], subnet: str = "10.213.77"):
        self.tag = f"bt{os.getpid() % 100000}"
        self.bridge = f"{self.tag}br"
        self.subnet = subnet
        self.names: list[str] = []
        _ip("link", "add", self.bridge, "type", "bridge")
        try:
            _ip("addr", "add", f"{subnet}.1/24", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            for name in names:
                self._add(name)
        except BaseException:
            self.close()
            raise

    def _add(self, name: str) -> None:
        i = len(self.names)
        ns, inner, outer = self.ns(name), f"{self.tag}v{i}", f"{self.tag}p{i}"
        _ip("netns", "add", ns)
        self.names.append(name)
        _ip("link", "add", inner, "type", "veth", "peer", "name", outer)
        _ip("link", "set", inner, "netns", ns)
        _ip("link", "set", outer, "master", self.bridge)
        _ip("link", "set", outer, "up")
        for args in (["addr", "add", f"{self.ip(name)}/24", "dev", inner], ["link", "set", inner, "up"],
                     ["link", "set", "lo", "up"]):
            _ip("netns", "exec", ns, "ip", *args)

    def ns(self, name: str) -> str:
        return f"{self.tag}-{name}"

    def ip(self, name: str) -> str:
        return f"{self.subnet}.{10 + self.names.index(name)}"

    def wrap(self, name: str) -> list[str]:
        """The prefix that runs a command on host `name`."""
        return ["ip", "netns", "exec", self.ns(name)]

    def popen(self, name: str, args: list[str], log: Path, env: dict[str, str], cwd: Path) -> subprocess.Popen:
        cwd.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as out:
            return subprocess.Popen([*self.wrap(name), *args], env=env, cwd=cwd, stdout=out,
                                    stderr=subprocess.STDOUT, start_new_session=True)

    def pids(self, name: str) -> list[int]:
        r = subprocess.run(["ip", "netns", "pids", self.ns(name)], capture_output=True, text=True)
        return [int(p) for p in r.stdout.split()]

    def lose(self, name: str) -> None:
        """The host is gone: every process on it SIGKILLed at once."""
        for pid in self.pids(name):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def close(self) -> None:
        for name in self.names:
            self.lose(name)
            subprocess.run(["ip", "netns", "del", self.ns(name)], capture_output=True)
        subprocess.run(["ip", "link", "del", self.bridge], capture_output=True)


def available() -> str | None:
    """None when namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"btprobe{os.getpid() % 100000}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` refused: {r.stderr.strip() or r.returncode}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None
