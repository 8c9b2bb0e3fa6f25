"""The bus between two real processes on loopback (Zenoh runs for real)."""

import json
import os
import signal
import socket
import stat
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dfmp.bus import BusConfig, Node, RpcError, keys, local, spawn_process, stop_process, stop_processes
from dfmp.bus import process as bproc
from dfmp.bus.node import release_zenoh
from dfmp.bus.selftest import (
    burst_main,
    demo_joint_state,
    display_main,
    echo_main,
    mesh_member_main,
    publisher_main,
    signal_inside_wait_main,
    wait_for,
)
from dfmp.errors import ConfigError
from dfmp.messages import CameraFrame, JointState, MessageError, decode, encode


def test_default_config_is_the_local_unix_socket_folder(tmp_path):
    cfg = BusConfig(runtime_dir=tmp_path / "rt")
    assert cfg.local
    j = cfg.to_json5()
    assert json.loads(j["listen/endpoints"]) == []  # without its reserved socket it listens nowhere
    assert json.loads(j["scouting/multicast/enabled"]) is False
    assert json.loads(j["mode"]) == "peer"
    loc = local.reserve(cfg.runtime_dir)
    j = cfg.to_json5(loc)
    assert json.loads(j["listen/endpoints"]) == [f"unixsock-stream/{loc.path}"]
    cfg.to_zenoh(loc)  # zenoh accepts it
    st = os.stat(tmp_path / "rt")
    assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.geteuid()
    assert BusConfig(connect=("tcp/10.0.0.1:7447",)).local  # a peer naming connect still joins the folder
    assert not BusConfig(listen=("tcp/127.0.0.1:7447",)).local
    assert not BusConfig(mode="client", connect=("tcp/127.0.0.1:7447",)).local


def test_local_folder_refuses_a_planted_one_and_prunes_dead_sockets(tmp_path):
    if os.geteuid() == 0:  # as root, plant a folder owned by "nobody"
        planted = tmp_path / "planted"
        planted.mkdir()
        os.chown(planted, 65534, 65534)
        with pytest.raises(ConfigError, match="belongs to uid 65534"):
            local.reserve(planted)
    link = tmp_path / "link"
    link.symlink_to(tmp_path)
    with pytest.raises(ConfigError, match="not a directory"):
        local.reserve(link)
    rt = tmp_path / "rt"
    rt.mkdir(mode=0o755)
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = rt / f"{dead.pid}-0-abcdef.sock"
    stale.touch()
    lock = rt / f"{dead.pid}-0-abcdef.sock.lock"
    lock.touch()
    loc = local.reserve(rt)
    assert not stale.exists() and not lock.exists()
    assert stat.S_IMODE(os.stat(rt).st_mode) == 0o700
    assert loc.path.exists() and loc.connect == ()
    other = local.reserve(rt)  # a live one (this process) is kept and connected to
    assert other.connect == (loc.listen,)


def test_three_processes_started_together_find_each_other():
    names = ("m0", "m1", "m2")
    out = bproc.queue()
    procs = [spawn_process(mesh_member_main, "meshtest", n, names, out) for n in names]
    try:
        heard = dict(out.get(timeout=60) for _ in names)
    finally:
        codes = stop_processes(procs, timeout_s=20.0)  # SIGTERM to all; 3 s each in turn was too short on a loaded CI host
    assert heard == {n: names for n in names}
    assert codes == [0, 0, 0]  # each left the bus on SIGTERM, none needed SIGKILL


class _Stuck:
    """Zenoh's entity at its ``undeclare`` / session at its ``close``: blocks until released, or raises."""

    def __init__(self, error: Exception | None = None) -> None:
        self.release = threading.Event()
        self.error = error
        self.calls = 0

    def _block(self) -> None:
        self.calls += 1
        if self.error is not None:
            raise self.error
        self.release.wait()

    undeclare = close = _block

    def __repr__(self) -> str:
        return "Subscriber(dfmp/x/mesh/*)"


def test_a_zenoh_teardown_that_hangs_or_fails_is_logged_and_left_behind(caplog):
    stuck, after = _Stuck(), _Stuck(RuntimeError("gone"))
    with caplog.at_level("WARNING", logger="dfmp.bus"):
        assert release_zenoh(None, [after, stuck], timeout_s=0.05, who="tool/x") is False
        assert "tool/x: Zenoh's teardown did not finish within 0 s (stuck undeclaring Subscriber(dfmp/x/mesh/*))" in caplog.text
        failing = _Stuck(RuntimeError("close operation timed out"))
        assert release_zenoh(failing, [_Stuck(RuntimeError("already gone"))], who="tool/y") is False
        assert "tool/y: Zenoh's session close failed: close operation timed out" in caplog.text
    stuck.release.set()
    wait_for(lambda: after.calls == 1)  # the stuck thread goes on once Zenoh returns
    node = Node("closer", kind="tool", robot_id="closetest", handle_signals=False).open()
    session = node.session
    node.close()
    assert session.is_closed()  # a real session is released through the same path


