"""The bus between two real processes on loopback (Zenoh runs for real)."""

import json
import os
import signal
import time

import pytest

from dfmp.bus import BusConfig, Node, keys, spawn_process, stop_process
from dfmp.bus import process as bproc
from dfmp.bus.selftest import echo_main, publisher_main, wait_for
from dfmp.errors import ConfigError
from dfmp.messages import CameraFrame, JointState, MessageError, decode


def test_default_config_listens_on_loopback_only():
    cfg = BusConfig()
    j = cfg.to_json5()
    assert json.loads(j["listen/endpoints"]) == ["tcp/127.0.0.1:0"]
    assert json.loads(j["scouting/multicast/interface"]) == "lo"
    assert json.loads(j["mode"]) == "peer"
    cfg.to_zenoh()  # zenoh accepts it


def test_config_errors_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="mode"):
        BusConfig(mode="satellite")
    with pytest.raises(ConfigError, match="tcp/"):
        BusConfig(connect=("localhost",))
    with pytest.raises(ConfigError, match="does not exist"):
        BusConfig(config_file=tmp_path / "nope.json5")
    with pytest.raises(ConfigError, match="invalid robot id"):
        keys.state("ur5/../x")


def test_config_file_is_the_base(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, scouting: { multicast: { enabled: false } } }')
    cfg = BusConfig(config_file=f, multicast=False)
    conf = cfg.to_zenoh()
    assert "127.0.0.1" in conf.get_json("listen/endpoints")


def test_two_processes_states_frames_and_malformed():
    ready = bproc.event()
    p = spawn_process(publisher_main, "bustest", 100.0, True, 5, ready)
    states, frames = [], []
    try:
        assert ready.wait(30)
        with Node("sub", kind="tool", robot_id="bustest", handle_signals=False) as node:
            node.subscribe(keys.state("bustest"), JointState, states.append)
            node.subscribe(keys.camera("bustest", "front"), CameraFrame, frames.append)
            assert wait_for(lambda: len(states) >= 20 and len(frames) >= 20 and node.counters.malformed >= 3)
            # the garbage was dropped and counted; every delivered message is whole
            assert all(s.names == ("j1", "j2", "j3", "j4", "j5", "j6") for s in states)
            assert frames[-1].to_rgb().shape == (480, 640, 3)
            assert node.counters.callback_errors == 0
            # the publisher is visible through its liveliness token
            assert ("bustest", "tool", "selftest-pub") in node.alive_nodes()
    finally:
        t0 = time.monotonic()
        code = stop_process(p, timeout_s=5.0)
        elapsed = time.monotonic() - t0
    assert code == 0, f"publisher exit code {code}"
    assert elapsed < 1.0, f"SIGTERM to exit took {elapsed:.2f} s"


def test_node_disappears_from_liveliness_after_sigterm():
    ready = bproc.event()
    p = spawn_process(publisher_main, "livetest", 20.0, False, 0, ready)
    assert ready.wait(30)
    with Node("watch", kind="tool", robot_id="livetest", handle_signals=False) as node:
        assert wait_for(lambda: ("livetest", "tool", "selftest-pub") in node.alive_nodes(0.3))
        os.kill(p.pid, signal.SIGTERM)
        p.join(2.0)
        assert p.exitcode == 0
        assert wait_for(lambda: ("livetest", "tool", "selftest-pub") not in node.alive_nodes(0.3))


def test_queryable_rpc_and_error_reply():
    with Node("server", kind="tool", robot_id="rpc", handle_signals=False) as server, Node(
        "client", kind="tool", robot_id="rpc", handle_signals=False
    ) as client:
        server.queryable("dfmp/rpc/upper", lambda b: b.upper())

        def fail(_b):
            raise RuntimeError("no episode running")

        server.queryable("dfmp/rpc/fail", fail)
        assert wait_for(lambda: client.get("dfmp/rpc/upper", b"start", timeout_s=0.5) == [b"START"])
        from dfmp.bus import RpcError

        with pytest.raises(RpcError, match="no episode running"):
            client.get("dfmp/rpc/fail", b"x", timeout_s=1.0)
        assert server.counters.queries >= 2


def test_echo_process_round_trip():
    ready = bproc.event()
    p = spawn_process(echo_main, "echotest", ready)
    got = []
    try:
        assert ready.wait(30)
        with Node("pinger", kind="tool", robot_id="echotest", handle_signals=False) as node:
            node.subscribe_raw("dfmp/echotest/pong/**", lambda k, b: got.append(b))
            pub = node.session.declare_publisher("dfmp/echotest/ping/x", express=True)
            try:
                assert wait_for(lambda: (pub.put(b"hello"), len(got) > 0)[1], 10)
            finally:
                pub.undeclare()
    finally:
        assert stop_process(p) == 0
    assert got[0] == b"hello"
    with pytest.raises(MessageError):
        decode(got[0])


def test_watch_nodes_sees_a_node_come_and_go():
    events = []
    with Node("watcher", kind="tool", robot_id="watch", handle_signals=False) as w:
        w.watch_nodes(keys.nodes_of("watch", "policy"), lambda who, alive: events.append((who, alive)))
        with Node("pol", kind="policy", robot_id="watch", handle_signals=False):
            assert wait_for(lambda: (("watch", "policy", "pol"), True) in events)
        assert wait_for(lambda: (("watch", "policy", "pol"), False) in events)


def test_exposure_beyond_loopback_is_warned_about(tmp_path):
    assert BusConfig().exposure_warnings() == []
    assert any("all interfaces" in w for w in BusConfig(multicast_interface=None).exposure_warnings())
    assert any("reachable beyond loopback" in w for w in BusConfig(listen=("tcp/0.0.0.0:7447",)).exposure_warnings())
    f = tmp_path / "z.json5"
    f.write_text("{}")
    assert any(str(f) in w for w in BusConfig(config_file=f).exposure_warnings())
