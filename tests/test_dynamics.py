import jax
import jax.numpy as jnp
import numpy as np

import fjsac_jax as fj

PLANT = fj.default_plant(500.0)
CONFIGS = [np.array([0.3, -1.2]), np.array([-2.0, 0.7]), np.array([1.1, 2.9])]


def test_mass_matrix_matches_spec_formula():
    q = np.array([0.4, -0.9])
    m, ll = 1.0, 6.3
    inertia = m * ll**2 / 12
    c2 = np.cos(q[1])
    m11 = m * ll**2 / 4 + inertia + m * (ll**2 + ll**2 / 4 + ll * ll * c2) + inertia
    m12 = m * (ll**2 / 4 + ll * ll / 2 * c2) + inertia
    m22 = m * ll**2 / 4 + inertia
    np.testing.assert_allclose(fj.mass_matrix(PLANT, q), [[m11, m12], [m12, m22]], rtol=1e-13)


def test_mdot_minus_2c_is_skew_symmetric():
    for q in CONFIGS:
        qd = np.array([0.7, -1.3])
        _, mdot = jax.jvp(lambda qq: fj.mass_matrix(PLANT, qq), (jnp.asarray(q),), (jnp.asarray(qd),))
        n = np.asarray(mdot - 2 * fj.coriolis_matrix(PLANT, q, qd))
        np.testing.assert_allclose(n + n.T, 0.0, atol=1e-10)
        assert np.abs(n).max() > 1e-3  # not trivially zero


def test_forward_kinematics_and_jacobian_against_finite_differences():
    h = 1e-6
    for q in CONFIGS:
        fd = np.zeros((2, 2))
        for j in range(2):
            dq = np.zeros(2)
            dq[j] = h
            fd[:, j] = (fj.forward_kinematics(PLANT, q + dq) - fj.forward_kinematics(PLANT, q - dq)) / (2 * h)
        np.testing.assert_allclose(fj.jacobian(PLANT, q), fd, atol=1e-7)
    # Known configuration: q = (0, -pi/2) puts the tip at the lower-right corner.
    np.testing.assert_allclose(fj.forward_kinematics(PLANT, [0.0, -np.pi / 2]), [6.3, -6.3], atol=1e-12)
    np.testing.assert_allclose(fj.inverse_kinematics(PLANT, [6.3, -6.3]), [0.0, -np.pi / 2], atol=1e-12)


def _free_motion(plant, x0, dt, steps, tau=(0.0, 0.0)):
    tau = jnp.asarray(tau)

    def body(x, _):
        return fj.rk4_step(lambda s: fj.plant_derivative(plant, s, tau), x, dt), None

    return jax.lax.scan(body, jnp.asarray(x0), None, length=steps)[0]


def test_energy_conserved_with_zero_torque():
    # tau = 0, K_v = 0, initial joint deflection and some velocity; 10 s of free motion.
    x0 = np.array([0.0, -np.pi / 2, 0.2, -0.1, 0.05, -np.pi / 2 - 0.04, 0.0, 0.3])
    e0 = float(fj.total_energy(PLANT, x0))
    drift = {}
    for dt in (1e-3, 5e-4):
        x1 = _free_motion(PLANT, x0, dt, round(10.0 / dt))
        drift[dt] = abs(float(fj.total_energy(PLANT, x1)) - e0) / e0
    assert e0 > 0.1
    assert np.abs(np.asarray(x1) - x0).max() > 0.1  # the state really moved
    # "RK4 accuracy": small at the default step, and shrinking at (at least) 4th order.
    assert drift[1e-3] < 2e-5
    assert drift[1e-3] / drift[5e-4] > 2**3.5


