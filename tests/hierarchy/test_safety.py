"""System 0's targets when System 1 goes quiet: hold, then ease to the safe pose."""

import numpy as np
import pytest

from physiflow.errors import UserError
from physiflow.hierarchy import Chunk
from physiflow.hierarchy.safety import Staleness, upper_body_targets

SAFE = np.array([0.0, 0.0])
CHUNK = Chunk(t_obs=1.0, t_release=1.02, targets=np.array([[1.0, 2.0], [3.0, 4.0]]), dt=0.1)
SLOW = Staleness(hold_s=0.2, ease_s=0.4)


def test_inside_the_chunk_its_own_targets():
    assert upper_body_targets(CHUNK, 1.05, SAFE, SLOW)[0].tolist() == [1.0, 2.0]
    assert upper_body_targets(CHUNK, 1.15, SAFE, SLOW)[0].tolist() == [3.0, 4.0]


def test_past_its_end_hold_then_ease_then_rest():
    # the chunk ends at 1.2: held to 1.4, halfway to the safe pose at 1.6, there from 1.8 on
    at = {t: upper_body_targets(CHUNK, t, SAFE, SLOW)[0] for t in (1.3, 1.4, 1.6, 1.8, 5.0)}
    assert at[1.3].tolist() == [3.0, 4.0] and at[1.4].tolist() == pytest.approx([3.0, 4.0])
    assert at[1.6].tolist() == pytest.approx([1.5, 2.0])
    assert at[1.8].tolist() == pytest.approx([0.0, 0.0]) and at[5.0].tolist() == [0.0, 0.0]


def test_the_lookahead_runs_past_the_end_the_same_way():
    rows = upper_body_targets(CHUNK, 1.15, SAFE, Staleness(hold_s=0.0, ease_s=0.2), lookahead=3)
    # 1.15 in the chunk; 1.25, 1.35 eased by 0.25 and 0.75; 1.45 at the safe pose
    assert rows[:, 0].tolist() == pytest.approx([3.0, 2.25, 0.75, 0.0])


def test_before_any_chunk_the_safe_pose():
    assert upper_body_targets(None, 0.0, SAFE, lookahead=2).tolist() == [[0.0, 0.0]] * 3


def test_bad_settings_are_one_line_errors():
    with pytest.raises(UserError, match="hold_s must be finite and >= 0"):
        Staleness(hold_s=-1.0)
