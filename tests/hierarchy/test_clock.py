"""The virtual clock: a known latency and fault schedule gives a known sequence of releases."""

import numpy as np
import pytest

from physiflow.errors import UserError
from physiflow.hierarchy import Channel, Chunk, Timing


def _drive(channel: Channel, until: float, dt: float = 0.02):
    """Tick a consumer every ``dt`` s; return (requests, releases, what it saw each tick)."""
    seen = []
    for k in range(round(until / dt)):
        t = k * dt
        if channel.due(t):
            channel.submit(t, lambda t_obs, t_release: t_obs)  # the message: its obs time
        seen.append(channel.newest(t))
    requests = [round(e.t, 6) for e in channel.events if e.kind == "request"]
    releases = [round(e.t, 6) for e in channel.events if e.kind == "release"]
    return requests, releases, seen


def test_period_and_latency_without_faults():
    # 10 Hz, 30 ms per request: requests at 0, 0.1, ...; each released 30 ms later
    requests, releases, seen = _drive(Channel("s2", Timing(0.1, (0.03, 0.03))), 0.5)
    assert requests == [0.0, 0.1, 0.2, 0.3, 0.4]
    assert releases == [0.03, 0.13, 0.23, 0.33, 0.43]
    # the consumer at 0.02 has nothing yet; at 0.04 it has the request of t = 0; at 0.12 still
    # that one (the next is released at 0.13), at 0.14 the request of t = 0.1
    assert seen[1] is None and seen[2] == 0.0 and seen[6] == 0.0 and seen[7] == 0.1


def test_a_stall_delays_the_request_in_flight_and_skips_requests():
    timing = Timing(0.1, (0.03, 0.03), stalls=((0.25, 0.2),))
    requests, releases, seen = _drive(Channel("s2", timing), 0.72)
    # no request starts inside the stall [0.25, 0.45); the first after it is at the tick 0.46
    assert requests == [0.0, 0.1, 0.2, 0.46, 0.56, 0.66]
    assert releases == [0.03, 0.13, 0.23, 0.49, 0.59, 0.69]
    assert seen[round(0.48 / 0.02)] == 0.2  # stale by 0.28 s, but still the newest
    # a request begun 10 ms before the stall works 10 ms, waits it out, then works 20 ms more
    assert Channel("s", timing)._finish_time(0.24, 0.03) == pytest.approx(0.47)
    assert [e.kind for e in Channel("s", timing).events] == []


def test_after_a_crash_nothing_more_is_released():
    channel = Channel("s1", Timing(0.1, (0.05, 0.05), crash_s=0.32))
    requests, releases, seen = _drive(channel, 0.8)
    # the request of 0.3 would be released at 0.35, after the crash: lost
    assert requests == [0.0, 0.1, 0.2, 0.3] and releases == [0.05, 0.15, 0.25]
    assert seen[-1] == 0.2
    assert [e.kind for e in channel.events if e.kind == "crash"] == ["crash"]


def test_seeded_latencies_repeat():
    def run(seed):
        return _drive(Channel("s2", Timing(0.1, (0.01, 0.09)), seed=seed), 2.0)[1]

    assert run(3) == run(3) and run(3) != run(4)
    gaps = np.diff(run(3))
    assert gaps.min() > 0.0  # one request at a time: releases are ordered


def test_a_chunk_gives_the_target_due_now_and_its_lookahead():
    chunk = Chunk(t_obs=1.0, t_release=1.03, targets=np.arange(5.0)[:, None], dt=0.02)
    assert chunk.index(1.0) == 0 and chunk.index(1.059) == 2
    assert chunk.at(1.06, lookahead=2)[:, 0].tolist() == [3.0, 4.0, 4.0]  # past its end: hold
    assert chunk.end == pytest.approx(1.1)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"period_s": 0.0}, "period_s must be finite and > 0"),
        ({"period_s": 0.1, "latency_s": (0.2, 0.1)}, "latency_s must be finite"),
        ({"period_s": 0.1, "stalls": ((1.0, 0.0),)}, "a stall needs"),
    ],
)
def test_bad_timings_are_one_line_errors(kwargs, match):
    with pytest.raises(UserError, match=match):
        Timing(**kwargs)
