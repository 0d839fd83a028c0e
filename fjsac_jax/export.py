"""The tuned controller as code for the arm: C99 and plain Python (NumPy), equal to the simulated one.

The exported controller is :meth:`fjsac_jax.controller.Controller.step` at a fixed rate, with
its own reference model, exactly as the sampled loop of the simulator runs it with
``SimConfig(control_period=h, hold_command=True)``: at each control instant it takes the
desired position and velocity and what the arm measures, updates its adaptive gains by the
Tustin rule at the period ``h``, returns the torque (clipped at the limits) to hold until
the next instant, and advances its reference model over the period under the instant's
command (``substeps`` RK4 steps). A measurement delay belongs to the arm's loop, not to the
controller: the code uses the measurement it is given.

``tests/test_export.py`` compiles the C, runs both in closed loop with the simulator's
plant and checks their torques against :func:`fjsac_jax.simulate` to 1e-9 N·m.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .config import SimConfig
from .controller import adaptation_rows
from .files import write_text_atomic
from .gains import FEEDFORWARD_FIELDS, Gains, check_controller
from .loop import LoopSpec
from .params import PlantParams
from .stability import sampling_limit

#: The files :func:`export_controller` writes.
FILES = ("fjsac_controller.h", "fjsac_controller.c", "controller.py", "README.md")
#: The longest reference-model step the exported code takes [s] (the simulator's dt).
REFERENCE_STEP = 1e-3
#: A control period within this fraction of a whole number of reference steps counts as whole.
WHOLE = 1e-9


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """Everything the exported controller is made of (all checked by :func:`controller_spec`).

    Attributes:
        controller: ``"DSAC"`` or ``"DMSAC"``.
        gains: the adaptation gains (NumPy arrays).
        link_lengths: (2,) the arm's link lengths [m] (for J(q) and, without a measured
            end-effector signal, the forward kinematics).
        control_period: h [s].
        substeps: RK4 steps of the reference model per period (step ``h / substeps``).
        torque_limit: (2,) |τ| at most this [N·m]; ``inf``: none.
        omega_n: reference-model natural frequency [rad/s].
        zeta: reference-model damping ratio.
        beta: reference-model velocity feed-in.
        provenance: where the gains came from and what they were checked on (for the README).
    """

    controller: str
    gains: Gains
    link_lengths: tuple[float, float]
    control_period: float
    substeps: int
    torque_limit: tuple[float, float]
    omega_n: float = 10.0
    zeta: float = 0.9
    beta: float = 0.0
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    @property
    def rows(self) -> int:
        """Adaptive gain rows: 3 (K_e, K_x, K_u) for DSAC, 1 (K_e) for DMSAC."""
        return adaptation_rows(self.controller)

    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Γ_P, Γ_I and σ as (3, 4) arrays, row order (e, x_m, u_m); DMSAC's unused rows zero."""
        g = self.gains
        rows = [(g.gamma_pe, g.gamma_ie, g.sigma_e), (g.gamma_px, g.gamma_ix, g.sigma_x),
                (g.gamma_pu, g.gamma_iu, g.sigma_u)]
        out = np.zeros((3, 3, 4))
        for r, row in enumerate(rows[: self.rows]):
            for i, value in enumerate(row):
                out[i, r] = np.asarray(value, float)
        return out[0], out[1], out[2]


