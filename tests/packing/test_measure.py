"""Packing measures on constructed arrangements with known answers (capabilities P2, P3).

Exactness argument for the lattices: every disk carries the same node set, symmetric
under the reflections that map a lattice neighbour onto the grain (node angles
(k + 1/2)·2π/n with n a multiple of 24). The set of points closer to grain A's
nodes than to a neighbour B's nodes is then exactly the half-plane of the
perpendicular bisector, so the set-Voronoi cell is exactly the hexagon / square of
the lattice and φ is exact up to floating-point rounding (~1e-16 per cell).
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from granjax.packing import (coordination_number, packing_fraction, rve, rve_study,
                             world_nodes)
from granjax.packing.measure import contact_degree

HEX_PHI = np.pi / (2 * np.sqrt(3))
# Exact constructions: Qhull's vertices carry ~1e-16 relative rounding; summing
# a few thousand region areas keeps the error well below 1e-12.
EXACT = 1e-12


def ring(n=24, r=1.0, offset=0.5):
    a = 2 * np.pi * (np.arange(n) + offset) / n
    return r * np.stack([np.cos(a), np.sin(a)], 1)


def hex_crystal(rows=15, cols=15, r=1.0):
    c = [[2 * r * i + r * (j % 2), np.sqrt(3) * r * j] for j in range(rows) for i in range(cols)]
    return np.array(c, dtype=np.float64)


def square_lattice(k=10, r=1.0):
    return np.array([[2 * r * i, 2 * r * j] for i in range(k) for j in range(k)], dtype=np.float64)


def disks(c, n=24, r=1.0, offset=0.5):
    return c[:, None, :] + ring(n, r, offset)[None], np.full(len(c), np.pi * r * r)


def touching_pairs(c, r=1.0):
    """Grain pairs whose centres are 2r apart (touching disks), from a KD-tree."""
    return np.array(sorted(cKDTree(c).query_pairs(2 * r * (1 + 1e-9))))


def test_hex_crystal_rve_gives_pi_over_2sqrt3():
    c = hex_crystal()
    nodes, areas = disks(c)
    sel = rve(c, diameter=16.0)
    res = packing_fraction(nodes, None, areas, sel, centroids=c)
    assert res.n_counted == sel.sum() > 40
    assert res.n_excluded == 0
    assert abs(res.phi - HEX_PHI) < EXACT
    # every counted cell is the regular hexagon 2√3 r²
    np.testing.assert_allclose(res.cell[sel], 2 * np.sqrt(3), rtol=EXACT)
    assert np.all(np.isnan(res.cell[~sel]))


def test_square_lattice_rve_gives_pi_over_4():
    c = square_lattice(12)
    nodes, areas = disks(c)
    sel = rve(c, diameter=12.0)
    res = packing_fraction(nodes, np.ones(nodes.shape[:2], bool), areas, sel)
    assert res.n_excluded == 0 and res.n_counted == sel.sum() > 20
    assert abs(res.phi - np.pi / 4) < EXACT


def test_phi_invariant_under_rigid_motion():
    """φ is a Euclidean invariant: rotating and shifting the whole crystal changes nothing."""
    c = hex_crystal(11, 11)
    nodes, areas = disks(c)
    t = 0.7
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    shift = np.array([123.4, -56.7])
    c2 = c @ rot.T + shift
    nodes2 = nodes @ rot.T + shift
    sel = rve(c, diameter=10.0)
    assert np.array_equal(sel, rve(c2, diameter=10.0))
    a = packing_fraction(nodes, None, areas, sel, centroids=c).phi
    b = packing_fraction(nodes2, None, areas, sel, centroids=c2).phi
    assert abs(a - HEX_PHI) < EXACT and abs(b - HEX_PHI) < EXACT


def test_unbounded_and_open_cells_are_excluded_not_clipped():
    # square lattice, all grains selected: the outer ring has unbounded cells
    k = 10
    nodes, areas = disks(square_lattice(k))
    res = packing_fraction(nodes, None, areas)
    assert res.n_excluded == 4 * (k - 1)
    assert res.n_counted == (k - 2) ** 2
    assert abs(res.phi - np.pi / 4) < EXACT
    # hex crystal: the zig-zag edge grains have bounded cells that bulge into the
    # open space (to 2r from their centre); unbounded-only exclusion keeps them
    c = hex_crystal()
    nodes, areas = disks(c)
    ring_count = 2 * 15 + 2 * 13
    open_only = packing_fraction(nodes, None, areas, centroids=c, outside=None)
    assert open_only.n_excluded < ring_count
    assert open_only.phi < HEX_PHI - 1e-3  # the bulging cells are larger than hexagons
    hull = packing_fraction(nodes, None, areas, centroids=c)
    assert hull.n_excluded == ring_count
    assert abs(hull.phi - HEX_PHI) < EXACT
    # the same grains are caught by walls half a radius outside the outer centroids
    box = np.stack([c.min(0) - 0.5, c.max(0) + 0.5])
    walled = packing_fraction(nodes, None, areas, centroids=c, outside=None, box=box)
    assert np.array_equal(walled.excluded, hull.excluded)
    # and by a reach limit of 1.5 r (interior hexagon corners are at 2r/√3 ≈ 1.155 r)
    reach = packing_fraction(nodes, None, areas, centroids=c, outside=None, max_reach=1.5)
    assert np.array_equal(reach.excluded, hull.excluded)


def test_shared_nodes_split_evenly():
    """Touching disks whose contact nodes coincide (node at angle 0 and π): one
    Voronoi region for two points; half to each grain keeps φ exact."""
    nodes, areas = disks(square_lattice(8), offset=0.0)
    res = packing_fraction(nodes, None, areas)
    assert res.n_counted == 36
    assert abs(res.phi - np.pi / 4) < EXACT


def test_random_packing_matches_brute_force_cells(rng):
    """Jittered, rotated ellipse-like grains: each cell area by Voronoi vs by
    assigning a fine raster to the nearest node's grain (independent method)."""
    c0 = hex_crystal(8, 8, r=1.0)
    c = c0 + rng.uniform(-0.15, 0.15, c0.shape)
    a, b = 0.8, 0.6
    t = 2 * np.pi * (np.arange(40) + 0.5) / 40
    body = np.stack([a * np.cos(t), b * np.sin(t)], 1)
    ang = rng.uniform(0, np.pi, len(c))
    nodes, mask = world_nodes(body[None], np.ones((1, 40), bool), np.zeros(len(c), int), c, ang)
    areas = np.full(len(c), np.pi * a * b)
    sel = rve(c, diameter=8.0)
    res = packing_fraction(nodes, mask, areas, sel, centroids=c)
    assert res.n_excluded == 0
    h = 0.01
    lo, hi = c[sel].min(0) - 2, c[sel].max(0) + 2
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], h), np.arange(lo[1], hi[1], h), indexing="ij")
    pix = np.stack([gx.ravel(), gy.ravel()], 1)
    pts = np.concatenate([nodes.reshape(-1, 2), c])
    owner = np.concatenate([np.repeat(np.arange(len(c)), 40), np.arange(len(c))])
    grain = owner[cKDTree(pts).query(pix)[1]]
    raster = np.bincount(grain, minlength=len(c)) * h * h
    # raster error ~ perimeter·h / area ≈ 7·0.01 / 3 ≈ 2e-2 at worst per pixel
    # row, far less on average; 5e-3 relative bounds it with margin in practice
    np.testing.assert_allclose(res.cell[sel], raster[sel], rtol=5e-3)
    assert abs(res.phi - areas[sel].sum() / raster[sel].sum()) < 5e-3