def _rigid_arm(plant, q0, tau, dt, steps):
    """Independent NumPy RK4 of the rigid arm (M(q) + J_m) q'' + C q' = tau."""
    l1, l2 = plant.link_lengths
    m1, m2 = plant.link_masses
    jm = plant.motor_inertias

    def f(s):
        q1, q2, w1, w2 = s
        i1, i2 = m1 * l1**2 / 12, m2 * l2**2 / 12
        h11 = m1 * l1**2 / 4 + i1 + m2 * (l1**2 + l2**2 / 4 + l1 * l2 * np.cos(q2)) + i2 + jm[0]
        h12 = m2 * (l2**2 / 4 + l1 * l2 / 2 * np.cos(q2)) + i2
        h22 = m2 * l2**2 / 4 + i2 + jm[1]
        h = -m2 * l1 * l2 / 2 * np.sin(q2)
        rhs = np.array(tau) - np.array([h * w2 * w1 + h * (w1 + w2) * w2, -h * w1 * w1])
        acc = np.linalg.solve([[h11, h12], [h12, h22]], rhs)
        return np.array([w1, w2, acc[0], acc[1]])

    s = np.array([q0[0], q0[1], 0.0, 0.0])
    for _ in range(steps):
        k1 = f(s)
        k2 = f(s + dt / 2 * k1)
        k3 = f(s + dt / 2 * k2)
        k4 = f(s + dt * k3)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def test_very_stiff_joints_approach_the_rigid_arm():
    q0, tau, dt, steps = (0.0, -np.pi / 2), (30.0, -10.0), 1e-4, 10_000
    rigid = _rigid_arm(fj.default_plant(1e5), q0, tau, dt, steps)
    errors = {}
    for k in (1e2, 1e5):
        x0 = np.array([q0[0], q0[1], 0, 0, q0[0], q0[1], 0, 0])
        x1 = np.asarray(_free_motion(fj.default_plant(k), x0, dt, steps, tau))
        errors[k] = np.abs(x1[:2] - rigid[:2]).max()
    assert np.abs(rigid[:2] - q0).max() > 0.3  # the arm moved noticeably
    # The flexible arm's error against the rigid one scales like 1/k.
    assert errors[1e5] < 5e-6
    assert errors[1e5] < errors[1e2] / 50


def test_fast_sincos_matches_numpy_to_an_ulp():
    from fjsac_jax.fastmath import sincos

    near = np.linspace(-7.0, 7.0, 200_001)
    s, c = sincos(jnp.asarray(near))
    # Within 1 ulp of libm's correctly rounded values over the working range…
    assert np.max(np.abs(np.asarray(s) - np.sin(near))) <= np.spacing(1.0)
    assert np.max(np.abs(np.asarray(c) - np.cos(near))) <= np.spacing(1.0)
    # …and at the quadrant boundaries, where the reduction changes branch.
    edges = np.pi / 2 * np.arange(-8, 9)
    edges = np.concatenate([edges, np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf)])
    s, c = sincos(jnp.asarray(edges))
    np.testing.assert_allclose(np.asarray(s), np.sin(edges), rtol=0, atol=4e-16)
    np.testing.assert_allclose(np.asarray(c), np.cos(edges), rtol=0, atol=4e-16)
    # Far out (up to the state bound 1e6) the absolute error stays at rounding level.
    far = np.random.default_rng(0).uniform(-1e6, 1e6, 100_000)
    s, c = sincos(jnp.asarray(far))
    assert np.max(np.abs(np.asarray(s) - np.sin(far))) < 1e-14
    assert np.max(np.abs(np.asarray(c) - np.cos(far))) < 1e-14


def test_fast_sincos_derivative_is_cos_and_minus_sin():
    from fjsac_jax.fastmath import sincos

    x = jnp.linspace(-5.0, 5.0, 101)
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(np.asarray(x)), atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(np.asarray(x)), atol=1e-15)
    # float32 keeps XLA's sin/cos.
    s32, _ = sincos(jnp.asarray([0.5], jnp.float32))
    assert s32.dtype == jnp.float32 and abs(float(s32[0]) - np.sin(0.5)) < 1e-7


def test_use_cpu_cores_rejects_bad_counts():
    for bad in (0, -2, 1.5, True, "2"):
        try:
            fj.use_cpu_cores(bad)
        except ValueError as exc:
            assert "positive integer" in str(exc)
        else:
            raise AssertionError(f"use_cpu_cores({bad!r}) did not raise")