def controller_spec(
    gains: Gains,
    controller: str,
    plant: PlantParams,
    control_period: float,
    *,
    torque_limit: float | tuple[float, float] = math.inf,
    delay: int = 0,
    omega_n: float = 10.0,
    zeta: float = 0.9,
    beta: float = 0.0,
    provenance: dict[str, Any] | None = None,
) -> ControllerSpec:
    """The :class:`ControllerSpec` of a gain set, refusing what the exported code could not honour.

    Args:
        gains: the gains (finite, ≥ 0).
        controller: the variant they are for.
        plant: the arm (its link lengths go into the code; its motor inertias set the K_v limit).
        control_period: the period the code will be called at [s].
        torque_limit: |τ| at the motors [N·m], one for both joints or two; ``inf``: none.
        delay: the measurement delay of the arm's loop in periods (for the K_v limit only).
        omega_n: reference-model natural frequency [rad/s].
        zeta: reference-model damping ratio.
        beta: reference-model velocity feed-in.
        provenance: recorded in the README.

    Raises:
        ValueError: for a non-finite or negative gain, a period ≤ 0, a torque limit ≤ 0, or a K_v
            beyond the sampled motor-damping limit ``K_v h / J_m < 2 sin(π / (2 (2D + 1)))`` of the
            period and delay (``docs/loop.md``): the arm's motor loop would be unstable.
    """
    check_controller(controller)
    arrays = _checked_gains(gains, controller)
    h = float(control_period)
    limit = np.broadcast_to(np.asarray(torque_limit, float), (2,))
    _check_loop_numbers(h, limit, delay, omega_n, zeta, beta)
    k_v = np.broadcast_to(arrays["k_v"], (2,))
    jm = np.broadcast_to(np.asarray(plant.motor_inertias, float), (2,))
    bound = sampling_limit(delay) * jm / h
    if np.any(k_v >= bound):
        rate = 1.0 / h
        raise ValueError(
            f"K_v = {k_v.tolist()} N·m·s/rad cannot run at {rate:.6g} Hz with {delay} period(s) of delay: the "
            f"sampled motor loop needs K_v < {float(bound.min()):.4g} (K_v h / J_m < {sampling_limit(delay):.3g}); "
            "tune for this rate (fjsac-tune --control-rate) or export at a faster one")
    ratio = h / REFERENCE_STEP
    substeps = max(1, round(ratio)) if abs(ratio - round(ratio)) <= WHOLE * max(ratio, 1.0) else math.ceil(ratio)
    lengths = np.asarray(plant.link_lengths, float)
    record = {"delay": delay, "motor_inertias": [float(v) for v in jm], "kv_bound": sampling_limit(delay),
              **(provenance or {})}
    return ControllerSpec(controller, Gains(**arrays), (float(lengths[0]), float(lengths[1])), h, int(substeps),
                          (float(limit[0]), float(limit[1])), float(omega_n), float(zeta), float(beta), record)


def _checked_gains(gains: Gains, controller: str) -> dict[str, np.ndarray]:
    """The gains as arrays by field, each finite and ≥ 0 (DMSAC's unused feedforward ones unchecked)."""
    arrays = {name: np.asarray(getattr(gains, name), float) for name in Gains._fields}
    for name, value in arrays.items():
        if controller == "DMSAC" and name in FEEDFORWARD_FIELDS:
            continue
        if not np.all(np.isfinite(value)) or np.any(value < 0):
            raise ValueError(f"gain {name} must be finite and >= 0, got {value.tolist()}")
    return arrays


def _check_loop_numbers(h: float, limit: np.ndarray, delay, omega_n: float, zeta: float, beta: float) -> None:
    """The period, torque limit, delay and reference model of an export, each refused where it is invalid."""
    if not math.isfinite(h) or h <= 0:
        raise ValueError(f"the control period must be a time > 0 s, got {h!r}")
    if np.any(np.isnan(limit)) or np.any(limit <= 0):
        raise ValueError(f"the torque limit must be > 0 N·m (inf: none), got {limit.tolist()}")
    if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
        raise ValueError(f"the delay must be a whole number of periods >= 0, got {delay!r}")
    for name, value in (("omega_n", omega_n), ("zeta", zeta)):
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    if not math.isfinite(beta):
        raise ValueError(f"beta must be finite, got {beta!r}")


def _c_number(value: float) -> str:
    if math.isinf(value):
        return "INFINITY"
    text = repr(float(value))
    return text if any(c in text for c in ".eE") else text + ".0"


def _c_matrix(a: np.ndarray) -> str:
    rows = ", ".join("{" + ", ".join(_c_number(v) for v in row) + "}" for row in a)
    return "{" + rows + "}"


def _c_pair(values) -> str:
    return "{" + ", ".join(_c_number(v) for v in values) + "}"


