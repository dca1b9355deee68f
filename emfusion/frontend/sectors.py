"""Sign patterns of the coil fields, the paper's sector tables and Algorithm 1 (corrected).

Derivation (dipole, paper Eq. 1, coil i along the dock axis e_i, moment m_i > 0):

    B_i(r) = k m_i [3 r_i r - e_i r^2] / r^5,

so the off-axis component j != i of coil i has the sign of r_i r_j and the on-axis
component has the sign of 3 r_i^2 - r^2 (it flips on the cone 3 r_i^2 = r^2, not on a
coordinate plane). B_i(-r) = B_i(r): opposite octants give the same pattern. The
off-axis signs are fixed by the three products (xy, yz, xz) whose product is
(xyz)^2 >= 0, so only four off-axis patterns exist: the reduced table. Off-axis pairs are
shared between coils: B_i[j] / m_i = B_j[i] / m_j = 3 k r_i r_j / r^5.

Sectors are numbered as in the paper's Table "phase_pos": 1..4 above the beacon
(z > 0) at (x, y) signs (+,+), (+,-), (-,-), (-,+); 5..8 below at (+,+), (+,-), (-,-),
(-,+), so the antipode of 1, 2, 3, 4 is 7, 8, 5, 6. Components on a plane (r_i = 0)
count as positive for the octant.

Corrections of the paper as printed (verified by ``tests/test_signs.py``):

1. Table "phase_pos" (and the reduced table) has its coil columns permuted against
   Eq. 1: the columns headed coil 1 (phi1^x, phi1^y), coil 2 (phi2^y, phi2^z) and
   coil 3 (phi3^x, phi3^z) hold the signs of coil 3 (x, y), coil 1 (y, z) and coil 2
   (x, z) respectively -- a cyclic shift of the coil index (printed k -> true k-1 mod 3,
   :data:`PAPER_COLUMN_TO_COIL`); the component labels are then right, and every entry
   is an off-axis component (sign of r_i r_j). We derive patterns from the model
   (:func:`sign_pattern`) and keep the printed table only as data.
2. Algorithm 1 tests ``sector`` where it means the looked-up ``state``. As printed,
   ``prev_sector = sector`` is assigned first, so the lookup is ignored and the sector
   never changes (:func:`algorithm1_as_printed`). With ``state`` substituted, its
   branches ``sector = 5`` / ``sector = 6`` test states that the four-row table never
   returns, so sectors 5 and 6 are unreachable; the intent is ``state = 3`` -> 5 and
   ``state = 4`` -> 6 (:func:`algorithm1`).
3. Motion constraint made explicit: the two octants sharing a state are antipodal
   (three planes apart); the one within one plane crossing of the previous sector is
   chosen, i.e. transitions across two planes (the paper's "diagonal", e.g. 1 -> 6) or
   through the dock (1 -> 7) are excluded (:data:`ALLOWED_TRANSITIONS`).
"""

from __future__ import annotations

import numpy as np

from emfusion.errors import EmfusionError

#: (sign x, sign y, sign z) of each sector 1..8 (paper numbering).
SECTOR_SIGNS: dict[int, tuple[int, int, int]] = {
    1: (1, 1, 1), 2: (1, -1, 1), 3: (-1, -1, 1), 4: (-1, 1, 1),
    5: (1, 1, -1), 6: (1, -1, -1), 7: (-1, -1, -1), 8: (-1, 1, -1),
}
_SIGNS_TO_SECTOR = {v: k for k, v in SECTOR_SIGNS.items()}
#: antipodal sector (same sign pattern, B(-r) = B(r)).
ANTIPODE = {1: 7, 2: 8, 3: 5, 4: 6, 7: 1, 8: 2, 5: 3, 6: 4}
#: reduced state 1..4 of each sector (the row of Table "phase_pos_reduced").
STATE_OF_SECTOR = {1: 1, 7: 1, 2: 2, 8: 2, 3: 3, 5: 3, 4: 4, 6: 4}


def _hamming(a: int, b: int) -> int:
    return sum(x != y for x, y in zip(SECTOR_SIGNS[a], SECTOR_SIGNS[b]))


#: motion constraint: from each sector, itself and the octants one plane crossing away.
ALLOWED_TRANSITIONS: dict[int, frozenset[int]] = {
    s: frozenset(t for t in SECTOR_SIGNS if _hamming(s, t) <= 1) for s in SECTOR_SIGNS
}

