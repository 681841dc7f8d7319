"""Atoms: the partition of a frame's pixels by the set of entities that cover them.

Coverage and pooling are linear in the mask, so a teacher's contribution to the target of
*any* union of entities is the sum of its contributions over the atoms that meet the union.
Caching, per (frame, view, atom), the coverage-weighted feature sum ``sum_p w_p F_p`` and its
mass ``sum_p w_p`` therefore lets every scope of every possible annotation be assembled
exactly without the teacher. Atoms are disjoint, so this holds even when masks overlap
(two entities claiming a pixel form their own atom).

An atom is named by its *code*: bit ``i`` set when entity ``i`` of the episode's entity list
covers the pixel (code 0: no entity). Codes are int64, so an episode has at most 62 entities.
"""

from __future__ import annotations

import numpy as np

from .coverage import GridMap

MAX_ENTITIES = 62


def atom_codes(masks: list[np.ndarray]) -> np.ndarray:
    """Per-pixel atom codes from the entities' boolean masks (in entity-list order).

    masks: E arrays [..., H, W] bool -> int64 [..., H, W]."""
    if len(masks) > MAX_ENTITIES:
        raise ValueError(f"{len(masks)} entities; atom codes hold at most {MAX_ENTITIES}")
    if not masks:
        raise ValueError("atom_codes needs at least one mask to know the image shape; use np.zeros for none")
    codes = np.zeros(masks[0].shape, np.int64)
    for i, m in enumerate(masks):
        codes |= np.asarray(m, dtype=np.int64) << i
    return codes


def entity_bits(entities: list[str] | tuple[str, ...], table: list[str]) -> int:
    """The code bits of an entity set in an episode's entity table (KeyError names the entity)."""
    bits = 0
    for e in entities:
        try:
            bits |= 1 << table.index(e)
        except ValueError:
            raise KeyError(e) from None
    return bits


def frame_atom_coverage(codes: np.ndarray, grid_map: GridMap, matrices: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The atoms of one frame and the exact coverage of each on the teacher grid.

    codes [H, W] int64 -> (atom codes [A] sorted, coverage [A, P] float64 with P = rows*cols).
    Only atoms with at least one pixel are listed; the coverages sum to the full-image
    coverage (SPEC 4: padding covers nothing, cropped-away pixels count nowhere)."""
    ay, ax = matrices if matrices is not None else grid_map.matrices()
    present, inverse = np.unique(codes, return_inverse=True)
    inverse = inverse.reshape(codes.shape)
    area = float(grid_map.rows.patch * grid_map.cols.patch)
    cov = np.empty((len(present), ay.shape[0] * ax.shape[0]), np.float64)
    for a in range(len(present)):
        m = (inverse == a).astype(np.float64)
        cov[a] = np.clip((ay @ m @ ax.T) / area, 0.0, 1.0).reshape(-1)
    return present, cov


def select_atoms(codes: np.ndarray, bits: np.ndarray | int) -> np.ndarray:
    """Which atoms meet an entity set: ``codes & bits != 0``. ``bits = -1`` selects every atom
    (the full-image scope, including the no-entity atom)."""
    b = np.asarray(bits, dtype=np.int64)
    return np.where(b == -1, True, (codes & b) != 0)


def sum_atoms(index: np.ndarray, sums: np.ndarray, mass: np.ndarray, selected: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Add the selected atoms' sums and masses per group (a group is one (frame, view) pair).

    index [N] group of each atom, sums [N, D], mass [N], selected [N] bool ->
    (numerator [n_groups, D] float64, mass [n_groups] float64)."""
    sel = np.nonzero(selected)[0]
    num = np.zeros((n_groups, sums.shape[1]), np.float64)
    m = np.zeros(n_groups, np.float64)
    if not sel.size:
        return num, m
    g = np.asarray(index)[sel]
    x, w = sums[sel].astype(np.float64), mass[sel].astype(np.float64)
    if np.all(g[1:] >= g[:-1]):
        # rows grouped (a cache's order): add the k-th atom of every group at once, k = 0, 1, ...
        # (a group holds a few atoms). The additions per group happen in row order, as
        # np.add.at makes them, so the sums are bit-identical; np.add.at is ~10x slower.
        first = np.concatenate([[0], np.nonzero(g[1:] != g[:-1])[0] + 1])
        rank = np.arange(len(g)) - np.repeat(first, np.diff(np.concatenate([first, [len(g)]])))
        for k in range(int(rank.max()) + 1):
            r = np.nonzero(rank == k)[0]
            num[g[r]] += x[r]
            m[g[r]] += w[r]
        return num, m
    np.add.at(num, g, x)
    np.add.at(m, g, w)
    return num, m


def partition_checksums(frame: np.ndarray, view: np.ndarray, code: np.ndarray, length: int, views: int) -> np.ndarray:
    """Per (frame, view), an order-free 64-bit checksum of its atoms' codes: uint64 [length, views].

    The teacher pass records it beside the sums it computed from the masks' partition; pool
    recomputes it from the cached table (O(atoms), whatever the image size) to find a damaged
    or edited cache without re-deriving the partition from the masks' pixels. Each code is
    mixed (splitmix64) and the mixes are added modulo 2**64, so the checksum does not depend
    on row order; an empty (frame, view) has checksum 0."""
    x = np.asarray(code, dtype=np.int64).view(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    x = x ^ (x >> np.uint64(31))
    out = np.zeros(int(length) * int(views), np.uint64)
    group = np.asarray(frame, np.int64) * int(views) + np.asarray(view, np.int64)
    ok = (group >= 0) & (group < out.size)
    np.add.at(out, group[ok], x[ok])
    return out.reshape(int(length), int(views))