_HEADER = """\
/* fjsac_controller.h: the {controller} controller tuned and checked with fjsac_jax {version}.
 *
 * Generated by fjsac-export from {gains_file}; see README.md next to this file.
 * C99, no dynamic memory, no globals but the constant gain set, only <math.h>.
 *
 * Units: SI. Angles in rad, rates in rad/s, positions in m, velocities in m/s,
 * torques in N*m. Joint order (1, 2); end-effector order (x, y).
 *
 * Call it from a fixed-rate loop at the period it was exported for
 * (FJSAC_GAINS.control_period seconds):
 *
 *     fjsac_state s;
 *     fjsac_init(&s, start);                      start: desired position at t = 0 [m]
 *     every period:
 *         read q, qd (link angles, rates) and qd_m (motor rates) from the arm;
 *         desired = {{x_rd, y_rd, xdot_rd, ydot_rd}} of the path now;
 *         fjsac_step(&s, &FJSAC_GAINS, desired, q, qd, qd_m, NULL, tau);
 *         apply tau to the motors and hold it until the next period.
 *
 * Pass y = {{x, y, xdot, ydot}} instead of NULL where the end effector is measured
 * directly (a camera, a tracker); NULL computes it from q and qd by the forward
 * kinematics of the arm's link lengths.
 */
#ifndef FJSAC_CONTROLLER_H
#define FJSAC_CONTROLLER_H

/* The gains and the arm, read-only. Row r of the (3 x 4) tables adapts the
 * gain on e (r = 0), x_m (r = 1) and u_m (r = 2); columns are (x, y, xdot, ydot).
 * DMSAC uses row 0 only. */
typedef struct {{
    int rows;                  /* adaptive rows: 3 (DSAC) or 1 (DMSAC) */
    double gamma_p[3][4];      /* proportional adaptation gains Gamma_P */
    double gamma_i[3][4];      /* integral adaptation gains Gamma_I */
    double sigma[3][4];        /* leakage of the integral gains [1/s] */
    double k_v[2];             /* motor-velocity feedback K_v [N*m*s/rad] */
    double link_lengths[2];    /* l1, l2 [m] */
    double omega_n;            /* reference model: natural frequency [rad/s] */
    double zeta;               /* reference model: damping ratio [-] */
    double beta;               /* reference model: velocity feed-in [-] */
    double control_period;     /* h: the period fjsac_step is called at [s] */
    int substeps;              /* RK4 steps of the reference model per period */
    double torque_limit[2];    /* |tau| at most this [N*m]; INFINITY: none */
}} fjsac_params;

/* The controller's state: its reference model and adaptive integral gains. */
typedef struct {{
    double x_m[4];             /* reference model (x_m, y_m, xdot_m, ydot_m) */
    double k_i[3][4];          /* integral adaptive gains K_I */
    double g[3][4];            /* last instant's products e * z (Tustin rule) */
}} fjsac_state;

/* The exported gain set ({controller}, {rate_hz:.6g} Hz). */
extern const fjsac_params FJSAC_GAINS;

/* At rest: the reference model at start (x, y) [m] with zero velocity, K_I = 0. */
void fjsac_init(fjsac_state *s, const double start[2]);

/* One control instant.
 *   desired: (x_rd, y_rd, xdot_rd, ydot_rd) of the path now [m, m/s]
 *   q, qd:   link angles [rad] and rates [rad/s] now (joint 1, 2)
 *   qd_m:    motor rates [rad/s] (the K_v term)
 *   y:       measured (x, y, xdot, ydot) [m, m/s], or NULL: from q, qd
 *   tau:     out, the joint torques to hold until the next instant [N*m]
 */
void fjsac_step(fjsac_state *s, const fjsac_params *p, const double desired[4], const double q[2],
                const double qd[2], const double qd_m[2], const double y[4], double tau[2]);

#endif
"""