def test_local_tessellation_equals_full(rng):
    """A small RVE in a large packing tessellates only nearby points (grown until
    provably exact); its cells must equal those of the full tessellation."""
    c0 = hex_crystal(30, 30, r=1.0)
    c = c0 + rng.uniform(-0.2, 0.2, c0.shape)
    nodes, areas = disks(c, n=16, r=0.75)
    sel = rve(c, diameter=10.0)
    local = packing_fraction(nodes, None, areas, sel, centroids=c)
    full = packing_fraction(nodes, None, areas, centroids=c)  # everything selected: one full diagram
    assert local.n_excluded == 0 and local.n_counted == sel.sum()
    # same regions from two Qhull runs on different point sets: rounding only
    np.testing.assert_allclose(local.cell[sel], full.cell[sel], rtol=1e-12)


def sphere_nodes():
    """96 unit vectors, invariant under the cube's symmetry group (needed for exactness)."""
    g = np.array([-0.75, -0.25, 0.25, 0.75])
    u, v = [x.ravel() for x in np.meshgrid(g, g, indexing="ij")]
    faces = []
    for axis in range(3):
        for s in (-1.0, 1.0):
            p = np.zeros((16, 3))
            p[:, axis] = s
            o = [k for k in range(3) if k != axis]
            p[:, o[0]], p[:, o[1]] = u, v
            faces.append(p)
    p = np.concatenate(faces)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_simple_cubic_spheres_give_pi_over_6():
    k = 5
    c = np.array([[2 * i, 2 * j, 2 * l] for i in range(k) for j in range(k) for l in range(k)], float)
    nodes = c[:, None, :] + sphere_nodes()[None]
    vol = np.full(len(c), 4 / 3 * np.pi)
    sel = rve(c, diameter=2 * 2 * np.sqrt(3) + 1e-9)  # the 3×3×3 core (corner distance 2√3)
    res = packing_fraction(nodes, None, vol, sel, centroids=c)
    assert res.n_counted == 27 and res.n_excluded == 0
    assert abs(res.phi - np.pi / 6) < EXACT
    np.testing.assert_allclose(res.cell[sel], 8.0, rtol=EXACT)


