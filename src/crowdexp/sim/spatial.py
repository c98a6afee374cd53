"""Cell lists (spatial hashing) for large crowds: close pairs and K nearest neighbours.

Used for contacts (:mod:`crowdexp.sim.physics`), start sampling, the K nearest neighbours and
the discs that rays may hit (:mod:`crowdexp.sim.observations`).

The dense searches compare every agent with every other, ``[B, N, N]``: fastest for small N
but quadratic (10,000 agents would need 10^8 distances per decision). Here points are sorted by
the cell of a square grid they fall in; the points near a query are the runs of the sorted
order that belong to the ``(2w + 1)^2`` cells around the query's cell (one run per row of
cells, found with ``searchsorted``). Everything stays batched: ``B`` environments are one grid
with empty padding cells around each, so no cell ever neighbours a cell of another environment.

Shapes: ``B`` environments, ``M`` points per environment (NaN = absent), ``Q`` queries per
environment; flat indices are ``b * M + i`` (points) and ``b * Q + i`` (queries).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

# From this many agents per environment on, the cell-list searches beat the dense [B, N, N]
# ones (one CPU thread, B = 1, 0.45 agents/m^2; dense vs cells: K nearest 1.05 vs 1.23 ms at 300
# agents, 1.85 vs 1.57 at 400; contact pairs 0.62 vs 0.63 ms at 500, 1.11 vs 0.85 at 700; rays
# that hit agents, 21 over +-90 degrees, 4 m: 5.7 vs 6.3 ms at 350, 10.2 vs 7.3 at 500).
KNN_GRID_MIN = 350
PAIRS_GRID_MIN = 500  # contact pairs, and the discs rays may hit
PAD = 3  # empty cells around each environment's grid: the widest block (7 x 7) never wraps


@dataclass
class CellGrid:
    """Points sorted by cell. keys ``[T]`` sorted cell keys of the present points, order ``[T]``
    their flat point indices; ``lo [2]`` the grid origin, ``cell`` the cell size, ``nx`` cells per
    row (padding included), ``per_env`` cells per environment."""

    keys: torch.Tensor
    order: torch.Tensor
    lo: torch.Tensor
    cell: float
    nx: int
    per_env: int


def build_grid(points: torch.Tensor, cell: float, extra: torch.Tensor | None = None) -> CellGrid:
    """Sort the present (finite) points ``[B, M, 2]`` by cell of side ``cell``.

    The grid covers the points and ``extra`` (``[B, Q, 2]`` queries that are not points), so that
    every query falls in a real cell with padding around it.
    """
    b, m, _ = points.shape
    flat = points.reshape(-1, 2)
    present = flat[:, 0].isfinite()
    cover = flat[present]
    if extra is not None:
        cover = torch.cat([cover, extra.reshape(-1, 2)], 0)
    if cover.shape[0] == 0:
        cover = flat.new_zeros(1, 2)
    lo, hi = cover.amin(0), cover.amax(0)
    span = ((hi - lo) / cell).floor().long()
    nx, ny = (int(v) + 1 + 2 * PAD for v in span.tolist())  # PAD empty cells on each side
    per_env = nx * ny
    key = (
        _cell_key(flat, lo, cell, nx)
        + torch.arange(b, device=flat.device).repeat_interleave(m) * per_env
    )
    key = torch.where(present, key, b * per_env)  # absent points sort last, never found
    keys, order = torch.sort(key, stable=True)
    n_present = int(present.sum())
    return CellGrid(keys[:n_present], order[:n_present], lo, cell, nx, per_env)


def _cell_key(xy: torch.Tensor, lo: torch.Tensor, cell: float, nx: int) -> torch.Tensor:
    """``[T, 2]`` -> ``[T]`` key iy * nx + ix of the cell (ix, iy counted from PAD: padding)."""
    ij = ((xy - lo) / cell).floor().long() + PAD
    return ij[:, 1] * nx + ij[:, 0]


def near_points(
    grid: CellGrid, queries: torch.Tensor, reach: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_near` for queries ``[B, Q, 2]`` (environment b's queries in grid b)."""
    b, q, _ = queries.shape
    env = torch.arange(b, device=queries.device).repeat_interleave(q)
    return _near(grid, queries.reshape(-1, 2), env, reach)


