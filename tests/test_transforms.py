"""Every public constructor under jax.jit, jax.vmap and jax.grad (traced constructors).

Each gradient is checked against central finite differences of the same
function in float64; each vmap against a Python loop. Short horizons: the
claims are about the plumbing, not the 60 s physics.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj

# One worker runs the whole module, so the module fixture (a compiled gradient) is built once.
pytestmark = pytest.mark.xdist_group("transforms")

CFG = fj.SimConfig(duration=1.0, save_every=10)
#: Relative agreement of jax.grad with central differences.
FD_RTOL = 1e-5
#: Central-difference step, relative to the value.
FD_REL_STEP = 1e-5


def central_difference(f, x: float) -> float:
    h = FD_REL_STEP * max(abs(x), 1.0)
    return (float(f(x + h)) - float(f(x - h))) / (2 * h)


def assert_grad_matches_fd(f, x: float):
    g = float(jax.grad(f)(x))
    fd = central_difference(f, x)
    assert abs(g) > 1e-9, "the output must depend on the input for the check to mean anything"
    assert abs(g - fd) <= FD_RTOL * abs(fd), (g, fd)


def end_x(plant=None, gains=None, trajectory=None, reference=None):
    r = fj.simulate(plant if plant is not None else fj.default_plant(300.0),
                    gains if gains is not None else fj.paper_gains(), CFG,
                    trajectory=trajectory, reference=reference)
    return r.y[-1, 0] + r.y[-1, 3]


#: Inputs of :func:`through_every_constructor`, each entering through a public constructor.
INPUTS = ("stiffness_1", "payload", "motor_inertia", "k_v", "gamma_pe_scale", "omega_n", "square_side",
          "waypoint_y")
P0 = np.array([300.0, 0.5, 0.1, 120.0, 1.0, 10.0, 12.6, 6.3])


def through_every_constructor(p):
    """One closed loop whose every input passes through a public constructor.

    ``default_plant`` (a 2-vector stiffness with one traced entry, the payload),
    ``PlantParams`` (the motor inertias), ``Gains`` and ``gains_from_dict``,
    ``ReferenceModel``, ``square_trajectory`` and ``polyline_trajectory``: one
    compiled gradient checks them all (compilation is what a test costs here).
    """
    made = fj.default_plant(stiffness=jnp.stack([p[0], 500.0]), payload_mass=p[1])
    plant = fj.PlantParams(made.link_lengths, made.link_masses, jnp.stack([p[2], p[2]]), made.stiffness,
                           made.payload_mass)
    g = fj.paper_gains()
    d = fj.gains_to_dict(g, "DSAC")
    scaled, _ = fj.gains_from_dict({**d, "gamma_pe": p[4] * jnp.asarray(d["gamma_pe"])})
    gains = fj.Gains(*scaled[:-1], k_v=jnp.stack([p[3], p[3]]))
    square = fj.square_trajectory(side=p[6])
    trajectory = fj.polyline_trajectory(jnp.asarray(square.waypoints).at[1, 1].set(p[7]), square.times)
    return end_x(plant, gains, trajectory, fj.ReferenceModel(p[5], 0.9, 0.0))


@pytest.fixture(scope="module")
def constructor_gradient():
    return np.asarray(jax.grad(through_every_constructor)(jnp.asarray(P0)))


@pytest.mark.parametrize("index", range(len(INPUTS)), ids=INPUTS)
def test_grad_through_each_constructor_matches_central_differences(constructor_gradient, index):
    def along(x):
        return through_every_constructor(jnp.asarray(P0).at[index].set(x))

    g, fd = constructor_gradient[index], central_difference(along, float(P0[index]))
    assert abs(g) > 1e-9, "the output must depend on the input for the check to mean anything"
    assert abs(g - fd) <= FD_RTOL * abs(fd), (INPUTS[index], g, fd)


def test_constructors_under_jit_and_vmap_equal_eager_calls():
    pts = jnp.asarray(P0) * jnp.array([[1.0], [0.9], [1.1]])  # three input vectors
    eager = [float(through_every_constructor(p)) for p in pts]
    np.testing.assert_allclose(float(jax.jit(through_every_constructor)(pts[0])), eager[0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.vmap(through_every_constructor)(pts)), eager, rtol=1e-12)
    ks = jnp.linspace(150.0, 900.0, 4)
    batched = jax.vmap(lambda k: fj.default_plant(stiffness=k))(ks)
    looped = fj.stack_plants([fj.default_plant(float(k)) for k in ks])
    for a, b in zip(batched, looped, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_plant_batch_under_grad_and_jit():
    def summed(k):
        plants = fj.plant_batch(stiffness=jnp.stack([k, 2.0 * k]))
        r = fj.simulate_batch(plants, fj.paper_gains(), CFG)
        return jnp.sum(r.y[:, -1, 0])

    assert_grad_matches_fd(summed, 200.0)
    np.testing.assert_allclose(float(jax.jit(summed)(200.0)), float(summed(200.0)), rtol=1e-12)


def test_circle_trajectory_under_grad():
    circle = lambda r: end_x(trajectory=fj.circle_trajectory(radius=r, segments=16))  # noqa: E731
    assert_grad_matches_fd(circle, 6.3)


def test_traced_values_skip_value_checks_but_keep_shape_checks():
    # A negative stiffness is refused when concrete ...
    with pytest.raises(ValueError, match="stiffness"):
        fj.default_plant(-1.0)
    # ... and a wrong shape is refused even under jit (shapes are static).
    with pytest.raises(ValueError, match="shape"):
        jax.jit(lambda k: fj.default_plant(stiffness=k).stiffness)(jnp.ones(3))
    with pytest.raises(ValueError, match="waypoints"):
        jax.jit(lambda w: fj.polyline_trajectory(w, jnp.arange(3.0)).waypoints)(jnp.ones((3, 3)))
    # Under jit a value check steps aside instead of failing on the tracer.
    out = jax.jit(lambda k: fj.default_plant(stiffness=k).stiffness)(jnp.asarray(-1.0))
    np.testing.assert_array_equal(np.asarray(out), [-1.0, -1.0])


def test_metrics_under_vmap_of_grad_as_in_the_readme_example():
    # d(corner-1 overshoot)/dk at two stiffness values from one vmap(grad), as fjsac-sensitivity does
    # (the metrics index the path with traced rows; a NumPy path must not leak into the trace).
    cfg = fj.SimConfig(duration=16.0)

    def overshoot(k):
        return fj.corner_overshoots(fj.simulate(fj.default_plant(stiffness=k), fj.paper_gains(), cfg))[0]

    ks = jnp.array([200.0, 500.0])
    values, slopes = jax.jit(jax.vmap(jax.value_and_grad(overshoot)))(ks)
    # The forward of a vmapped value_and_grad is another compiled program than the eager run:
    # round-off level agreement (1.7e-12 measured), not bit equality.
    np.testing.assert_allclose(np.asarray(values), [float(overshoot(float(k))) for k in ks], rtol=1e-9)
    fd = central_difference(overshoot, 200.0)
    assert abs(float(slopes[0])) > 1e-9 and abs(float(slopes[0]) - fd) <= 1e-3 * abs(fd), (float(slopes[0]), fd)
