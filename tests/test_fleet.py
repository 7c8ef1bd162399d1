"""A fleet on loopback (DESIGN.md §11): linked Zenoh routers, replicas that share the robots' queries, failover.

Two routers, linked; two server replicas are Zenoh clients of one router, the robot a Zenoh client of the other,
and the robot is given no replica's address. Processes are real (``server.zenoh_router``, uvicorn servers).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh

from client import ZenohPolicyClient
from client.errors import PolicyRejected
from client.protocol import DEFAULT_ZENOH_PREFIX, zenoh_server_token
from client.zenoh_client import make_config
from devkit.fleet import ZenohRouter, drive_through_kill
from devkit.tiny_bundle import make_tiny_bundle, random_obs
from server.launch import LocalServer

pytestmark = pytest.mark.slow


@pytest.fixture
def routers(tmp_path):
    with ZenohRouter(tmp_path) as servers_side, ZenohRouter(tmp_path, connect=(servers_side.endpoint,)) as robots_side:
        yield servers_side, robots_side


@contextmanager
def _replicas(tmp_path, router: ZenohRouter, *envs: dict) -> Iterator[list[LocalServer]]:
    """One ready replica per ``envs`` entry (its extra settings), Zenoh clients of ``router``; stopped on exit."""
    make_tiny_bundle(tmp_path / "models")
    started = [
        LocalServer(tmp_path / "models", tmp_path, zenoh_connect=(router.endpoint,), env=env).start() for env in envs
    ]
    try:
        for r in started:
            r.wait_ready()
        yield started
    finally:
        for r in started:
            r.stop()


def _robot(router: ZenohRouter, **kw) -> ZenohPolicyClient:
    return ZenohPolicyClient("tiny", connect=[router.endpoint], mode="client", timeout_s=10, **kw)


def test_replicas_behind_linked_routers_share_the_queries(tmp_path, routers):
    servers_side, robots_side = routers
    with _replicas(tmp_path, servers_side, {}, {}) as replicas:
        obs = random_obs()
        with _robot(robots_side, failover=True) as robot:
            assert len(robot.wait_for_replicas(2, 10)) == 2
            answers = [robot.predict(obs, seed=3) for _ in range(40)]
            # found through the routers, by a liveliness query (capped at 1 s each: under load, ask again)
            deadline = time.monotonic() + 20
            while len(servers := robot.health()["servers"]) < 2 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert len(servers) == 2, servers
        for a in answers[1:]:
            np.testing.assert_array_equal(a, answers[0])
        served = [r.requests_total("zenoh", "200") for r in replicas]
        assert served == [20.0, 20.0]  # taken in turn
        with _robot(robots_side) as plain:  # the shared key still answers, from one replica
            np.testing.assert_array_equal(plain.predict(obs, seed=3), answers[0])


def test_a_replica_killed_with_a_request_in_hand_loses_none(tmp_path, routers):
    """The victim is frozen (SIGSTOP: its links stay up, it answers nothing), so the request that falls to it
    waits; then it is killed. That request is resent to the survivor with the same seed, and the caller gets the
    same chunk, once."""
    servers_side, robots_side = routers
    with _replicas(tmp_path, servers_side, {}, {}) as (survivor, victim):
        obs = random_obs()
        with _robot(robots_side, failover=True) as robot:
            assert len(robot.wait_for_replicas(2, 10)) == 2
            want = robot.predict(obs, seed=11)
            assert victim.proc is not None
            victim.proc.send_signal(signal.SIGSTOP)
            threading.Timer(0.5, victim.kill).start()
            answers = [robot.predict(obs, seed=11) for _ in range(4)]  # one of the first two falls to the victim
            resent = robot.resent
            assert resent == 1
            with pytest.raises(PolicyRejected):  # a refusal of the request itself is not resent
                robot.predict({"nope": np.zeros(2, np.float32)})
            assert robot.resent == resent
            assert len(robot.replicas) == 1  # the victim's token went with it
        for a in answers:
            np.testing.assert_array_equal(a, want)
        assert victim.proc.poll() is not None


def test_a_replica_whose_token_outlives_its_queryable_costs_one_resend_not_one_per_round(tmp_path, routers):
    """After a kill, the token's removal can reach the robot later than the queryable's (through two routers,
    under load): meanwhile the gone replica is passed over, not tried again on each of its turns. The ghost here
    is a token with no queryable behind it, so it stays "gone but listed" for the whole test."""
    servers_side, robots_side = routers
    with (
        _replicas(tmp_path, servers_side, {}) as (replica,),
        zenoh.open(make_config(connect=[servers_side.endpoint], mode="client")) as ghost,
    ):
        token = ghost.liveliness().declare_token(zenoh_server_token(DEFAULT_ZENOH_PREFIX, "ghost"))
        obs = random_obs()
        with _robot(robots_side, failover=True) as robot:
            assert len(robot.wait_for_replicas(2, 10)) == 2
            answers = [robot.predict(obs, seed=5) for _ in range(6)]
            assert robot.resent == 1
            assert "ghost" in robot.replicas  # passed over, not forgotten: its token still shows
        token.undeclare()
        for a in answers[1:]:
            np.testing.assert_array_equal(a, answers[0])
        assert replica.requests_total("zenoh", "200") == 6


def test_a_10hz_loop_never_holds_when_one_of_two_replicas_dies(tmp_path, routers):
    servers_side, robots_side = routers
    with _replicas(tmp_path, servers_side, {}, {}) as replicas:
        one_step = {k: v[0] for k, v in random_obs().items()}
        with _robot(robots_side, failover=True) as robot:
            assert len(robot.wait_for_replicas(2, 10)) == 2
            run = drive_through_kill(
                robot,
                one_step,
                n_action_steps=4,
                n_obs_steps=2,
                control_hz=10,
                ticks=40,
                kill_at_tick=20,
                kill=replicas[0].kill,
            )
        assert run.hold_ticks == 0 and run.errors == 0
        assert run.longest_gap_ticks <= 4  # never past one chunk's window
        assert replicas[1].requests_total("zenoh", "200") > 0
