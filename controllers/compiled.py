"""A frame controller stepped by its compiled kernel, behind the Python controller's own interface.

The MAVLink companion (bridge.mavlink.offboard) calls ``step(meas, ref, t)``
and ``telemetry()`` once per control tick with typed messages. ``Compiled``
wraps a NominalController, RobustController or Px4PidController: it packs the
object (controllers.outer_loop_kernel / px4_pid_kernel, bit-identical to the
classes), fills the flat MEAS/REF arrays from the messages, steps the kernel
and hands back an ActuatorCommand and the telemetry as the class would. The
wrapped object is never stepped; ``reset()`` resets it and packs it again, so
the reset state is the class's own.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .kernel_layout import MEAS_SIZE, REF_SIZE, cmd_omega_ref, cmd_saturated, cmd_size, cmd_U, cmd_u
from .types import ActuatorCommand, FlatReference, FrameMeasurement


class Compiled:
    """``controller`` (NominalController, RobustController or Px4PidController) on its compiled kernel.

    Raises NotImplementedError for a controller the kernels do not cover (the caller keeps the object).
    """

    def __init__(self, controller: Any) -> None:
        from sim.jit import JIT_ENABLED

        if not JIT_ENABLED:
            raise NotImplementedError("numba is off (QUADLINK_NO_JIT=1 or numba missing)")
        from .outer_loop_kernel import fill_meas, fill_ref, outer_loop_step, pack_outer_loop
        from .px4_pid import Px4PidController
        from .px4_pid_kernel import pack_px4_pid, px4_pid_step

        if isinstance(controller, Px4PidController):
            self._pack, self._step = pack_px4_pid, px4_pid_step
        else:
            self._pack, self._step = pack_outer_loop, outer_loop_step  # raises for other classes
        self.inner = controller
        self._fill_meas, self._fill_ref = fill_meas, fill_ref
        self.P, self.S = self._pack(controller)
        cmd = controller.cmd if hasattr(controller, "cmd") else None
        n = len(cmd.u) if cmd is not None else int(getattr(controller, "n_rotors", getattr(controller, "n", 4)))
        self.n = n
        self._m = np.zeros(MEAS_SIZE + n)
        self._r = np.zeros(REF_SIZE)
        self._c = c = np.zeros(cmd_size(n))
        self._names = tuple(controller.telemetry_names())
        self._tel = np.zeros(len(self._names))
        self._at = iu, iU, iw, isat = (cmd_u(n), cmd_U(n), cmd_omega_ref(n), cmd_saturated(n))
        # the command's arrays are views into the kernel's CMD array (no copies per step); saturated is bool
        self.cmd = ActuatorCommand(u=c[iu:iu + n], esc_mode=cmd.esc_mode if cmd is not None else
                                   getattr(controller, "esc_mode", "speed_loop"), U=c[iU:iU + 4],
                                   rotor_speed_ref_rad_s=c[iw:iw + n], saturated=np.zeros(n, dtype=bool))
        self._c_sat = c[isat:isat + n]
        self._step(self.P.copy(), self.S.copy(), self._m, self._r, 0.0, self._c, self._tel)  # compile or load now
        self._c[:] = 0.0
        self._tel[:] = 0.0

    def reset(self) -> None:
        self.inner.reset()
        self.P, self.S = self._pack(self.inner)
        self._tel[:] = 0.0

    def telemetry_names(self) -> tuple[str, ...]:
        return self._names

    def telemetry(self) -> np.ndarray:
        """The last step's telemetry (the array is reused between calls)."""
        return self._tel

    @property
    def meas_array(self) -> np.ndarray:
        """The flat MEAS array (controllers.kernel_layout) ``step`` fills from its FrameMeasurement and the
        kernel reads: a caller that keeps its measurement in it (views) steps with ``step_filled``."""
        return self._m

    @property
    def ref_array(self) -> np.ndarray:
        """The flat REF array ``step`` fills from its FlatReference (see ``meas_array``)."""
        return self._r

    def step(self, meas: FrameMeasurement, ref: FlatReference, t_s: float) -> ActuatorCommand:
        """The class's ``step`` (the same command instance every call: copy what you keep)."""
        self._fill_meas(self._m, meas)
        self._fill_ref(self._r, ref)
        return self.step_filled(t_s)

    def step_filled(self, t_s: float) -> ActuatorCommand:
        """``step`` on what ``meas_array`` and ``ref_array`` hold now (filled by the caller, as
        ``fill_meas``/``fill_ref`` would): the companion's per-step path, without the copies."""
        self._step(self.P, self.S, self._m, self._r, float(t_s), self._c, self._tel)
        cmd = self.cmd
        np.not_equal(self._c_sat, 0.0, out=cmd.saturated)
        return cmd


def compiled_or_python(controller: Any) -> Any:
    """``Compiled(controller)``, or the controller itself where the kernels do not cover it (or numba is off)."""
    try:
        return Compiled(controller)
    except (NotImplementedError, ImportError):
        return controller