#: Table "phase_pos" as printed: sector -> ((phi1^x, phi1^y), (phi2^y, phi2^z), (phi3^x, phi3^z)).
PAPER_TABLE_PRINTED: dict[int, tuple[tuple[int, int], ...]] = {
    1: ((1, 1), (1, 1), (1, 1)),
    7: ((1, 1), (1, 1), (1, 1)),
    2: ((1, -1), (-1, 1), (-1, -1)),
    8: ((1, -1), (-1, 1), (-1, -1)),
    3: ((-1, -1), (1, -1), (1, -1)),
    5: ((-1, -1), (1, -1), (1, -1)),
    4: ((-1, 1), (-1, -1), (-1, 1)),
    6: ((-1, 1), (-1, -1), (-1, 1)),
}
#: Table "phase_pos_reduced" as printed (rows 1..4 of the full table).
PAPER_REDUCED_PRINTED = {s: PAPER_TABLE_PRINTED[s] for s in (1, 2, 3, 4)}
#: printed column headings: (coil, (component, component)), components 0=x 1=y 2=z.
PAPER_COLUMNS: tuple[tuple[int, tuple[int, int]], ...] = ((1, (0, 1)), (2, (1, 2)), (3, (0, 2)))
#: correction 1: printed coil column -> the coil whose components it really holds.
PAPER_COLUMN_TO_COIL = {1: 3, 2: 1, 3: 2}


def octant_sector(r: np.ndarray) -> np.ndarray:
    """Sector 1..8 (N,) of points r (N, 3) [m] in the dock frame; zero counts as positive."""
    r = np.atleast_2d(np.asarray(r, dtype=float))
    neg = r < 0.0
    sx, sy, sz = neg[:, 0], neg[:, 1], neg[:, 2]
    upper = np.where(sx, np.where(sy, 3, 4), np.where(sy, 2, 1))
    return np.where(sz, upper + 4, upper).astype(int)


def sector_of(r: np.ndarray) -> int:
    """Sector of a single point r (3,) [m]."""
    return int(octant_sector(np.asarray(r, dtype=float).reshape(1, 3))[0])


def _axis_signs(moments: np.ndarray | None, ncoils: int) -> np.ndarray:
    """Signed axis index per coil from (ncoils, 3) moment vectors; coils must lie on D axes."""
    if moments is None:
        return np.ones(3)
    m = np.asarray(moments, dtype=float)
    if m.shape != (3, 3) or np.count_nonzero(m) != 3 or np.count_nonzero(m - np.diag(np.diag(m))):
        raise EmfusionError(
            f"sign patterns need three coils along the dock axes (moments diagonal), got {m.tolist()}"
        )
    return np.sign(np.diag(m))


def sign_pattern(r: np.ndarray, moments: np.ndarray | None = None) -> np.ndarray:
    """Derived sign of every field component (N, 3 coils, 3 axes) in {-1, 0, +1}.

    Off-axis [i, j]: sign(r_i r_j); on-axis [i, i]: sign(3 r_i^2 - r^2); times the sign of
    coil i's moment along e_i (``moments`` (3, 3), e.g. ``Beacon.moments``; default +).
    """
    r = np.atleast_2d(np.asarray(r, dtype=float))
    s = np.sign(r[:, :, None] * r[:, None, :])  # (N, 3, 3): sign(r_i r_j)
    r2 = np.einsum("ij,ij->i", r, r)
    diag = np.sign(3.0 * r**2 - r2[:, None])
    idx = np.arange(3)
    s[:, idx, idx] = diag
    return (s * _axis_signs(moments, 3)[None, :, None]).astype(np.int8)


def off_axis_pattern(state_or_sector: int) -> np.ndarray:
    """(3, 3) signs fixed by the octant (off-axis entries); on-axis entries are 0."""
    sx, sy, sz = SECTOR_SIGNS[state_or_sector]
    v = np.array([sx, sy, sz])
    p = np.outer(v, v)
    np.fill_diagonal(p, 0)
    return p.astype(np.int8)


#: derived reduced table: state 1..4 -> (3, 3) off-axis signs (on-axis 0).
REDUCED_TABLE: dict[int, np.ndarray] = {s: off_axis_pattern(s) for s in (1, 2, 3, 4)}
_REDUCED_PRODUCTS = {
    s: (int(p[0, 1]), int(p[1, 2]), int(p[0, 2])) for s, p in REDUCED_TABLE.items()
}


