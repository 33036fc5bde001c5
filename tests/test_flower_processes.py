"""Process management for Flower: real flower-superlink/flower-supernode start, fail, stop, clean up."""
from __future__ import annotations

import os
import socket
import time

import pytest

from federated.federation.flower.launch import READY_TIMEOUT, config_arg, flower_environment, start_superlink, start_supernode
from federated.federation.flower.processes import ProcessError, ProcessSet, free_ports, tagged_pids


@pytest.fixture
def env(tmp_path):
    return flower_environment(tmp_path / "flwr-home")


def _port_is_free(port: int) -> bool:
    """Nobody listens on ``port`` (SO_REUSEADDR: connections in TIME_WAIT do not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


def test_superlink_and_its_detached_superexec_are_stopped(tmp_path, env):
    port = free_ports(1)[0]
    with ProcessSet(tmp_path / "logs", env=env) as procs:
        link = start_superlink(procs, port=port)
        # The SuperLink spawns flower-superexec in a session of its own: a process-group
        # kill would miss it; the tag finds it.
        deadline = time.monotonic() + READY_TIMEOUT  # a cap: a second idle
        while len(procs.alive()) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        pids = procs.alive()
        assert link.popen.pid in pids and len(pids) >= 2
        others = [p for p in pids if p != link.popen.pid]
        assert any(os.getsid(p) != os.getsid(link.popen.pid) for p in others)
        assert not _port_is_free(port)
        tag = procs.tag
    assert tagged_pids(tag) == []
    assert link.popen.returncode is not None
    assert _port_is_free(port)


def test_an_exception_inside_the_block_still_stops_everything(tmp_path, env):
    port, node_port = free_ports(2)
    with pytest.raises(RuntimeError, match="test failure"):
        with ProcessSet(tmp_path / "logs", env=env) as procs:
            start_superlink(procs, port=port)
            # a SuperNode of a vehicle that never gets work
            start_supernode(procs, name="supernode-x", superlink=f"127.0.0.1:{port}", port=node_port,
                            node_config={"vehicle": "x"})
            assert len(procs.procs) == 2
            tag = procs.tag
            raise RuntimeError("test failure")
    assert tagged_pids(tag) == []
    assert all(p.popen.returncode is not None for p in procs.procs)


def test_a_superlink_that_cannot_bind_fails_fast_with_its_log(tmp_path, env):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with ProcessSet(tmp_path / "logs", env=env) as procs:
            started = time.monotonic()
            with pytest.raises(ProcessError, match=r"superlink exited with code \d+") as info:
                start_superlink(procs, port=port)
            assert time.monotonic() - started < READY_TIMEOUT / 2  # at its exit, not at the readiness cap
            assert "address already in use" in str(info.value)
            tag = procs.tag
    assert tagged_pids(tag) == []


def test_readiness_wait_is_bounded(tmp_path, env):
    with ProcessSet(tmp_path / "logs", env=env) as procs:
        proc = procs.start("sleeper", ["sleep", "30"])
        started = time.monotonic()
        with pytest.raises(ProcessError, match=r"sleeper: 'never printed' not in its log after 0.5 s"):
            procs.wait_log(proc, "never printed", timeout=0.5)
        assert time.monotonic() - started < 30  # at its timeout, not at the sleeper's end
    assert proc.popen.returncode is not None


def test_node_config_strings_are_quoted_and_unsafe_values_refused():
    assert config_arg({"vehicle": "a1", "partition-id": 3, "flag": True}) == 'vehicle="a1" partition-id=3 flag=true'
    with pytest.raises(ValueError, match="double quotes"):
        config_arg({"vehicle": 'a"1'})
    with pytest.raises(ValueError, match="config key"):
        config_arg({"bad key": "x"})
