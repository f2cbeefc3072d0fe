"""Messages as safetensors bytes (no pickle) and a system served over ZeroMQ."""

import threading
import time

import numpy as np
import pytest

from physiflow.errors import UserError
from physiflow.hierarchy import Chunk, Plan
from physiflow.hierarchy.transport import RemoteChannel, decode, encode, serve


def test_messages_round_trip_exactly():
    chunk = Chunk(1.25, 1.3, np.arange(6, dtype=np.float32).reshape(3, 2), 0.02)
    kind, back = decode(encode(chunk))
    assert kind == "chunk" and (back.t_obs, back.t_release, back.dt) == (1.25, 1.3, 0.02)
    assert np.array_equal(back.targets, chunk.targets) and back.targets.dtype == np.float32
    plan = Plan(0.5, 0.6, {"k0": np.ones((2, 3)), "v0": np.zeros(4)}, step=1, refused=None)
    kind, back = decode(encode(plan))
    assert kind == "plan" and back.step == 1 and not back.done and back.refused is None
    assert sorted(back.conditioning) == ["k0", "v0"]
    assert np.array_equal(back.conditioning["k0"], np.ones((2, 3)))
    kind, (t, obs, none) = decode(encode({"policy": np.ones((1, 5))}, t=0.04))
    assert kind == "observation" and t == 0.04 and obs["policy"].shape == (1, 5) and none is None
    # a System 1 request: the observation with the plan it follows
    kind, (t, obs, with_plan) = decode(encode({"policy": np.ones((1, 5))}, 0.06, plan))
    assert with_plan.step == 1 and np.array_equal(with_plan.conditioning["v0"], np.zeros(4))


def test_torch_tensors_travel_as_arrays():
    import torch

    plan = Plan(0.0, 0.1, {"k0": torch.ones(1, 2, 3), "v0": torch.zeros(1, 2, 3)})
    _, back = decode(encode(plan))
    assert isinstance(back.conditioning["k0"], np.ndarray)
    assert back.conditioning["k0"].shape == (1, 2, 3) and back.conditioning["k0"].sum() == 6.0


def test_garbage_is_a_one_line_error_not_a_crash():
    with pytest.raises(UserError, match="hierarchy message"):
        decode(b"\x00\x01")
    with pytest.raises(UserError, match="hierarchy message"):
        decode(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}")
    with pytest.raises(UserError, match="not a JSON object"):
        decode(b"\x02\x00\x00\x00\x00\x00\x00\x00[]")


def test_a_served_system_answers_while_the_loop_never_waits():
    import socket

    with socket.socket() as s:  # a free port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = threading.Event()

    def slow_system1(t, obs, plan):  # 50 ms per chunk, as a slow System 1 might take
        time.sleep(0.05)
        targets = np.full((4, 1), float(obs["policy"][0, 0]))
        return Chunk(t, t + 0.05, targets, 0.02)

    server = threading.Thread(
        target=serve, args=(f"tcp://127.0.0.1:{port}", slow_system1, done.is_set), daemon=True
    )
    server.start()
    remote = RemoteChannel(f"tcp://127.0.0.1:{port}")
    try:
        remote.submit({"policy": np.array([[7.0]])}, 0.0)
        start = time.perf_counter()
        assert remote.newest() is None  # nothing yet, and asking did not wait
        assert time.perf_counter() - start < 0.02
        deadline = time.perf_counter() + 5.0
        while remote.newest() is None and time.perf_counter() < deadline:
            time.sleep(0.005)
        chunk = remote.newest()
        assert chunk is not None and chunk.t_obs == 0.0 and chunk.targets[0, 0] == 7.0
        assert remote.in_flight == 0
    finally:
        done.set()
        remote.close()
        server.join(timeout=2)


def test_a_real_clock_episode_with_both_upper_systems_served():
    """System 2 and System 1 each served on their own port (threads here; processes or other
    machines in use), System 0 and the physics paced to the wall clock. Timings are not
    asserted (they belong in benchmarks); the plumbing is: every step is taken, chunks arrive
    and are used, System 1 gets System 2's plan with its request."""
    import socket

    from physiflow.hierarchy.runtime import run_episode_realtime
    from tests.hierarchy.test_runtime import Clock

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    done = threading.Event()
    seen_plans = []

    def system2(t, obs, plan):
        return Plan(t, t, np.array([float(obs["policy"][0, 0])]))

    def system1(t, obs, plan):
        seen_plans.append(plan)
        return Chunk(t, t, (float(obs["policy"][0, 0]) + 0.02 * np.arange(10))[:, None], 0.02)

    servers = [
        threading.Thread(
            target=serve, args=(f"tcp://127.0.0.1:{port}", fn, done.is_set, 5), daemon=True
        )
        for port, fn in zip(ports, (system2, system1), strict=True)
    ]
    for s in servers:
        s.start()
    remote2, remote1 = (RemoteChannel(f"tcp://127.0.0.1:{p}") for p in ports)

    def system0(chunk, t, obs):
        return np.array([[-1.0 if chunk is None else float(chunk.at(t)[0, 0])]])

    try:
        episode = run_episode_realtime(Clock(), remote2, remote1, system0)
    finally:
        done.set()
        remote2.close()
        remote1.close()
        for s in servers:
            s.join(timeout=2)
    assert episode.steps == 30 and len(episode.lateness_s) == 30
    assert np.isfinite(episode.chunk_age_s).any()  # chunks arrived and System 0 used them
    assert seen_plans and all(p is not None and p.conditioning.shape == (1,) for p in seen_plans)
    assert episode.real_time_factor > 0 and episode.missed_deadlines >= 0


def test_a_system_that_is_gone_never_blocks_the_control_loop():
    """No server at the address (its process died): sends do not block, an unanswered
    request is given up after the timeout, and the newest message stays what it was."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    channel = RemoteChannel(f"tcp://127.0.0.1:{port}", timeout_s=0.05)
    start = time.perf_counter()
    for _ in range(3):
        channel.submit({"x": np.zeros(2)}, 0.0)
        assert channel.newest() is None
    time.sleep(0.06)
    channel.newest()
    assert channel.in_flight == 0 and channel.lost + channel.dropped >= 1
    assert time.perf_counter() - start < 1.0
    channel.close()


def test_missed_deadlines_are_matched_to_the_hosts_steal():
    """Step 2 starts 30 ms late (missed: 32 ms > 20 ms) and the core's steal counter moved
    after step 3, a tick later: booked to the host. Step 0's miss had no steal near it."""
    from physiflow.hierarchy.real import missed_under_steal

    lateness = [0.0, 0.0, 0.030, 0.0, 0.0, 0.0, 0.0]
    work = [0.025, 0.002, 0.002, 0.002, 0.002, 0.002, 0.002]
    steal = [0.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.01]
    assert missed_under_steal(lateness, work, steal, dt=0.02) == 1
    assert missed_under_steal(lateness, work, [0.0] * 7, dt=0.02) == 0
    assert missed_under_steal(lateness, work, [], dt=0.02) == 0
