"""Chunk execution across delay: what each mode plays, step by step, for chunks whose numbers
are the times they were computed for."""

import numpy as np
import pytest

from physiflow.errors import UserError
from physiflow.hierarchy import Chunk
from physiflow.hierarchy.execution import Executor
from physiflow.hierarchy.safety import Staleness

DT = 0.1


def ramp(t_obs: float, t_release: float, offset: float = 0.0, n: int = 10) -> Chunk:
    """Row k is the time it is due for (plus ``offset``): a chunk that knows the clock."""
    times = t_obs + DT * np.arange(n)
    return Chunk(t_obs, t_release, (times + offset)[:, None], DT)


def play(executor, t, chunk=None):
    return float(executor.targets(chunk, t)[0, 0])


def test_latest_skips_the_rows_that_fell_due_during_the_delay():
    ex = Executor("latest", np.zeros(1), lookahead=2)
    c = ramp(0.0, 0.3)
    # released at 0.3: its row for 0.3 plays, not its first row
    assert play(ex, 0.3, c) == pytest.approx(0.3)
    assert ex.targets(c, 0.4)[:, 0].tolist() == pytest.approx([0.4, 0.5, 0.6])


def test_sync_pauses_from_the_request_and_plays_the_new_chunk_from_its_start():
    ex = Executor("sync", np.zeros(1), lookahead=0)
    first = ramp(0.0, 0.0)
    assert play(ex, 0.0, first) == 0.0 and play(ex, 0.1, first) == pytest.approx(0.1)
    ex.requested(0.2)  # System 1 asked: hold what was played last until the answer
    assert play(ex, 0.2, first) == pytest.approx(0.1) and play(ex, 0.3, first) == pytest.approx(0.1)
    second = ramp(0.2, 0.35, offset=10.0)
    assert play(ex, 0.4, second) == pytest.approx(10.2)  # its first row, at its arrival
    assert play(ex, 0.5, second) == pytest.approx(10.3)


def test_ensemble_weights_older_chunks_higher():
    ex = Executor("ensemble", np.zeros(1), lookahead=0, ensemble_m=np.log(2.0))
    ex.targets(ramp(0.0, 0.0), 0.0)
    # a second chunk disagreeing by +3: weights 1 (older) and 1/2 -> +1
    assert play(ex, 0.2, ramp(0.1, 0.2, offset=3.0)) == pytest.approx(0.2 + 1.0)


def two_columns(t_obs: float, offset: float) -> Chunk:
    """An arm column and a body-command column, both the ramp plus ``offset``."""
    c = ramp(t_obs, t_obs, offset)
    return Chunk(c.t_obs, c.t_release, np.repeat(c.targets, 2, axis=1), DT)


def test_ensemble_plays_the_newest_chunk_in_the_body_command_columns():
    ex = Executor("ensemble", np.zeros(2), lookahead=1, ensemble_m=np.log(2.0), newest_columns=1)
    ex.targets(two_columns(0.0, 0.0), 0.0)
    rows = ex.targets(two_columns(0.1, 3.0), 0.2)
    # The arm column votes (weights 1 and 1/2: +1), the body column is the newest chunk's.
    assert rows[:, 0].tolist() == pytest.approx([1.2, 1.3])
    assert rows[:, 1].tolist() == pytest.approx([3.2, 3.3])
    with pytest.raises(UserError, match="newest_columns"):
        Executor("ensemble", np.zeros(2), lookahead=0, newest_columns=-1)


def test_rtc_hands_system1_the_rest_of_the_plan_with_the_delay_frozen():
    ex = Executor("rtc", np.zeros(1), lookahead=0, rtc_freeze_s=0.3)
    ex.targets(ramp(0.0, 0.0), 0.0)
    guide = ex.requested(0.4)
    assert guide.frozen == 3 and guide.t0 == 0.4
    # rows for 0.4 .. 0.9: what the current plan will execute
    assert guide.targets[:, 0].tolist() == pytest.approx([0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    assert Executor("latest", np.zeros(1), 0).requested(0.0) is None


def test_past_the_newest_chunk_every_mode_holds_then_eases_to_the_safe_pose():
    for mode in ("sync", "latest", "ensemble", "rtc"):
        ex = Executor(mode, np.zeros(1), lookahead=0, staleness=Staleness(0.2, 0.2))
        c = ramp(0.0, 0.0, offset=1.0, n=2)  # ends at 0.2, last row 1.1
        ex.targets(c, 0.0)
        assert play(ex, 0.3, c) == pytest.approx(1.1)  # held
        assert play(ex, 0.5, c) == pytest.approx(0.55)  # halfway
        assert play(ex, 1.0, c) == pytest.approx(0.0)  # at rest


def test_unknown_mode_is_a_one_line_error():
    with pytest.raises(UserError, match="execution mode must be one of sync, latest"):
        Executor("fastest", np.zeros(1), 0)


def test_mean_squared_jerk_of_a_cubic_is_its_constant_third_derivative_squared():
    from physiflow.hierarchy.execution import mean_squared_jerk

    dt = 0.5
    t = dt * np.arange(6)
    # x = t^3 has x''' = 6 everywhere, and the third finite difference of a cubic is exact:
    # 6 dt^3 / dt^3 = 6, squared 36; the second dimension, 2 t^3 - t, gives 12^2 = 144.
    rows = np.stack([t**3, 2 * t**3 - t], axis=1)
    assert mean_squared_jerk(rows, dt) == pytest.approx((36 + 144) / 2)
    assert mean_squared_jerk(rows[:3], dt) is None


def test_the_executor_keeps_every_step_it_played():
    ex = Executor("latest", np.zeros(1), lookahead=0)
    for k in range(5):
        play(ex, DT * k, ramp(0.0, 0.0) if k == 0 else None)
    assert len(ex.executed) == 5
