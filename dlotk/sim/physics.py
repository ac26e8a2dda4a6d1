"""Batched physics of N copies of the DLO, stepped with ``mujoco.rollout`` on worker threads.

The grippers are mocap bodies, so a control step is an open-loop trajectory of mocap poses:
exactly what ``mujoco.rollout`` takes as its control (``mjSTATE_MOCAP_POS | MOCAP_QUAT``).
One call steps a copy through all its substeps in C with the GIL released; a batch is split
into one contiguous chunk per worker thread. The single env and the vector env share this
one code path, so they produce bit-identical trajectories.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout

from dlotk.constants import KEYPOINT_SITE, N_KEYPOINTS
from dlotk.sim.config import EnvConfig
from dlotk.sim.model import build_model

_CONTROL = mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
"""State layout that ``mujoco.rollout`` takes. In MuJoCo 4 it leaves the mocap poses out,
so the gripper poses are kept beside it (``BatchSim.pose``) and put back by :meth:`BatchSim.load`."""


def yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` of rotations by ``yaw`` about +z; shape ``yaw.shape + (4,)``."""
    half = np.asarray(yaw) / 2
    q = np.zeros((*np.shape(half), 4))
    q[..., 0] = np.cos(half)
    q[..., 3] = np.sin(half)
    return q


logger = logging.getLogger(__name__)


@contextmanager
def _mujoco_log_muted() -> Iterator[None]:
    """MuJoCo's log off (console and ``MUJOCO_LOG.TXT``) while dlotk steps, restored afterwards.

    A diverging step makes MuJoCo print "Nan, Inf or huge value in QACC ... The simulation is
    unstable" and append it to ``MUJOCO_LOG.TXT`` in the working directory. :class:`BatchSim`
    detects that step itself, re-simulates it and reports what it could not save as the failure
    ``sim_unstable``, so the raw message only broke progress bars and left a stray file behind.
    """
    cfg = mujoco.MjLogConfig.get()
    console, to_file = cfg.logto_console, cfg.logto_file
    cfg.logto_console, cfg.logto_file = False, False
    cfg.set()
    try:
        yield
    finally:
        cfg.logto_console, cfg.logto_file = console, to_file
        cfg.set()


