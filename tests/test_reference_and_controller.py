import jax
import jax.numpy as jnp
import numpy as np

import fjsac_jax as fj
from fjsac_jax.controller import cartesian_force, tustin_integral
from fjsac_jax.reference_model import ReferenceModel, reference_derivative


def test_reference_model_step_response_matches_closed_form():
    wn, zeta, dt, steps = 10.0, 0.9, 1e-3, 2000
    ref = ReferenceModel(wn, zeta, 0.0)
    u = jnp.array([1.0, -2.0, 0.0, 0.0])  # unit / -2 m position step, no velocity command

    def body(x, _):
        x = fj.rk4_step(lambda s: reference_derivative(ref, s, u), x, dt)
        return x, x[:2]

    _, p = jax.lax.scan(body, jnp.zeros(4), None, length=steps)
    t = dt * np.arange(1, steps + 1)
    wd = wn * np.sqrt(1 - zeta**2)
    unit = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    np.testing.assert_allclose(np.asarray(p)[:, 0], unit, atol=1e-9)
    np.testing.assert_allclose(np.asarray(p)[:, 1], -2 * unit, atol=2e-9)


def test_reference_model_velocity_feed_in():
    # Ramp command held per step (ZOH): beta = 1 tracks it to within the hold's half-step lag,
    # beta = 0 lags by 2 zeta v / omega_n = 0.1512 m.
    v, dt = 0.84, 1e-3
    lag = {}
    for beta in (0.0, 1.0):
        ref = ReferenceModel(10.0, 0.9, beta)

        def body(x, n, ref=ref):
            u = jnp.array([v * n * dt, 0.0, v, 0.0])
            return fj.rk4_step(lambda s: reference_derivative(ref, s, u), x, dt), None

        x = jax.lax.scan(body, jnp.zeros(4), jnp.arange(5000))[0]
        lag[beta] = v * 5.0 - float(x[0])
    assert abs(lag[1.0]) <= v * dt
    np.testing.assert_allclose(lag[0.0], 2 * 0.9 * v / 10.0, atol=2 * v * dt)


def test_tustin_update_hand_computed():
    # sigma = 0.5, dt = 0.1: ((1 - 0.025) * 2 + 0.05 * 4 * (1 + 3)) / 1.025 = (1.95 + 0.8) / 1.025
    out = tustin_integral(
        jnp.array([2.0]), jnp.array([1.0]), jnp.array([3.0]), jnp.array([4.0]), jnp.array([0.5]), 0.1
    )
    np.testing.assert_allclose(out, [2.75 / 1.025], rtol=1e-14)
    # sigma = 0 is the plain trapezoid rule.
    out = tustin_integral(0.0, 2.0, 4.0, 1.0, 0.0, 0.5)
    np.testing.assert_allclose(out, 1.5, rtol=1e-14)


def test_decentralized_force_pattern():
    k = jnp.array([[1.0, 2.0, 3.0, 4.0]])
    z = jnp.array([[10.0, 20.0, 30.0, 40.0]])
    # F = [g1 z1 + g3 z3, g2 z2 + g4 z4]
    np.testing.assert_allclose(cartesian_force(k, z), [10 + 90, 40 + 160])


def test_controller_value_is_the_exported_controller_instant_by_instant(tmp_path):
    # The controller as a value, stepped by hand (init, step, then its reference model advanced over the
    # period in the export's substeps), gives the exported Python controller's torques and state: two
    # renderings of one law, the export's written out as text.
    from fjsac_jax.export import controller_spec, export_controller
    from fjsac_jax.exportcheck import python_controller

    plant, h = fj.default_plant(300.0), 2e-3
    gains = fj.paper_gains()._replace(k_v=jnp.array([20.0, 20.0]))
    spec = controller_spec(gains, "DSAC", plant, h)
    export_controller(spec, tmp_path)
    start = np.array([0.9, 0.3])
    exported = python_controller(tmp_path, start)
    controller = fj.make_controller(spec.gains._replace(k_v=jnp.asarray(gains.k_v)), "DSAC", jnp.asarray(h),
                                    ReferenceModel(spec.omega_n, spec.zeta, spec.beta))

    @jax.jit
    def instant(state, q, qd, qd_m, desired):
        y = jnp.concatenate([fj.forward_kinematics(plant, q), fj.jacobian(plant, q) @ qd])
        tau, state, _ = controller.step(state, fj.Measurement(y, tuple(fj.jacobian(plant, q).reshape(-1)), qd, qd_m),
                                        desired)
        for _ in range(spec.substeps):
            state = controller.advance(state, desired, h / spec.substeps)
        return tau, state

    state = controller.init(jnp.asarray(start))
    rng = np.random.default_rng(5)
    for _ in range(40):
        q, qd, qd_m = rng.normal(0.0, [0.5, 0.3]) + [0.2, -1.0], rng.normal(0, 0.2, 2), rng.normal(0, 0.2, 2)
        desired = np.concatenate([start + rng.normal(0, 0.05, 2), rng.normal(0, 0.1, 2)])
        tau, state = instant(state, q, qd, qd_m, desired)
        np.testing.assert_allclose(np.asarray(tau), exported.step(desired, q, qd, qd_m), rtol=1e-13, atol=1e-11)
    np.testing.assert_allclose(np.asarray(state.x_m), exported.x_m, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(state.k_i), exported.k_i, rtol=1e-13, atol=1e-11)
    np.testing.assert_allclose(np.asarray(state.g_prev), exported.g, rtol=0, atol=1e-13)