_SOURCE = """\
/* fjsac_controller.c: generated by fjsac-export; see fjsac_controller.h. */
#include <math.h>
#include <stddef.h>

#include "fjsac_controller.h"

const fjsac_params FJSAC_GAINS = {{
    {rows},
    {gamma_p},
    {gamma_i},
    {sigma},
    {k_v},
    {link_lengths},
    {omega_n}, {zeta}, {beta},
    {control_period},
    {substeps},
    {torque_limit},
}};

void fjsac_init(fjsac_state *s, const double start[2])
{{
    int r, i;
    s->x_m[0] = start[0];
    s->x_m[1] = start[1];
    s->x_m[2] = 0.0;
    s->x_m[3] = 0.0;
    for (r = 0; r < 3; ++r) {{
        for (i = 0; i < 4; ++i) {{
            s->k_i[r][i] = 0.0;
            s->g[r][i] = 0.0;
        }}
    }}
}}

/* d/dt of the reference model (x_m, v_m) under the command u = (x_rd, xdot_rd). */
static void reference_derivative(const fjsac_params *p, const double x[4], const double u[4], double dx[4])
{{
    double w2 = p->omega_n * p->omega_n, two_zw = 2.0 * p->zeta * p->omega_n;
    int i;
    for (i = 0; i < 2; ++i) {{
        dx[i] = x[2 + i];
        dx[2 + i] = w2 * (u[i] - x[i]) + two_zw * (p->beta * u[2 + i] - x[2 + i]);
    }}
}}

/* The reference model over one period: RK4 steps under the held command. */
static void advance_reference(const fjsac_params *p, double x[4], const double u[4])
{{
    double dt = p->control_period / p->substeps, k1[4], k2[4], k3[4], k4[4], tmp[4];
    int n, i;
    for (n = 0; n < p->substeps; ++n) {{
        reference_derivative(p, x, u, k1);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + 0.5 * dt * k1[i];
        reference_derivative(p, tmp, u, k2);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + 0.5 * dt * k2[i];
        reference_derivative(p, tmp, u, k3);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + dt * k3[i];
        reference_derivative(p, tmp, u, k4);
        for (i = 0; i < 4; ++i) x[i] = x[i] + (dt / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }}
}}

void fjsac_step(fjsac_state *s, const fjsac_params *p, const double desired[4], const double q[2],
                const double qd[2], const double qd_m[2], const double y[4], double tau[2])
{{
    double l1 = p->link_lengths[0], l2 = p->link_lengths[1];
    double s1 = sin(q[0]), c1 = cos(q[0]), s12 = sin(q[0] + q[1]), c12 = cos(q[0] + q[1]);
    double j11 = -l1 * s1 - l2 * s12, j12 = -l2 * s12, j21 = l1 * c1 + l2 * c12, j22 = l2 * c12;
    double out[4], e[4], z[3][4], f4[4], half, force0, force1, lim;
    double h = p->control_period;
    int r, i;
    if (y != NULL) {{
        for (i = 0; i < 4; ++i) out[i] = y[i];
    }} else {{
        out[0] = l1 * c1 + l2 * c12;
        out[1] = l1 * s1 + l2 * s12;
        out[2] = j11 * qd[0] + j12 * qd[1];
        out[3] = j21 * qd[0] + j22 * qd[1];
    }}
    for (i = 0; i < 4; ++i) {{
        e[i] = s->x_m[i] - out[i];
        z[0][i] = e[i];
        z[1][i] = s->x_m[i];
        z[2][i] = desired[i];
        f4[i] = 0.0;
    }}
    for (r = 0; r < p->rows; ++r) {{
        for (i = 0; i < 4; ++i) {{
            double g = e[i] * z[r][i];
            half = 0.5 * h * p->sigma[r][i];
            s->k_i[r][i] = ((1.0 - half) * s->k_i[r][i] + 0.5 * h * p->gamma_i[r][i] * (s->g[r][i] + g))
                           / (1.0 + half);
            s->g[r][i] = g;
            f4[i] += (p->gamma_p[r][i] * g + s->k_i[r][i]) * z[r][i];
        }}
    }}
    force0 = f4[0] + f4[2];
    force1 = f4[1] + f4[3];
    tau[0] = j11 * force0 + j21 * force1 + p->k_v[0] * (qd[0] - qd_m[0]);
    tau[1] = j12 * force0 + j22 * force1 + p->k_v[1] * (qd[1] - qd_m[1]);
    for (i = 0; i < 2; ++i) {{
        lim = p->torque_limit[i];
        tau[i] = fmin(fmax(tau[i], -lim), lim);
    }}
    advance_reference(p, s->x_m, desired);
}}
"""