def test_packing_fraction_rejects_bad_input():
    nodes, areas = disks(square_lattice(4))
    with pytest.raises(ValueError, match="grain_areas"):
        packing_fraction(nodes, None, -areas)
    with pytest.raises(ValueError, match="node_mask"):
        packing_fraction(nodes, np.ones((3, 3), bool), areas)
    with pytest.raises(ValueError, match="box"):
        packing_fraction(nodes, None, areas, box=[[0, 0], [-1, 5]])
    with pytest.raises(ValueError, match="outside"):
        packing_fraction(nodes, None, areas, outside="walls")


# ---------------------------------------------------------------- coordination number


def test_chain_counted_per_pair_not_per_node():
    n = 6
    base = np.array([[i, i + 1] for i in range(n - 1)])
    # each contact reported three times (three touching nodes) and in both orders
    pairs = np.concatenate([base, base[:, ::-1], base])
    assert np.array_equal(contact_degree(pairs, n), [1, 2, 2, 2, 2, 1])
    assert coordination_number(pairs, n) == pytest.approx(2 * (n - 1) / n, abs=1e-15)
    inner = np.zeros(n, bool)
    inner[1:-1] = True
    assert coordination_number(pairs, n, inner) == 2.0


def test_triangle_lattice_interior_z_is_6():
    c = hex_crystal(12, 12)
    pairs = touching_pairs(c)
    n = len(c)
    # handshake lemma: mean degree over all grains = 2 E / N
    assert coordination_number(pairs, n) == pytest.approx(2 * len(pairs) / n, abs=1e-15)
    sel = rve(c, diameter=14.0)
    assert sel.sum() > 30
    assert coordination_number(pairs, n, sel) == 6.0


