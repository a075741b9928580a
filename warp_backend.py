"""The MuJoCo Warp physics backend of instruction_learning.py (--backend warp): optional.

instruction_learning.py steps its N copies of H1 with mujoco.batch.Batch (CPU threads,
float64). With --backend warp it steps them with MuJoCo Warp instead, as "worlds" on a GPU
(--device cuda) or on Warp's CPU device, in float32, through the class below: the part of
Batch's interface the environment uses. The environment only ever touches the host arrays
(one row of mjSTATE_INTEGRATION per copy, as Batch keeps them); WarpBatch sends the rows to
the device before each control step's substeps and reads them back after, so Eqs. (2)-(6),
resets and the perturbations of experiments.py are the same numpy code on both backends.

Needs `pip install -r requirements-warp.txt`; instruction_learning.check_device says so in
one line before this file is imported. How the two backends agree: docs/speed.md.
"""

from __future__ import annotations

import mujoco
import numpy as np

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION     # the rows Batch keeps, the same layout
_WARP_NOTED = []      # the first WarpBatch of a process says that its first step compiles


class WarpBatch:
    """The part of mujoco.batch.Batch's interface InstructionEnv uses, over MuJoCo Warp:
    `state` (N, nstate) host rows and their views (qpos, qvel, ctrl, eq_active, mocap_pos,
    mocap_quat, bind("xfrc_applied")), step(nstep), reset(ids), xpos, warning,
    expand(field) + set_const() for per-copy masses and frictions."""

    def __init__(self, model: mujoco.MjModel, nsim: int, device: str = "cpu",
                 nconmax: int = 64, njmax: int = 256):
        import warp as wp
        import mujoco_warp as mjw
        wp.config.log_level = wp.LOG_WARNING     # not a line per kernel module loaded
        self.mjw, self.wp, self.model, self.nsim = mjw, wp, model, nsim
        self.device = wp.get_device(device)
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        data = mujoco.MjData(model)
        self.reset_row = np.empty(self.nstate)           # the model's default state
        mujoco.mj_getState(model, data, self.reset_row, STATE_SPEC)
        self.state = np.tile(self.reset_row, (nsim, 1))
        # mj_getState's order: each component of the spec in the order of its bit
        offset, self._views = 0, {}
        for bit in sorted(int(b) for b in mujoco.mjtState.__members__.values()
                          if int(b) & (int(b) - 1) == 0 and int(b) & int(STATE_SPEC)):
            size = mujoco.mj_stateSize(model, bit)
            self._views[mujoco.mjtState(bit).name.removeprefix("mjSTATE_").lower()] = \
                slice(offset, offset + size)
            offset += size
        assert offset == self.nstate
        rows = lambda name: self.state[:, self._views[name]]       # noqa: E731 (views)
        self.qpos, self.qvel, self.ctrl = rows("qpos"), rows("qvel"), rows("ctrl")
        self.eq_active, self.mocap_pos = rows("eq_active"), rows("mocap_pos").reshape(
            nsim, model.nmocap, 3)
        self.mocap_quat = rows("mocap_quat").reshape(nsim, model.nmocap, 4)
        self.xpos = np.zeros((nsim, model.nbody, 3))
        # MuJoCo's warning counters, as Batch keeps them: a world whose contacts or
        # constraints overflowed their buffers (below) counts one, and the env resets it
        self.warning = np.zeros((nsim, len(data.warning), 2), dtype=np.int64)
        full = mjw.OverflowType
        self._overflow = int(full.NEFC | full.NJMAX_NNZ | full.BROADPHASE | full.NARROWPHASE |
                             full.CCD | full.NVMAX)   # (not the solver's iteration limits)
        self._expanded: dict[str, np.ndarray] = {}
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(model)
            # per world: contacts (standing: 2-8, a fallen robot more) and constraint rows
            # (4 per contact, pyramidal friction; joint limits; the pelvis weld's 6)
            self.d = mjw.put_data(model, data, nworld=nsim, nconmax=nconmax, njmax=njmax)
            self.rows = wp.zeros((nsim, self.nstate), dtype=float)
        self._graph = None      # cuda: the substeps captured once as a graph and replayed
        self._loaded = False    # (a graph is captured after one plain step has loaded kernels)
        if not _WARP_NOTED:
            _WARP_NOTED.append(True)
            print(f"MuJoCo Warp {mjw.__version__} on {self.device}: the first step compiles "
                  f"its kernels (a minute or more the first time; cached after that)",
                  flush=True)

    def bind(self, name: str) -> np.ndarray:
        if name != "xfrc_applied":
            raise KeyError(f"WarpBatch binds xfrc_applied only, not {name!r}")
        return self.state[:, self._views["xfrc_applied"]].reshape(self.nsim, -1, 6)

    def expand(self, name: str) -> np.ndarray:
        """A per-copy (N, ...) host array of model field `name`; set_const() sends it."""
        if name not in self._expanded:
            value = getattr(self.model, name)
            self._expanded[name] = np.repeat(value[None], self.nsim, axis=0)
        return self._expanded[name]

    def expanded(self, name: str) -> np.ndarray:
        return self._expanded[name] if name in self._expanded else \
            np.repeat(getattr(self.model, name)[None], self.nsim, axis=0)

    # what set_const derives from masses and inertias: one per world as well
    DERIVED = ("body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0")

    def set_const(self) -> None:
        wp = self.wp
        with wp.ScopedDevice(self.device):
            if any(getattr(self.m, name).shape[0] != self.nsim for name in self._expanded):
                # first time: a model whose expanded fields (and what derives from them)
                # hold one value per world; a captured graph holds the old arrays
                batched = {name: self.nsim for name in (*self._expanded, *self.DERIVED)}
                self.m, self._graph = self.mjw.put_model(self.model, batch_sizes=batched), None
            for name, value in self._expanded.items():
                field = getattr(self.m, name)
                field.assign(wp.array(value.astype(np.float32), dtype=field.dtype))
            self.mjw.set_const(self.m, self.d)

    def reset(self, ids, stage=None) -> None:
        self.state[np.asarray(ids)] = self.reset_row

    def step(self, nstep: int = 1) -> None:
        wp, mjw = self.wp, self.mjw
        with wp.ScopedDevice(self.device):
            self.rows.assign(self.state.astype(np.float32))
            mjw.set_state(self.m, self.d, self.rows, int(STATE_SPEC))
            if self.device.is_cuda and self._loaded:   # one graph launch for the substeps
                if self._graph is None or self._graph[0] != nstep:
                    with wp.ScopedCapture() as capture:
                        for _ in range(nstep):
                            mjw.step(self.m, self.d)
                    self._graph = (nstep, capture.graph)
                wp.capture_launch(self._graph[1])
            else:
                for _ in range(nstep):
                    mjw.step(self.m, self.d)
                self._loaded = True
            mjw.get_state(self.m, self.d, self.rows, int(STATE_SPEC))
            self.state[:] = self.rows.numpy()
            self.xpos[:] = self.d.xpos.numpy()
            overflow = self.d.overflow.numpy()       # (the solver's limits set bits too)
            if overflow.any():
                overflowed = (overflow & self._overflow) != 0
                self.warning[overflowed, int(mujoco.mjtWarning.mjWARN_CNSTRFULL), 1] += 1
                self.d.overflow.zero_()