def test_a_sigterm_that_lands_inside_event_wait_still_stops():
    # The hang CI met (a node that needed SIGKILL): a handler calling Event.set() while the main thread
    # held the event's lock inside Event.wait. Run in a child so the old behaviour fails, not hangs.
    p = spawn_process(signal_inside_wait_main)
    p.join(60)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive and p.exitcode == 0


def test_configured_endpoints_still_work():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    got = []
    with Node("srv", kind="tool", robot_id="eptest", handle_signals=False, config=BusConfig(listen=(ep,))) as a, Node(
        "cli", kind="tool", robot_id="eptest", handle_signals=False, config=BusConfig(mode="client", connect=(ep,))
    ) as b:
        a.subscribe(keys.state("eptest"), JointState, got.append)
        pub = b.publisher(keys.state("eptest"))
        assert wait_for(lambda: (pub.put(demo_joint_state()), len(got) > 0)[1])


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
        code = stop_process(p, timeout_s=20.0)
    assert code == 0, f"publisher exit code {code}"  # it left on SIGTERM (SIGKILL gives -9)


N_BURST = 1000


def test_a_blocking_publisher_loses_no_frame_to_a_slow_subscriber():
    # 1000 raw 96x96 frames (27 KB each, 27 MB: more than the loopback socket buffers hold) as fast as the
    # publisher can put them, to a subscriber that takes 2 ms per frame: once the buffers and Zenoh's queue
    # are full, block=True makes the publisher wait (DROP, the default, lost 595, 720 and 920 of the 1000 in 3 of 3 runs)
    from dfmp.robots.cameras import FrameGapCounter

    go, done, gaps, seqs = bproc.event(), bproc.event(), FrameGapCounter(), []

    def slow(frame: CameraFrame) -> None:
        time.sleep(0.002)
        gaps.update(frame)
        seqs.append(frame.seq)

    with Node("slow-sub", kind="tool", robot_id="bursttest", handle_signals=False) as node:
        node.subscribe(keys.camera("bursttest", "front"), CameraFrame, slow)
        p = spawn_process(burst_main, "bursttest", N_BURST, 96, 96, True, go, done)
        go.set()
        try:  # the publisher stays up until every frame is in (a slowed host may take tens of seconds)
            assert wait_for(lambda: len(seqs) >= N_BURST, 120.0), f"{len(seqs)} of {N_BURST} frames arrived, gaps {gaps.dropped}"
        finally:
            done.set()
            stop_process(p, timeout_s=5.0)
    assert seqs == list(range(N_BURST)) and gaps.dropped == {"front": 0}


