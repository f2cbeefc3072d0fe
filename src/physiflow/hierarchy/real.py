"""The real clock: System 2 and System 1 each in their own OS process, served over ZeroMQ
(``transport.serve``); System 0 and the physics in this process, paced to the wall clock.

``physiflow hierarchy serve --role system2 --checkpoint CKPT --address tcp://*:5555`` runs a
system anywhere (System 2 on a GPU server); ``run_real`` starts both upper systems as local
processes unless it is given their addresses, runs episodes back to back for a wall-clock
budget, can kill System 2's process mid-run, and reports System 0's period jitter, its missed
deadlines and the real-time factor.
"""

from __future__ import annotations

import gc
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from physiflow.errors import UserError
from physiflow.hierarchy.messages import Chunk, Plan

READY = "physiflow-system-ready"


def text_array(text: str) -> np.ndarray:
    """A string as a uint8 array (messages carry arrays only)."""
    return np.frombuffer(text.encode("utf-8"), dtype=np.uint8).copy()


def array_text(array: np.ndarray) -> str:
    return bytes(np.asarray(array, dtype=np.uint8)).decode("utf-8")


def remote_observation(obs: dict) -> dict[str, np.ndarray]:
    """``psi0.observe``'s dict with the instruction and time as arrays, to send."""
    out = {k: np.asarray(v) for k, v in obs.items() if k != "instruction"}
    out["instruction"] = text_array(obs["instruction"])
    return out


def _local(obs: dict[str, np.ndarray], t: float) -> dict:
    out = dict(obs)
    out["instruction"] = array_text(obs["instruction"])
    out["t"] = float(t)
    return out


# -- the server side -------------------------------------------------------------------------


@dataclass(frozen=True)
class ServeArgs:
    """Serve System 2 or System 1 of an assembly's checkpoint at an address."""

    role: Literal["system2", "system1"]
    checkpoint: Path
    """Psi0: a VLA checkpoint; PhysiFlow: a physiflow checkpoint."""
    assembly: Literal["psi0", "physiflow"] = "psi0"
    address: str = "tcp://127.0.0.1:5555"
    seed: int = 0
    dt: float = 0.02


def serve_role(args: ServeArgs) -> int:
    import torch

    from physiflow.hierarchy.assembly import upper_systems
    from physiflow.hierarchy.execution import Guide
    from physiflow.hierarchy.transport import serve

    torch.set_num_threads(1)
    system2, system1 = upper_systems(args.assembly, args.checkpoint, args.dt, args.seed)
    role = system2 if args.role == "system2" else system1

    def compute(t: float, obs: dict, plan: Plan | None):
        local = _local(obs, t)
        if args.role == "system2":
            if "reset" in local:
                system2.reset()
            return Plan(t, time.time(), *system2(local))
        guide = None
        if "guide_targets" in local:
            guide = Guide(
                t,
                local.pop("guide_targets"),
                int(np.asarray(local.pop("guide_frozen")).reshape(-1)[0]),
            )
        return Chunk(t, time.time(), role(plan, local, guide), args.dt)

    print(READY, flush=True)
    return serve(args.address, compute)


# -- the control side ------------------------------------------------------------------------


def free_address() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


class Served:
    """A system's server process started here (killed on ``close``)."""

    def __init__(
        self,
        role: str,
        checkpoint: Path,
        address: str,
        timeout_s: float = 120.0,
        cpus: set[int] | None = None,
        assembly: str = "psi0",
    ):
        self.role, self.address = role, address
        cmd = [
            sys.executable,
            "-m",
            "physiflow.hierarchy.real",
            "--role",
            role,
            "--checkpoint",
            str(checkpoint),
            "--assembly",
            assembly,
            "--address",
            address,
        ]
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        if cpus is not None:  # off System 0's core, and below it in priority
            os.sched_setaffinity(self.process.pid, cpus)
            os.setpriority(os.PRIO_PROCESS, self.process.pid, 5)
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            line = self.process.stdout.readline()
            if READY in line:
                return
            if self.process.poll() is not None:
                raise UserError(f"{role}'s process exited before it was ready")
        self.close()
        raise UserError(f"{role}'s process was not ready within {timeout_s:.0f} s")

    def alive(self) -> bool:
        return self.process.poll() is None

    def kill(self) -> None:
        """SIGKILL, without waiting for the process to go: the control loop kills System 2
        mid-episode, and waiting there for the kernel to tear down a process that holds a
        model would spend System 0's time on it. ``close`` reaps it."""
        self.process.kill()

    def close(self) -> None:
        if self.alive():
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill()
        self.process.wait()