class BatchSim:
    """N independent DLO simulations sharing one compiled model.

    Args:
        config: Environment configuration (material, timestep, substeps, move profile).
        n: Number of simulations.
        nthread: Worker threads, each running a serial ``mujoco.rollout`` on its share of
            the batch (1 runs in the calling thread).
    """

    def __init__(self, config: EnvConfig, n: int = 1, nthread: int = 1) -> None:
        if n < 1 or nthread < 1:
            raise ValueError(f"need n >= 1 and nthread >= 1, got n={n}, nthread={nthread}")
        self.config = config
        self.model = build_model(config.material, config.timestep)
        self.n = n
        self.nthread = min(nthread, n)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._scratch = self._datas[0]
        self.nstate = mujoco.mj_stateSize(self.model, STATE_SPEC)
        self.state = np.zeros((n, self.nstate))
        self.pose = np.zeros((n, 2, 3))
        self._kp_ids = np.array([self.model.site(KEYPOINT_SITE.format(i)).id for i in range(N_KEYPOINTS)])
        nsub = config.substeps
        n_move = max(1, round(nsub * config.move_fraction))
        a = np.minimum(1.0, np.arange(1, nsub + 1) / n_move)
        # Smoothstep: the clamped end starts and stops with zero velocity, so the chain
        # is not hit by an impulse at each control step.
        self._profile = a * a * (3 - 2 * a)
        self._ctrl = np.zeros((n, nsub, 14))
        self._state_out = np.zeros((n, nsub, self.nstate))
        self._sensor_out = np.zeros((n, nsub, self.model.nsensordata))
        self._warmstart = np.zeros((n, self.model.nv))
        self._rollouts = [rollout.Rollout(nthread=0) for _ in range(self.nthread)]
        self.unstable = np.zeros(n, dtype=bool)
        """Per simulation: its last step diverged even at the finer timestep (see :meth:`step`)."""
        self.retries = 0
        """Steps re-simulated at the finer timestep so far."""
        self._fine: tuple[Any, ...] | None = None
        self._pool = (
            ThreadPoolExecutor(self.nthread, thread_name_prefix="dlotk-sim") if self.nthread > 1 else None
        )

    def set_pose(
        self, i: int, pose: np.ndarray, hinge: np.ndarray | None = None, settle: float = 0.0
    ) -> None:
        """Put simulation ``i`` at rest with grippers at ``pose`` and the given hinge angles.

        Args:
            i: Index of the simulation.
            pose: ``(2, 3)`` gripper poses.
            hinge: ``(nq,)`` hinge angles; ``None`` means straight.
            settle: Seconds of physics with the grippers held, to reach equilibrium.
        """
        d = self._scratch
        mujoco.mj_resetData(self.model, d)
        if hinge is not None:
            d.qpos[:] = hinge
        d.mocap_pos[:, :2] = pose[:, :2]
        d.mocap_quat[:] = yaw_quat(pose[:, 2])
        mujoco.mj_forward(self.model, d)
        if settle > 0:
            mujoco.mj_step(self.model, d, nstep=max(1, round(settle / self.model.opt.timestep)))
            d.time = 0.0
            d.qvel[:] = 0.0
        mujoco.mj_getState(self.model, d, self.state[i], STATE_SPEC)
        self.pose[i] = pose

    def keypoints(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Keypoints ``(k, 13, 2)`` of the simulations ``idx`` (all by default)."""
        ids = np.arange(self.n) if idx is None else np.asarray(idx)
        out = np.empty((len(ids), N_KEYPOINTS, 2))
        d = self._scratch
        for j, i in enumerate(ids):
            self.load(int(i), d)
            mujoco.mj_kinematics(self.model, d)
            out[j] = d.site_xpos[self._kp_ids, :2]
        return out

    def load(self, i: int, d: mujoco.MjData) -> None:
        """Copy simulation ``i`` (physics state and gripper poses) into ``d``."""
        mujoco.mj_setState(self.model, d, self.state[i], STATE_SPEC)
        d.mocap_pos[:, :2] = self.pose[i, :, :2]
        d.mocap_pos[:, 2] = 0.0
        d.mocap_quat[:] = yaw_quat(self.pose[i, :, 2])

    def time(self, i: int) -> float:
        """Simulation clock of simulation ``i`` (s)."""
        return float(self.state[i, 0])

    def step(self, dr: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        """Move the grippers of simulations ``idx`` by ``dr`` over one control period.

        Args:
            dr: ``(k, 2, 3)`` pose increments, already clipped by the caller.
            idx: Which simulations (all by default); the others do not advance.

        Returns:
            Keypoints ``(k, 13, 2)`` at the end of the period.
        """
        ids = np.arange(self.n) if idx is None else np.asarray(idx)
        k = len(ids)
        start = self.pose[ids]
        traj = start[:, None] + self._profile[None, :, None, None] * dr[:, None]  # (k, nsub, 2, 3)
        ctrl = self._ctrl[:k]
        ctrl[:, :, 0:6:3] = traj[:, :, :, 0]
        ctrl[:, :, 1:6:3] = traj[:, :, :, 1]
        ctrl[:, :, 2:6:3] = 0.0
        ctrl[:, :, 6:14] = yaw_quat(traj[:, :, :, 2]).reshape(k, -1, 8)
        init = self.state[ids]
        bounds = np.linspace(0, k, min(self.nthread, k) + 1).astype(int)
        chunks = [(c, int(a), int(b)) for c, (a, b) in enumerate(itertools.pairwise(bounds))]

        def run(chunk: tuple[int, int, int]) -> None:
            c, a, b = chunk
            self._rollouts[c].rollout(
                [self.model] * (b - a),
                [self._datas[c]],
                init[a:b],
                ctrl[a:b],
                control_spec=_CONTROL,
                skip_checks=True,
                nstep=self.config.substeps,
                # Without an explicit warmstart, rollout reuses whatever its MjData last
                # solved, so results would depend on how the batch is split over threads
                # (near a singular configuration, such as a taut DLO, such a difference grows).
                initial_warmstart=self._warmstart[a:b],
                state=self._state_out[a:b],
                sensordata=self._sensor_out[a:b],
            )

        with _mujoco_log_muted():
            if self._pool is None or len(chunks) == 1:
                for chunk in chunks:
                    run(chunk)
            else:
                # One contiguous chunk per thread, each a serial rollout that releases the GIL;
                # measured a little faster here than mujoco.rollout's own pool with many small chunks.
                list(self._pool.map(run, chunks))
        final = self._state_out[:k, -1]
        dt = self.model.opt.timestep
        # MuJoCo resets a diverged simulation to its initial state (time 0) and warns; that
        # shows as a clock that did not advance by the full period, or as non-finite values.
        bad = ~(
            (final[:, 0] > init[:, 0] + (self.config.substeps - 0.5) * dt) & np.isfinite(final).all(axis=1)
        )
        self.unstable[ids] = False
        for j in np.flatnonzero(bad):
            logger.debug("simulation %d diverged at t=%.2f s; re-simulating the step", ids[j], init[j, 0])
            with _mujoco_log_muted():
                final[j] = self._step_fine(init[j], start[j], dr[j], int(ids[j]))
        self.state[ids] = final
        self.pose[ids] = np.where(self.unstable[ids][:, None, None], start, start + dr)
        return self.keypoints(ids)

    def _step_fine(self, init: np.ndarray, start: np.ndarray, dr: np.ndarray, i: int) -> np.ndarray:
        """Re-simulate one diverged step at a quarter of the timestep.

        Divergence happens when the grippers pull a DLO that is already straight further apart:
        near that singular configuration the right clamp's weld produces huge accelerations.
        The finer step survives it (the episode then ends as an overstretch by the safety
        rules). Should it diverge too, the step is undone (state and grippers as before it)
        and ``unstable[i]`` is set, which the env reports as the failure ``sim_unstable``.
        """
        self.retries += 1
        if self._fine is None:
            factor = 4
            model = build_model(self.config.material, self.config.timestep / factor)
            nsub = self.config.substeps * factor
            n_move = max(1, round(nsub * self.config.move_fraction))
            a = np.minimum(1.0, np.arange(1, nsub + 1) / n_move)
            self._fine = (model, mujoco.MjData(model), rollout.Rollout(nthread=0), nsub, a * a * (3 - 2 * a))
        model, data, roll, nsub, profile = self._fine
        traj = start[None] + profile[:, None, None] * dr[None]  # (nsub, 2, 3)
        ctrl = np.zeros((1, nsub, 14))
        ctrl[0, :, 0:6:3] = traj[:, :, 0]
        ctrl[0, :, 1:6:3] = traj[:, :, 1]
        ctrl[0, :, 6:14] = yaw_quat(traj[:, :, 2]).reshape(nsub, 8)
        state = np.zeros((1, nsub, self.nstate))
        roll.rollout(
            [model],
            [data],
            init[None],
            ctrl,
            control_spec=_CONTROL,
            skip_checks=True,
            nstep=nsub,
            initial_warmstart=np.zeros((1, model.nv)),
            state=state,
            sensordata=np.zeros((1, nsub, model.nsensordata)),
        )
        final = state[0, -1]
        ok = final[0] > init[0] + (nsub - 0.5) * model.opt.timestep and np.isfinite(final).all()
        if ok:
            return final
        self.unstable[i] = True
        undone = init.copy()
        undone[0] += self.config.substeps * self.model.opt.timestep  # the clock still advances
        return undone