def _near(
    grid: CellGrid, qf: torch.Tensor, env: torch.Tensor, reach: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The present points in the ``(2 reach + 1)^2`` cells around each query's cell.

    The cells of one row of the block have consecutive keys, so their points are one run of the
    sorted order: a query reads ``2 reach + 1`` runs (``reach <= PAD``). Queries ``qf [F, 2]``
    of environments ``env [F]`` -> candidate flat point indices ``[F, L]`` and their validity
    ``[F, L]`` (L = rows x the longest run).
    """
    f = qf.shape[0]
    dev = qf.device
    base = _cell_key(qf, grid.lo, grid.cell, grid.nx) + env * grid.per_env
    rows = torch.arange(-reach, reach + 1, device=dev) * grid.nx  # [R] key offsets of the rows
    first = (base[:, None] + rows).reshape(-1)  # [F * R] key of the row's middle cell
    start = torch.searchsorted(grid.keys, first - reach)
    count = torch.searchsorted(grid.keys, first + reach, right=True) - start
    width = int(count.max()) if count.numel() else 0
    if width == 0 or grid.order.numel() == 0:
        empty = torch.zeros(f, 0, dtype=torch.long, device=dev)
        return empty, empty.bool()
    slot = torch.arange(width, device=dev)
    valid = slot < count[:, None]  # [F * R, width]
    at = (start[:, None] + slot).clamp_max_(grid.order.shape[0] - 1)
    idx = grid.order.index_select(0, at.view(-1)).view_as(at)
    return idx.view(f, -1), valid.view(f, -1)


def close_pairs(points: torch.Tensor, cutoff: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs of present points ``[B, M, 2]`` closer than ``cutoff``, same environment.

    Returns flat indices ``i < j`` ``[E]`` each, ordered by (i, j) as the dense upper-triangle
    test lists them (so a solver that sums over the list adds in the same order).
    """
    b, m, _ = points.shape
    grid = build_grid(points, cutoff)
    cand, valid = near_points(grid, points, 1)  # [B * M, L]
    flat = points.reshape(-1, 2)
    me = torch.arange(b * m, device=points.device)[:, None]
    diff = flat[cand] - flat[:, None]  # [B * M, L, 2]; NaN rows (absent queries) fail below
    close = valid & (cand > me) & ((diff * diff).sum(-1) < cutoff * cutoff)
    row, col = close.nonzero(as_tuple=True)
    i, j = row, cand[row, col]
    key = i * (b * m) + j
    key, perm = torch.sort(key)
    return i.index_select(0, perm), j.index_select(0, perm)


def knn_cell(k: int, density: float, sight_radius: float) -> float:
    """Cell side for a K-nearest search at ``density`` points/m^2: the 3 x 3 block around a query
    holds, on average, a disc with about 1.6 K points (so most searches are exact at once), and
    never more than the sight radius needs."""
    r_k = math.sqrt((k + 1) / (math.pi * max(density, 1e-9)))
    return min(max(1.25 * r_k, 0.5), sight_radius)


def knn(
    points: torch.Tensor, queries: torch.Tensor, self_index: torch.Tensor | None, k: int,
    sight_radius: float, cell: float,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The ``k`` nearest present points of each query, nearest first, exact within
    ``sight_radius`` (beyond it the slots are inf, as a masked dense search leaves them).

    points ``[B, M, 2]`` (NaN = absent), queries ``[B, Q, 2]``, self_index ``[Q]`` the point index
    of each query itself (excluded) or None. Returns squared distances ``[B, Q, k]``
    (inf past the last point found) and point indices within the environment ``[B, Q, k]``.

    The 3 x 3 cells around a query hold every point within its guaranteed radius (its distance
    to the block's edge, at least one cell). A query whose k-th candidate lies beyond that (and
    within sight) may have missed a nearer point: it is searched again over 7 x 7 cells, and if
    that is still not enough, densely.
    """
    b, m, _ = points.shape
    q = queries.shape[1]
    dev = points.device
    grid = build_grid(points, cell, queries)
    # complex points with a sentinel at infinity (index B * M) for the empty slots
    flat = torch.view_as_complex(points.reshape(-1, 2).contiguous())
    flat = torch.cat([flat, flat.new_full((1,), complex(math.inf, math.inf))])
    qf = queries.reshape(-1, 2)
    env = torch.arange(b, device=dev).repeat_interleave(q)  # [B * Q]
    own = None if self_index is None else self_index.to(dev).repeat(b) + env * m  # [B * Q]
    d2k, idx, unsure = _grid_pass(grid, flat, qf, own, env, k, 1, sight_radius)
    redo = unsure.nonzero().squeeze(1)
    if redo.numel():  # a wider block for the few unsure queries
        own_r = None if own is None else own.index_select(0, redo)
        e2k, eidx, still = _grid_pass(
            grid, flat, qf.index_select(0, redo), own_r, env.index_select(0, redo), k, 3,
            sight_radius,
        )  # fmt: skip
        d2k, idx = d2k.index_copy(0, redo, e2k), idx.index_copy(0, redo, eidx)
        redo = redo[still]
        if redo.numel():  # still unsure (a sparse corner): every point
            e2k, eidx = _dense_rows(points, qf, env, self_index, redo, k)
            d2k, idx = d2k.index_copy(0, redo, e2k), idx.index_copy(0, redo, eidx)
    return d2k.view(b, q, k), (idx - env[:, None] * m).view(b, q, k)


def _grid_pass(grid, flat, qf, own, env, k: int, reach: int, sight_radius: float):
    """Top-k over the ``(2 reach + 1)^2`` cells around queries ``qf [F, 2]``.

    flat ``[B * M + 1]`` complex points (last: the sentinel at infinity), own ``[F]`` flat index
    of each query's own point (or None), env ``[F]`` each query's environment. Returns squared
    distances ``[F, k]``, flat point indices ``[F, k]`` and whether each result may miss a
    nearer point within sight ``[F]``.
    """
    f = qf.shape[0]
    cand, valid = _near(grid, qf, env, reach)  # [F, L]
    if own is not None:
        valid &= cand != own[:, None]
    sentinel = flat.shape[0] - 1
    z = flat.index_select(0, cand.masked_fill(~valid, sentinel).view(-1)).view(cand.shape)
    z = z - torch.view_as_complex(qf.contiguous())[:, None]  # [F, L]
    d2 = torch.addcmul(z.real * z.real, z.imag, z.imag)  # rounded as the dense search does
    if d2.shape[1] < k:
        d2 = torch.cat([d2, d2.new_full((f, k - d2.shape[1]), math.inf)], 1)
        cand = torch.cat([cand, cand.new_zeros(f, k - cand.shape[1])], 1)
    d2k, slot = d2.topk(k, dim=1, largest=False, sorted=True)
    # guaranteed radius: distance from the query to the edge of its block of cells
    frac = (qf - grid.lo) / grid.cell
    frac = frac - frac.floor()
    edge = torch.minimum(frac, 1 - frac).amin(1)  # [F] in cells, to the own cell's edge
    sure = (reach + edge) * grid.cell
    unsure = (d2k[:, -1] > sure * sure) & (sure < sight_radius)
    return d2k, cand.gather(1, slot), unsure


def _dense_rows(points, qf, env, self_index, rows, k):
    """The dense search for some queries: ``rows [F]`` of the flat queries ``qf [B * Q, 2]``."""
    m = points.shape[1]
    rq, rb = qf.index_select(0, rows), env.index_select(0, rows)
    dd = points.index_select(0, rb) - rq[:, None]  # [F, M, 2]
    e2 = (dd * dd).sum(-1).nan_to_num_(nan=math.inf)  # absent points never win
    if self_index is not None:
        mine = self_index.to(qf.device).repeat(points.shape[0]).index_select(0, rows)
        e2.scatter_(1, mine[:, None], math.inf)
    kk = min(k, m)
    e2k, eidx = e2.topk(kk, dim=1, largest=False, sorted=True)
    if kk < k:
        e2k = torch.cat([e2k, e2k.new_full((e2k.shape[0], k - kk), math.inf)], 1)
        eidx = torch.cat([eidx, eidx.new_zeros(eidx.shape[0], k - kk)], 1)
    return e2k, eidx
