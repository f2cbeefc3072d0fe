"""Batched G1 physics: N copies stepped together with ``mujoco.rollout`` on a thread pool.

Only arrays cross the Python boundary: the full physics state of every env ``[N, nstate]``,
PD targets ``[N, nu]`` and external forces ``[N, nbody, 6]`` in, the new states and sensor
readings out. Observations and rewards are then computed with NumPy over the whole batch.
"""

from __future__ import annotations

import copy
import os

import mujoco
import numpy as np
from mujoco import rollout

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
CONTROL = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED


def usable_cpus() -> int:
    """The cores this process may run on (taskset, cgroups), not all the machine has."""
    if hasattr(os, "sched_getaffinity"):  # Linux
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


class BatchedSim:
    def __init__(
        self,
        model: mujoco.MjModel,
        num_envs: int,
        substeps: int,
        nthread: int | None = None,
        per_env_models: bool = False,
    ):
        self.model, self.num_envs, self.substeps = model, num_envs, substeps
        self.nthread = nthread or min(usable_cpus(), num_envs)
        self.nstate = mujoco.mj_stateSize(model, FULL)
        self._qpos0 = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
        self._qvel0 = self._qpos0 + model.nq
        self.state = np.zeros((num_envs, self.nstate))
        self._datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        # One model per env lets domain randomisation change masses and friction per env.
        self.models = (
            [copy.copy(model) for _ in range(num_envs)] if per_env_models else [model] * num_envs
        )
        self._out_state = np.zeros((num_envs, substeps, self.nstate))
        self._out_sensor = np.zeros((num_envs, substeps, model.nsensordata))
        self._control = np.zeros((num_envs, substeps, model.nu + 6 * model.nbody))
        self._pool = rollout.Rollout(nthread=self.nthread) if self.nthread > 1 else None
        self.sensordata = np.zeros((num_envs, model.nsensordata))

    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self._qpos0 : self._qpos0 + self.model.nq]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self._qvel0 : self._qvel0 + self.model.nv]

    def set_state(self, idx: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Reset the envs ``idx`` to (qpos, qvel), time 0, no actuator state; their sensor
        readings are recomputed (``mj_forward``), so observations taken right after a reset see
        the new state, not the last episode's."""
        idx = np.atleast_1d(np.arange(self.num_envs)[idx])
        self.state[idx] = 0.0
        self.state[idx, self._qpos0 : self._qpos0 + self.model.nq] = qpos
        self.state[idx, self._qvel0 : self._qvel0 + self.model.nv] = qvel
        d = self._datas[0]
        for i in idx:
            # A clean slate first: the constraint solver warm-starts from whatever this MjData
            # last held, which after a threaded rollout depends on which thread stepped which
            # env, and the contact-force sensors would differ from run to run.
            mujoco.mj_resetData(self.models[i], d)
            mujoco.mj_setState(self.models[i], d, self.state[i], FULL)
            mujoco.mj_forward(self.models[i], d)
            self.sensordata[i] = d.sensordata

    def step(self, ctrl: np.ndarray, xfrc: np.ndarray | None = None) -> None:
        """Hold ``ctrl`` (PD targets) for ``substeps`` physics steps in every env."""
        nu = self.model.nu
        self._control[:, :, :nu] = ctrl[:, None, :]
        if xfrc is None:
            self._control[:, :, nu:] = 0.0
        else:
            self._control[:, :, nu:] = xfrc.reshape(self.num_envs, 1, -1)
        runner = self._pool if self._pool is not None else rollout
        runner.rollout(
            self.models,
            self._datas,
            self.state,
            self._control,
            control_spec=CONTROL,
            nstep=self.substeps,
            state=self._out_state,
            sensordata=self._out_sensor,
            skip_checks=True,
        )
        self.state[:] = self._out_state[:, -1]
        self.sensordata[:] = self._out_sensor[:, -1]

    def set_physics(self, idx: np.ndarray, friction: np.ndarray, mass: np.ndarray) -> None:
        """Envs ``idx`` get sliding friction ``friction`` [k, ngeom] and masses ``mass``
        [k, nbody] (the domain randomisation's draws; needs ``per_env_models``)."""
        for i, f, ms in zip(idx, friction, mass, strict=True):
            self.models[i].geom_friction[:, 0] = f
            self.models[i].body_mass[:] = ms

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None


def raw_step_rate(
    model: mujoco.MjModel,
    num_envs: int,
    substeps: int,
    ctrl: np.ndarray,
    qpos: np.ndarray,
    seconds: float = 2.0,
) -> float:
    """Control steps per second of a bare ``mj_step`` loop over ``num_envs`` MjData, one thread,
    no observation or reward work: the physics-only reference for ``bench env``."""
    import time

    datas = [mujoco.MjData(model) for _ in range(num_envs)]
    for d in datas:
        d.qpos[:] = qpos
        d.ctrl[:] = ctrl
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for d in datas:
            for _ in range(substeps):
                mujoco.mj_step(model, d)
        steps += num_envs
    return steps / (time.perf_counter() - start)
