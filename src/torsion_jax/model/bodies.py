"""The flexible bodies shipped with the package: a drive-unit housing and a stiff test-rig plate (paper §2.8 e–f,
§4.2), as small in-plane finite-element models made here, reduced by Craig–Bampton (`torsion_jax.craig_bampton`).

Both bodies lie in the plane of the gears (the plane normal to the shafts). Coordinates [m] have their origin on the
rotor axis; the bearing seats sit at the shaft centres given by the gear geometry (`shaft_centres`).

**FE model.** Two-node Euler–Bernoulli frame elements with three DOFs per node `(u, v, θ)` (in-plane translations
[m], rotation about the shaft direction [rad]); consistent mass matrices; a lumped mass at each bearing seat (the
bearing boss and outer ring). Element stiffness in local axes: axial E A / L, bending E I / L³ [12, 6L, …] with
I = d t³ / 12 for a wall of in-plane thickness t and axial depth d (Przemieniecki, *Theory of Matrix Structural
Analysis*, 1968, §5 and §11).

- **housing** (`housing_fe`): a thin-walled closed frame — the rectangle around the seats, grown by `margin`, wall
  thickness `wall_thickness`, depth `depth` — with ribs from each bearing seat to its `ribs_per_seat` nearest wall
  nodes and a bulkhead rib between every pair of seats (rib thickness `rib_thickness`). Die-cast aluminium by
  default.
- **test_rig** (`test_rig_fe`): a thick steel plate modelled as an in-plane grillage (rectangular lattice of beams
  with both diagonals in each cell, each member carrying the plate strip it stands for), the seats tied to the four
  lattice nodes around them. Very stiff compared with the housing: its modes lie far above the housing's.

**Interface DOFs** (kept physically by Craig–Bampton): the `(u, v)` of every bearing seat, in the order of
`SEATS` present, then the `(u, v)` of every mounting point. The mounting points attach to the ground by springs of
stiffness `mount_stiffness` [N/m] in both directions; those springs are added in the assembly (model/embd.py), so
the reduction basis does not depend on them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SEATS: tuple[str, ...] = ("rotor_shaft", "intermediate_shaft", "output_shaft")


@dataclass(frozen=True)
class FEBody:
    """A finite-element body before reduction (NumPy, float64).

    **Fields:** `mass`, `stiffness` (n, n) at the reference material values; `nodes` (n_nodes, 2) [m];
    `elements` (n_el, 2) node indices; `interface` DOF indices (seats first, then mounts); `interface_names`
    (`seat_rotor_shaft_x`, …, `mount1_x`, …); `seat_names`, `n_mounts`; `youngs_modulus` [Pa] and `density`
    [kg/m³] at which the matrices were built.
    """

    mass: np.ndarray
    stiffness: np.ndarray
    nodes: np.ndarray
    elements: np.ndarray
    interface: tuple[int, ...]
    interface_names: tuple[str, ...]
    seat_names: tuple[str, ...]
    n_mounts: int
    youngs_modulus: float
    density: float
    kind: str


def shaft_centres(a1: float, a2: float, angle1_deg: float, angle2_deg: float) -> dict[str, np.ndarray]:
    """Centres of the three shafts in the gear plane [m]: rotor shaft at the origin, the intermediate shaft at the
    stage-1 centre distance `a1` in direction `angle1_deg`, the output shaft at `a2` from it in `angle2_deg`."""
    c1 = np.zeros(2)
    t1, t2 = math.radians(angle1_deg), math.radians(angle2_deg)
    c2 = c1 + a1 * np.array([math.cos(t1), math.sin(t1)])
    c3 = c2 + a2 * np.array([math.cos(t2), math.sin(t2)])
    return {"rotor_shaft": c1, "intermediate_shaft": c2, "output_shaft": c3}


def _frame_element(xy1, xy2, E, rho, A, I):
    """Global stiffness and consistent mass (6×6) of a 2-D frame element between points xy1, xy2."""
    d = np.asarray(xy2, float) - np.asarray(xy1, float)
    L = float(np.hypot(*d))
    if L <= 0:
        raise ValueError("frame element of zero length")
    c, s = d / L
    k = np.zeros((6, 6))
    ea = E * A / L
    k[np.ix_([0, 3], [0, 3])] = ea * np.array([[1, -1], [-1, 1]])
    ei = E * I / L**3
    kb = ei * np.array(
        [[12, 6 * L, -12, 6 * L], [6 * L, 4 * L**2, -6 * L, 2 * L**2], [-12, -6 * L, 12, -6 * L],
         [6 * L, 2 * L**2, -6 * L, 4 * L**2]]
    )
    ib = [1, 2, 4, 5]
    k[np.ix_(ib, ib)] = kb
    m = np.zeros((6, 6))
    mt = rho * A * L
    m[np.ix_([0, 3], [0, 3])] = mt / 6.0 * np.array([[2, 1], [1, 2]])
    mb = mt / 420.0 * np.array(
        [[156, 22 * L, 54, -13 * L], [22 * L, 4 * L**2, 13 * L, -3 * L**2], [54, 13 * L, 156, -22 * L],
         [-13 * L, -3 * L**2, -22 * L, 4 * L**2]]
    )
    m[np.ix_(ib, ib)] = mb
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    T = np.zeros((6, 6))
    T[:3, :3] = R
    T[3:, 3:] = R
    return T.T @ k @ T, T.T @ m @ T


def _assemble(nodes, members, E, rho):
    """Assemble K, M of a frame. `members`: list of (n1, n2, A [m²], I [m⁴])."""
    n = 3 * len(nodes)
    K = np.zeros((n, n))
    M = np.zeros((n, n))
    for a, b, A, I in members:
        ke, me = _frame_element(nodes[a], nodes[b], E, rho, A, I)
        idx = [3 * a, 3 * a + 1, 3 * a + 2, 3 * b, 3 * b + 1, 3 * b + 2]
        K[np.ix_(idx, idx)] += ke
        M[np.ix_(idx, idx)] += me
    return 0.5 * (K + K.T), 0.5 * (M + M.T)


def _nearest(nodes, p, k, exclude=()):
    d = np.hypot(*(nodes - p).T)
    d[list(exclude)] = np.inf
    return list(np.argsort(d)[:k])


def _rectangle(seats: dict[str, np.ndarray], margin: float):
    pts = np.array(list(seats.values()))
    lo = pts.min(axis=0) - margin
    hi = pts.max(axis=0) + margin
    return lo, hi


def _mount_nodes(points, mounts, what: str) -> list[int]:
    """Indices of the `points` nearest to each mounting point; two mounts on one node are a `ValueError`."""
    out: list[int] = []
    for p in np.asarray(mounts, float):
        j = int(_nearest(points, p, 1)[0])
        if j in out:
            raise ValueError(f"two mounting points snap to the same {what} node at {points[j]}")
        out.append(j)
    return out


def _default_mounts(lo, hi) -> np.ndarray:
    # Three mounting points at three corners of the rectangle (a drive unit hangs on two frame plates with three or
    # more bolts; three corners keep the body held without symmetry).
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]]])


def _finish(nodes, K, M, *, seat_nodes, mount_nodes, seat_mass, E, rho, kind, elements) -> FEBody:
    for s in seat_nodes.values():
        M[3 * s, 3 * s] += seat_mass
        M[3 * s + 1, 3 * s + 1] += seat_mass
    iface, names = [], []
    for name, s in seat_nodes.items():
        iface += [3 * s, 3 * s + 1]
        names += [f"seat_{name}_x", f"seat_{name}_y"]
    for j, mnode in enumerate(mount_nodes, 1):
        iface += [3 * mnode, 3 * mnode + 1]
        names += [f"mount{j}_x", f"mount{j}_y"]
    return FEBody(
        mass=M, stiffness=K, nodes=np.asarray(nodes), elements=np.asarray(elements, int), interface=tuple(iface),
        interface_names=tuple(names), seat_names=tuple(seat_nodes), n_mounts=len(mount_nodes),
        youngs_modulus=float(E), density=float(rho), kind=kind,
    )


def housing_fe(
    seats: dict[str, np.ndarray],
    *,
    youngs_modulus: float = 70e9,
    density: float = 2700.0,
    wall_thickness: float = 6e-3,
    depth: float = 40e-3,
    rib_thickness: float = 10e-3,
    margin: float = 40e-3,
    seat_mass: float = 0.05,
    elements_per_side: int = 8,
    ribs_per_seat: int = 4,
    mounts: np.ndarray | None = None,
) -> FEBody:
    """FE model of a thin-walled housing around the bearing seats (see the module docstring).

    **Arguments:** `seats` name → centre [m]; material `youngs_modulus` [Pa], `density` [kg/m³]; wall and rib
    in-plane thicknesses and axial `depth` [m]; `margin` from the outermost seat to the wall [m]; lumped
    `seat_mass` [kg]; `elements_per_side` of the rectangle; `mounts` (k, 2) [m] (default three corners; each is
    snapped to the nearest wall node).
    """
    lo, hi = _rectangle(seats, margin)
    ne = int(elements_per_side)
    corners = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    wall = []
    for c in range(4):
        p, q = corners[c], corners[(c + 1) % 4]
        for j in range(ne):
            wall.append(p + (q - p) * j / ne)
    wall = np.array(wall)
    nw = len(wall)
    Aw, Iw = depth * wall_thickness, depth * wall_thickness**3 / 12.0
    Ar, Ir = depth * rib_thickness, depth * rib_thickness**3 / 12.0
    members = [(j, (j + 1) % nw, Aw, Iw) for j in range(nw)]
    nodes = list(wall)
    seat_nodes = {}
    for name, p in seats.items():
        s = len(nodes)
        nodes.append(np.asarray(p, float))
        seat_nodes[name] = s
        for w in _nearest(wall, p, ribs_per_seat):
            members.append((s, int(w), Ar, Ir))
    names = list(seat_nodes)
    for a in range(len(names)):  # the bulkhead between neighbouring seats
        for b in range(a + 1, len(names)):
            members.append((seat_nodes[names[a]], seat_nodes[names[b]], Ar, Ir))
    nodes = np.array(nodes)
    K, M = _assemble(nodes, members, youngs_modulus, density)
    mount_nodes = _mount_nodes(wall, _default_mounts(lo, hi) if mounts is None else mounts, "wall")
    return _finish(nodes, K, M, seat_nodes=seat_nodes, mount_nodes=mount_nodes, seat_mass=seat_mass,
                   E=youngs_modulus, rho=density, kind="housing", elements=[(a, b) for a, b, _, _ in members])


def test_rig_fe(
    seats: dict[str, np.ndarray],
    *,
    youngs_modulus: float = 210e9,
    density: float = 7850.0,
    plate_thickness: float = 25e-3,
    margin: float = 40e-3,
    seat_mass: float = 0.2,
    cells: tuple[int, int] = (6, 5),
    mounts: np.ndarray | None = None,
) -> FEBody:
    """FE model of the stiff test-rig plate (paper §4.2) holding the bearing seats (see the module docstring).

    The plate (axial thickness `plate_thickness` [m]) is represented in its plane by a grillage of
    `cells` = (nx, ny) rectangular cells; each edge member carries the plate strip of half a cell on either side
    (width = cell size), and the two diagonals of each cell give it shear stiffness. The seats are tied to the four
    lattice nodes of the cell they lie in by members of one cell's strip width.
    """
    lo, hi = _rectangle(seats, margin)
    nx, ny = int(cells[0]), int(cells[1])
    xs = np.linspace(lo[0], hi[0], nx + 1)
    ys = np.linspace(lo[1], hi[1], ny + 1)
    hx, hy = xs[1] - xs[0], ys[1] - ys[0]
    grid = np.array([[x, y] for y in ys for x in xs])
    idx = lambda i, j: j * (nx + 1) + i  # noqa: E731
    t = plate_thickness
    members = []

    def strip(w):
        return t * w, t * w**3 / 12.0

    for j in range(ny + 1):
        for i in range(nx):
            members.append((idx(i, j), idx(i + 1, j), *strip(hy / (2.0 if j in (0, ny) else 1.0))))
    for j in range(ny):
        for i in range(nx + 1):
            members.append((idx(i, j), idx(i, j + 1), *strip(hx / (2.0 if i in (0, nx) else 1.0))))
    diag = 0.35 * min(hx, hy)  # shear panel stand-in: diagonal strips of about a third of a cell
    for j in range(ny):
        for i in range(nx):
            members.append((idx(i, j), idx(i + 1, j + 1), *strip(diag)))
            members.append((idx(i + 1, j), idx(i, j + 1), *strip(diag)))
    nodes = list(grid)
    seat_nodes = {}
    for name, p in seats.items():
        s = len(nodes)
        nodes.append(np.asarray(p, float))
        seat_nodes[name] = s
        for g in _nearest(grid, p, 4):
            members.append((s, int(g), *strip(min(hx, hy))))
    nodes = np.array(nodes)
    K, M = _assemble(nodes, members, youngs_modulus, density)
    mount_nodes = _mount_nodes(grid, _default_mounts(lo, hi) if mounts is None else mounts, "plate")
    return _finish(nodes, K, M, seat_nodes=seat_nodes, mount_nodes=mount_nodes, seat_mass=seat_mass,
                   E=youngs_modulus, rho=density, kind="test_rig", elements=[(a, b) for a, b, _, _ in members])


BODY_BUILDERS = {"housing": housing_fe, "test_rig": test_rig_fe}
test_rig_fe.__test__ = False  # not a pytest test