def test_a_display_copy_carries_every_fifteenth_of_a_500_hz_state_by_its_stamps():
    # a 500 Hz state (stamps 2 ms apart) with a 30 Hz display copy: the copy goes out when a stamp is >= 0.9 / 30 s
    # after the last copied one, i.e. every 15th state (33 Hz), the same bytes on dfmp/<rid>/display/state
    go, done, full, copies = bproc.event(), bproc.event(), [], []
    assert keys.display(keys.state("disptest")) == "dfmp/disptest/display/state"
    with pytest.raises(ConfigError, match="no display copy"):
        keys.display("dfmp/disptest/display/state")
    with Node("display-sub", kind="tool", robot_id="disptest", handle_signals=False) as node:
        node.subscribe(keys.state("disptest"), JointState, full.append)
        node.subscribe(keys.display(keys.state("disptest")), JointState, copies.append)
        p = spawn_process(display_main, "disptest", 2_000_000, go, done)
        go.set()
        try:
            assert wait_for(lambda: len(copies) >= 20, 60.0), f"{len(copies)} display copies, {len(full)} states"
        finally:
            done.set()
            stop_process(p, timeout_s=5.0)
    ticks = [c.stamp_ns // 2_000_000 for c in copies]
    assert all(b - a == 15 for a, b in zip(ticks[:-1], ticks[1:], strict=True)), ticks  # none lost, none extra
    by_stamp = {s.stamp_ns: s for s in full}
    same = [c for c in copies if c.stamp_ns in by_stamp]
    assert same and all(np.array_equal(c.position, by_stamp[c.stamp_ns].position) for c in same)
    assert len(full) > 10 * len(copies)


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


def test_a_sigterm_taken_by_another_thread_still_ends_node_wait():
    """The kernel may hand a process-wide SIGTERM to any thread (Zenoh's, a worker's); Python runs the handler in
    the main thread only once that thread executes bytecode again. Node.wait must get there: an untimed wait on
    the old code never returned (the echo process hung on 1 stop in 8 and was SIGKILLed)."""
    import threading

    with Node("sigwait", kind="tool", robot_id="sigtest") as node:  # installs its SIGTERM handler (main thread)

        def kick() -> None:
            time.sleep(0.2)
            signal.pthread_kill(threading.get_ident(), signal.SIGTERM)  # to this thread, not the main one

        th = threading.Thread(target=kick)
        th.start()
        assert node.wait(10.0) is True and node.stopping  # old code: parked until the 10 s ran out, then False
        th.join()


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
    finally:  # a clean exit on SIGTERM (it hung on 1 stop in 8 while Node.wait parked the main thread untimed)
        assert stop_process(p, timeout_s=15.0) == 0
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
    assert any("UDP socket on all interfaces" in w for w in BusConfig(multicast=True).exposure_warnings())
    assert any("LAN" in w for w in BusConfig(multicast=True, multicast_interface=None).exposure_warnings())
    assert any("reachable beyond loopback" in w for w in BusConfig(listen=("tcp/0.0.0.0:7447",)).exposure_warnings())
    f = tmp_path / "z.json5"
    f.write_text("{}")
    assert any(str(f) in w for w in BusConfig(config_file=f).exposure_warnings())


def test_subscribers_and_queryables_act_on_exact_keys_only():
    exact, wild, answered = [], [], []
    with Node("a", kind="tool", robot_id="exact", handle_signals=False) as a, Node(
        "b", kind="tool", robot_id="exact", handle_signals=False
    ) as b:
        a.subscribe(keys.state("exact"), JointState, exact.append)
        a.subscribe(keys.cameras("exact"), JointState, wild.append)
        a.queryable("dfmp/exact/verb", lambda req: answered.append(req) or b"ok")
        payload = encode(demo_joint_state())
        assert wait_for(lambda: (b.session.put(keys.state("exact"), payload), len(exact) > 0)[1])
        assert wait_for(lambda: (b.session.put(keys.camera("exact", "front"), payload), len(wild) > 0)[1])
        time.sleep(0.3)  # the retried puts of the two waits above have all landed
        n_exact, n_wild = len(exact), len(wild)
        import zenoh

        for key in ("dfmp/*/state", "dfmp/**", "dfmp/exact/*", "dfmp/exact/camera/*", "dfmp/exact/camera/**"):
            b.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped under load
        with pytest.raises(RpcError, match="exact key"):
            b.get("dfmp/exact/*", b"go", timeout_s=1.0)
        assert b.get("dfmp/exact/verb", b"go") == [b"ok"]
        # 3 puts and the query cover the exact keys; 3 wildcards fall under camera/*
        assert wait_for(lambda: a.counters.wrong_key == 4 and a.counters.wildcard_key == 3)
        assert (len(exact), len(wild), answered) == (n_exact, n_wild, [b"go"])


def test_user_password_config_refuses_a_peer_without_the_right_user(tmp_path):
    """docs/zenoh/{robot,commander}.json5 as shipped (on loopback, a free port, a temporary dictionary):
    the commander with a listed user reaches the robot's subscriber; one with a wrong password does not."""
    docs = Path(__file__).resolve().parents[2] / "docs" / "zenoh"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    users = tmp_path / "users.txt"
    users.write_text("robot:change-me\nworkstation:change-me-too\n")

    def local_copy(name: str, **swap: str) -> Path:
        text = (docs / name).read_text().replace("192.168.1.20:7447", f"127.0.0.1:{port}")
        text = text.replace("/etc/dfmp/zenoh-users.txt", str(users))
        for old, new in swap.items():
            text = text.replace(old, new)
        out = tmp_path / f"{len(swap)}-{name}"
        out.write_text(text)
        return out

    got = []
    robot = BusConfig(config_file=local_copy("robot.json5"))
    with Node("robot", kind="tool", robot_id="authtest", handle_signals=False, config=robot) as r:
        r.subscribe(keys.state("authtest"), JointState, got.append)
        good = BusConfig(config_file=local_copy("commander.json5"))
        with Node("good", kind="tool", robot_id="authtest", handle_signals=False, config=good) as c:
            pub = c.publisher(keys.state("authtest"))
            assert wait_for(lambda: (pub.put(demo_joint_state()), len(got) > 0)[1], 10)
        time.sleep(0.3)  # the good commander's retried puts have all landed
        got.clear()
        bad = BusConfig(config_file=local_copy("commander.json5", **{"change-me-too": "guessed"}))
        with Node("bad", kind="tool", robot_id="authtest", handle_signals=False, config=bad) as c:
            pub = c.publisher(keys.state("authtest"))
            for _ in range(50):
                pub.put(demo_joint_state())
                time.sleep(0.02)
            assert got == [] and list(c.session.info.peers_zid()) == []


def test_environment_overrides_select_the_configured_setups(monkeypatch, tmp_path):
    monkeypatch.setenv("DFMP_ZENOH_CONNECT", "tcp/10.0.0.5:7447, tcp/10.0.0.6:7447")
    cfg = BusConfig.from_env()
    assert cfg.connect == ("tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447") and cfg.local  # still joins the local folder
    loc = local.reserve(tmp_path / "rt")
    assert json.loads(cfg.to_json5(loc)["connect/endpoints"])[:2] == list(cfg.connect)
    monkeypatch.setenv("DFMP_ZENOH_LISTEN", "tcp/0.0.0.0:7447")
    monkeypatch.setenv("DFMP_ZENOH_MODE", "router")
    cfg = BusConfig.from_env()
    assert not cfg.local and cfg.mode == "router" and cfg.listen == ("tcp/0.0.0.0:7447",)
    assert any("reachable beyond loopback" in w for w in cfg.exposure_warnings())
