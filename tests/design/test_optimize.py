"""`granjax.design.optimize`: the three methods on objectives with known optima (cheap
stand-ins for packing measures, same interface), and the interface's checks."""

import numpy as np
import jax.numpy as jnp
import pytest

from granjax.design.optimize import Objective, Space, fit_gp, optimize


def _bowl(theta):
    """A smooth 'packing fraction' with its maximum 0.9 at θ = (0.3, −0.2)."""
    t = jnp.atleast_1d(theta)
    c = jnp.asarray([0.3, -0.2])[: t.shape[0]]
    return {"phi": 0.9 - jnp.sum((t - c) ** 2), "Z": jnp.asarray(4.0)}


def test_gradient_method_climbs_to_the_maximum():
    space = Space(_bowl, lower=[-1.0, -1.0], upper=[1.0, 1.0])
    res = optimize(Objective("phi", "max"), space, method="gradient", budget=200,
                   theta0=[0.9, 0.9], learning_rate=0.05)
    # Adam with a fixed step oscillates within ~lr of the optimum; 200 steps from 1.2 away
    np.testing.assert_allclose(res.theta, [0.3, -0.2], atol=0.05)
    assert res.value == pytest.approx(0.9, abs=5e-3)
    assert res.evaluations == 200 and len(res.history) == 200
    values = [h["value"] for h in res.history]
    assert values[-1] > values[0]


def test_gradient_method_stays_in_the_box():
    space = Space(_bowl, lower=[0.5, 0.5], upper=[1.0, 1.0])  # optimum outside: a corner
    res = optimize(Objective("phi", "max"), space, method="gradient", budget=100, theta0=[0.9, 0.9],
                   learning_rate=0.05)
    assert np.all(np.asarray([h["theta"] for h in res.history]) >= 0.5 - 1e-12)
    np.testing.assert_allclose(res.theta, [0.5, 0.5], atol=1e-9)


def test_ga_finds_the_maximum_within_its_budget():
    space = Space(_bowl, lower=[-1.0, -1.0], upper=[1.0, 1.0])
    res = optimize(Objective("phi", "max"), space, method="ga", budget=120, population=12, seed=3)
    assert res.evaluations <= 120
    # a (12 + 12) GA over 120 evaluations of a 2D bowl: within 0.1 of the optimum
    assert np.linalg.norm(res.theta - np.array([0.3, -0.2])) < 0.1
    assert res.value > 0.89


def test_surrogate_hits_a_target_with_few_evaluations():
    space = Space(_bowl, lower=[-1.0], upper=[1.0])  # φ = 0.9 − (θ − 0.3)²: φ = 0.8 at θ = −0.016, 0.616
    res = optimize(Objective("phi", "target", target=0.8), space, method="surrogate", budget=12,
                   seed=0)
    assert res.evaluations == 12
    # the GP of 4 Sobol points + 8 refinements lands within 1e-3 of the target value
    assert abs(res.value - 0.8) < 1e-3
    assert min(abs(res.theta[0] + 0.016), abs(res.theta[0] - 0.616)) < 0.02


def test_gaussian_process_interpolates_and_reports_uncertainty():
    x = np.linspace(0, 1, 9)[:, None]
    y = np.sin(3 * x[:, 0])
    predict = fit_gp(x, y)
    mu, sd = predict(np.array([[0.0625], [0.5]]))
    # a smooth function sampled every 1/8: the RBF GP interpolates to ~1e-3
    np.testing.assert_allclose(np.asarray(mu), np.sin(3 * np.array([0.0625, 0.5])), atol=2e-3)
    far = predict(np.array([[3.0]]))[1]
    assert float(far[0]) > 10 * float(np.max(sd))  # uncertain far from the data


def test_bad_inputs():
    with pytest.raises(ValueError, match="goal"):
        Objective("phi", "maximise")
    with pytest.raises(ValueError, match="target"):
        Objective("phi", "target")
    with pytest.raises(ValueError, match="lower < upper"):
        Space(_bowl, lower=[1.0], upper=[0.0])
    space = Space(_bowl, lower=[-1.0], upper=[1.0])
    with pytest.raises(ValueError, match="method"):
        optimize(Objective(), space, method="annealing")
    with pytest.raises(ValueError, match="budget"):
        optimize(Objective(), space, budget=0)
    nan = Space(lambda t: {"phi": jnp.sqrt(-jnp.abs(t[0]) - 1.0)}, lower=[-1.0], upper=[1.0])
    with pytest.raises(FloatingPointError, match="not finite"):
        optimize(Objective(), nan, method="gradient", budget=1, theta0=[0.5])