def test_walls_mask_and_adjacency_matrix():
    n = 4
    pairs = np.array([[0, 1], [1, 2], [2, -1], [-1, 2], [3, -2], [0, 3], [7, 9]])
    valid = np.array([True, True, True, True, True, True, False])  # last row: stale slot
    assert np.array_equal(contact_degree(pairs, n, mask=valid), [2, 2, 1, 1])
    assert np.array_equal(contact_degree(pairs, n, mask=valid, include_walls=True), [2, 2, 2, 2])
    adj = np.zeros((n, n), bool)
    adj[0, 1] = adj[1, 2] = adj[3, 0] = True  # one direction only is enough
    assert coordination_number(adj, n) == coordination_number(pairs, n, mask=valid) == 1.5
    with pytest.raises(ValueError, match="n_grains"):
        coordination_number(pairs, n)  # row [7, 9] is out of range without the mask
    with pytest.raises(ValueError, match="two walls"):
        coordination_number(np.array([[-1, -2]]), n)


# ---------------------------------------------------------------- RVE selection and study


def test_rve_circle_about_mean_centroid():
    c = np.stack([np.arange(11.0), np.zeros(11)], 1)
    assert np.nonzero(rve(c, diameter=5.0))[0].tolist() == [3, 4, 5, 6, 7]
    active = np.ones(11, bool)
    active[8:] = False  # mean of the active grains 0..7 is 3.5
    assert np.nonzero(rve(c, active, diameter=3.0))[0].tolist() == [2, 3, 4, 5]


def test_rve_excludes_wall_adjacent_grains():
    x, y = np.meshgrid(np.arange(0.5, 10), np.arange(0.5, 10), indexing="ij")
    c = np.stack([x.ravel(), y.ravel()], 1)  # 10×10 grains in the box [0,10]²
    box = [[0.0, 0.0], [10.0, 10.0]]
    # bounding radius 0.5 touches the walls for the outer ring (gap 0)
    sel = rve(c, diameter=np.inf, box=box, radius=0.5)
    assert sel.sum() == 100 - 36
    # a margin of 1.0 also drops the second ring (gap 1.0 − 0.5 = 0.5 < 1)
    sel = rve(c, diameter=np.inf, box=box, radius=0.5, wall_margin=1.0)
    assert sel.sum() == 36
    touching = np.zeros(100, bool)
    touching[55] = True
    assert rve(c, diameter=np.inf, touching_wall=touching).sum() == 99
    with pytest.raises(ValueError, match="diameter"):
        rve(c, diameter=0.0)


def test_rve_study_star_closed_form():
    """Centre grain touching 4 grains at distance 2: Z = 4 for D < 4 and 8/5 from D = 4."""
    c = np.array([[0, 0], [2, 0], [0, 2], [-2, 0], [0, -2]], float)
    pairs = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 0]])
    study = rve_study(c, pairs, diameters=np.arange(1.0, 7.0))
    np.testing.assert_array_equal(study.n_grains, [1, 1, 1, 5, 5, 5])
    np.testing.assert_allclose(study.z, [4, 4, 4, 1.6, 1.6, 1.6], rtol=1e-15)
    assert np.isnan(study.z_smooth[0]) and np.isnan(study.z_smooth[-1])
    np.testing.assert_allclose(study.z_smooth[1:-1], [4, (8 + 1.6) / 3, (4 + 3.2) / 3, 1.6], rtol=1e-15)
    assert study.reference == pytest.approx(1.6, abs=1e-15)  # Z over all 5 grains
    np.testing.assert_allclose(study.deviation[1:-1], [2.4, (8 + 1.6) / 3 - 1.6, (4 + 3.2) / 3 - 1.6, 0],
                               atol=1e-15)


def test_rve_study_on_crystal_settles_to_zero():
    c = hex_crystal(15, 15)
    pairs = touching_pairs(c)
    box = np.stack([c.min(0) - 1, c.max(0) + 1])
    # walls one radius beyond the outer centroids: the outer ring (rows 0 and 14
    # with gap 0, zig-zag edge grains with gap r) is within the 1.5 r margin
    study = rve_study(c, pairs, box=box, radius=1.0, wall_margin=1.5)
    assert study.reference == 6.0
    filled = study.n_grains > 0
    assert np.all(study.z[filled] == 6.0) and np.all(np.isnan(study.z[~filled]))
    assert np.all(np.diff(study.n_grains) >= 0)
    assert study.diameters[1] - study.diameters[0] == 1.0  # 1 m steps (§5.5)
    window = filled[:-2] & filled[1:-1] & filled[2:]
    np.testing.assert_array_equal(study.deviation[1:-1][window], 0.0)


