"""An assembly: three checkpoints (or scripted stand-ins), an execution mode and the systems'
timings, in one config, run episode by episode on ``g1-reach-standing`` under the virtual
clock. ``evaluate`` reports what the text's claim needs: success, falls, refusals, and each
system's measured compute time on this machine."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.hierarchy.clock import Timing
from physiflow.hierarchy.execution import MODES, Executor, mean_squared_jerk
from physiflow.hierarchy.physiflow import physiflow_systems
from physiflow.hierarchy.psi0 import (
    ScriptedSystem1,
    ScriptedSystem2,
    System0,
    observe,
    psi0_systems,
)
from physiflow.hierarchy.runtime import Episode, Timings, run_episode
from physiflow.hierarchy.safety import Staleness

SCENES = ("g1-reach-standing", "g1-reach-wholebody")
"""The hierarchy's robots and scenes (``AssemblyConfig.scene``)."""
SCENE_OPTIONS = ("push.enabled=false",)
"""The default scene: no pushes (``--push`` switches g1-balance's pushes on)."""


ASSEMBLY_TIMINGS = {
    # Psi0: System 2 (the VLA backbone) at 5 Hz taking 50-100 ms, System 1 (the flow expert)
    # at 10 Hz taking 10-20 ms; a chunk covers 1 s, so a new one every 0.1 s replans well
    # before it runs out.
    "psi0": lambda: Timings(system2=Timing(0.2, (0.05, 0.1)), system1=Timing(0.1, (0.01, 0.02))),
    # PhysiFlow (text 4.2.2): System 2's latents at 10 Hz, System 1's motion at 50 Hz, each
    # taking what it measured on a 2-core CPU, one thread per episode (System 2 6.3 ms p50,
    # 8.5 ms p95; System 1 through onnxruntime 15.9 ms p50, 19.3 ms p95).
    "physiflow": lambda: Timings(
        system2=Timing(0.1, (0.006, 0.009)), system1=Timing(0.02, (0.015, 0.02))
    ),
}
"""Each assembly's rates and compute times under the virtual clock (and its real-mode
periods)."""


SYSTEM0 = {
    "g1-reach-standing": Path("checkpoints/system0-reach"),
    "g1-reach-wholebody": Path("checkpoints/g1-wholebody"),
}
"""Each scene's System 0 when none is named: the arm-tracking balance policy, and the
whole-body student."""


