"""granjax side of the YADE peer scenario: grains settling in an open box (../shared/peers/yade).

Builds, from one YADE export (``states/*.npz``, README §5 of the peer folder), everything
granjax needs to rerun the same workload: the grain template (YADE's own level-set grid
``distField`` and ray-traced ``surfNodes``, its mass and principal inertia), the five box
walls, the lattice start (README §3.5, regenerated with the same RNG draws) or the exported
rest state, and `granjax.dem.Params` for the two contact laws. Also the measurements of
README §3.11 on a granjax state: KE ratio, packing fraction of the central sub-box by point
sampling of the trilinear level sets, coordination numbers Z_gg and Z_all.

The peer folder is ``$GRANJAX_YADE_PEER``, else ``../shared/peers/yade`` beside the
repository, else ``/work/shared/peers/yade`` (`PEER`); `state_file` names its exported R1
rest states.

Units SI throughout. This is benchmark support code, not library code: it never touches
``jax_enable_x64`` (the caller chooses the dtype).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

#: The repository root (this file is benchmarks/yade_scenario.py).
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _peer() -> str:
    env = os.environ.get("GRANJAX_YADE_PEER")
    if env:
        return os.path.abspath(env)
    beside = os.path.join(os.path.dirname(ROOT), "shared", "peers", "yade")
    return beside if os.path.isdir(beside) else "/work/shared/peers/yade"


#: The YADE peer folder (settle_box.py, states/, README).
PEER = _peer()
#: granjax steps per compiled chunk in the YADE comparisons = YADE's rest-check interval
#: (peer README §3.11).
CHUNK = 250


def state_file(shape: str, n: int, peer: str | None = None) -> str:
    """Exported R1 rest state of (shape, N): ``states/{shape}_N{n}_R1.npz``; N = 400:
    ``..._R1_cont.npz`` (the N = 400 settling needed a second segment, peer README §5)."""
    suffix = "_cont" if n == 400 else ""
    p = os.path.join(peer or PEER, "states", f"{shape}_N{n}_R1{suffix}.npz")
    if not os.path.exists(p):
        raise ValueError(f"no exported R1 state for shape={shape!r}, N={n}: {p} missing "
                         "(set GRANJAX_YADE_PEER to the peer folder)")
    return p

#: Scenario constants of the peer README (§1 table); the export's ``params_json`` overrides them.
KN = 1.0e5          # N/m, YADE normal stiffness per contact
KS_OVER_KN = 0.7    # YADE KS = 0.7 KN
MU = 0.5
DAMP = 0.3          # Cundall local damping
DT = 3.0e-5         # s
G = 9.81            # m/s^2


@dataclass
class Scenario:
    """One YADE export, read into numpy arrays (fields in SI units)."""

    path: str
    params: dict            # the export's params_json (N, SHAPE, KN, DT, ...)
    shape: dict             # the export's shape_json
    phi: np.ndarray         # [nx, ny, nz] level set of the template, m
    grid_min: np.ndarray    # [3] body-frame position of grid point (0, 0, 0), m
    spacing: float          # grid spacing h, m
    nodes: np.ndarray       # [M, 3] surface nodes, body frame, m
    volume: float           # m^3 (YADE smeared-Heaviside volume)
    mass: float             # kg
    inertia: np.ndarray     # [3] principal moments, kg m^2
    box_w: float            # inner box width W, m
    data: dict              # every array of the export (init_*, rest_*, final_*)

    @property
    def n_grains(self) -> int:
        return int(self.params["N"])

    @property
    def r_eq(self) -> float:
        return float(self.params["R_EQ"])


def load(path: str) -> Scenario:
    """Read a YADE export ``.npz`` (peer README §5) into a `Scenario`."""
    z = np.load(path)
    need = ("params_json", "shape_json", "distField", "grid_min", "grid_spacing", "surfNodes",
            "volume", "mass", "inertia_body", "box_W", "init_pos", "init_ori_wxyz")
    missing = [k for k in need if k not in z.files]
    if missing:
        raise ValueError(f"{path} is not a YADE settle_box export: missing keys {missing}")
    return Scenario(path=path, params=json.loads(str(z["params_json"])),
                    shape=json.loads(str(z["shape_json"])), phi=np.asarray(z["distField"], float),
                    grid_min=np.asarray(z["grid_min"], float), spacing=float(z["grid_spacing"]),
                    nodes=np.asarray(z["surfNodes"], float), volume=float(z["volume"]),
                    mass=float(z["mass"]), inertia=np.asarray(z["inertia_body"], float),
                    box_w=float(z["box_W"]), data={k: z[k] for k in z.files})


# ------------------------------------------------------------------ level set (numpy, trilinear)
def trilinear(phi, grid_min, h, y):
    """(Φ [K], ∇Φ [K, 3]) of YADE's trilinear interpolant at body-frame points y [K, 3], m.

    Reduced coordinates clamped to the cell as in peer README §3.1; +inf outside the grid.
    """
    n = np.asarray(phi.shape)
    g = (y - grid_min) / h
    i0 = np.floor(g).astype(int)
    out = np.any(i0 < 0, axis=1) | np.any(i0 > n - 2, axis=1)
    i0 = np.clip(i0, 0, n - 2)
    t = np.clip(g - i0, 0.0, 1.0)
    val = np.zeros(len(y))
    grad = np.zeros((len(y), 3))
    for a in (0, 1):
        wa, da = (t[:, 0], 1.0) if a else (1 - t[:, 0], -1.0)
        for b in (0, 1):
            wb, db = (t[:, 1], 1.0) if b else (1 - t[:, 1], -1.0)
            for c in (0, 1):
                wc, dc = (t[:, 2], 1.0) if c else (1 - t[:, 2], -1.0)
                v = phi[i0[:, 0] + a, i0[:, 1] + b, i0[:, 2] + c]
                val += v * wa * wb * wc
                grad += v[:, None] * np.stack([da * wb * wc, db * wa * wc, dc * wa * wb], 1) / h
    val[out] = np.inf
    return val, grad


def node_weights(sc: Scenario) -> np.ndarray:
    """[M] surface area carried by each ray-traced node, m² (for the node law).

    YADE's nodes (peer README §3.3) are the surface hits of n rays with nearly uniform
    directions u_i from the centre, each covering a solid angle 4π/n. A star-shaped surface
    r(u) has dA = r² dΩ / (n̂·û), so w_i = (4π/n) r_i² / (n̂_i·û_i) with n̂ the normal of the
    trilinear interpolant at the node. Σw is checked against the analytic area by the
    benchmark (sphere 4πR², prolate spheroid 2πa²(1 + c·asin(e)/(a e))).
    """
    p = sc.nodes
    r = np.linalg.norm(p, axis=1)
    u = p / r[:, None]
    _, grad = trilinear(sc.phi, sc.grid_min, sc.spacing, p)
    nhat = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    cos = np.clip(np.sum(nhat * u, axis=1), 0.2, 1.0)  # convex shapes here: cos ≥ 0.6 in practice
    return 4 * np.pi / len(p) * r * r / cos


def analytic_area(sc: Scenario) -> float:
    """Surface area of the analytic shape (sphere or prolate spheroid), m²; nan otherwise."""
    kind = sc.shape.get("kind")
    if kind == "sphere":
        return 4 * np.pi * sc.shape["radius"] ** 2
    if kind == "ellipsoid":
        a, _, c = sc.shape["semi_axes"]
        e = math.sqrt(1 - (a / c) ** 2)
        return 2 * np.pi * a * a * (1 + c / (a * e) * math.asin(e))
    return float("nan")


def template(sc: Scenario):
    """The `GrainTemplates` (T = 1) of the export: YADE's grid, nodes, mass and inertia."""
    from granjax.shape import make_template

    rho = sc.mass / sc.volume
    return make_template(sc.phi, sc.grid_min, sc.spacing, sc.nodes, node_weights(sc), sc.volume,
                         sc.inertia / rho, density=rho)


