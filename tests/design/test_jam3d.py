"""Jammed spheroids in a periodic cube (`granjax.design.jam` in 3D) and the implicit gradient
of φ with respect to their aspect ratio (`granjax.design.shapes.spheroid`), against the
jamming literature and finite differences."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from granjax import design
from granjax.design import implicit, shapes

P = 1e-4  # pressure in units of k_n × r̄ (node law, k_n = 1)
A0 = 1.2  # prolate: c/a = 1.2
N = 40  # the fewest whose jammed cube stays wider than 2 pair reaches (`design.jam`), with margin


@pytest.fixture(scope="module")
def spheroids():
    fam = shapes.spheroid(r_eq=0.5, n_nodes=150, min_aspect=0.5, max_aspect=2.0)
    setup = design.JamSetup(pressure=P, force_tol=1e-9, pressure_tol=1e-9, max_steps=200_000,
                            chunk=5_000)
    jammed = design.jam(fam(jnp.asarray(A0)), [N], setup=setup, key=jax.random.PRNGKey(0))
    return fam, setup, jammed


def test_the_spheroid_template_has_the_closed_form_volume_and_area(spheroids):
    fam, _, _ = spheroids
    tpl = fam(jnp.asarray(A0))
    a, c = (float(v) for v in fam.axes(A0))
    assert a * a * c == pytest.approx(0.5 ** 3, rel=1e-12)  # the volume of the r_eq sphere
    assert float(tpl.volume[0]) == pytest.approx(4 / 3 * np.pi * 0.5 ** 3, rel=1e-12)
    e = np.sqrt(1 - a * a / (c * c))
    area = 2 * np.pi * a * a * (1 + c / (a * e) * np.arcsin(e))  # prolate spheroid
    # 150 Fibonacci nodes weighted by the mapped area element: the sum is a quadrature of the
    # area, good to 0.1 % at this node count (measured 0.004 %)
    assert float(tpl.node_weight.sum()) == pytest.approx(area, rel=1e-3)
    nodes = np.asarray(tpl.nodes[0])
    assert np.allclose(np.sum((nodes / [a, a, c]) ** 2, 1), 1.0)  # on the surface
    # Φ is the distance to the meridian's inscribed 192-gon: at the centre −a (the nearest
    # surface points are the equator's), less by at most the chords' sagitta a (1 − cos(π/192))
    g = fam.grid
    centre = float(tpl.phi[0][g // 2, g // 2, g // 2])
    assert centre == pytest.approx(-a, abs=a * (1 - np.cos(np.pi / 192)) + 1e-12)
    # a grid point on the axis beyond the tip (a vertex of the polygon): its distance to the
    # tip, to 1e-7 of the grain size (measured: 1e-8, the distance kernel's round-off)
    k = g // 2 + int(np.ceil(c / fam.spacing)) + 1
    assert float(tpl.phi[0][g // 2, g // 2, k]) == pytest.approx((k - g // 2) * fam.spacing - c,
                                                                abs=1e-7)


def test_spheroids_jam_at_the_literature_packing_fraction(spheroids):
    _, _, jammed = spheroids
    m = design.measures(jammed)
    assert jammed.converged and m["converged"]
    # the virial pressure is the prescribed one (pressure_tol 1e-9 plus round-off)
    assert m["pressure"] == pytest.approx(P, rel=1e-6)
    # Donev et al. (Science 303, 990, 2004): frictionless spheroids of aspect 1.2 jam at
    # φ ≈ 0.70–0.72 with Z between the spheres' 6 and the isostatic 10 of ellipsoids (≈ 7–8 at
    # 1.2: hypostatic); 40 grains scatter by ~0.02
    assert 0.66 < m["phi"] < 0.75, m["phi"]
    assert 6.0 <= m["Z"] <= 10.0, m["Z"]


def test_implicit_gradient_wrt_spheroid_aspect_ratio_matches_finite_differences(spheroids):
    fam, setup, jammed = spheroids
    g = float(implicit.implicit_vjp(jammed, fam, jnp.asarray(A0), {"phi": 1.0}))
    out = []
    for s in (+1, -1):
        jj = design.jam(fam(jnp.asarray(A0 + s * 1e-5)), [N], setup=setup, init=jammed)
        assert jj.converged
        out.append(design.measures(jj)["phi"])
    fd = (out[0] - out[1]) / 2e-5
    # within 5 %: as for the 2D families (tests/design/test_jam.py; measured 1.3 %, docs/design.md)
    assert g == pytest.approx(fd, rel=0.05)
