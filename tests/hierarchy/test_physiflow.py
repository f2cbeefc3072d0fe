"""PhysiFlow's assembly in the hierarchy: a tiny System 2/1 trained on synthetic frames of the
scene's shapes drives the free-standing G1 under the shipped System 0 for a second; the wrong
kind of checkpoint and a model of other shapes are one-line errors."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from physiflow.cli import main
from physiflow.errors import UserError
from physiflow.hierarchy.assembly import Assembly, AssemblyConfig, make_env
from physiflow.hierarchy.commands import Faults
from physiflow.hierarchy.physiflow import physiflow_systems

SYSTEM0 = Path("checkpoints/g1-balance")
TINY = ["--chunk", "8", "--width", "16", "--heads", "2", "--vit-depth", "1", "--depth", "1"]
TINY += ["--latent", "4", "--flow-depth", "1", "--embed", "8", "--no-progress", "--steps", "2"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from physiflow.il.dataset import DatasetWriter, Feature

    root = tmp_path_factory.mktemp("pf")
    features = {
        "observation.state": Feature("float32", (34,)),
        "action": Feature("float32", (14,)),
        "observation.images.head": Feature("image", (64, 64, 3)),
        "observation.step": Feature("float32", (1,)),
        "observation.at_goal": Feature("float32", (1,)),
        "observation.possible": Feature("float32", (1,)),
        "observation.num_steps": Feature("float32", (1,)),
    }
    w = DatasetWriter(root / "ds", fps=50, features=features, env_options=("palm_frame=head",))
    rng = np.random.default_rng(0)
    for _ in range(3):
        t = 10
        w.add_episode(
            {
                "observation.state": rng.normal(size=(t, 34)).astype(np.float32),
                "action": 0.05 * rng.normal(size=(t, 14)).astype(np.float32),
                "observation.images.head": rng.integers(0, 255, (t, 64, 64, 3), dtype=np.uint8),
                "observation.step": np.zeros((t, 1), np.float32),
                "observation.at_goal": (np.arange(t) >= t - 3).astype(np.float32)[:, None],
                "observation.possible": np.ones((t, 1), np.float32),
                "observation.num_steps": np.ones((t, 1), np.float32),
            },
            task="raise your right arm",
        )
    w.close()
    out = root / "run"
    assert (
        main(["train", "physiflow", "--dataset", str(root / "ds"), "--out", str(out), *TINY]) == 0
    )
    return out


@pytest.mark.parametrize("mode", ["ensemble", "rtc"])
def test_the_physiflow_assembly_runs_an_episode_and_the_robot_stands(tiny, mode):
    env = make_env(("push.enabled=false", "episode_s=1"), seed=3)
    cfg = AssemblyConfig(name="physiflow", physiflow=tiny, system0=SYSTEM0, mode=mode)
    assembly = Assembly(cfg, env)
    episode = assembly.run(3)
    env.close()
    assert not episode.fell and episode.steps == 50
    kinds = {(e.system, e.kind) for e in episode.events}
    assert ("system2", "release") in kinds and ("system1", "release") in kinds
    assert len(assembly.system2.seconds) >= 4 and len(assembly.system1.seconds) >= 9


def test_wrong_checkpoints_for_the_physiflow_roles_are_one_line_errors(tiny, tmp_path):
    env = make_env(seed=0)
    with pytest.raises(UserError, match="need a physiflow checkpoint"):
        physiflow_systems(SYSTEM0, 0.02, env=env)
    env.close()
    with pytest.raises(UserError, match="--name must be psi0 or physiflow"):
        AssemblyConfig(name="helix")


def test_each_assembly_runs_at_its_own_rates_unless_told_otherwise():
    """Psi0: System 2 at 5 Hz, System 1 at 10 Hz; PhysiFlow (text 4.2.2): 10 Hz and 50 Hz.
    Given timings win; faults applied to a config keep its assembly's rates."""
    from physiflow.hierarchy.clock import Timing
    from physiflow.hierarchy.runtime import Timings

    periods = {
        name: (c.timings.system2.period_s, c.timings.system1.period_s)
        for name, c in (("psi0", AssemblyConfig()), ("physiflow", AssemblyConfig("physiflow")))
    }
    assert periods == {"psi0": (0.2, 0.1), "physiflow": (0.1, 0.02)}
    given = Timings(system2=Timing(0.5), system1=Timing(0.05))
    assert AssemblyConfig("physiflow", timings=given).timings == given
    stalled = dataclasses.replace(
        AssemblyConfig("physiflow"),
        timings=Faults(stall2=(1.0, 2.0)).apply(AssemblyConfig("physiflow").timings, 0.02),
    )
    assert stalled.timings.system1.period_s == 0.02
    assert stalled.timings.system2.stalls