@dataclass(frozen=True)
class AssemblyConfig:
    name: Literal["psi0", "physiflow"] = "psi0"
    """Whose upper systems: ``psi0`` (the VLA's backbone as System 2, its flow expert as
    System 1) or ``physiflow`` (the CVAE's latents as System 2, the latent flow as System 1)."""
    system0: Path | None = None
    """The legs-and-waist policy (PPO, or a distilled student) of the scene's observation
    layout; None: the scene's own (``SYSTEM0``: ``checkpoints/system0-reach`` standing,
    ``checkpoints/g1-wholebody`` walking)."""
    vla: Path | None = Path("checkpoints/psi0-vla")
    """Psi0: the VLA whose backbone is System 2 and whose flow expert is System 1; None: the
    scripted expert as System 1 and the env's own step as System 2 (an oracle)."""
    physiflow: Path = Path("checkpoints/physiflow")
    """PhysiFlow: a ``physiflow train physiflow`` checkpoint (System 2 and System 1)."""
    mode: str = "ensemble"
    """How System 0 executes chunks across delay: sync, latest, ensemble or rtc."""
    timings: Timings | None = None
    """When System 2 and System 1 run and how long they take; None: the assembly's own
    (``ASSEMBLY_TIMINGS``)."""
    staleness: Staleness = field(default_factory=Staleness)
    coupled: bool = False
    """Ablation: System 0 waits for each of System 1's chunks (a naive single loop): the
    physics does not advance while System 1 computes, so the robot's loop stalls with it."""
    dual: bool = False
    """Ablation (Helix-style dual system): no System 0; the legs and waist hold the home pose
    by PD alone."""
    scene: str = "g1-reach-standing"
    """The robot and scene: ``g1-reach-standing`` (System 0 a ``g1-balance``-style policy,
    the balls within reach) or ``g1-reach-wholebody`` (a ``g1-wholebody`` policy, the table
    out of reach: the upper systems must also send base velocity)."""

    def __post_init__(self) -> None:
        if self.timings is None and self.name in ASSEMBLY_TIMINGS:
            object.__setattr__(self, "timings", ASSEMBLY_TIMINGS[self.name]())
        if self.mode not in MODES:
            raise UserError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.name not in ("psi0", "physiflow"):
            raise UserError(f"--name must be psi0 or physiflow, got {self.name!r}")
        if self.scene not in SCENES:
            raise UserError(f"--scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if self.system0 is None:
            object.__setattr__(self, "system0", SYSTEM0[self.scene])

    @classmethod
    def from_args(cls, args, **kw) -> AssemblyConfig:
        """The assembly the CLI's flags name (``--assembly``, ``--system0``, ``--vla``,
        ``--physiflow``, ``--mode``), with any other field given here."""
        return cls(
            name=args.assembly,
            system0=args.system0,
            vla=args.vla,
            physiflow=args.physiflow,
            mode=args.mode,
            **({"scene": args.scene} if getattr(args, "scene", None) else {}),
            **kw,
        )

    @property
    def upper(self) -> Path | None:
        """The upper systems' checkpoint (None: Psi0's scripted stand-ins)."""
        return self.vla if self.name == "psi0" else self.physiflow

    def check_paths(self, hint: str = "") -> None:
        """A one-line error for a checkpoint that does not exist, named by its flag."""
        upper_flag = "--vla" if self.name == "psi0" else "--physiflow"
        for path, flag in ((self.system0, "--system0"), (self.upper, upper_flag)):
            if path is not None and not Path(path).exists():
                raise UserError(f"{flag} {path} does not exist{hint}")

    @property
    def learned(self) -> bool:
        """Whether System 2 is a learned model (it then reads the head camera)."""
        return self.name == "physiflow" or self.vla is not None


def upper_systems(name: str, checkpoint: Path, dt: float, seed: int = 0, env=None):
    """System 2 and System 1 of assembly ``name`` from ``checkpoint`` (with ``env``, checked
    against its scene where the assembly can)."""
    if name == "physiflow":
        return physiflow_systems(checkpoint, dt, seed, env=env)
    return psi0_systems(checkpoint, dt, seed)


@dataclass
class Timed:
    """A role whose calls are timed (wall clock, this machine)."""

    role: object
    seconds: list[float] = field(default_factory=list)

    def __call__(self, *args):
        start = time.perf_counter()
        out = self.role(*args)
        self.seconds.append(time.perf_counter() - start)
        return out

    def reset(self, *args) -> None:
        if hasattr(self.role, "reset"):
            self.role.reset(*args)


@dataclass
class Outcome:
    """One evaluated episode: what ``summarize`` needs of it (picklable, so that episodes can
    be run in worker processes)."""

    episode: Episode
    possible: bool
    seconds: dict[str, list[float]]
    """Each system's compute time per call during the episode (wall clock, this machine)."""
    jumps: list[float]
    dt: float
    """The control step (s)."""
    jerk: float | None = None
    """Mean squared jerk of the arm targets System 0 was given (rad^2/s^6)."""


class Assembly:
    """The three roles of ``cfg`` around one ``g1-reach-standing`` env."""

    def __init__(self, cfg: AssemblyConfig, env):
        import torch

        from physiflow.utils.loaders import load_policy

        # One thread per process: System 0's network is tiny, and a thread pool that has
        # gone to sleep between control steps costs milliseconds to wake on a busy CPU
        # (measured: 3.5 ms a call on two threads, 0.1 ms on one).
        torch.set_num_threads(1)
        self.cfg, self.env = cfg, env
        dt = env.spec.control_dt
        if cfg.name == "psi0" and cfg.vla is None:
            s2, s1 = ScriptedSystem2(env), ScriptedSystem1(env)
        else:
            s2, s1 = upper_systems(cfg.name, cfg.upper, dt, env=env)
            if env.body_command_dim and s1.width == 14:
                flag = "--vla" if cfg.name == "psi0" else "--physiflow"
                raise UserError(
                    f"{flag} {cfg.upper} sends arm targets only; on {cfg.scene} the table is "
                    "out of reach and the robot would never walk: use a model trained on its "
                    "walking demonstrations (e.g. --vla training/psi0-vla-walk-student3 or "
                    "--physiflow training/physiflow-walk-student4)"
                )
        self.system2, self.system1 = Timed(s2), Timed(s1)
        # What System 0 falls back to, as wide as System 1's rows (arm targets, and to a
        # whole-body System 0 maybe its walk too).
        self.safe = env.safe_command()[: getattr(s1, "width", 14)]
        self.executor = Executor(
            cfg.mode, self.safe, env.lookahead, cfg.staleness, newest_columns=env.body_command_dim
        )
        if cfg.dual:
            zero = np.zeros((1, len(env.act_idx)))
            executor = self.executor

            def hold(chunk, t, obs):
                rows = executor.targets(chunk, t)
                env.command_arms(rows[:1], rows[env.lookahead : env.lookahead + 1], obs)
                return zero

            self.system0 = Timed(hold)
        else:
            self.system0 = Timed(System0(load_policy(cfg.system0), env, self.executor))

    def observe(self, env, system: str, t: float) -> dict:
        obs = observe(env, image=system == "system2" and self.cfg.learned)
        obs["t"] = t
        return obs

    def outcome(self, episode: Episode) -> Outcome:
        """The episode just run, with the calls' compute times it took."""
        return Outcome(
            episode,
            self.possible,
            {k: list(getattr(self, k).seconds) for k in ("system2", "system1", "system0")},
            list(self.executor.jumps),
            self.env.spec.control_dt,
            mean_squared_jerk(np.array(self.executor.executed), self.env.spec.control_dt),
        )

    def run(self, seed: int, on_step=None, instruction: str | None = None) -> Episode:
        """One episode of the scene drawn by ``seed`` (with ``instruction`` instead of the
        drawn one, if given)."""
        for role in (self.system2, self.system1, self.system0):
            role.seconds.clear()
        self.env.reset(seed=seed)
        if instruction is not None:
            self.env.set_instruction(0, instruction)
        self.possible, self.instruction = bool(self.env.possible[0]), self.env.instructions[0]
        self.system2.reset()
        self.system1.reset(seed)  # its sampling noise too: an episode is a function of its seed
        self.system0.reset()
        self.executor.__init__(
            self.cfg.mode,
            self.safe,
            self.env.lookahead,
            self.cfg.staleness,
            newest_columns=self.env.body_command_dim,
        )
        timings = self.cfg.timings
        if self.cfg.coupled:
            # System 0 waits for System 1: in simulated time the robot's loop stands still
            # while System 1 computes, i.e. every control step lasts as long as its inference.
            return run_coupled(self, seed)
        return run_episode(
            self.env,
            self.system2,
            self.system1,
            self.system0,
            timings,
            seed=seed,
            observe=self.observe,
            executor=self.executor,
            reset=False,
            on_step=on_step,
        )


def run_coupled(assembly: Assembly, seed: int) -> Episode:
    """The coupled-loop ablation: one loop that asks System 1 for a chunk and waits for it
    before System 0's step. Whatever System 1's latency, the PD loop gets no new target for
    that long: the joints keep the last ones while gravity and pushes act, so this runs the
    physics through each wait with System 0's action frozen (the robot is not paused, only its
    controller)."""
    env, cfg = assembly.env, assembly.cfg
    dt = env.spec.control_dt
    rng = np.random.default_rng(seed)
    run = run_episode(
        env,
        assembly.system2,
        assembly.system1,
        _Frozen(assembly.system0, cfg.timings.system1, dt, rng),
        Timings(system2=cfg.timings.system2, system1=Timing(cfg.timings.system1.period_s)),
        seed=seed,
        observe=assembly.observe,
        executor=assembly.executor,
        reset=False,
    )
    return run


class _Frozen:
    """System 0 inside a coupled loop: at each of System 1's periods it waits out System 1's
    latency (its last action held for that many control steps) before acting again."""

    def __init__(self, system0, timing: Timing, dt: float, rng):
        self.system0, self.timing, self.dt, self.rng = system0, timing, dt, rng
        self.held, self.wait, self.next = None, 0, 0.0

    def __call__(self, chunk, t, obs):
        if self.wait > 0 and self.held is not None:
            self.wait -= 1
            return self.held
        if t + 1e-9 >= self.next:
            lo, hi = self.timing.latency_s
            latency = float(self.rng.uniform(lo, hi)) if hi > lo else lo
            self.wait = int(round(latency / self.dt))
            self.next = t + self.timing.period_s
        self.held = self.system0(chunk, t, obs)
        return self.held


def trained_options(cfg: AssemblyConfig) -> tuple[str, ...]:
    """The scene options the assembly's checkpoints were trained under, which the hierarchy's
    scene must be made with: the upper systems' (``env_options`` in their meta, e.g.
    ``palm_frame=head``) and the one System 0's actions need (``system0_options``)."""
    options = list(_meta(cfg.upper).get("env_options", ()))
    if not cfg.dual:
        options += [o for o in system0_options(cfg.system0) if o not in options]
    return tuple(options)


def system0_options(path) -> tuple[str, ...]:
    """The task option a System 0 checkpoint's actions need (``posture_prior=true``: its
    ``ActionSpace.reference``, in a student's meta or a PPO model spec), if any."""
    m = _meta(path)
    reference = m.get("action_reference") or (
        m.get("model_spec", {}).get("action_space", {}).get("reference", "")
    )
    return tuple(reference.split())


def _meta(path) -> dict:
    """A checkpoint's meta alone, not its weights ({} where there is none: the role's own
    loading says what is missing)."""
    from physiflow.utils.loaders import resolve_checkpoint

    if path is None or not Path(path).exists():
        return {}
    file = resolve_checkpoint(path) / "meta.json"
    return json.loads(file.read_text()) if file.is_file() else {}


def make_env(
    options=(),
    seed: int = 0,
    compositions=None,
    templates=None,
    connectors=None,
    scene: str = "g1-reach-standing",
):
    """A one-env hierarchy scene (``SCENES``; external arm targets)."""
    return make(
        scene,
        num_envs=1,
        seed=seed,
        options=tuple(options),
        compositions=compositions,
        templates=templates,
        connectors=connectors,
    )


def percentiles(seconds: list[float]) -> dict[str, float]:
    if not seconds:
        return {"p50_ms": float("nan"), "p95_ms": float("nan"), "calls": 0}
    x = np.asarray(seconds) * 1e3
    return {
        "p50_ms": round(float(np.median(x)), 3),
        "p95_ms": round(float(np.percentile(x, 95)), 3),
        "calls": len(x),
    }


_WORKER: dict = {}
_POOLS: dict = {}


def _assembly(init: tuple) -> Assembly:
    """This process's assembly for ``init`` (cfg, options, seed, compositions, templates,
    connectors), built on first use and kept while the same one is asked for."""
    if _WORKER.get("init") != init:
        if "assembly" in _WORKER:
            _WORKER.pop("assembly").env.close()
        cfg, options, seed, compositions, templates, connectors = init
        options = (*options, *trained_options(cfg))
        _WORKER["assembly"] = Assembly(
            cfg, make_env(options, seed, compositions, templates, connectors, cfg.scene)
        )
        _WORKER["init"] = init
    return _WORKER["assembly"]


def _worker_episode(task: tuple) -> Outcome:
    init, seed = task
    a = _assembly(init)
    return a.outcome(a.run(seed))


def _pool(workers: int):
    """A pool of ``workers`` spawned processes, kept for the next evaluation (a benchmark
    runs dozens; each worker keeps its last assembly, so the same checkpoints load once)."""
    import atexit
    import multiprocessing

    if workers not in _POOLS:
        pool = multiprocessing.get_context("spawn").Pool(workers)
        atexit.register(pool.terminate)
        _POOLS[workers] = pool
    return _POOLS[workers]


def evaluate(
    cfg: AssemblyConfig,
    episodes: int,
    seed: int = 10000,
    options: tuple[str, ...] = SCENE_OPTIONS,
    compositions=None,
    templates=None,
    connectors=None,
    events: Path | None = None,
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """``episodes`` hierarchical episodes (one env, seeds ``seed + i``); one JSON-ready dict.
    ``events``: also write every episode's timeline there (JSON lines, one event a line).
    ``workers`` > 1 runs the episodes in that many processes (one torch thread each); every
    episode is a function of its seed alone, so the results do not depend on ``workers``."""
    from tqdm import tqdm

    init = (cfg, tuple(options), seed, compositions, templates, connectors)
    tasks = [(init, seed + i) for i in range(episodes)]
    workers = max(1, min(workers, episodes))
    if workers == 1:
        outcomes = map(_worker_episode, tasks)
    else:
        outcomes = _pool(workers).imap(_worker_episode, tasks)
    results: list[Outcome] = []
    out = None if events is None else open(events, "w", encoding="utf-8")  # noqa: SIM115
    try:
        bar = tqdm(outcomes, total=episodes, desc=f"{cfg.name} {cfg.mode}", disable=not progress)
        for i, outcome in enumerate(bar):
            results.append(outcome)
            if out is not None:
                for e in outcome.episode.events:
                    row = {"episode": i, "t": round(e.t, 4), "system": e.system, "kind": e.kind}
                    out.write(json.dumps({**row, **e.detail}) + "\n")
    finally:
        if out is not None:
            out.close()
        if "assembly" in _WORKER:  # this process's own (workers == 1)
            _WORKER.pop("assembly").env.close()
            _WORKER.pop("init")
    return summarize(results)


def summarize(outcomes: list[Outcome]) -> dict:
    results = [o.episode for o in outcomes]
    ok = np.array([o.possible for o in outcomes])
    success = np.array([e.success for e in results])
    refused = np.array([e.refused is not None for e in results])
    fell = np.array([e.fell for e in results])
    jumps = [j for o in outcomes for j in o.jumps]
    jerks = [o.jerk for o in outcomes if o.jerk is not None]
    out = {
        "episodes": len(results),
        "success_rate": float(np.mean(success[ok])) if ok.any() else None,
        "falls": int(fell.sum()),
        "fall_rate": float(fell.mean()),
        "mean_length_s": float(np.mean([o.episode.steps * o.dt for o in outcomes])),
        "chunk_jump_rad": float(np.mean(jumps)) if jumps else None,
        "arm_jerk_rad2_s6": float(np.mean(jerks)) if jerks else None,
        "latency": {
            k: percentiles([x for o in outcomes for x in o.seconds[k]])
            for k in ("system2", "system1", "system0")
        },
    }
    if ok.any():
        out["wrongly_refused"] = float(np.mean(refused[ok]))
    if (~ok).any():
        out["impossible_refused"] = float(np.mean(refused[~ok]))
    return out