def walls(sc: Scenario):
    """The open-topped box: floor z = 0 and side walls x, y = ±W/2 (peer README §3.5)."""
    from granjax.dem import walls as walls_mod

    w = sc.box_w
    return walls_mod.box((-w / 2, -w / 2, 0.0), (w / 2, w / 2, 1.0), open_top=True)


# ------------------------------------------------------------------ initial states
def lattice(sc: Scenario):
    """(x [N,3], q_wxyz [N,4], v [N,3]) of the lattice start, regenerated as settle_box.py does.

    Rc is the circumscribed radius of the analytic shape; the RNG draws follow README §3.5
    (jitter, rotation, velocity, in that order).
    """
    p = sc.params
    n, r = int(p["N"]), float(p["R_EQ"])
    kind = sc.shape["kind"]
    if kind == "sphere":
        rc = sc.shape["radius"]
    elif kind == "ellipsoid":
        rc = sc.shape["semi_axes"][2]
    else:
        raise ValueError(f"lattice: shape {kind!r} not supported (sphere, ellipsoid)")
    n_side = int(math.ceil(n ** (1.0 / 3.0) - 1e-9))
    w = n_side * 2.0 * r * (1.0 + p["GAP"])
    s = 2.0 * rc * (1.0 + p["GAP"])
    m = int(math.floor(w / s + 1e-9))
    rng = np.random.default_rng(int(p["SEED"]))
    jit = p["JIT"] * (s - 2.0 * rc)
    jitter = rng.uniform(-jit, jit, size=(n, 2))
    u = rng.uniform(0.0, 1.0, size=(n, 3))
    q = np.stack([np.sqrt(u[:, 0]) * np.cos(2 * np.pi * u[:, 2]),
                  np.sqrt(1 - u[:, 0]) * np.sin(2 * np.pi * u[:, 1]),
                  np.sqrt(1 - u[:, 0]) * np.cos(2 * np.pi * u[:, 1]),
                  np.sqrt(u[:, 0]) * np.sin(2 * np.pi * u[:, 2])], axis=1)
    v = rng.uniform(-p["V0"], p["V0"], size=(n, 3))
    x0 = -0.5 * w + 0.5 * (w - m * s)
    k = np.arange(n)
    layer, rem = np.divmod(k, m * m)
    j, i = np.divmod(rem, m)
    x = np.stack([x0 + (i + 0.5) * s + jitter[:, 0], x0 + (j + 0.5) * s + jitter[:, 1],
                  (layer + 0.5) * s], axis=1)
    return x, q, v


