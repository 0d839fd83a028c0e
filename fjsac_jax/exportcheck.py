"""Run exported controller code in closed loop with the simulator's plant and compare it with ``simulate``.

The loop is the one a real arm runs: at every control instant the controller gets the desired
state and the (delayed) link angles, link rates and motor rates of the plant; its torque is held
over the period while the plant is integrated by the simulator's own RK4 step. The torques are
compared with those of :func:`fjsac_jax.simulate` on the sampled loop with the command held
(``SimConfig(hold_command=True)``), which is what the exported code is.
"""

from __future__ import annotations

import ctypes
import importlib.util
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .config import SimConfig
from .dynamics import inverse_kinematics, plant_derivative, rk4_step
from .export import ControllerSpec
from .loop import loop_settings
from .params import PlantParams, is_lossless
from .simulate import simulate
from .trajectory import Trajectory, desired_state, square_trajectory

#: Flags the exported C must compile with, warning-free.
C_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic")
_DP = ctypes.POINTER(ctypes.c_double)
#: Doubles in ``fjsac_state`` (x_m, K_I and g of three rows).
_STATE_DOUBLES = 4 + 12 + 12


def find_compiler() -> str | None:
    """The system's C compiler (``cc``, else ``gcc``), or None."""
    return shutil.which("cc") or shutil.which("gcc")


def compile_controller(folder: str | Path, cc: str | None = None) -> Path:
    """Compile ``folder/fjsac_controller.c`` into a shared library with :data:`C_FLAGS`; return its path.

    Raises:
        ValueError: without a compiler, or with the compiler's message when the code does not compile.
    """
    cc = cc or find_compiler()
    if cc is None:
        raise ValueError("no C compiler (cc or gcc) on PATH: the exported C controller cannot be checked")
    folder = Path(folder)
    lib = folder / "libfjsac_controller.so"
    run = subprocess.run([cc, *C_FLAGS, "-shared", "-fPIC", str(folder / "fjsac_controller.c"), "-o", str(lib),
                          "-lm"], capture_output=True, text=True)
    if run.returncode:
        raise ValueError(f"{cc} could not compile {folder / 'fjsac_controller.c'}: {run.stderr.strip()}")
    return lib


class CController:
    """The compiled C controller behind the Python controller's interface (``step`` returns the torques)."""

    def __init__(self, library: str | Path, start) -> None:
        """Load ``library`` and put a state at rest at ``start`` (x, y) [m]."""
        self._lib = ctypes.CDLL(str(library))
        self._lib.fjsac_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [_DP] * 6
        self._lib.fjsac_init.argtypes = [ctypes.c_void_p, _DP]
        self._params = ctypes.addressof(ctypes.c_char.in_dll(self._lib, "FJSAC_GAINS"))
        self._state = (ctypes.c_double * _STATE_DOUBLES)()
        start = _contiguous(start)
        self._lib.fjsac_init(self._state, start.ctypes.data_as(_DP))

    def step(self, desired, q, qd, qd_m, y=None) -> np.ndarray:
        """``fjsac_step``: the torques [N·m] of one instant."""
        tau = np.zeros(2)
        arrays = [_contiguous(v) for v in (desired, q, qd, qd_m)]  # alive (locals) until the call returns
        measured = None if y is None else _contiguous(y)
        self._lib.fjsac_step(self._state, self._params, *(a.ctypes.data_as(_DP) for a in arrays),
                             None if measured is None else measured.ctypes.data_as(_DP), tau.ctypes.data_as(_DP))
        return tau


def _contiguous(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, float))


def python_controller(folder: str | Path, start) -> Any:
    """The exported ``controller.py`` of ``folder``, imported, at rest at ``start``."""
    path = Path(folder) / "controller.py"
    spec = importlib.util.spec_from_file_location(f"fjsac_exported_{abs(hash(str(path)))}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.Controller(start)


def _end_effector(plant: PlantParams, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """``[x, y, ẋ, ẏ]`` of the link angles and rates, as a separate end-effector sensor would report it."""
    l1, l2 = np.asarray(plant.link_lengths, float)
    s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q.sum()), np.cos(q.sum())
    jac = np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])
    return np.concatenate([[l1 * c1 + l2 * c12, l1 * s1 + l2 * s12], jac @ qd])