# ---------------------------------------------------------------- core region (issue 34 item 4)


def cubic_stack(k, layers, r=1.0):
    """k × k × layers simple-cubic spheres (spacing 2r) resting on the floor of [0, 2kr]²."""
    c = np.array([[2 * r * i + r, 2 * r * j + r, 2 * r * l + r]
                  for i in range(k) for j in range(k) for l in range(layers)], float)
    box = np.array([[0.0, 0.0, 0.0], [2 * r * k, 2 * r * k, 4 * r * layers]])  # lid far above
    return c, box


def test_core_region_of_a_cubic_stack_gives_pi_over_6():
    from granjax.packing.measure import core_region, exclusions, free_surface_height

    c, box = cubic_stack(6, 6)
    vol = np.full(len(c), 4 / 3 * np.pi)
    assert free_surface_height(c, 1.0, box) == 12.0  # the top of the top layer, every column
    core = core_region(c, box, radius=1.0, volume=vol)
    # d̄ = 2 (volume-equivalent diameter of a unit sphere): one whole layer between a core
    # grain and each side wall, the floor and the free surface → the inner 4 × 4 × 4
    assert core.diameter == pytest.approx(2.0, rel=1e-15) and core.margin == core.diameter
    assert core.n == 64
    np.testing.assert_allclose(core.lower, [2, 2, 2], rtol=1e-15)
    np.testing.assert_allclose(core.upper, [10, 10, 10], rtol=1e-15)
    nodes = c[:, None, :] + sphere_nodes()[None]
    res = packing_fraction(nodes, None, vol, core.selection, centroids=c, box=box)
    # every core cell is the lattice cube 8 r³ (exact: see the module doc), so φ = π/6
    assert res.n_counted == 64 and res.n_excluded == 0
    assert abs(res.phi - np.pi / 6) < EXACT
    pairs = np.array(sorted(cKDTree(c).query_pairs(2 * (1 + 1e-9))))
    assert coordination_number(pairs, len(c), core.selection) == 6.0  # simple cubic
    # margin 0: every grain comes in (gap 0 is allowed); the outer ones' cells are open
    # (the top layer's and the corners') or reach the walls / leave the hull of the
    # centroids, and `exclusions` says which: the same 64 cubes are counted
    edge = core_region(c, box, radius=1.0, margin=0.0)
    assert edge.n == 216
    res0 = packing_fraction(nodes, None, vol, edge.selection, centroids=c, box=box)
    why = exclusions(edge.selection, res0)
    assert res0.n_counted == 64 and why.n_excluded == res0.n_excluded == 216 - 64
    assert abs(res0.phi - np.pi / 6) < EXACT
    assert sum(why.causes[k].size for k in ("unbounded", "reaches_box", "reaches_hull")) == 152
    top = np.flatnonzero(c[:, 2] == 11.0)
    assert np.isin(top, why.causes["unbounded"]).all()  # nothing above the top layer
    assert why.summary().endswith("(grains 0, 1, 2, 3, 4, 5, 6, 7, … 144 more)")


def test_free_surface_is_the_lowest_column_and_core_refuses_nonsense():
    from granjax.packing.measure import core_region, free_surface_height

    c, box = cubic_stack(6, 6)
    low = (c[:, 0] < 4) & (c[:, 1] < 4) & (c[:, 2] > 8)  # a 2 × 2 pit in one corner column
    active = ~low
    # columns of side 4 r = 4: the pit's column tops at 8 (its grains' tops), the others at 12
    assert free_surface_height(c, 1.0, box, active) == 8.0
    core = core_region(c, box, radius=1.0, active=active)
    assert core.surface == 8.0 and core.upper[2] == 6.0
    assert core.n == 4 * 4 * 2  # layers 2 and 3 (centroids 3, 5): bounding tops ≤ 6
    with pytest.raises(ValueError, match="margin"):
        core_region(c, box, radius=1.0, margin=-1.0)
    with pytest.raises(ValueError, match="box"):
        core_region(c, None, radius=1.0)


