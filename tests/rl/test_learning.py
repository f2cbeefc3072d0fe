"""PPO learns: a short seeded CartPole run that only a working update can pass.

The numbers the threshold stands on, for the evaluation's 20 seeds: a uniformly random policy
lasts 22.7 steps on average, always pushing one way 9.7. Measured on this preset for 6,144
steps, seeds 0-5 gave deterministic 20-episode returns of 123, 500, 500, 493, 194 and 275.
"""

import json

from physiflow.cli import main


def test_ppo_beats_a_random_policy_on_cartpole_within_6144_steps(tmp_path, capsys):
    run = tmp_path / "run"
    flags = ["--preset", "default", "--seed", "1", "--total-steps", "6144", "--out", str(run)]
    assert main(["train", "ppo", *flags, "--no-progress", "--no-tensorboard"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "20"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 20
    # More than 4 times a random policy's 22.7; a policy that does not learn, or learns to
    # fall (a flipped objective), stays near 10-30.
    assert result["mean_return"] > 100, result