def closed_loop_torques(controller, plant: PlantParams, config: SimConfig, trajectory: Trajectory, delay: int,
                        measure_y: bool = False) -> np.ndarray:
    """The torques (instants, 2) of ``controller`` (``step(desired, q, qd, qd_m, y)``) driving the plant.

    The plant starts at rest on the path's first point (elbow q2 < 0) and is integrated by RK4 at
    ``config.dt`` under each held torque; the controller sees the measurement ``delay`` instants
    old (the rest state before the run), and with ``measure_y`` also the end-effector position and
    velocity instead of computing them.
    """
    m, dt = config.control_every, config.dt
    losses = not is_lossless(plant)

    @jax.jit
    def advance(x, tau):
        def body(xx, _):
            return rk4_step(lambda s: plant_derivative(plant, s, tau, losses), xx, dt), None

        return jax.lax.scan(body, x, None, length=m)[0]

    path = jax.tree_util.tree_map(jnp.asarray, trajectory)
    t = (jnp.arange(config.num_steps) * dt)[::m]
    x_rd, xd_rd = jax.vmap(desired_state, in_axes=(None, 0))(path, t)
    desired = np.asarray(jnp.concatenate([x_rd, xd_rd], axis=1))
    q0 = inverse_kinematics(plant, jnp.asarray(trajectory.waypoints[0]))
    x = jnp.concatenate([q0, jnp.zeros(2), q0, jnp.zeros(2)])
    history = [np.concatenate([np.asarray(q0), np.zeros(4)])] * (delay + 1)
    taus = np.zeros((desired.shape[0], 2))
    for c in range(desired.shape[0]):
        xn = np.asarray(x)
        history = history[1:] + [np.concatenate([xn[0:2], xn[2:4], xn[6:8]])]
        q, qd, qd_m = history[0][0:2], history[0][2:4], history[0][4:6]
        y = _end_effector(plant, q, qd) if measure_y else None
        taus[c] = controller.step(desired[c], q, qd, qd_m, y)
        x = advance(x, jnp.asarray(taus[c]))
    return taus


def check_export(spec: ControllerSpec, folder: str | Path, plant: PlantParams, *, duration: float = 10.0,
                 delay: int = 0, trajectory: Trajectory | None = None, cc: str | None = None,
                 measure_y: bool = False) -> dict[str, Any]:
    """The exported code of ``spec`` in ``folder`` against ``simulate``: the largest torque difference of each.

    The simulated loop runs ``spec``'s controller, period, limits and reference model with the
    measurement ``delay`` and the command held, on ``trajectory`` (the square by default) for
    ``duration`` seconds.

    Returns:
        ``{"C": max |Δτ|, "Python": max |Δτ|, "instants": n, "peak_torque": max |τ|}`` [N·m].

    Raises:
        ValueError: without a C compiler, or when the C does not compile, or the period is not a
            whole number of 1 ms steps.
    """
    trajectory = trajectory if trajectory is not None else square_trajectory()
    ratio = spec.control_period / 1e-3
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ValueError(f"the check simulates at 1 ms: the control period {spec.control_period} s must be a whole "
                         "number of milliseconds")
    every = round(ratio)
    config = SimConfig(controller=spec.controller, duration=duration, control_period=None if every == 1 else
                       spec.control_period, delay=delay, hold_command=True, omega_n=spec.omega_n, zeta=spec.zeta,
                       beta=spec.beta)
    loop = loop_settings(torque_limit=np.asarray(spec.torque_limit))
    gains = spec.gains._replace(k_v=jnp.asarray(np.broadcast_to(np.asarray(spec.gains.k_v, float), (2,))))
    simulated = np.asarray(simulate(plant, gains, config, trajectory=trajectory, loop=loop).tau)[::every]
    library = compile_controller(folder, cc)
    start = np.asarray(trajectory.waypoints[0], float)
    out: dict[str, Any] = {"instants": int(simulated.shape[0]), "peak_torque": float(np.max(np.abs(simulated)))}
    for name, controller in (("C", CController(library, start)), ("Python", python_controller(folder, start))):
        taus = closed_loop_torques(controller, plant, config, trajectory, delay, measure_y)
        worst = float(np.max(np.abs(taus - simulated)))
        out[name] = worst if math.isfinite(worst) else math.inf
    return out