def test_rtc_inpainting_weights_by_hand():
    """Guide.inpainting, shared by both assemblies' System 1: frozen rows at 1, the rest of
    the replaced plan at c (e^c - 1) / (e - 1) with c = 1 - i / (n + 1), then nothing."""
    from physiflow.hierarchy.execution import Guide

    plan = np.arange(4.0)[:, None] * np.ones((1, 2))
    target, weights = Guide(0.0, plan, frozen=1).inpainting(6)
    np.testing.assert_allclose(weights, [1.0, 0.4876, 0.18877, 0.041325, 0.0, 0.0], atol=1e-4)
    np.testing.assert_array_equal(target[:4], plan)
    np.testing.assert_array_equal(target[4:], plan[[3, 3]])


def test_the_scene_options_of_the_demonstrations_follow_the_model_into_the_hierarchy(tiny):
    """Demonstrations recorded with palm_frame=head say so in info.json; the model trained on
    them keeps it in its meta, and the hierarchy makes its scene with it."""
    from physiflow.hierarchy.assembly import _WORKER, _assembly, trained_options
    from physiflow.il.dataset import Dataset

    assert Dataset(tiny.parent / "ds").env_options == ("palm_frame=head",)
    cfg = AssemblyConfig(name="physiflow", physiflow=tiny, system0=SYSTEM0)
    assert trained_options(cfg) == ("palm_frame=head",)
    assembly = _assembly((cfg, ("episode_s=1",), 0, None, None, None))
    assert assembly.env.cfg.palm_frame == "head"
    _WORKER.pop("assembly").env.close()
    _WORKER.pop("init")
    assert trained_options(AssemblyConfig(vla=None)) == ()


def test_the_option_system0_s_actions_need_comes_with_it_into_the_scene(tmp_path):
    """A System 0 trained under g1-wholebody's posture prior (a student's meta, or a PPO
    model spec's action space) makes the hierarchy's scene with the prior; not in the
    Helix-style dual ablation, which has no System 0."""
    import json

    from physiflow.hierarchy.assembly import trained_options

    student, ppo = tmp_path / "student", tmp_path / "ppo"
    for path, meta in (
        (student, {"kind": "student", "action_reference": "posture_prior=true"}),
        (ppo, {"model_spec": {"action_space": {"reference": "posture_prior=true"}}}),
    ):
        path.mkdir()
        (path / "meta.json").write_text(json.dumps(meta))
    for path in (student, ppo):
        cfg = AssemblyConfig(vla=None, scene="g1-reach-wholebody", system0=path)
        assert trained_options(cfg) == ("posture_prior=true",)
    dual = AssemblyConfig(vla=None, scene="g1-reach-wholebody", system0=ppo, dual=True)
    assert trained_options(dual) == ()
    legs = tmp_path / "legs"  # a reference of two options gives both
    legs.mkdir()
    reference = "posture_prior=true posture_waist=false"
    (legs / "meta.json").write_text(json.dumps({"action_reference": reference}))
    cfg = AssemblyConfig(vla=None, scene="g1-reach-wholebody", system0=legs)
    assert trained_options(cfg) == ("posture_prior=true", "posture_waist=false")
