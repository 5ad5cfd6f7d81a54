"""Three hosts on one machine: network namespaces joined by veth pairs (root only).

::

    client ns                 netem ns                          server ns
    10.201.1.2/24 <--veth--> 10.201.1.1/24 | 10.201.2.1/24 <--veth--> 10.201.2.2/24

The client can reach only the proxy and the proxy only the server; there is
no forwarding between the two links, so whatever reaches the server from the
client went through the process running in the netem namespace.  Names carry
a random token, so runs (and concurrent test sessions) never collide, and
:meth:`ThreeHosts.down` deletes everything even after a failed test.
"""

from __future__ import annotations

import contextlib
import functools
import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator, Sequence

import pytest

CLIENT, NETEM, SERVER = "client", "netem", "server"
#: Addresses of each host on the link(s) it is on.
ADDRESSES = {
    CLIENT: "10.201.1.2",
    NETEM: "10.201.1.1",  # on the client side; the server side is NETEM_UPSTREAM
    SERVER: "10.201.2.2",
}
NETEM_UPSTREAM = "10.201.2.1"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


@functools.cache
def netns_unavailable() -> str | None:
    """Why namespaces cannot be used here, or None if they can (tried once per session)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    probe = f"sgi-probe-{secrets.token_hex(4)}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    try:
        veth = _ip(
            "link",
            "add",
            f"p{probe[-8:]}",
            "type",
            "veth",
            "peer",
            "name",
            "q" + probe[-8:],
            check=False,
        )
        if veth.returncode != 0:
            return f"cannot make a veth pair: {veth.stderr.strip()}"
        _ip("link", "del", f"p{probe[-8:]}", check=False)
    finally:
        _ip("netns", "del", probe, check=False)
    return None


class ThreeHosts:
    """The client, netem and server namespaces; :meth:`up` builds, :meth:`down` removes."""

    def __init__(self) -> None:
        token = secrets.token_hex(3)
        self.namespaces = {role: f"sgi-{token}-{role}" for role in (CLIENT, NETEM, SERVER)}
        # veth names are limited to 15 characters.
        self._veths = {
            CLIENT: (f"v{token}c0", f"v{token}c1"),
            SERVER: (f"v{token}s0", f"v{token}s1"),
        }
        self._processes: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._root_links: list[str] = []

    # ------------------------------------------------------------ topology

    def up(self) -> ThreeHosts:
        for role, name in self.namespaces.items():
            _ip("netns", "add", name)
            self._made.append(name)
            self.exec_ip(role, "link", "set", "lo", "up")
        self._link(CLIENT, ADDRESSES[CLIENT], ADDRESSES[NETEM])
        self._link(SERVER, ADDRESSES[SERVER], NETEM_UPSTREAM)
        return self

    def _link(self, role: str, host_address: str, netem_address: str) -> None:
        """A veth pair between ``role``'s namespace and netem's, addressed in a /24."""
        host_end, netem_end = self._veths[role]
        _ip("link", "add", host_end, "type", "veth", "peer", "name", netem_end)
        self._root_links.append(host_end)  # deleted by down() if it never left the root ns
        for end, ns, address in (
            (host_end, self.namespaces[role], host_address),
            (netem_end, self.namespaces[NETEM], netem_address),
        ):
            _ip("link", "set", end, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", end)
            _ip("-n", ns, "link", "set", end, "up")

    def down(self) -> None:
        """Stop every process started here, then delete the namespaces (and their veths)."""
        for proc in self._processes:
            if proc.poll() is None:
                proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
        for name in reversed(self._made):
            _ip("netns", "del", name, check=False)
        for link in self._root_links:
            if _ip("link", "show", link, check=False).returncode == 0:
                _ip("link", "del", link, check=False)
        self._made.clear()
        self._root_links.clear()

    # ------------------------------------------------------------ running things

    def command(self, role: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.namespaces[role], *argv]

    def exec_ip(self, role: str, *args: str) -> subprocess.CompletedProcess:
        return _ip("-n", self.namespaces[role], *args)

    def run(self, role: str, argv: Sequence[str], **kwargs) -> subprocess.CompletedProcess:
        """Run ``argv`` in ``role``'s namespace to completion (text output captured)."""
        kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        kwargs.setdefault("timeout", 120)
        return subprocess.run(self.command(role, argv), **kwargs)

    def popen(self, role: str, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` in ``role``'s namespace; :meth:`down` kills it if still running."""
        proc = subprocess.Popen(self.command(role, argv), **kwargs)
        self._processes.append(proc)
        return proc


@pytest.fixture
def three_hosts() -> Iterator[ThreeHosts]:
    """A fresh :class:`ThreeHosts`, torn down after the test whatever happened."""
    reason = netns_unavailable()
    if reason is not None:
        pytest.skip(reason)
    hosts = ThreeHosts()
    try:
        yield hosts.up()
    finally:
        hosts.down()