_PYTHON = '''\
"""The {controller} controller tuned and checked with fjsac_jax {version}, in plain Python (NumPy only).

Generated by fjsac-export from {gains_file}; see README.md next to this file. Units SI
(rad, rad/s, m, m/s, N*m). Call ``step`` once every ``CONTROL_PERIOD`` seconds::

    ctl = Controller(start)                     # desired (x, y) at t = 0 [m]
    every period:
        tau = ctl.step(desired, q, qd, qd_m)    # desired = (x_rd, y_rd, xdot_rd, ydot_rd)
        apply tau, hold it until the next period
"""

import numpy as np

CONTROLLER = {controller!r}
ROWS = {rows}
#: Adaptation gains, rows (e, x_m, u_m), columns (x, y, xdot, ydot).
GAMMA_P = np.array({gamma_p})
GAMMA_I = np.array({gamma_i})
SIGMA = np.array({sigma})
K_V = np.array({k_v})
LINK_LENGTHS = ({l1!r}, {l2!r})
OMEGA_N, ZETA, BETA = {omega_n!r}, {zeta!r}, {beta!r}
CONTROL_PERIOD = {control_period!r}
SUBSTEPS = {substeps}
TORQUE_LIMIT = np.array({torque_limit})


def _reference_derivative(x, u):
    w2, two_zw = OMEGA_N * OMEGA_N, 2.0 * ZETA * OMEGA_N
    return np.concatenate([x[2:], w2 * (u[:2] - x[:2]) + two_zw * (BETA * u[2:] - x[2:])])


class Controller:
    """The controller's state (reference model, integral gains) and its step."""

    def __init__(self, start):
        """At rest: the reference model at ``start`` (x, y) [m], zero velocity, K_I = 0."""
        self.x_m = np.array([float(start[0]), float(start[1]), 0.0, 0.0])
        self.k_i = np.zeros((ROWS, 4))
        self.g = np.zeros((ROWS, 4))

    def step(self, desired, q, qd, qd_m, y=None):
        """The joint torques [N*m] to hold until the next instant.

        Args:
            desired: (x_rd, y_rd, xdot_rd, ydot_rd) of the path now [m, m/s].
            q: link angles [rad]; qd: link rates [rad/s]; qd_m: motor rates [rad/s].
            y: measured (x, y, xdot, ydot) [m, m/s], or None: from q, qd.
        """
        desired = np.asarray(desired, float)
        q, qd, qd_m = (np.asarray(v, float) for v in (q, qd, qd_m))
        l1, l2 = LINK_LENGTHS
        s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
        j11, j12, j21, j22 = -l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12
        if y is None:
            y = np.array([l1 * c1 + l2 * c12, l1 * s1 + l2 * s12, j11 * qd[0] + j12 * qd[1], j21 * qd[0] + j22 * qd[1]])
        e = self.x_m - np.asarray(y, float)
        z = np.stack([e, self.x_m, desired])[:ROWS]
        g = e * z
        h = CONTROL_PERIOD
        half = 0.5 * h * SIGMA[:ROWS]
        self.k_i = ((1.0 - half) * self.k_i + 0.5 * h * GAMMA_I[:ROWS] * (self.g + g)) / (1.0 + half)
        self.g = g
        f4 = ((GAMMA_P[:ROWS] * g + self.k_i) * z).sum(axis=0)
        force = f4[:2] + f4[2:]
        tau = np.array([j11 * force[0] + j21 * force[1], j12 * force[0] + j22 * force[1]]) + K_V * (qd - qd_m)
        tau = np.minimum(np.maximum(tau, -TORQUE_LIMIT), TORQUE_LIMIT)
        x, dt = self.x_m, h / SUBSTEPS
        for _ in range(SUBSTEPS):
            k1 = _reference_derivative(x, desired)
            k2 = _reference_derivative(x + 0.5 * dt * k1, desired)
            k3 = _reference_derivative(x + 0.5 * dt * k2, desired)
            k4 = _reference_derivative(x + dt * k3, desired)
            x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self.x_m = x
        return tau
'''