def rotation_matrices(q):
    """[N, 3, 3] body→world rotations of unit quaternions q [N, 4] (w, x, y, z)."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def exported_state(sc: Scenario, which: str = "rest"):
    """(x, q_wxyz, v, ω_body) of the exported ``rest`` or ``final`` state.

    YADE stores the world angular velocity; granjax's `State.w` is body-frame, ω_b = Rᵀω.
    """
    if which not in ("rest", "final", "init"):
        raise ValueError(f"which must be 'rest', 'final' or 'init', got {which!r}")
    d = sc.data
    if which == "rest" and "rest_pos" not in d:
        which = "final"
    if which == "init":
        return d["init_pos"], d["init_ori_wxyz"], None, None
    x, q = d[f"{which}_pos"], d[f"{which}_ori_wxyz"]
    w_world = d[f"{which}_angVel"]
    w_body = np.einsum("nba,nb->na", rotation_matrices(q), w_world)
    return x, q, d[f"{which}_vel"], w_body


# ------------------------------------------------------------------ parameters
def node_law_kn(sc: Scenario, kn_point: float | None = None) -> float:
    """Node-law traction stiffness k_n (N/m³) matched to YADE's per-contact KN (N/m).

    Mapping: one penetrating node of mean area w̄ in a grain–grain contact carries
    ½·k_n·w̄·pen (each direction counts half), so k_n = 2·KN/w̄ gives a single-node contact
    YADE's stiffness KN exactly. At the static overlaps of these packings (~1 µm, contact
    radius √(Rδ) ≈ 0.1 mm against 1.8 mm node spacing) a contact holds one or a few nodes,
    so this is the regime that matters. In the continuum limit (many nodes) two spheres
    give F = (π/2)·k_n·R·δ², whose secant equals KN at δ = 2KN/(π R k_n) = w̄/(πR) ≈ 0.1 mm.
    Grain–wall contacts use the full node weight (no halving), i.e. 2·KN per node.
    """
    kn = float(sc.params.get("KN", KN)) if kn_point is None else kn_point
    return 2.0 * kn / float(np.mean(node_weights(sc)))


def params(sc: Scenario, law: str = "point", *, dt: float | None = None):
    """`granjax.dem.Params` of the scenario for ``law`` ("point", "master_slave": k_n = KN N/m;
    "node": mapped).

    No contact viscosity (e_n = e_t = 1), Cundall local damping DAMP, friction MU on grains
    and walls, k_s/k_n = KS/KN, gravity −G along z (peer README §3.6–§3.10).
    """
    from granjax.dem import make_params

    p = sc.params
    kn = float(p.get("KN", KN))
    ks = float(p.get("KS", KS_OVER_KN * kn))
    if law in ("point", "master_slave"):
        k_n = kn
    elif law == "node":
        k_n = node_law_kn(sc)
    else:
        raise ValueError(f"law must be 'point', 'master_slave' or 'node', got {law!r}")
    return make_params(3, dt=float(p.get("DT", DT)) if dt is None else dt, k_n=k_n,
                       k_s=k_n * ks / kn, mu=float(p.get("MU", MU)), e_n=1.0, e_t=1.0,
                       local_damping=float(p.get("DAMP", DAMP)),
                       gravity=(0.0, 0.0, -float(p.get("G", G))), walls=walls(sc), law=law)


# ------------------------------------------------------------------ measurements (README §3.11)
def ke_ratio(sc: Scenario, v, w_body) -> float:
    """[Σ ½ m v² + ½ Σ_k I_k ω_b,k²] / (N m g R_EQ)."""
    v, w_body = np.asarray(v, float), np.asarray(w_body, float)
    ke = 0.5 * sc.mass * np.sum(v * v) + 0.5 * np.sum(sc.inertia * w_body * w_body)
    return float(ke / (sc.n_grains * sc.mass * float(sc.params.get("G", G)) * sc.r_eq))


def rc_of(sc: Scenario) -> float:
    """Circumscribed radius Rc of the analytic shape, m (used for φ sampling windows)."""
    kind = sc.shape["kind"]
    if kind == "sphere":
        return float(sc.shape["radius"])
    if kind == "ellipsoid":
        return float(sc.shape["semi_axes"][2])
    return float(np.max(np.linalg.norm(sc.nodes, axis=1))) + sc.spacing


def packing_fraction(sc: Scenario, x, q, *, ds_frac: float = 10.0) -> dict:
    """φ of the central sub-box by point sampling, exactly as settle_box.py does (README §3.11).

    Sub-box x, y ∈ [−W/2 + 2R, W/2 − 2R], z ∈ [2R, z_top − 2R] with z_top the mean centre
    height of the highest max(1, N//10) grains; samples at the centres of cells of size
    R/ds_frac; a point is solid when any grain's trilinear Φ < 0 there.
    Returns dict(phi, phi_centers, n_sample) (phi None when the sub-box is empty).
    """
    x, q = np.asarray(x, float), np.asarray(q, float)
    n, r, w = sc.n_grains, sc.r_eq, sc.box_w
    zc = np.sort(x[:, 2])
    z_top = float(zc[-max(1, n // 10):].mean())
    lo = np.array([-w / 2 + 2 * r, -w / 2 + 2 * r, 2 * r])
    hi = np.array([w / 2 - 2 * r, w / 2 - 2 * r, z_top - 2 * r])
    if np.any(hi <= lo):
        return dict(phi=None, phi_centers=None, n_sample=0)
    nax = np.maximum(1, np.floor((hi - lo) / (r / ds_frac)).astype(int))
    axes = [lo[d] + (np.arange(nax[d]) + 0.5) * (hi[d] - lo[d]) / nax[d] for d in range(3)]
    inside = np.zeros(tuple(nax), dtype=bool)
    rot = rotation_matrices(q / np.linalg.norm(q, axis=1, keepdims=True))
    rc = rc_of(sc)
    for i in range(n):
        sl = [(np.searchsorted(axes[d], x[i, d] - rc * 1.01),
               np.searchsorted(axes[d], x[i, d] + rc * 1.01)) for d in range(3)]
        if any(b <= a for a, b in sl):
            continue
        grid = np.meshgrid(*[axes[d][sl[d][0]:sl[d][1]] for d in range(3)], indexing="ij")
        pts = np.stack([g.ravel() for g in grid], 1) - x[i]
        val, _ = trilinear(sc.phi, sc.grid_min, sc.spacing, pts @ rot[i])
        inside[sl[0][0]:sl[0][1], sl[1][0]:sl[1][1], sl[2][0]:sl[2][1]] |= (
            val < 0).reshape(grid[0].shape)
    inbox = np.all((x >= lo) & (x <= hi), axis=1)
    return dict(phi=float(inside.mean()), phi_centers=float(inbox.sum() * sc.volume / np.prod(hi - lo)),
                n_sample=int(inside.size))


def coordination(cf, n: int) -> dict:
    """Z_gg = 2 C_gg / N and Z_all = (2 C_gg + C_gw) / N from `granjax.dem.ContactForces`."""
    c_gg = int(np.sum(np.asarray(cf.touching)))
    c_gw = int(np.sum(np.asarray(cf.wall_touching)))
    return dict(contacts_gg=c_gg, contacts_gw=c_gw, Z_gg=2.0 * c_gg / n,
                Z_all=(2.0 * c_gg + c_gw) / n)
