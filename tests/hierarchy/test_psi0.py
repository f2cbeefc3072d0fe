"""System 2's decisions (``StepDecider``) on hand-made answers of its heads."""

import numpy as np
import torch

from physiflow.hierarchy.psi0 import Psi0System2, StepDecider
from physiflow.vla.model import VLA, VLAConfig


def test_a_step_moves_on_once_done_has_held_for_hold_s():
    d = StepDecider(hold_s=0.2, threshold=0.5, refuse_calls=3)
    answers = [(0.0, 0.9), (0.1, 0.9), (0.2, 0.2), (0.3, 0.9), (0.4, 0.9), (0.5, 0.9)]
    steps = []
    for t, p_done in answers:
        d.update(t, p_done, p_refuse=0.0, steps=2)
        steps.append(d.step)
    # 0.0-0.1 held 0.1 s, broken at 0.2; held again from 0.3, 0.2 s at 0.5: step two
    assert steps == [0, 0, 0, 0, 0, 1] and not d.finished
    for t in (0.6, 0.7, 0.8):
        d.update(t, 0.9, 0.0, 2)
    assert d.finished and d.step == 1  # the last step done: the instruction is


def test_refusal_is_decided_on_the_mean_of_the_first_answers_then_kept():
    d = StepDecider(refuse_calls=3)
    d.update(0.0, 0.0, 0.9, 1)  # one answer is not enough
    assert d.refused is None and d.deciding_refusal
    d.update(0.2, 0.0, 0.1, 1)  # mean 0.5: not above the threshold
    d.update(0.4, 0.0, 0.8, 1)  # mean 0.6: refused
    assert d.refused is not None and not d.deciding_refusal
    d = StepDecider(refuse_calls=3)
    for t in (0.0, 0.2, 0.4):
        d.update(t, 0.0, 0.2, 1)
    d.update(0.6, 0.0, 1.0, 1)  # after the first three answers, no new vote
    assert d.refused is None and not d.deciding_refusal


class _Upper:
    """The parts of ``UpperModel`` System 2 uses, around a tiny VLA."""

    def __init__(self, model):
        self.model = model

    def lang(self, text):
        return torch.randn(1, 4, self.model.cfg.lang_dim), torch.ones(1, 4, dtype=torch.bool)

    def state(self, obs):
        return torch.zeros(1, self.model.cfg.state_dim)

    def clauses(self, text):
        return None  # the model reads the whole instruction


def _two_step_vla() -> VLA:
    """A tiny Psi0-split VLA with two-step heads, seeded."""
    torch.manual_seed(0)
    cfg = VLAConfig(
        state_dim=3, action_dim=2, chunk=6, image_size=16, width=16, heads=2, depth=1,
        vit_depth=1, lang_dim=8, state_in="expert", max_steps=2,
    )  # fmt: skip
    return VLA(cfg).eval()


def test_an_impossible_later_clause_is_refused_from_its_own_steps_prefix():
    """The refuse head answers "impossible" only on the second step's prefix: System 2 asks
    it there too while it decides, and refuses while the robot is still on step one."""
    model = _two_step_vla()

    def heads(h, keep, state, step, lang=None, lang_mask=None):
        refuse = torch.tensor([10.0 if int(step[0]) == 1 else -10.0])
        return torch.tensor([-10.0]), refuse, torch.tensor([[0.0, 10.0]])  # two steps

    model.heads = heads
    system2 = Psi0System2(_Upper(model), dt=0.02)
    obs = {"image": np.zeros((16, 16, 3), np.uint8), "instruction": "a, then b"}
    for t in (0.0, 0.2):
        *_, refused = system2({**obs, "t": t})
    assert refused is not None and system2.step == 0


def test_a_split_instruction_is_read_clause_by_clause_and_its_clauses_are_its_steps():
    """With a clause tagger (``split_clauses``), each step's prefix reads that step's clause
    alone, the refusal is asked of the later clause's own words, and the instruction has as
    many steps as clauses whatever the count head says."""
    model = _two_step_vla()
    read = []

    class Split(_Upper):
        def clauses(self, text):
            return ["touch red", "raise arm"]

        def lang(self, text):
            read.append(text)
            return super().lang(text)

    def heads(h, keep, state, step, lang=None, lang_mask=None):
        return torch.tensor([10.0]), torch.tensor([-10.0]), torch.tensor([[10.0, 0.0]])  # 1?

    model.heads = heads
    system2 = Psi0System2(Split(model), dt=0.02)
    obs = {"image": np.zeros((16, 16, 3), np.uint8), "instruction": "touch red, then raise arm"}
    finished = []
    for t in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5):
        _, step, done, refused = system2({**obs, "t": t})
        assert refused is None
        finished.append((step, done))
    assert read[:2] == ["touch red", "raise arm"]  # step 0's prefix, then the later refusal
    assert finished == [(0, False), (0, False), (1, False), (1, False), (1, False), (1, True)]
    assert read[-1] == "raise arm" and system2.last["steps"] == 2