@dataclass(frozen=True)
class RealArgs:
    """The triple system under the real clock for ``minutes`` of wall time."""

    assembly: Literal["psi0", "physiflow"] = "psi0"
    vla: Path = Path("checkpoints/psi0-vla")
    """Psi0's System 2 and System 1."""
    physiflow: Path = Path("checkpoints/physiflow")
    """PhysiFlow's System 2 and System 1."""
    system0: Path = Path("checkpoints/system0-reach")
    mode: Literal["sync", "latest", "ensemble", "rtc"] = "ensemble"
    minutes: float = 10.0
    seed: int = 10_000
    steps: int = 1
    push: bool = False
    episode_s: float = 10.0
    system2_address: str | None = None
    """A System 2 served elsewhere (``physiflow hierarchy serve``); default: a local process."""
    system1_address: str | None = None
    crash2: float | None = None
    """Kill System 2's process at this simulated time of the first episode."""
    pin: bool = True
    """Give System 0 a core of its own (the upper systems' local processes share the others,
    at a lower priority), the real-time scheduler where permitted, and keep Python's cycle
    collector out of the control loop: what a real-time controller on a shared computer
    does. Needs >= 2 cores; ignored otherwise."""


def realtime_priority(priority: int = 50) -> str:
    """Put this process (System 0 and the physics) under the real-time FIFO scheduler, as a
    robot's control loop runs, so that nothing of normal priority on its core can delay a
    step: on this machine, without it, one step in about 5,000 started 30-40 ms late (the
    process was not scheduled) and missed its deadline. Linux keeps 5 % of each second for
    the rest (``sched_rt_runtime_us``), and the loop sleeps most of each period. Where it is
    not permitted (no CAP_SYS_NICE), the loop runs as before; returns which it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return "SCHED_FIFO"
    except (AttributeError, OSError) as e:
        print(f"physiflow: System 0 runs without real-time priority ({e})", file=sys.stderr)
        return "SCHED_OTHER"


def steal_s(core: int | None = None) -> float | None:
    """CPU time the hypervisor has taken from this virtual machine so far (``steal`` of
    /proc/stat: all cores, or ``core``'s), or None where there is none to read: a control
    step the host did not run is late whatever the loop does."""
    name = "cpu" if core is None else f"cpu{core}"
    try:
        with open("/proc/stat") as f:
            for line in f:
                fields = line.split()
                if fields and fields[0] == name:
                    return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        pass
    return None


def missed_under_steal(lateness, work, steal, dt: float) -> int:
    """Of an episode's missed deadlines (a step that ended after its period), how many fell
    within a step of one in which the host took System 0's core (``steal`` [steps]: the
    core's steal counter read after each step; it moves in scheduler ticks, so a stolen
    stretch can be booked to a neighbouring step)."""
    missed = np.flatnonzero(np.asarray(lateness) + np.asarray(work) > dt)
    stolen = np.diff(np.asarray(steal), prepend=steal[0]) > 0 if len(steal) else []
    near = [bool(np.any(stolen[max(k - 1, 0) : k + 2])) for k in missed if k < len(stolen)]
    return int(sum(near))


def split_cores(pin: bool) -> tuple[set[int] | None, set[int] | None]:
    """(System 0's cores, the upper systems' cores), or (None, None): no pinning."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or len(cores) < 2:
        return None, None
    return {cores[0]}, set(cores[1:])


def warm_up(env, system2, system1, system0, observe, timeout_s: float = 60.0) -> None:
    """One request to each upper system and one System 0 step, answered before the clock
    starts: the first call of each (the camera's renderer, ZeroMQ's connection, torch's
    first forward pass, the servers' first inference) takes tens of milliseconds or more, and
    inside the loop that missed the first episode's first deadlines."""
    import time

    def answer(channel, *request):
        if not channel.submit(*request):
            return None
        deadline = time.perf_counter() + timeout_s
        while channel.in_flight and time.perf_counter() < deadline:
            channel.newest()
            time.sleep(0.001)
        return None if channel.in_flight else channel.released

    plan = answer(system2, observe(env, "system2", 0.0), 0.0)
    if plan is not None:
        answer(system1, observe(env, "system1", 0.0), 0.0, plan)
    system0(None, 0.0, env._obs())
    for channel in (system1, system2):
        channel.drain()