_README = """\
# The {controller} controller for your arm

Generated by `fjsac-export` ({version}, {date}) from `{gains_file}`
(sha256 `{sha}`).

| | |
|---|---|
| controller | {controller} |
| control rate | {rate_hz:.6g} Hz (period {control_period:.6g} s) |
| torque limit | {limit_text} |
| reference model | ω_n = {omega_n:.6g} rad/s, ζ = {zeta:.6g}, β = {beta:.6g} |
| link lengths | {l1:.6g} m, {l2:.6g} m |
| tuned on | {tuned_on} |

## Files

* `fjsac_controller.h`, `fjsac_controller.c`: C99, no dynamic memory, only `<math.h>`
  (`cc -std=c99 -O2 -c fjsac_controller.c`, link with `-lm`). The gains are the
  constant `FJSAC_GAINS` in the `.c` file.
* `controller.py`: the same controller in plain Python with NumPy.

## Calling it

```c
#include "fjsac_controller.h"

fjsac_state s;
double start[2] = {{x0, y0}}, desired[4], q[2], qd[2], qd_m[2], tau[2];
fjsac_init(&s, start);                  /* the desired position at t = 0 */
for (;;) {{                              /* every {control_period:.6g} s */
    read_arm(q, qd, qd_m);              /* link angles, rates; motor rates */
    path(t, desired);                   /* x_rd, y_rd, xdot_rd, ydot_rd now */
    fjsac_step(&s, &FJSAC_GAINS, desired, q, qd, qd_m, NULL, tau);
    write_motors(tau);                  /* held until the next period */
    wait_for_next_period(); t += FJSAC_GAINS.control_period;
}}
```

Units are SI (rad, rad/s, m, m/s, N·m). `NULL` computes the end-effector position
and velocity from `q`, `qd` and the link lengths; pass them instead where they are
measured.

## What it equals, and where it holds

It is the controller the simulator runs on its sampled loop at this rate, with the
reference model given the path at the control instants
(`SimConfig(control_period={control_period!r}, hold_command=True)`): in closed loop
with the simulator's plant its torques equal the simulated ones to 1e-9 N·m.

* Call it at {rate_hz:.6g} Hz: the adaptation's Tustin step and the reference model
  assume this period. At another rate export again (`--control-rate`), and check
  the gains there (`fjsac-sweep --control-rate`) or tune for it.
* The motor-velocity loop bounds K_v at this rate: K_v h / J_m < {kv_bound:.3g} with
  {delay} period(s) of measurement delay (K_v = {k_v}, J_m = {jm} kg·m²).
* The gains hold for the arm and the paths they were tuned and checked on (see the
  tuning run's `evaluation.md`); on an arm or a path outside those, check first.
* Start it with the arm at rest on the path's first point, as the simulator does.
"""


