"""Pure-NumPy reference of the SPEC: square or polyline path, DSAC / DMSAC, RK4 + Tustin.

Written from SPEC.md alone, sharing no helper with the JAX code, so that the
two can check each other. It is slow (a Python loop of scalar arithmetic) and
only meant for tests and the benchmark's baseline.
"""

from __future__ import annotations

import math

import numpy as np


def reference_simulate(
    stiffness=(500.0, 500.0),
    gains: dict | None = None,
    controller: str = "DSAC",
    dt: float = 1e-3,
    duration: float = 60.0,
    omega_n: float = 10.0,
    zeta: float = 0.9,
    beta: float = 0.0,
    link_lengths=(6.3, 6.3),
    link_masses=(1.0, 1.0),
    motor_inertias=(0.1, 0.1),
    path=None,
    payload_mass: float = 0.0,
    control_every: int = 1,
    delay: int = 0,
    noise=None,
    noise_sigma=(0.0, 0.0, 0.0),
    disturbance=None,
    disturbance_sigma: float = 0.0,
    torque_limit=None,
    transmission: dict | None = None,
) -> dict[str, np.ndarray]:
    """Simulate the paper's square (or a polyline) with the paper's arm; return the recorded rows.

    Args:
        stiffness: joint stiffness k1, k2 [N·m/rad].
        gains: dict of diagonals (keys as in the gains JSON); the paper's if None.
        controller: "DSAC" or "DMSAC".
        dt: step [s].
        duration: horizon [s].
        omega_n: reference-model natural frequency (SPEC §4).
        zeta: reference-model damping ratio.
        beta: reference-model velocity feed-in.
        link_lengths: the arm's link lengths (SPEC §1).
        link_masses: the arm's link masses.
        motor_inertias: the motor inertias.
        path: ``(waypoints (K+1, 2), times (K+1,))`` of a polyline (SPEC §7a); the
            square (SPEC §3) if None. The arm starts at rest on the first waypoint,
            elbow branch q2 < 0.
        payload_mass: a point mass at the tip of link 2 [kg], folded into link 2 as one
            composite body (mass, centre of mass and inertia about it).
        control_every: the controller runs every this many steps (zero-order hold between).
        delay: the controller uses the measurement taken this many control instants earlier
            (the rest state's before the run).
        noise: standard-normal draws (instants, 6) added at each control instant, scaled by
            ``noise_sigma``, to x, y, ẋ, ẏ, q̇_m1, q̇_m2.
        noise_sigma: (position, velocity, motor velocity) σ of the measurement noise.
        disturbance: standard-normal joint torques (steps, 2), added at the plant over each step.
        disturbance_sigma: σ of the disturbance torques [N·m].
        torque_limit: (2,) the motors clip the torque at ± this; None: no limit.
        transmission: SPEC §1b's terms by their plant-file names (``stiffness_cubic``,
            ``joint_damping``, ``link_viscous``, ``motor_viscous``, ``motor_coulomb``,
            ``coulomb_velocity``), each a number or a pair; missing ones zero (v_s 0.01).

    Returns:
        Dict with ``t`` (N,), ``y`` (N, 4), ``y_m`` (N, 4), ``x_rd`` (N, 2),
        ``tau`` (N, 2), ``q`` (N, 2), ``q_m`` (N, 2).
    """
    if gains is None:
        gains = _paper(controller)
    l1, l2 = link_lengths
    m1, m2 = link_masses
    jm1, jm2 = motor_inertias
    k1, k2 = stiffness
    # Uniform rods: centre of mass at l/2, inertia m l^2 / 12 about it.
    i1, i2 = m1 * l1 * l1 / 12.0, m2 * l2 * l2 / 12.0
    lc1, lc2 = l1 / 2.0, l2 / 2.0
    if payload_mass:
        # Link 2 and the tip payload as one body: total mass, its centre of mass, and the
        # inertia about that centre (parallel-axis theorem for both parts).
        rod, tip = m2, float(payload_mass)
        m2 = rod + tip
        lc2 = (rod * l2 / 2.0 + tip * l2) / m2
        i2 = rod * l2 * l2 / 12.0 + rod * (l2 / 2.0 - lc2) ** 2 + tip * (l2 - lc2) ** 2

    extra = dict(transmission or {})

    def pair(name, default=0.0):
        v = extra.pop(name, default)
        return [float(v), float(v)] if np.ndim(v) == 0 else [float(v[0]), float(v[1])]

    cubic, damp, b_link = pair("stiffness_cubic"), pair("joint_damping"), pair("link_viscous")
    b_motor, coulomb, v_s = pair("motor_viscous"), pair("motor_coulomb"), pair("coulomb_velocity", 0.01)
    if extra:
        raise ValueError(f"unknown transmission terms {sorted(extra)}")

    def shaft(j, q, w, p, v):
        """The torque the transmission of joint j passes from motor to link, τ_s = k δ + k3 δ³ + D δ̇."""
        stiff = (k1, k2)[j]
        return stiff * (q - p) + cubic[j] * (q - p) ** 3 + damp[j] * (w - v)

    def accel(q1, q2, w1, w2, p1, p2, tau1, tau2, v1=0.0, v2=0.0):
        c2, s2 = math.cos(q2), math.sin(q2)
        M11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2) + i2
        M12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
        M22 = m2 * lc2**2 + i2
        h = -m2 * l1 * lc2 * s2
        # C q̇ with C = [[h w2, h (w1 + w2)], [-h w1, 0]]
        cq1 = h * w2 * w1 + h * (w1 + w2) * w2
        cq2 = -h * w1 * w1
        s1, s2 = shaft(0, q1, w1, p1, v1), shaft(1, q2, w2, p2, v2)
        f1 = -cq1 - b_link[0] * w1 - s1
        f2 = -cq2 - b_link[1] * w2 - s2
        # M [a1, a2] = [f1, f2], M symmetric positive definite: the 2×2 solve by Cramer's rule.
        det = M11 * M22 - M12 * M12
        a1 = (M22 * f1 - M12 * f2) / det
        a2 = (M11 * f2 - M12 * f1) / det
        b1 = (tau1 + s1 - b_motor[0] * v1 - coulomb[0] * math.tanh(v1 / v_s[0])) / jm1
        b2 = (tau2 + s2 - b_motor[1] * v2 - coulomb[1] * math.tanh(v2 / v_s[1])) / jm2
        return a1, a2, b1, b2

    def deriv(s, tau, xrd, vrd):
        # Python floats: scalar arithmetic on them is several times cheaper than on NumPy scalars.
        q1, q2, w1, w2, p1, p2, v1, v2, mx, my, mvx, mvy = s.tolist()
        a1, a2, b1, b2 = accel(q1, q2, w1, w2, p1, p2, float(tau[0]), float(tau[1]), v1, v2)
        ax = omega_n**2 * (xrd[0] - mx) + 2 * zeta * omega_n * (beta * vrd[0] - mvx)
        ay = omega_n**2 * (xrd[1] - my) + 2 * zeta * omega_n * (beta * vrd[1] - mvy)
        return np.array([w1, w2, a1, a2, v1, v2, b1, b2, mvx, mvy, ax, ay])

    if path is None:
        points = [(6.3, -6.3), (6.3, 6.3), (-6.3, 6.3), (-6.3, -6.3), (6.3, -6.3)]
        arrivals = [0.0, 15.0, 30.0, 45.0, 60.0]
    else:
        points = [tuple(float(c) for c in p) for p in path[0]]
        arrivals = [float(v) for v in path[1]]

    def desired(t):
        if t >= arrivals[-1]:
            return np.array(points[-1]), np.zeros(2)
        side = 0
        while side + 2 < len(arrivals) and t >= arrivals[side + 1]:
            side += 1
        a, b = np.array(points[side]), np.array(points[side + 1])
        v = (b - a) / (arrivals[side + 1] - arrivals[side])
        return a + (t - arrivals[side]) * v, v

    # Inverse kinematics of the start point, elbow branch q2 < 0 (law of cosines).
    x0, y0 = points[0]
    cos_q2 = (x0 * x0 + y0 * y0 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    q20 = -math.acos(max(-1.0, min(1.0, cos_q2)))
    q10 = math.atan2(y0, x0) - math.atan2(l2 * math.sin(q20), l1 + l2 * math.cos(q20))

    feed = controller == "DSAC"
    n_rows = 3 if feed else 1
    gp = np.array([gains["gamma_pe"], gains.get("gamma_px", [0] * 4), gains.get("gamma_pu", [0] * 4)])
    gi = np.array([gains["gamma_ie"], gains.get("gamma_ix", [0] * 4), gains.get("gamma_iu", [0] * 4)])
    sg = np.array([gains["sigma_e"], gains.get("sigma_x", [0] * 4), gains.get("sigma_u", [0] * 4)])
    gp, gi, sg = gp[:n_rows], gi[:n_rows], sg[:n_rows]
    kv = np.broadcast_to(np.asarray(gains["k_v"], dtype=float), (2,))

    s = np.array([q10, q20, 0.0, 0.0, q10, q20, 0.0, 0.0, x0, y0, 0.0, 0.0])
    k_int = np.zeros((n_rows, 4))
    g_old = np.zeros((n_rows, 4))
    steps = int(round(duration / dt))
    out = {name: np.zeros((steps, w)) for name, w in
           [("y", 4), ("y_m", 4), ("x_rd", 2), ("tau", 2), ("q", 2), ("q_m", 2)]}
    out["t"] = np.zeros(steps)
    h = control_every * dt  # the controller's period: its Tustin step
    sp, sv, sm = (float(v) for v in noise_sigma)
    limit = None if torque_limit is None else np.broadcast_to(np.asarray(torque_limit, float), (2,))

    def kin(q1, q2):
        pos = np.array([l1 * math.cos(q1) + l2 * math.cos(q1 + q2), l1 * math.sin(q1) + l2 * math.sin(q1 + q2)])
        jac = np.array([
            [-l1 * math.sin(q1) - l2 * math.sin(q1 + q2), -l2 * math.sin(q1 + q2)],
            [l1 * math.cos(q1) + l2 * math.cos(q1 + q2), l2 * math.cos(q1 + q2)],
        ])
        return pos, jac

    # What the controller saw at the last delay + 1 instants: (y measured, q, q̇, q̇_m), oldest first.
    rest = (np.array([x0, y0, 0.0, 0.0]), np.array([q10, q20]), np.zeros(2), np.zeros(2))
    seen = [rest] * (delay + 1)
    held = np.zeros(2)
    for n in range(steps):
        t = n * dt
        q1, q2, w1, w2 = s[0], s[1], s[2], s[3]
        pos, jac = kin(q1, q2)
        vel = jac @ np.array([w1, w2])
        y = np.array([pos[0], pos[1], vel[0], vel[1]])
        xm = s[8:12].copy()
        xrd, vrd = desired(t)
        um = np.concatenate([xrd, vrd])
        if n % control_every == 0:
            c = n // control_every
            y_meas, wm_meas = y.copy(), s[6:8].copy()
            if noise is not None:
                nu = noise[c]
                y_meas = y_meas + np.array([sp * nu[0], sp * nu[1], sv * nu[2], sv * nu[3]])
                wm_meas = wm_meas + np.array([sm * nu[4], sm * nu[5]])
            seen = seen[1:] + [(y_meas, s[0:2].copy(), s[2:4].copy(), wm_meas)]
            y_c, q_c, w_c, wm_c = seen[0]
            _, jac_c = kin(q_c[0], q_c[1])
            e = xm - y_c
            zs = [e, xm, um][:n_rows]
            g_new = np.array([e * z for z in zs])
            k_int = ((1 - sg * h / 2) * k_int + h / 2 * gi * (g_old + g_new)) / (1 + sg * h / 2)
            g_old = g_new
            K = gp * g_new + k_int
            u4 = sum(K[r] * zs[r] for r in range(n_rows))
            force = np.array([u4[0] + u4[2], u4[1] + u4[3]])
            held = jac_c.T @ force + kv * (w_c - wm_c)
        tau = held if limit is None else np.minimum(np.maximum(held, -limit), limit)
        applied = tau if disturbance is None else tau + disturbance_sigma * np.asarray(disturbance[n], float)
        out["t"][n] = t
        out["y"][n], out["y_m"][n], out["x_rd"][n] = y, xm, xrd
        out["tau"][n], out["q"][n], out["q_m"][n] = tau, s[0:2], s[4:6]
        d1 = deriv(s, applied, xrd, vrd)
        d2 = deriv(s + dt / 2 * d1, applied, xrd, vrd)
        d3 = deriv(s + dt / 2 * d2, applied, xrd, vrd)
        d4 = deriv(s + dt * d3, applied, xrd, vrd)
        s = s + dt / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
    return out


def reference_overshoots(rows: dict[str, np.ndarray], path=None) -> np.ndarray:
    """SPEC §7 / §7a corner overshoots from recorded rows, (C,).

    The square's three corners when ``path`` is None; otherwise the interior
    waypoints of ``(waypoints, times)`` where the direction turns by more than 1°
    (none for a fine circle), each over ``[t_k, t_k + min(5 s, t_{k+1} − t_k)]``,
    less the desired point's own progress past the corner (see the README).
    """
    t, pos, desired = rows["t"], rows["y"][:, :2], rows["x_rd"]
    if path is None:
        corners = np.array([(6.3, 6.3), (-6.3, 6.3), (-6.3, -6.3)])
        arriving = np.array([(0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)])
        result = np.zeros(3)
        for k in range(3):
            tk = 15.0 * (k + 1)
            sel = (t >= tk - 1e-9) & (t <= tk + 5.0 + 1e-9)
            result[k] = max(0.0, float(np.max((pos[sel] - corners[k]) @ arriving[k])))
        return result
    points = np.asarray(path[0], dtype=float)
    arrivals = np.asarray(path[1], dtype=float)
    result = []
    for k in range(1, len(points) - 1):
        d_in = points[k] - points[k - 1]
        d_out = points[k + 1] - points[k]
        d_in, d_out = d_in / math.hypot(*d_in), d_out / math.hypot(*d_out)
        turn = math.degrees(math.acos(max(-1.0, min(1.0, float(d_in @ d_out)))))
        if turn <= 1.0:
            continue
        tk = arrivals[k]
        end = tk + min(5.0, arrivals[k + 1] - tk)
        sel = (t >= tk - 1e-9) & (t <= end + 1e-9)
        # Past the corner beyond the desired point's own progress along d_in (zero at turns of
        # 90° or more; at a shallower turn the next segment itself runs on along d_in).
        own = np.maximum((desired[sel] - points[k]) @ d_in, 0.0)
        result.append(max(0.0, float(np.max((pos[sel] - points[k]) @ d_in - own))))
    return np.asarray(result)


def _paper(controller: str) -> dict:
    if controller == "DSAC":
        return {
            "gamma_pe": [80, 80, 50, 50], "gamma_ie": [120, 120, 150, 150],
            "gamma_px": [0.1, 0.1, 2, 2], "gamma_ix": [0.2, 0.2, 2, 2],
            "gamma_pu": [0.1, 0.1, 2, 2], "gamma_iu": [0.2, 0.2, 2, 2],
            "sigma_e": [0.75, 0.75, 0.15, 0.15], "sigma_x": [0.9, 0.9, 0.4, 0.4],
            "sigma_u": [0.9, 0.9, 0.4, 0.4], "k_v": [120, 120],
        }
    return {"gamma_pe": [150, 150, 25, 25], "gamma_ie": [150, 150, 25, 25],
            "sigma_e": [0.008, 0.008, 0.023, 0.023], "k_v": [35, 35]}
