"""Local means local: a robot node holds no socket beyond loopback, and a forged Zenoh HELLO from
another host (a network namespace on a veth pair, never an address beyond this machine) makes it
open no session."""

from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
import sys
import time

import pytest

from dfmp.bus import Node, keys, spawn_process, stop_process
from dfmp.bus import process as bproc
from dfmp.bus.selftest import wait_for
from dfmp.messages import JointState
from dfmp.robots.node import DriverFactory, run_robot_node

RID = "exposuretest"
SCOUT_PORT = 7446  # Zenoh's multicast scouting port


def _addr(hex_addr: str) -> tuple[ipaddress._BaseAddress, int]:
    """Decode a /proc/net/{tcp,udp}[6] ``ADDR:PORT`` field (host byte order words)."""
    a, p = hex_addr.rsplit(":", 1)
    raw = bytes.fromhex(a)
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return ipaddress.ip_address(raw), int(p, 16)


def inet_sockets(pid: int) -> list[tuple[str, ipaddress._BaseAddress, int, ipaddress._BaseAddress]]:
    """(protocol, local address, local port, remote address) of every IP socket process ``pid`` holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        for line in open(f"/proc/{pid}/net/{proto}").read().splitlines()[1:]:
            f = line.split()
            if f[9] in inodes:
                (la, lp), (ra, _) = _addr(f[1]), _addr(f[2])
                out.append((proto, la, lp, ra))
    return out


def beyond_loopback(socks: list) -> list:
    """Sockets bound to, or connected to, an address that is not loopback."""
    return [s for s in socks if not s[1].is_loopback or not (s[3].is_loopback or s[3].is_unspecified)]


@pytest.fixture
def robot_node():
    ready = bproc.event()
    p = spawn_process(run_robot_node, RID, DriverFactory("kinematic", {"robot": "ur5"}), ready=ready)
    try:
        assert ready.wait(60), "robot node did not come up"
        with Node("probe", kind="tool", robot_id=RID, handle_signals=False) as node:
            got: list[JointState] = []
            node.subscribe(keys.state(RID), JointState, got.append)
            assert wait_for(lambda: len(got) > 5), "no state from the robot node"
        yield p
    finally:
        assert stop_process(p, timeout_s=5.0) == 0


def test_robot_node_holds_no_socket_beyond_loopback(robot_node) -> None:
    socks = inet_sockets(robot_node.pid)
    assert beyond_loopback(socks) == [], socks


NETNS_HOST, NETNS_OUTSIDE = "10.213.7.1", "10.213.7.2"

# Runs inside the namespace: a TCP listener at the "outside" address, and a Zenoh HELLO
# (scouting message id 2 with the L flag, protocol version 9, a peer with a 16-byte id, one
# locator: that listener) sent to every given UDP port of the host side. Prints the sessions
# the node opened to it.
_OUTSIDE = r"""
import secrets, select, socket, sys
ports = [int(x) for x in sys.argv[1].split(",") if x]
lst = socket.socket()
lst.bind((sys.argv[2], 0))
lst.listen(8)
loc = f"tcp/{sys.argv[2]}:{lst.getsockname()[1]}".encode()
hello = bytes([0x22, 0x09, 0xF1]) + secrets.token_bytes(16) + bytes([1, len(loc)]) + loc
udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sessions = 0
for _ in range(6):
    for port in ports:
        udp.sendto(hello, (sys.argv[3], port))
    if select.select([lst], [], [], 0.5)[0]:
        lst.accept()
        sessions += 1
print("sessions", sessions)
"""


@pytest.fixture
def outside_host():
    """A network namespace joined to this one by a veth pair: it stands for a host on the lab network."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 100000}"
    ns, vh, vn = f"dfmpout{tag}", f"dfh{tag}", f"dfn{tag}"
    setup = (f"ip netns add {ns} && ip link add {vh} type veth peer name {vn} && ip link set {vn} netns {ns} "
             f"&& ip addr add {NETNS_HOST}/30 dev {vh} && ip link set {vh} up "
             f"&& ip -n {ns} addr add {NETNS_OUTSIDE}/30 dev {vn} && ip -n {ns} link set {vn} up")
    r = subprocess.run(setup, shell=True, capture_output=True, text=True)
    if r.returncode != 0:
        subprocess.run(f"ip netns del {ns}; ip link del {vh}", shell=True, capture_output=True)
        pytest.skip(f"network namespaces are not available here: {r.stderr.strip()}")
    try:
        yield ns
    finally:
        subprocess.run(f"ip netns del {ns}; ip link del {vh}", shell=True, capture_output=True)


def test_forged_hello_from_another_host_opens_no_session(robot_node, outside_host) -> None:
    udp_ports = sorted({port for proto, _, port, _ in inet_sockets(robot_node.pid) if proto.startswith("udp")})
    ports = ",".join(str(p) for p in [*udp_ports, SCOUT_PORT])
    r = subprocess.run(["ip", "netns", "exec", outside_host, sys.executable, "-c", _OUTSIDE, ports, NETNS_OUTSIDE, NETNS_HOST],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["sessions", "0"], f"the node connected out to the forged locator: {r.stdout}"
    time.sleep(0.2)
    assert beyond_loopback(inet_sockets(robot_node.pid)) == []