def run_real(args: RealArgs) -> dict:
    import torch

    from physiflow.hierarchy.assembly import AssemblyConfig, make_env, trained_options
    from physiflow.hierarchy.execution import Executor
    from physiflow.hierarchy.psi0 import System0, observe
    from physiflow.hierarchy.runtime import run_episode_realtime
    from physiflow.hierarchy.transport import RemoteChannel
    from physiflow.utils.loaders import load_policy

    torch.set_num_threads(1)
    cfg = AssemblyConfig.from_args(args)
    cfg.check_paths()
    options = (
        f"num_steps={args.steps},{args.steps}",
        f"push.enabled={str(args.push).lower()}",
        f"episode_s={args.episode_s}",
    )
    env = make_env((*options, *trained_options(cfg)), args.seed)
    executor = Executor(args.mode, np.zeros(14), env.lookahead, cfg.staleness)
    system0 = System0(load_policy(args.system0), env, executor)
    servers: list[Served] = []
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    control, upper = split_cores(args.pin)
    scheduler = None
    try:
        addresses = {}
        for role, given in (("system2", args.system2_address), ("system1", args.system1_address)):
            if given is None:
                servers.append(
                    Served(role, cfg.upper, free_address(), cpus=upper, assembly=args.assembly)
                )
                given = servers[-1].address
            addresses[role] = given
        s2, s1 = RemoteChannel(addresses["system2"]), RemoteChannel(addresses["system1"])
        results, lateness, work, killed = [], [], [], None
        budget, i = args.minutes * 60.0, 0

        def observe_remote(e, system, t):
            obs = remote_observation(observe(e, image=system == "system2"))
            if system == "system2" and t == 0.0:
                obs["reset"] = np.zeros(1)  # a new episode: System 2 starts at step one
            return obs

        env.reset(seed=args.seed)
        warm_up(env, s2, s1, system0, observe_remote)
        if control is not None:
            os.sched_setaffinity(0, control)
            scheduler = realtime_priority()
        core = min(control) if control is not None and steal_s(min(control)) is not None else None
        under_steal = 0
        start, stolen = time.time(), steal_s()
        while time.time() - start < budget:
            env.reset(seed=args.seed + i)
            executor.__init__(args.mode, np.zeros(14), env.lookahead, cfg.staleness)
            system0.reset()
            for channel in (s1, s2):  # no reply of the last episode may count in this one
                channel.drain()

            marks: list[float] = []

            def fault(k: int, t: float, first=(i == 0), marks=marks) -> None:
                nonlocal killed
                if core is not None:
                    marks.append(steal_s(core) or 0.0)
                if first and args.crash2 is not None and killed is None and t >= args.crash2:
                    server = next((s for s in servers if s.role == "system2"), None)
                    if server is not None:
                        server.kill()
                        killed = t

            if control is not None:  # collect between episodes, never inside one
                gc.collect()
                gc.disable()
            try:
                ep = run_episode_realtime(
                    env,
                    s2,
                    s1,
                    system0,
                    cfg.timings.system2.period_s,
                    cfg.timings.system1.period_s,
                    observe=observe_remote,
                    executor=executor,
                    reset=False,
                    on_step=fault,
                )
            finally:
                gc.enable()
            results.append(ep)
            if core is not None:
                under_steal += missed_under_steal(
                    ep.lateness_s, ep.work_s, marks, env.spec.control_dt
                )
            lateness.append(ep.lateness_s)
            work.append(ep.work_s)
            i += 1
            if killed is not None:
                break  # no System 2 any more: the episode after the crash is the last
        lat = np.concatenate(lateness) * 1e3
        return {
            "episodes": len(results),
            "wall_s": round(time.time() - start, 1),
            "success_rate": float(np.mean([r.success for r in results])),
            "falls": int(sum(r.fell for r in results)),
            "real_time_factor": round(
                sum(r.steps for r in results)
                * env.spec.control_dt
                / max(
                    sum(r.steps / r.real_time_factor for r in results) * env.spec.control_dt, 1e-9
                ),
                4,
            ),
            "system0_jitter_ms": {
                "p50": round(float(np.percentile(lat, 50)), 3),
                "p99": round(float(np.percentile(lat, 99)), 3),
                "max": round(float(lat.max()), 3),
            },
            "system0_work_ms_p99": round(float(np.percentile(np.concatenate(work) * 1e3, 99)), 3),
            "missed_deadlines": int(sum(r.missed_deadlines for r in results)),
            "system2_killed_at_s": killed,
            "mode": args.mode,
            "cores": {"system0": sorted(control), "upper": sorted(upper)}
            if control is not None
            else None,
            "system0_scheduler": scheduler,
            "host_steal_s": None if stolen is None else round(steal_s() - stolen, 2),
            "missed_deadlines_under_host_steal": None if core is None else under_steal,
        }
    finally:
        if scheduler == "SCHED_FIFO":
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if before is not None:
            os.sched_setaffinity(0, before)
        for server in servers:
            server.close()
        env.close()


def main(argv: list[str] | None = None) -> int:
    import tyro

    args = tyro.cli(ServeArgs, args=argv)
    try:
        return 0 if serve_role(args) >= 0 else 1
    except UserError as e:  # one line on stderr; the parent reports the process as gone
        print(f"physiflow hierarchy serve: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