def paper_table_as_coil_pattern(row: tuple[tuple[int, int], ...], column_to_coil=None) -> np.ndarray:
    """Place a printed row into a (3, 3) coil x axis pattern (0 where the table is silent).

    ``column_to_coil`` maps printed coil columns to coils; the identity reads the table as
    printed, :data:`PAPER_COLUMN_TO_COIL` applies correction 1.
    """
    column_to_coil = column_to_coil or {1: 1, 2: 2, 3: 3}
    out = np.zeros((3, 3), dtype=np.int8)
    headings = {1: (0, 1), 2: (1, 2), 3: (0, 2)}
    for col, (a, b) in zip((1, 2, 3), row):
        coil = column_to_coil[col] - 1
        ja, jb = headings[col]
        out[coil, ja], out[coil, jb] = a, b
    return out


def lookup_state(signs: np.ndarray, weights: np.ndarray | None = None) -> int:
    """Reduced state 1..4 best matching measured signs (3, 3); 0 if nothing is informative.

    Each off-axis entry votes with its weight (e.g. SNR) for the rows it agrees with; the
    on-axis entries carry no octant information and are ignored; a tie returns 0.
    """
    s = np.asarray(signs, dtype=float)
    sw = (s if weights is None else s * np.asarray(weights, dtype=float)).tolist()  # Python floats
    e = (sw[0][1] + sw[1][0], sw[1][2] + sw[2][1], sw[0][2] + sw[2][0])  # xy, yz, xz evidence
    if e[0] == 0.0 and e[1] == 0.0 and e[2] == 0.0:
        return 0
    scores = sorted(
        ((pxy * e[0] + pyz * e[1] + pxz * e[2], k) for k, (pxy, pyz, pxz) in _REDUCED_PRODUCTS.items()),
        reverse=True,
    )
    return 0 if scores[0][0] == scores[1][0] else scores[0][1]  # a tie is not informative


def algorithm1(prev_sector: int, state: int) -> int:
    """Algorithm 1 as intended: the looked-up ``state`` and the motion constraints.

    Returns the sector; ``state == 0`` (no information) keeps ``prev_sector``.
    """
    if state == 0:
        return prev_sector
    p = prev_sector
    if state == 1 and p in (1, 2, 4, 5):
        return 1
    if state == 1 and p in (7, 6, 8, 3):
        return 7
    if state == 2 and p in (2, 1, 3, 6):
        return 2
    if state == 2 and p in (8, 5, 7, 4):
        return 8
    if state == 3 and p in (3, 2, 4, 7):
        return 3
    if state == 3 and p in (5, 6, 8, 1):  # printed: "sector = 5" (unreachable)
        return 5
    if state == 4 and p in (4, 1, 3, 8):
        return 4
    if state == 4 and p in (6, 5, 7, 2):  # printed: "sector = 6" (unreachable)
        return 6
    raise EmfusionError(f"Algorithm 1: invalid prev_sector {prev_sector} / state {state}")


def algorithm1_as_printed(prev_sector: int, state: int, substitute_state: bool = False) -> int:
    """Algorithm 1 exactly as printed, to demonstrate its faults (not for use).

    With ``substitute_state=False`` the branches test ``sector`` (== prev_sector); with
    True they test ``state`` but keep the printed numbers (5, 6 for the last two).
    """
    sector = prev_sector
    x = state if substitute_state else sector
    branches = [
        (1, (1, 2, 4, 5), 1), (1, (7, 6, 8, 3), 7), (2, (2, 1, 3, 6), 2), (2, (8, 5, 7, 4), 8),
        (3, (3, 2, 4, 7), 3), (5, (5, 6, 8, 1), 5), (4, (4, 1, 3, 8), 4), (6, (6, 5, 7, 2), 6),
    ]
    for test, prevs, result in branches:
        if x == test and prev_sector in prevs:
            return result
    return sector


def nearest_of_pair(prev_sector: int, state: int) -> int:
    """Independent formulation: of the two sectors with ``state``, the one nearer prev."""
    a = state
    b = ANTIPODE[state]
    return a if _hamming(prev_sector, a) <= 1 else b