def _packing(c, box, touching_wall):
    """A `Packing` of unit spheres at rest at centroids c (just what `Packing.measure` reads)."""
    from types import SimpleNamespace

    from granjax.packing.pluviation import Packing

    n = len(c)
    nodes = sphere_nodes()
    tpl = SimpleNamespace(radius=np.array([1.0]), volume=np.array([4 / 3 * np.pi]),
                          nodes=nodes[None], node_mask=np.ones((1, len(nodes)), bool))
    state = SimpleNamespace(x=c, active=np.ones(n, bool), template=np.zeros(n, np.int64),
                            orientation=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), dim=3)
    pairs = np.array(sorted(cKDTree(c).query_pairs(2 * (1 + 1e-9))))
    forces = SimpleNamespace(pairs=pairs, touching=np.ones(len(pairs), bool),
                             wall_touching=touching_wall[:, None])
    return Packing(state=state, contacts=None, templates=tpl, params=None, box=box, steps=0,
                   reached_rest=True, wall_time_s=0.0, compile_time_s=0.0,
                   ke_history=np.zeros(0), forces=forces)


def test_packing_measure_warns_why_phi_is_nan_and_gives_the_core():
    # issue 34 item 4: a small 3D box, every RVE grain on the floor or in the top layer
    c, box = cubic_stack(4, 2)
    pk = _packing(c, box, touching_wall=c[:, 2] < 1.5)
    with pytest.warns(RuntimeWarning) as rec:
        out = pk.measure(rve_diameter=4.0)
    msgs = [str(w.message) for w in rec if w.category is RuntimeWarning]
    assert np.isnan(out["phi"]) and np.isnan(out["phi_core"]) and out["n_core"] == 0
    # the 8 grains within 2 m of the mean centroid (4, 4, 2): 4 rest on the floor, the
    # 4 above have unbounded cells (no grain above them)
    assert out["n_rve"] == 4 and out["n_phi_excluded"] == 4
    assert "none of the 8 active grains" in msgs[0] and "4 rest on a wall" in msgs[0]
    assert "4 have an unbounded set-Voronoi cell" in msgs[0] and "free surface" in msgs[0]
    assert "phi_core is NaN" in msgs[1] and "4 m tall" in msgs[1]
    # a taller stack: the RVE about the mean centroid (6, 6, 6) holds no grain centroid
    # (the nearest are √3 away); the core holds the inner 4 × 4 × 4 with φ = π/6 exactly
    c, box = cubic_stack(6, 6)
    pk = _packing(c, box, touching_wall=(c[:, 2] < 1.5) | (c.min(1) < 1.5) | (c[:, :2].max(1) > 10.5))
    with pytest.warns(RuntimeWarning, match=r"no active grain has its centroid in the RVE.*"
                                            r"phi_core = 0\.5236 over 64 grains"):
        out = pk.measure(rve_diameter=3.0)
    assert out["n_core"] == out["n_core_phi"] == 64 and out["n_core_phi_excluded"] == 0
    assert abs(out["phi_core"] - np.pi / 6) < EXACT and out["Z_core"] == 6.0
    assert out["free_surface"] == 12.0 and out["core_margin"] == pytest.approx(2.0, rel=1e-15)
    # where the RVE works, its numbers are those of before and nothing warns
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = pk.measure(rve_diameter=5.0)  # the 8 grains (5|7, 5|7, 5|7), inside the core
    assert out["n_rve"] == out["n_phi"] == 8 and abs(out["phi"] - np.pi / 6) < EXACT
