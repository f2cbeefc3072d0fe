"""Typed, frozen PPO and training configs, validated on construction, and named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from physiflow.errors import UserError


class ConfigError(UserError):
    """A config value is out of range."""


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class PPOConfig:
    """PPO-Clip with GAE (text §3.2). Flag names follow the text's symbols."""

    num_envs: int = 16
    """Parallel environments per rank."""
    num_steps: int = 32
    """Steps per environment per rollout (the longest episode in ``episode`` mode)."""
    rollout: Literal["steps", "episode"] = "steps"
    """``steps``: fixed-length rollouts across episode boundaries. ``episode``: one episode per
    update, the env reset before each (the text's loop; needs num_envs = 1)."""

    gamma: float = 0.99
    """Discount factor gamma."""
    gae_lambda: float = 0.95
    """GAE lambda: 0 is the one-step TD error, 1 the Monte-Carlo return minus V."""
    advantage: Literal["gae", "mc"] = "gae"
    """``gae``: A_t from GAE(gamma, lambda). ``mc``: the text's estimator, normalised Monte-Carlo
    returns minus the current critic's V(s_t), recomputed every epoch."""
    clip_eps: float = 0.2
    """Clip range epsilon of L^CLIP."""
    clip_value: bool = False
    """Clip the value update to +/- clip_eps around the rollout's values."""
    value_coef: float = 0.5
    """Weight of L^VF in the loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    advantage_norm: Literal["none", "rollout", "minibatch", "running"] = "rollout"
    """How GAE advantages are normalised: ``none``; to zero mean and unit std over the whole
    rollout once (rsl_rl's default) or over each minibatch (SB3, CleanRL); or ``running``:
    centred per rollout but scaled by the mean advantage variance of all rollouts so far. Once
    a policy stops failing, a rollout's advantages are only the critic's noise, and scaling them
    to unit variance turns it into full-size policy steps that can undo a solved task
    (CartPole with --normalize-obs: 2 of 24 final policies collapsed; 1 of 24 with ``running``,
    none with it and --max-grad-norm 0.25). ``mc`` advantages are never normalised."""

    lr: float = 3e-4
    """Adam learning rate."""
    lr_schedule: Literal["constant", "linear", "kl"] = "linear"
    """``linear`` anneals lr (and clip_eps when anneal_clip) to 0; ``kl`` adapts lr to keep
    the approximate KL near desired_kl."""
    lr_anneal_steps: int | None = None
    """Env steps over which the ``linear`` schedule anneals: the rate (and clip_eps with
    anneal_clip) reaches 0 at the larger of this and --total-steps; None: at --total-steps.
    The continuous default sets 1M, so that a shorter run learns at the rates the first steps
    of a 1M-step run have, instead of annealing faster the shorter it is (Hopper, 300k steps,
    seeds 0-2: 3288 / 3177 / 2122 against 1420 / 2159 / 1375 annealed over the 300k)."""
    anneal_clip: bool = False
    """Anneal clip_eps linearly to 0 together with a linear lr schedule."""
    desired_kl: float = 0.01
    """KL the ``kl`` schedule aims for."""
    target_kl: float | None = None
    """Stop the epoch loop early once the approximate KL exceeds this."""
    epochs: int = 10
    """K: passes over each rollout."""
    minibatch_size: int | None = 256
    """Samples per gradient step; None uses the whole rollout."""
    gradients: Literal["auto", "autograd", "analytic"] = "auto"
    """How the update differentiates the loss: ``autograd``; ``analytic``, the closed-form
    chain rule of ``physiflow.rl.analytic`` (an error where a loss term or a layer has none, e.g.
    the mirror loss); ``auto``: analytic where it applies, else autograd. Both give the same
    gradients to rounding; on CartPole's default networks a minibatch step (optimizer included)
    takes about 700 us analytic and 1,000-1,150 us with autograd."""
    max_grad_norm: float | None = 0.5
    """Clip the global gradient norm; None disables."""
    adam_eps: float = 1e-5

    layout: Literal["separate", "shared"] = "separate"
    """``shared``: the text's one-trunk network; ``separate``: actor and critic MLPs."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    critic_hidden_sizes: tuple[int, ...] | None = None
    """The critic's hidden layers when they differ from the actor's (``separate`` layout;
    None: the same as --hidden-sizes)."""
    activation: Literal["tanh", "relu", "elu"] = "tanh"
    init_log_std: float = 0.0
    """Initial log-std of the Gaussian policy (continuous actions)."""
    init_std: float | None = None
    """Initial std of the Gaussian as a fraction of each action dimension's half-range
    (high - low) / 2, instead of --init-log-std; needs a bounded action box."""
    action_bounds: Literal["env", "clip", "tanh"] = "env"
    """Bounded continuous actions. ``env``: the env gets the Gaussian's sample and clips it to
    its box; PPO's ratio is that of the unclipped sample (SB3, CleanRL). ``clip``: the policy
    clips the sample and PPO's ratio is that of the clipped action, the action the env
    executes (on a bound, the Gaussian's mass beyond it; Fujita & Maeda 2018). ``tanh``:
    the sample is squashed into the box (Andrychowicz et al. 2021)."""
    normalize_obs: bool = False
    """Running mean/std observation normalisation (stored in the model)."""
    obs_norm_update: Literal["rollout", "step"] = "rollout"
    """When the observation statistics absorb new observations: once per rollout (rsl_rl; the
    whole rollout is normalised alike) or after every env step (SB3's VecNormalize). Stored
    observations are the normalised ones either way, so PPO's ratio still starts at 1."""
    scale_rewards: bool = False
    """Divide rewards by the running std of the discounted return."""
    critic_obs: tuple[str, ...] = ("policy",)
    """Observation groups the critic reads (add ``privileged`` for an asymmetric critic)."""
    critic_warmup_iterations: int = 0
    """Updates that train only the critic (used with --init-actor, so that the first policy
    updates do not destroy a cloned skill on the advice of an untrained critic)."""
    bound_coef: float = 0.0
    """Weight of a penalty on the Gaussian's mean outside the action box, the mean over
    samples of sum_i max(|mu_i - c_i| / h_i - 1, 0)^2 with the box's centre c and half-range
    h (rl_games' bounds loss; Makoviychuk et al. 2021). Without it nothing stops a mean beyond
    a bound from drifting further, where every sample lands on the bound and that dimension's
    gradient vanishes. 0 disables it; needs a bounded action box."""
    symmetry_coef: float = 0.0
    """Weight of a mirror loss on the actor, ||mu(M_s s) - M_a mu(s)||^2, with the env's
    left-right reflections M_s, M_a (Mittal et al. 2024, "Symmetry Considerations for Learning
    Task Symmetric Robot Policies", https://arxiv.org/abs/2403.04359): what the policy learns
    for a push from one side it also learns for the mirrored push. 0 disables it."""
    actor_obs: tuple[str, ...] = ("policy",)
    """Observation groups the actor reads; a privileged *teacher* for distillation adds
    ``privileged`` here."""

    def __post_init__(self) -> None:
        _check(self.num_envs >= 1, f"--num-envs must be >= 1, got {self.num_envs}")
        _check(self.num_steps >= 1, f"--num-steps must be >= 1, got {self.num_steps}")
        _check(0.0 <= self.gamma <= 1.0, f"--gamma must lie in [0, 1], got {self.gamma}")
        _check(
            0.0 <= self.gae_lambda <= 1.0, f"--gae-lambda must lie in [0, 1], got {self.gae_lambda}"
        )
        _check(self.clip_eps > 0.0, f"--clip-eps must be > 0, got {self.clip_eps}")
        _check(self.lr > 0.0, f"--lr must be > 0, got {self.lr}")
        _check(
            self.lr_anneal_steps is None or self.lr_anneal_steps >= 1,
            f"--lr-anneal-steps must be >= 1, got {self.lr_anneal_steps}",
        )
        _check(self.epochs >= 1, f"--epochs must be >= 1, got {self.epochs}")
        _check(self.value_coef >= 0.0, f"--value-coef must be >= 0, got {self.value_coef}")
        _check(self.entropy_coef >= 0.0, f"--entropy-coef must be >= 0, got {self.entropy_coef}")
        _check(self.symmetry_coef >= 0.0, f"--symmetry-coef must be >= 0, got {self.symmetry_coef}")
        _check(self.bound_coef >= 0.0, f"--bound-coef must be >= 0, got {self.bound_coef}")
        # The mirror loss rebuilds raw observations with the normaliser's statistics at update
        # time; per-step statistics normalised each stored observation differently.
        _check(
            self.symmetry_coef == 0.0 or self.obs_norm_update == "rollout",
            "--symmetry-coef needs --obs-norm-update rollout (the mirror loss un-normalises "
            "stored observations with one set of statistics)",
        )
        _check(self.desired_kl > 0.0, f"--desired-kl must be > 0, got {self.desired_kl}")
        _check(len(self.hidden_sizes) >= 1, "--hidden-sizes needs at least one layer")
        if self.critic_hidden_sizes is not None:
            _check(
                len(self.critic_hidden_sizes) >= 1,
                "--critic-hidden-sizes needs at least one layer",
            )
            _check(
                self.layout == "separate",
                "--critic-hidden-sizes needs --layout separate (a shared trunk has one width)",
            )
        if self.init_std is not None:
            _check(self.init_std > 0, f"--init-std must be > 0, got {self.init_std}")
        if self.max_grad_norm is not None:
            _check(self.max_grad_norm > 0, f"--max-grad-norm must be > 0, got {self.max_grad_norm}")
        if self.rollout == "episode":
            _check(self.num_envs == 1, f"--rollout episode needs --num-envs 1, got {self.num_envs}")
            # Episodes end at different steps on different ranks; per-step statistics would
            # all-reduce a different number of times on each.
            _check(
                self.obs_norm_update == "rollout",
                "--obs-norm-update step needs --rollout steps",
            )
        if self.minibatch_size is not None:
            _check(
                self.minibatch_size >= 1,
                f"--minibatch-size must be >= 1, got {self.minibatch_size}",
            )
            if self.rollout == "steps":
                _check(
                    self.batch_size % self.minibatch_size == 0,
                    f"--minibatch-size {self.minibatch_size} must divide the batch "
                    f"num_envs x num_steps = {self.batch_size}",
                )

    @property
    def batch_size(self) -> int:
        """Transitions per rollout (per rank), in ``steps`` mode."""
        return self.num_envs * self.num_steps


@dataclass(frozen=True)
class TrainConfig:
    """``physiflow train ppo``: which env, how long, where to write."""

    env: str = "CartPole-v1"
    """Env id: a physiflow env or any Gymnasium id."""
    env_option: tuple[str, ...] = ()
    """Task options PATH=VALUE for the g1-* envs, e.g. ``push.force_n=30,120
    randomization.enabled=false`` (fields of the task's config; dots descend); a shorthand
    for the ``--task.*`` flags, applied after them."""
    task: Annotated[Any, tyro.conf.Suppress] = None
    """The task's config (``StandConfig``, ... for the g1-* envs; None: the task's defaults).
    On the command line its fields are typed flags, ``--task.push.force-n 30 120``."""
    seed: int = 0
    total_steps: int = 100_000
    """Environment steps to train for (summed over envs and ranks)."""
    out: Path | None = None
    """Run directory to write."""
    resume: Path | None = None
    """Continue the run in this directory from its latest checkpoint."""
    preset: str = "auto"
    """Named settings to start from; explicit flags override them. ``auto``: the preset named
    after the env if there is one, else ``default``."""
    device: str = "auto"
    """``auto`` (cuda if available), ``cpu`` or ``cuda[:i]``."""
    torch_threads: int = 1
    """CPU threads for torch; small networks run fastest on one."""
    log_interval: int = 1
    """Iterations between metrics rows."""
    save_interval: int = 25
    """Iterations between checkpoints (a final one is always written)."""
    keep_checkpoints: int = 3
    progress: bool = True
    """Show a progress bar on stderr."""
    tensorboard: bool = True
    init_actor: Path | None = None
    """Start the actor from a behaviour-cloning run (same hidden sizes and activation) or
    from a PPO run (same body; its actor's observation groups first, new ones start at
    zero weight, the critic is copied where it matches)."""
    init_actor_norm: Literal["adapt", "freeze"] = "adapt"
    """The observation statistics a PPO ``--init-actor`` brings: ``adapt`` caps their weight
    so that they follow a new task's observations within a few rollouts; ``freeze`` keeps
    them as loaded, for the same task under a changed setting. There, a policy that starts
    to fall shifts adapting statistics, and the shifted inputs make it fall more (g1-wholebody
    under ``posture_prior=true``: the means moved by up to 2 std in 20 updates of the critic
    alone, and the unchanged actor's mean episode length fell from 328 to 62 steps)."""
    ppo: Annotated[PPOConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=PPOConfig)
    """PPO's settings (flags without a prefix: ``--lr``, ``--clip-eps``, ...)."""

    def __post_init__(self) -> None:
        _check(self.total_steps >= 1, f"--total-steps must be >= 1, got {self.total_steps}")
        _check(self.log_interval >= 1, f"--log-interval must be >= 1, got {self.log_interval}")
        _check(self.save_interval >= 1, f"--save-interval must be >= 1, got {self.save_interval}")
        _check(self.keep_checkpoints >= 1, "--keep-checkpoints must be >= 1")
        _check(self.torch_threads >= 1, f"--torch-threads must be >= 1, got {self.torch_threads}")


def with_task_flags(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` as an instance of a TrainConfig whose ``task`` field has the env's task config
    type (so that tyro turns its fields into typed ``--task.*`` flags); ``cfg`` itself for
    envs without a task config."""
    from physiflow.envs.registry import task_config

    cls = task_config(cfg.env)
    if cls is None:
        return cfg
    typed = dataclasses.make_dataclass(
        "TrainConfig",
        [("task", cls, field(default_factory=cls))],
        bases=(TrainConfig,),
        frozen=True,
    )
    typed.__doc__ = TrainConfig.__doc__
    task = cfg.task if isinstance(cfg.task, cls) else cls()
    values = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    return typed(**{**values, "task": task})


def to_dict(cfg: TrainConfig) -> dict:
    """The config as ``config.json`` holds it."""
    from physiflow.utils.config import to_plain

    return to_plain(cfg)


def from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    ppo = dict(d.pop("ppo"))
    for key in ("hidden_sizes", "critic_hidden_sizes", "critic_obs", "actor_obs"):
        if ppo.get(key) is not None:
            ppo[key] = tuple(ppo[key])
    if "normalize_advantages" in ppo:
        # Configs from before advantage_norm took "none": a switch and a mode. There,
        # gradients "analytic" (the default) meant "closed form unless a term needs autograd".
        if not ppo.pop("normalize_advantages"):
            ppo["advantage_norm"] = "none"
        if ppo.get("gradients") == "analytic":
            ppo["gradients"] = "auto"
    known = {f.name for f in dataclasses.fields(PPOConfig)}
    unknown = set(ppo) - known
    if unknown:
        raise ConfigError(f"config has unknown PPO fields {sorted(unknown)}")
    for key in ("out", "resume", "init_actor"):
        d[key] = None if d.get(key) is None else Path(d[key])
    d["env_option"] = tuple(d.get("env_option", ()))
    if d.get("task") is not None:
        from physiflow.envs.registry import task_config
        from physiflow.utils.config import from_plain

        cls = task_config(d.get("env", TrainConfig.env))
        if cls is None:
            raise ConfigError(f"config has a task config, but env {d.get('env')!r} has none")
        d["task"] = from_plain(cls, d["task"])
    return TrainConfig(**d, ppo=PPOConfig(**ppo))


# -- presets -------------------------------------------------------------------------------


def _default() -> TrainConfig:
    # Tuned for wall-clock time to solve CartPole-v1 on a 2-core CPU, and for a final policy
    # that stays solved (benchmarks/ppo_cartpole.py, benchmarks/cartpole_robustness.py).
    # Observation normalisation halves the samples to solve; the running advantage scale and
    # the tighter gradient clip keep the solved policies from collapsing (0 of 24 seeds).
    return TrainConfig(
        total_steps=70_000,
        ppo=PPOConfig(
            num_envs=8,
            num_steps=32,
            gamma=0.98,
            gae_lambda=0.8,
            lr=3e-3,
            epochs=4,
            minibatch_size=64,
            lr_schedule="linear",
            anneal_clip=True,
            normalize_obs=True,
            advantage_norm="running",
            max_grad_norm=0.25,
        ),
    )


def _continuous() -> TrainConfig:
    # The default for continuous actions (Gymnasium's MuJoCo suite, any bounded box), from
    # what the literature measured rather than one task's tuning (Andrychowicz et al. 2021,
    # "What matters in on-policy RL", https://arxiv.org/abs/2006.05990; Huang et al. 2022,
    # "The 37 implementation details of PPO"): 2048 transitions per update (from 8 envs: one
    # network call per 8 env steps), 10 epochs of 64-sample minibatches, lr 3e-4 annealed to
    # 0 over 1M steps (or the run, if longer), advantages normalised per minibatch, gamma
    # 0.99, GAE lambda 0.95, observations normalised after every step and rewards scaled
    # (SB3's VecNormalize), separate 64x64 tanh networks, orthogonal initialisation with a
    # 100x smaller last policy layer, a state-independent log-std, no value clipping (it hurt
    # in Andrychowicz et al.'s study).
    # Measured here (300k steps, Hopper seeds 0-2, HalfCheetah 0-1, Walker2d 0; docs/results/
    # ppo.md): an initial std of each dimension's half-range (1 on Hopper, 0.4 on Humanoid),
    # and the policy clipping its actions with PPO scoring the clipped action (sum of the six
    # returns 14,302) ahead of the env clipping with PPO scoring the unclipped sample
    # (9,641) and of a tanh squash (7,678). A penalty of 0.01 on Gaussian means outside the
    # box (rl_games' bounds loss): without it the means drift past the bounds, where nearly
    # every sample is clipped onto the bound and learns nothing. 1M steps, seeds 10-12,
    # medians of Hopper / Walker2d: 3,682 / 5,028 with 0.01; 2,565 / 5,379 with 0.1 (Hopper
    # swinging by up to 1,700 late in a run); 3,316 / 4,363 without.
    return TrainConfig(
        env="Hopper-v5",
        total_steps=1_000_000,
        save_interval=50,
        ppo=PPOConfig(
            num_envs=8,
            num_steps=256,
            gamma=0.99,
            gae_lambda=0.95,
            lr=3e-4,
            lr_schedule="linear",
            lr_anneal_steps=1_000_000,
            epochs=10,
            minibatch_size=64,
            clip_eps=0.2,
            clip_value=False,
            advantage_norm="minibatch",
            entropy_coef=0.0,
            max_grad_norm=0.5,
            hidden_sizes=(64, 64),
            activation="tanh",
            init_std=1.0,
            action_bounds="clip",
            normalize_obs=True,
            obs_norm_update="step",
            scale_rewards=True,
            bound_coef=0.01,
        ),
    )


def _seed() -> TrainConfig:
    # The text's PPO exactly: one episode (at most 300 steps) per update, Monte-Carlo returns
    # normalised, shared 128-unit ReLU trunk, K = 4 full-batch epochs, no gradient clipping.
    return TrainConfig(
        total_steps=300_000,
        save_interval=200,
        log_interval=10,
        ppo=PPOConfig(
            num_envs=1,
            num_steps=300,
            rollout="episode",
            gamma=0.99,
            advantage="mc",
            clip_eps=0.2,
            value_coef=0.5,
            entropy_coef=0.01,
            advantage_norm="none",
            lr=0.002,
            lr_schedule="constant",
            epochs=4,
            minibatch_size=None,
            max_grad_norm=None,
            adam_eps=1e-8,
            layout="shared",
            hidden_sizes=(128,),
            activation="relu",
        ),
    )


def _debug() -> TrainConfig:
    # Tiny and quick: what the tests train, kill and resume.
    return TrainConfig(
        total_steps=2_048,
        save_interval=2,
        progress=False,
        tensorboard=False,
        ppo=PPOConfig(num_envs=4, num_steps=32, epochs=2, minibatch_size=64, hidden_sizes=(16,)),
    )


def _g1_stand() -> TrainConfig:
    # rsl_rl-style settings for legged robots, sized for a 2-core CPU: 64 envs x 64 steps
    # (smaller batches made the KL-adaptive lr collapse), an asymmetric critic that also
    # reads the privileged state.
    return TrainConfig(
        env="g1-stand",
        total_steps=20_000_000,
        save_interval=20,
        log_interval=1,
        ppo=PPOConfig(
            num_envs=64,
            num_steps=64,
            gamma=0.99,
            gae_lambda=0.95,
            lr=1e-3,
            lr_schedule="kl",
            desired_kl=0.01,
            epochs=5,
            minibatch_size=1024,
            # With an entropy bonus the policy's std kept growing once returns plateaued.
            entropy_coef=0.0,
            clip_value=True,
            max_grad_norm=1.0,
            hidden_sizes=(256, 128, 128),
            activation="elu",
            init_log_std=-0.7,
            normalize_obs=True,
            critic_obs=("policy", "privileged"),
            # The estimated base velocity: without it the actor cannot see that a push has set
            # the robot drifting (checkpoints/g1-stand predates it and reads ``policy`` only).
            actor_obs=("policy", "velocity"),
        ),
    )


def _g1_balance() -> TrainConfig:
    # The same controller recipe; the arms' reference motions are part of its observation.
    return dataclasses.replace(_g1_stand(), env="g1-balance")


def _g1_wholebody() -> TrainConfig:
    # The teacher of the whole-body System 0: g1-stand's recipe, its actor also reading the
    # privileged state (true base velocity, height, foot forces, push force, physics
    # parameters); a student on proprioception is distilled from it with DAgger (``physiflow
    # train distill``). The task steps its physics at 1 kHz. The actor starts from g1-walk's
    # (its observations are a prefix of this task's; the new inputs' weights start at zero),
    # so the teacher begins from a gait instead of from standing still.
    cfg = _g1_stand()
    return dataclasses.replace(
        cfg,
        env="g1-wholebody",
        total_steps=200_000_000,
        init_actor=Path("training/g1-walk"),
        ppo=dataclasses.replace(
            cfg.ppo,
            actor_obs=("policy", "velocity", "privileged"),
            critic_obs=("policy", "velocity", "privileged"),
        ),
    )


def _system0_reach() -> TrainConfig:
    # The hierarchy's System 0: g1-balance's controller fine-tuned on the standing reach scene,
    # its arm targets from the scripted expert's chunks (reaches, points, raises, several in one
    # episode and the moves between them), pushes a little harder than evaluated. Only the
    # actor is warm-started: the critic learns first while the actor waits.
    cfg = _g1_stand()
    return dataclasses.replace(
        cfg,
        env="g1-reach-standing",
        total_steps=20_000_000,
        init_actor=Path("checkpoints/g1-balance"),
        env_option=(
            "arm_source=expert",
            "on_done=next",
            "num_steps=1,3",
            "impossible_prob=0.05",
            "episode_s=20",
            "sim_dt=0.002",
            "push.force_n=30,120",
        ),
        ppo=dataclasses.replace(
            cfg.ppo, lr=5e-5, lr_schedule="constant", critic_warmup_iterations=20
        ),
    )


PRESETS = {
    "default": _default,
    "continuous": _continuous,
    "seed": _seed,
    "debug": _debug,
    "g1-stand": _g1_stand,
    "g1-balance": _g1_balance,
    "g1-reach-standing": _system0_reach,
    "g1-wholebody": _g1_wholebody,
    "g1-walk": lambda: dataclasses.replace(_g1_stand(), env="g1-walk", total_steps=100_000_000),
}


def choose_preset(name: str, env: str | None) -> tuple[str, str]:
    """(the preset ``--preset NAME`` means for ``env``, why). ``auto`` takes the preset named
    after the env if there is one; otherwise ``default`` for discrete actions (tuned on
    CartPole) and ``continuous`` for continuous ones."""
    if name != "auto":
        return name, "named by --preset"
    if env is None or env == TrainConfig.env:
        return "default", f"{TrainConfig.env}: the default env"
    if env in PRESETS:
        return env, f"the preset named after {env}"
    from physiflow.envs.registry import action_space

    space = action_space(env)
    if space.kind == "discrete":
        return "default", f"{env} has {space.n} discrete actions"
    return "continuous", f"{env} has continuous actions (a box of shape {space.shape})"


def preset(name: str, env: str | None = None) -> TrainConfig:
    """The named preset; ``auto`` chooses by the env (``choose_preset``)."""
    if name == "auto":
        name, _ = choose_preset(name, env)
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}; expected one of {', '.join(sorted(PRESETS))}")
    cfg = PRESETS[name]()
    return cfg if env is None else dataclasses.replace(cfg, env=env)