def _format(spec: ControllerSpec) -> dict[str, Any]:
    gamma_p, gamma_i, sigma = spec.stacked()
    prov = spec.provenance
    limit = spec.torque_limit
    return {
        "controller": spec.controller, "rows": spec.rows, "version": prov.get("fjsac_jax", ""),
        "gains_file": prov.get("gains_file", "the gains given"), "rate_hz": 1.0 / spec.control_period,
        "control_period": spec.control_period, "substeps": spec.substeps, "omega_n": spec.omega_n,
        "zeta": spec.zeta, "beta": spec.beta, "l1": spec.link_lengths[0], "l2": spec.link_lengths[1],
        "c": {"gamma_p": _c_matrix(gamma_p), "gamma_i": _c_matrix(gamma_i), "sigma": _c_matrix(sigma),
              "k_v": _c_pair(np.broadcast_to(np.asarray(spec.gains.k_v, float), (2,))),
              "link_lengths": _c_pair(spec.link_lengths), "torque_limit": _c_pair(limit)},
        "py": {"gamma_p": repr(gamma_p.tolist()), "gamma_i": repr(gamma_i.tolist()), "sigma": repr(sigma.tolist()),
               "k_v": repr(np.broadcast_to(np.asarray(spec.gains.k_v, float), (2,)).tolist()),
               "torque_limit": "[" + ", ".join("float('inf')" if math.isinf(v) else repr(v) for v in limit) + "]"},
        "limit_text": "none" if all(math.isinf(v) for v in limit) else f"{limit[0]:.6g}, {limit[1]:.6g} N·m",
    }


def render(spec: ControllerSpec) -> dict[str, str]:
    """The text of each file of :data:`FILES` for ``spec``."""
    f = _format(spec)
    prov = spec.provenance
    common = {k: v for k, v in f.items() if k not in ("c", "py")}
    header = _HEADER.format(**common)
    source = _SOURCE.format(**common, **f["c"])
    python = _PYTHON.format(**common, **f["py"])
    k_v = np.broadcast_to(np.asarray(spec.gains.k_v, float), (2,))
    readme = _README.format(
        **common, date=prov.get("date", ""), sha=prov.get("sha256", "-"), tuned_on=prov.get("tuned_on", "not recorded"),
        kv_bound=prov.get("kv_bound", float("nan")), delay=prov.get("delay", 0),
        k_v=", ".join(f"{v:.4g}" for v in k_v), jm=", ".join(f"{v:.4g}" for v in prov.get("motor_inertias", []))
    )
    return dict(zip(FILES, (header, source, python, readme), strict=True))


def export_controller(spec: ControllerSpec, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the files of :data:`FILES` for ``spec`` into ``out_dir`` (each atomically); return their paths."""
    texts = render(spec)
    out = Path(out_dir)
    paths = []
    for name, text in texts.items():
        write_text_atomic(out / name, text)
        paths.append(out / name)
    return paths


def provenance(gains_file: str | os.PathLike[str], run: dict[str, Any] | None) -> dict[str, Any]:
    """Where the gains came from: the file, its hash, the date, and the loop of the run that tuned them."""
    from . import __version__

    data = Path(gains_file).read_bytes()
    out = {"gains_file": Path(gains_file).name, "sha256": hashlib.sha256(data).hexdigest()[:16],
           "fjsac_jax": __version__, "date": datetime.date.today().isoformat()}
    if run is not None:
        settings = _run_settings(run)
        loop = LoopSpec.from_json(settings.get("loop"))
        where = loop.describe(SimConfig().dt)
        paths = ", ".join(settings.get("paths", []) or [])
        out["tuned_on"] = f"{where}; paths {paths or 'square'} (run.json next to the gains)"
    return out


def _run_settings(run: dict[str, Any]) -> dict[str, Any]:
    """A ``run.json``'s settings by field name: its sections' fields (``loss``, ``members``, ...) lifted to the top.

    An older run.json kept them flat, which this reads as it is.
    """
    settings = run.get("settings", {})
    flat = dict(settings)
    for section in ("members", "tasks", "loss", "parametrisation", "optimiser", "curriculum"):
        part = settings.get(section)
        if isinstance(part, dict):
            flat.update(part)
    return flat


def spec_defaults_from_run(run: dict[str, Any] | None) -> dict[str, Any]:
    """Control period, delay, torque limit and β of the tuning run a ``run.json`` describes (empty if none)."""
    if not run:
        return {}
    settings = _run_settings(run)
    out: dict[str, Any] = {}
    if "beta" in settings:
        out["beta"] = float(settings["beta"])
    loop = LoopSpec.from_json(settings.get("loop"))
    given = {"control_period": loop.control_period, "delay": loop.delay or None, "torque_limit": loop.torque_limit}
    return out | {name: value for name, value in given.items() if value is not None}
