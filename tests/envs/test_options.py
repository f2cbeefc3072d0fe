"""Task options (``--env-option PATH=VALUE``) parsed by tyro against the task's config."""

import dataclasses

import pytest

from physiflow.envs.g1.reach import ReachConfig
from physiflow.envs.g1.stand import PushConfig, StandConfig
from physiflow.envs.g1.walk import WalkConfig
from physiflow.envs.options import apply_options
from physiflow.errors import UserError


def test_values_are_parsed_by_the_field_types():
    cfg = apply_options(
        StandConfig(),
        (
            "push.force_n=40,120",
            "randomization.action_delay_steps=0,0",
            "episode_s=5",
            "actuated=all",
            "push.enabled=0",
            "randomization.enabled=TRUE",
            "rewards.fall=-2.5",
        ),
    )
    assert cfg.push.force_n == (40.0, 120.0) and isinstance(cfg.push.force_n[0], float)
    assert cfg.randomization.action_delay_steps == (0, 0)
    assert isinstance(cfg.randomization.action_delay_steps[0], int)
    assert cfg.episode_s == 5.0 and cfg.max_steps == 250  # 5 s at 50 Hz
    assert cfg.actuated == "all"
    assert cfg.push.enabled is False and cfg.randomization.enabled is True
    assert cfg.rewards.fall == -2.5
    # Everything not named keeps its value.
    assert cfg.push.interval_s == (3.0, 6.0) and cfg.rewards.upright == 1.0
    assert cfg.randomization.friction == (0.5, 1.25) and cfg.sim_dt == 0.002


def test_negative_numbers_and_dashes_are_values():
    cfg = apply_options(WalkConfig(), ("command_vx=-1,-0.5", "command_yaw=-0.25,0"))
    assert cfg.command_vx == (-1.0, -0.5) and cfg.command_yaw == (-0.25, 0.0)
    with pytest.raises(UserError, match="actuated must be 'lower' or 'all', got '--help'"):
        apply_options(StandConfig(), ("actuated=--help",))


def test_the_given_config_is_the_default():
    # g1-walk's pushes are weaker than g1-stand's; setting one push field keeps the others.
    walk = apply_options(WalkConfig(), ("push.enabled=false",))
    assert walk.push == PushConfig(enabled=False, force_n=(20.0, 60.0))
    calm = dataclasses.replace(StandConfig(), init_noise=0.0)
    assert apply_options(calm, ("episode_s=2",)).init_noise == 0.0
    assert apply_options(calm, ()) is calm


def test_options_are_applied_together():
    # sim_dt=0.003 alone does not divide ctrl_dt=0.02; with ctrl_dt=0.03 it does, 10 substeps.
    cfg = apply_options(StandConfig(), ("sim_dt=0.003", "ctrl_dt=0.03"))
    assert cfg.substeps == 10 and cfg.max_steps == 667  # 20 s / 0.03 s, rounded
    with pytest.raises(UserError, match="ctrl_dt 0.02 must be a multiple of sim_dt 0.003"):
        apply_options(StandConfig(), ("sim_dt=0.003",))
    # A later option wins over an earlier one for the same field.
    assert apply_options(StandConfig(), ("push.enabled=0", "push.enabled=1")).push.enabled


@pytest.mark.parametrize(
    ("config", "option", "message"),
    [
        (StandConfig(), "push.enabled=maybe", "'push.enabled=maybe': 'maybe' is not a bool"),
        (StandConfig(), "push.enabled=--help", "'--help' is not a bool"),
        (StandConfig(), "sim_dt=fast", "'sim_dt=fast': 'fast' is not a float"),
        (
            StandConfig(),
            "push.force_n=1",
            "'push.force_n=1': expected 2 comma-separated values \\(float, float\\), got '1'",
        ),
        (StandConfig(), "push.force_n=1,2,3", "expected 2 comma-separated values"),
        (StandConfig(), "push.force_n=a,b", "expected 2 comma-separated values"),
        (
            ReachConfig(),
            "num_balls=2.5,3",
            "'num_balls=2.5,3': expected 2 comma-separated values \\(int, int\\), got '2.5,3'",
        ),
        (
            StandConfig(),
            "randomization.nope=1",
            "Randomization has no option 'nope'; expected one of enabled, friction, mass_scale, "
            "motor_strength, obs_noise, action_delay_steps, velocity_noise$",
        ),
        (WalkConfig(), "nope=1", "WalkConfig has no option 'nope'; expected one of sim_dt, "),
        (StandConfig(), "push=1", "push is a group; set one of its fields"),
        (StandConfig(), "sim_dt.x=1", "sim_dt has no fields"),
        (StandConfig(), "=1", "expected PATH=VALUE"),
        (StandConfig(), "push.force_n=-5,100", r"push.force_n must be finite \(low, high\)"),
        (ReachConfig(), "hold_s=-1", "hold_s must be finite and >= 0, got -1.0"),
    ],
)
def test_bad_options_are_one_line_errors_and_print_nothing(config, option, message, capsys):
    with pytest.raises(UserError, match=message) as e:
        apply_options(config, (option,))
    assert "\n" not in str(e.value)
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""  # no tyro help screen or error box


def test_the_bad_option_among_several_is_named():
    with pytest.raises(UserError, match="^--env-option 'sim_dt=fast': 'fast' is not a float$"):
        apply_options(StandConfig(), ("push.enabled=true", "sim_dt=fast", "episode_s=3"))
