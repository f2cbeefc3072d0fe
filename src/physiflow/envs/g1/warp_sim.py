"""Batched G1 physics on MuJoCo Warp (``mujoco-warp``): every env a world of one device model,
the same MJCF, stepped together on the GPU (or on Warp's CPU device, where a correctness
check can run without one). ``WarpSim`` has ``BatchedSim``'s interface, so every G1 task runs
on it unchanged (``--env-option physics=warp``); its arrays cross to the host once a control
step, and the task computes observations and rewards with NumPy as on the CPU backend.

    pip install 'physiflow[gpu]'    # mujoco-warp and warp-lang; a CUDA GPU for speed

Numerics: Warp computes in float32 where MuJoCo's C code uses float64, so trajectories agree
to float32 rounding over short rollouts and drift apart over long chaotic ones, as two CPU
builds of MuJoCo would.
"""

from __future__ import annotations

import mujoco
import numpy as np

from physiflow.errors import UserError


def _import():
    try:
        import mujoco_warp as mjw
        import warp as wp
    except ImportError:
        raise UserError(
            "physics=warp needs MuJoCo Warp, which is not installed; pip install mujoco-warp"
        ) from None
    wp.config.quiet = True
    return wp, mjw


class WarpSim:
    def __init__(
        self,
        model: mujoco.MjModel,
        num_envs: int,
        substeps: int,
        per_env_models: bool = False,
        device: str | None = None,
    ):
        wp, mjw = _import()
        self._wp, self._mjw = wp, mjw
        self.model, self.num_envs, self.substeps = model, num_envs, substeps
        self.device = device or ("cuda:0" if wp.get_cuda_device_count() > 0 else "cpu")
        n = num_envs
        # Friction and masses randomised per env: those two fields get a world dimension.
        batch = {"geom_friction": n, "body_mass": n} if per_env_models else {}
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(model, batch_sizes=batch)
            self.d = mjw.put_data(model, mujoco.MjData(model), nworld=n)
        # The scene's solver stops after 3 iterations by design (the CPU engine's does too,
        # silently): no warning each time it does. Contact-buffer overflows still warn.
        for kind in ("ITERATIONS", "LS_ITERATIONS"):
            flag = getattr(getattr(mjw, "OverflowType", None), kind, None)
            if flag is not None and hasattr(self.m.opt, "warn_overflow"):
                self.m.opt.warn_overflow &= ~flag
        self._host = mujoco.MjData(model)  # reset states are computed on the host
        self.qpos = np.tile(model.qpos0, (n, 1))
        self.qvel = np.zeros((n, model.nv))
        self.sensordata = np.zeros((n, model.nsensordata))
        self._friction = np.tile(model.geom_friction, (n, 1, 1)).astype(np.float32)
        self._mass = np.tile(model.body_mass, (n, 1)).astype(np.float32)
        self._graph = None

    # -- the interface of BatchedSim ----------------------------------------------------------
    def set_state(self, idx: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Reset envs ``idx`` to (qpos, qvel) at time 0 from a clean slate (no controls, no
        push, no solver warm start, as ``BatchedSim`` does with ``mj_resetData``) with their
        sensors recomputed; the other envs' state, warm start and sensor readings are
        untouched."""
        wp, mjw = self._wp, self._mjw
        idx = np.atleast_1d(np.arange(self.num_envs)[idx])
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[idx] = True
        self.qpos[idx] = qpos
        self.qvel[idx] = qvel
        d = self.d
        with wp.ScopedDevice(self.device):
            warm = d.qacc_warmstart.numpy().copy()  # forward must not move the others' start
            mjw.reset_data(self.m, d, reset=wp.array(mask, dtype=bool))
            warm[idx] = 0.0
            d.qpos.assign(self.qpos.astype(np.float32))
            d.qvel.assign(self.qvel.astype(np.float32))
            mjw.forward(self.m, d)
            d.qacc_warmstart.assign(warm)
            self.sensordata[idx] = d.sensordata.numpy()[idx]

    def step(self, ctrl: np.ndarray, xfrc: np.ndarray | None = None) -> None:
        """Hold ``ctrl`` (PD targets) for ``substeps`` physics steps in every world."""
        wp, mjw = self._wp, self._mjw
        d = self.d
        with wp.ScopedDevice(self.device):
            d.ctrl.assign(np.asarray(ctrl, dtype=np.float32))
            forces = np.zeros((self.num_envs, self.model.nbody, 6), dtype=np.float32)
            if xfrc is not None:
                forces[:] = xfrc.reshape(self.num_envs, self.model.nbody, 6)
            d.xfrc_applied.assign(forces)
            if self.device.startswith("cuda"):
                if self._graph is None:  # the substeps as one CUDA graph, captured once
                    with wp.ScopedCapture() as capture:
                        for _ in range(self.substeps):
                            mjw.step(self.m, d)
                    self._graph = capture.graph
                wp.capture_launch(self._graph)
            else:
                for _ in range(self.substeps):
                    mjw.step(self.m, d)
            self.qpos[:] = d.qpos.numpy()
            self.qvel[:] = d.qvel.numpy()
            self.sensordata[:] = d.sensordata.numpy()

    def set_physics(self, idx: np.ndarray, friction: np.ndarray, mass: np.ndarray) -> None:
        """Envs ``idx`` get sliding friction ``friction`` [k, ngeom] and masses ``mass``
        [k, nbody] (the domain randomisation's draws)."""
        self._friction[idx, :, 0] = friction
        self._mass[idx] = mass
        with self._wp.ScopedDevice(self.device):
            self.m.geom_friction.assign(self._friction)
            self.m.body_mass.assign(self._mass)  # in place: a captured graph sees them

    def close(self) -> None:
        self._graph = None
