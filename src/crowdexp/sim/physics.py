"""Rigid contacts (SPEC section 4): project overlapping discs apart after each substep.

Agents are discs of radius r. Pairs of live agents that overlap share the correction equally;
walls (segments) and pillars (static discs) take none. Each Jacobi round projects the pairs,
then the statics, so nothing ends inside a wall; rounds repeat until the pairs have settled and
the statics no longer move anyone by more than ``settle`` (an agent wedged between two pillars
alternates between them and needs more rounds; stopping on the pairs alone left it up to 4 cm
inside a pillar). A contact is an overlap found right after integration (before correction): an
agent touching k bodies registers k.
Moving at most 2 m/s * 1/120 s = 1.7 cm per substep, far less than r, no disc can tunnel.

Speed: once per decision, :func:`find_candidates` lists the (agent, agent) and (agent, static)
pairs close enough to touch within the decision (all ``[B, N, N]`` distances for small crowds,
cell lists from ``spatial.PAIRS_GRID_MIN`` agents on: the same list); the 10 substeps then only
visit those lists (flat indices into ``[B * N]``), so a substep costs O(contacts), not O(N^2).
A substep is dominated by per-op dispatch (a few us per torch op), so :class:`ContactSolver`
keeps positions as one flat complex vector ``[B * N]`` (x + iy: one gather and one scatter per
list, no ``[E, 2]`` reductions), folds constants into 0-dim tensors and the lists once per
decision, and projects a pair with ``push = off * (r / dist - 1/2)``, where a distance penalty
that is huge for constraints with a done agent takes them out of the world. Long pair lists are
cut after the first round to the pairs near contact (exactly: see :meth:`ContactSolver.solve`).

Notation. B environments of N agents; a flat agent index is ``b * N + i``. E = number of listed
agent pairs, W = number of listed (agent, static body) pairs, Ws of them with a wall segment and
Wp with a pillar (W = Ws + Wp). "off" is always the offset vector from the other body (the other
agent, or the closest point of the static body) to the agent, "dist" its length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from crowdexp.sim import spatial

EPS = 1e-12  # sqrt(0) takes a slow path on CPU: keep squared distances away from 0
_DEAD = 1e20  # distance penalty that takes a constraint with a done agent out of the world
_TINY = 1e-30  # added to distances: coincident discs get a zero push, not 0 * inf
_FAR = 1e6  # how far an excluded segment end vertex is pushed (as ``static_offsets`` does)
ACTIVE_MIN_PAIRS = 512  # pair lists at least this long are cut to the pairs near contact
ACTIVE_GAP = 0.04  # [m] the cut keeps pairs closer than 2r + this
CLEAR_MARGIN = 1e-4  # relative margin of ContactSolver.may_touch over the contact distance


def sq(z: torch.Tensor) -> torch.Tensor:
    """|z|^2 of a complex tensor (a strided real view)."""
    return (z * z.conj()).real


def _norm(z: torch.Tensor) -> torch.Tensor:
    """|z| of a complex tensor: ``abs`` is one op, but hypot is slow on long CPU vectors."""
    if z.shape[0] > 2048:
        return sq(z).add_(_TINY).sqrt_()  # never sqrt(0), which takes a slow path on CPU
    return z.abs()


@dataclass
class Candidates:
    """Pairs that may touch during one decision (flat agent index = b * N + i).

    Agent pairs: pair_i, pair_j ``[E]`` flat indices of the two agents (i < j, same
    environment). Static contacts, one row per (agent, static body): static_i ``[W]`` the flat
    agent index; static_a ``[W, 2]`` the segment's start point a (a pillar's centre);
    static_u ``[W, 2]`` the segment's direction u = b - a (zero for pillars); static_inv_len2
    ``[W]`` 1 / |u|^2 (0 for pillars); static_open ``[W]`` bool, True where the segment's end
    vertex is excluded (half-open, see :func:`static_offsets`); static_dist ``[W]`` the contact
    distance (r for segments, 2r for pillars).
    n_segments: when known, the first ``n_segments`` statics are segments and the rest pillars.
    """

    pair_i: torch.Tensor
    pair_j: torch.Tensor
    static_i: torch.Tensor
    static_a: torch.Tensor
    static_u: torch.Tensor
    static_inv_len2: torch.Tensor
    static_open: torch.Tensor
    static_dist: torch.Tensor
    n_segments: int | None = None


def static_offsets(p, a, u, inv_len2, half_open):
    """Offset from the closest point of segments (or points, u = 0) to positions ``p``.

    Segments are half-open: a segment owns its start vertex but not its end vertex, so the shared
    corner of two consecutive edges of a closed outline pushes once, not twice; an offset whose
    closest point is the end vertex is reported as far away. Shapes broadcast: ``[..., 2]``.

    Args:
        p: agent positions ``[..., 2]``.
        a: segment start points ``[..., 2]`` (a point body's position).
        u: segment directions, end - start ``[..., 2]`` (zero for a point).
        inv_len2: 1 / |u|^2 ``[...]`` (0 for a point).
        half_open: ``[...]`` bool, True where the end vertex is excluded.
    Returns:
        offsets ``[..., 2]`` from the closest point to ``p`` (``_FAR`` where excluded).
    """
    from_start = p - a
    # position of the closest point along the segment: t = (p - a).u / |u|^2, clamped to [0, 1]
    t = (from_start * u).sum(-1) * inv_len2
    off = from_start - t.clamp(0, 1)[..., None] * u
    return off.masked_fill((half_open & (t >= 1))[..., None], _FAR)


def find_candidates(
    pos: torch.Tensor,
    live: torch.Tensor,
    segments: torch.Tensor,
    pillars: torch.Tensor,
    radius: float,
    reach: float,
) -> Candidates:
    """List pairs within contact distance + ``reach`` (how far two bodies can close in on each
    other during one decision). pos ``[B, N, 2]``, live ``[B, N]``, segments ``[S, 4]``,
    pillars ``[B, P, 2]``. Statics are listed segments first, then pillars. A segment is listed
    when the agent is inside its bounding box grown by r + reach, a superset of the agents within
    reach of it (the solver applies the exact geometry and the end-vertex exclusion)."""
    _, n, _ = pos.shape
    device, dtype = pos.device, pos.dtype
    # Done agents sit at NaN: every distance test with them fails, so they are never listed.
    pos_nan = pos.masked_fill(~live[..., None], math.nan).contiguous()  # [B, N, 2]
    z = torch.view_as_complex(pos_nan)  # [B, N] complex positions x + iy
    # Agent pairs (contact at 2r): dense for small crowds, cell lists for large ones (the same
    # list, ordered by flat index).
    if n >= spatial.PAIRS_GRID_MIN:
        pair_i, pair_j = spatial.close_pairs(pos_nan, 2 * radius + reach)
    else:
        pair_i, pair_j = _dense_pairs(pos_nan, 2 * radius + reach)
    # Wall segments (contact at r): every agent inside a segment's bounding box grown by
    # r + reach. An agent is inside a box when clamping it to the box leaves it where it is.
    table = _segment_table(segments, device, dtype)
    flat = None
    if table is not None:
        box_lo, box_hi = table.grown(radius + reach)  # [S, 2]
        clamped = torch.view_as_complex(torch.clamp(pos_nan[:, :, None], box_lo, box_hi))
        flat = (clamped == z[:, :, None]).view(-1).nonzero().squeeze(1)  # (b N + i) S + s
    n_pillars = pillars.shape[1]
    if (flat is None or not flat.shape[0]) and not n_pillars:  # no statics (the common case)
        return Candidates(pair_i, pair_j, *_no_statics(device, dtype), n_segments=0)
    if flat is not None:
        n_segs = box_lo.shape[0]
        seg_agent, seg_index = flat // n_segs, flat % n_segs  # [Ws] flat agent, segment index
        seg_start = table.start.index_select(0, seg_index)  # complex [Ws]
        seg_dir = table.direction.index_select(0, seg_index)  # complex [Ws]
        seg_inv_len2 = table.inv_len2.index_select(0, seg_index)  # [Ws]
    else:
        seg_agent = pair_i.new_zeros(0)
        seg_start = seg_dir = z.new_zeros(0)
        seg_inv_len2 = pos.new_zeros(0)
    n_seg_rows = seg_agent.shape[0]  # Ws
    # Pillars (points, contact at 2r): agents within 2r + reach of a pillar of their environment.
    if n_pillars:
        centres = torch.view_as_complex(pillars.to(dtype).contiguous())  # [B, P]
        near = sq(z[:, :, None] - centres[:, None]) < (2 * radius + reach) ** 2  # [B, N, P]
        flat = near.view(-1).nonzero().squeeze(1)  # (b N + i) P + k
        pillar_agent = flat // n_pillars  # [Wp] flat agent index b N + i
        # the pillar's flat index b P + k, with b = (b N + i) // N
        pillar_centre = centres.view(-1).index_select(
            0, pillar_agent // n * n_pillars + flat % n_pillars
        )  # complex [Wp]
        n_pillar_rows = pillar_agent.shape[0]  # Wp
        # statics: segments first, then pillars (zero direction, 1 / |u|^2 = 0)
        static_i = torch.cat([seg_agent, pillar_agent])
        static_a = torch.cat([seg_start, pillar_centre])
        static_u = torch.cat([seg_dir, torch.zeros_like(pillar_centre)])
        static_inv_len2 = torch.cat([seg_inv_len2, seg_inv_len2.new_zeros(n_pillar_rows)])
    else:
        n_pillar_rows = 0
        static_i, static_a, static_u, static_inv_len2 = seg_agent, seg_start, seg_dir, seg_inv_len2
    return Candidates(
        pair_i=pair_i,
        pair_j=pair_j,
        static_i=static_i,
        static_a=torch.view_as_real(static_a),
        static_u=torch.view_as_real(static_u),
        static_inv_len2=static_inv_len2,
        static_open=torch.arange(n_seg_rows + n_pillar_rows, device=device) < n_seg_rows,
        static_dist=torch.cat(
            [pos.new_full((n_seg_rows,), radius), pos.new_full((n_pillar_rows,), 2 * radius)]
        ),
        n_segments=n_seg_rows,
    )


_EMPTY: dict = {}


def _no_statics(device, dtype) -> tuple[torch.Tensor, ...]:
    """The static fields of :class:`Candidates` without any static contact (cached, empty):
    static_i, static_a, static_u, static_inv_len2, static_open, static_dist."""
    key = (device, dtype)
    if key not in _EMPTY:
        flat = torch.zeros(0, dtype=dtype, device=device)
        _EMPTY[key] = (
            torch.zeros(0, dtype=torch.long, device=device), flat.view(0, 2), flat.view(0, 2),
            flat, torch.zeros(0, dtype=torch.bool, device=device), flat,
        )  # fmt: skip
    return _EMPTY[key]


def _dense_pairs(pos_nan: torch.Tensor, cutoff: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs i < j closer than ``cutoff`` from all ``[B, N, N]`` distances, as flat indices
    ``[E]`` ordered by (i, j). pos_nan ``[B, N, 2]`` (NaN = done, never listed)."""
    _, n, _ = pos_nan.shape
    device, dtype = pos_nan.device, pos_nan.dtype
    z = torch.view_as_complex(pos_nan)  # [B, N]
    # squared distances of the upper triangle (inf on and below the diagonal: each pair once)
    if n <= 32:
        d2 = sq(z[:, :, None] - z[:, None]).add(_lower_inf(n, dtype, device))  # [B, N, N]
    else:  # |a|^2 + |b|^2 - 2 a.b as one batched matmul of [x, y, |p|^2, 1] and
        # [-2x, -2y, 1, |p|^2]: exact enough for a test with a 0.5 m margin
        sq_norm = sq(z)[..., None]  # [B, N, 1]
        one = torch.ones_like(sq_norm)
        lhs = torch.cat([pos_nan, sq_norm, one], -1)  # [B, N, 4]
        rhs = torch.cat([pos_nan * -2.0, one, sq_norm], -1)  # [B, N, 4]
        d2 = torch.baddbmm(_lower_inf(n, dtype, device), lhs, rhs.transpose(1, 2))  # [B, N, N]
    flat = (d2 < const(cutoff**2, d2)).view(-1).nonzero().squeeze(1)  # (b N + i) N + j
    if d2.numel() > _PAIR_TABLE_MAX:
        pair_i = flat // n  # b N + i
        return pair_i, pair_i - pair_i % n + flat % n  # and b N + j
    first, second = _pair_tables(d2.shape[0], n, device)
    return first.index_select(0, flat), second.index_select(0, flat)


_PAIR_TABLE_MAX = 1 << 16  # [B, N, N] up to this size have their pair tables cached
_PAIR_TABLES: dict = {}


def _pair_tables(b: int, n: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat index (b N + i) N + j of ``[B, N, N]`` -> flat agent indices b N + i and b N + j,
    as two cached tables ``[B N N]``."""
    key = (b, n, device)
    if key not in _PAIR_TABLES:
        flat = torch.arange(b * n * n, device=device)
        first = flat // n
        if len(_PAIR_TABLES) > 16:
            _PAIR_TABLES.clear()
        _PAIR_TABLES[key] = (first, first - first % n + flat % n)
    return _PAIR_TABLES[key]


@dataclass
class _SegmentTable:
    """Per-segment constants ``[S]``, complex: start a, direction u = b - a, 1 / |u|^2 (0 for a
    degenerate segment) and the bounding box corners lo, hi ``[S, 2]`` (real)."""

    start: torch.Tensor
    direction: torch.Tensor
    inv_len2: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    source: torch.Tensor  # held, so that its id is not reused while cached
    version: int
    boxes: dict = field(default_factory=dict)  # pad -> bounding boxes grown by pad (lo, hi)

    def grown(self, pad: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The bounding boxes grown by ``pad`` on every side, lo and hi ``[S, 2]`` (cached)."""
        if pad not in self.boxes:
            self.boxes[pad] = (self.lo - pad, self.hi + pad)
        return self.boxes[pad]


_SEGMENTS: dict = {}


def _segment_table(segments: torch.Tensor, device, dtype) -> _SegmentTable | None:
    """Constants of a segment set ``[S, 4]`` (x0, y0, x1, y1), cached per tensor (the walls of
    an env never change); None without segments."""
    if segments.shape[0] == 0:
        return None
    key = (id(segments), device, dtype)
    table = _SEGMENTS.get(key)
    # rebuild when the cached entry is for another tensor (a reused id) or was edited in place
    if table is None or table.source is not segments or table.version != segments._version:
        seg = segments.to(device=device, dtype=dtype)
        start, direction = seg[:, :2], seg[:, 2:] - seg[:, :2]  # [S, 2]
        len2 = (direction * direction).sum(-1)
        inv_len2 = torch.where(len2 > 0, 1 / len2.clamp_min(EPS), 0.0)
        table = _SegmentTable(
            torch.view_as_complex(start.contiguous()),
            torch.view_as_complex(direction.contiguous()), inv_len2,
            torch.minimum(seg[:, :2], seg[:, 2:]), torch.maximum(seg[:, :2], seg[:, 2:]),
            segments, segments._version,
        )  # fmt: skip
        if len(_SEGMENTS) > 64:
            _SEGMENTS.clear()
        _SEGMENTS[key] = table
    return table


_LOWER: dict = {}


def _lower_inf(n: int, dtype, device) -> torch.Tensor:
    """``[N, N]``: 0 above the diagonal, inf on and below it (cached)."""
    key = (n, dtype, device)
    if key not in _LOWER:
        _LOWER[key] = torch.full((n, n), math.inf, dtype=dtype, device=device).tril_()
    return _LOWER[key]


_CONSTS: dict = {}


def const(value: float | tuple[float, ...], like: torch.Tensor) -> torch.Tensor:
    """A cached 0-dim tensor (``[len(value)]`` for a tuple) of ``like``'s dtype and device:
    arithmetic with it dispatches ~2x faster than with a Python float, with the same result."""
    key = (value, like.dtype, like.device)
    if key not in _CONSTS:
        _CONSTS[key] = torch.tensor(value, dtype=like.dtype, device=like.device)
    return _CONSTS[key]


def _read(values: dict) -> dict:
    """Read 0-dim tensors back to the host in one sync: name -> float."""
    if not values:
        return {}
    if len(values) == 1:
        return {k: v.item() for k, v in values.items()}
    return dict(zip(values, torch.stack(list(values.values())).tolist(), strict=True))


class ContactSolver:
    """The contact projection of one decision on flat complex positions ``x [B * N]``.

    Built once per decision from the candidate lists; :meth:`solve` then runs the Jacobi rounds
    of one substep in place. Per list it keeps the gather indices and, per constraint, the
    penalty added to the distance (tiny, or huge once an agent of the constraint is done). The
    contact flags of round 0 (the push factors, > 0 where in contact) are recorded per
    substep; :meth:`contacts` turns them into counts per agent.

    Three lists, each with its flat agent indices: agent pairs (``pair_i``, ``pair_j`` ``[E]``),
    wall segments (``seg_agent`` ``[Ws]``) and pillars (``pillar_agent`` ``[Wp]``).

    Args:
        cand: the candidate lists of this decision, as :func:`find_candidates` makes them:
            segments are half-open with contact at r, pillars are points with contact at 2r.
        alive: ``[B * N]`` float, > 0 for agents that take part.
        radius: agent radius r; min_rounds, max_rounds, settle, tol: see
            :func:`resolve_contacts`.
        lists_alive: promise that every agent in the lists is alive (as after
            :func:`find_candidates`), which saves the check.
    """

    def __init__(
        self,
        cand: Candidates,
        alive: torch.Tensor,
        radius: float,
        min_rounds: int = 2,
        max_rounds: int = 20,
        settle: float = 0.002,
        tol: float = 1e-5,
        lists_alive: bool = False,
    ):
        real_dtype = alive.dtype
        self.min_rounds, self.max_rounds = min_rounds, max_rounds
        # agent pairs: flat indices of both agents [E]
        self.pair_i, self.pair_j = cand.pair_i, cand.pair_j
        self.n_pairs = int(self.pair_i.shape[0])
        # statics: segments first, then pillars (hand-made lists are sorted that way here)
        n_segments = cand.n_segments
        if n_segments is None:  # hand-made lists: split segments (half-open) from pillars
            order = torch.argsort((~cand.static_open).to(torch.int8), stable=True)
            n_segments = int(cand.static_open.sum())
            cand = Candidates(
                cand.pair_i, cand.pair_j, *(
                    t.index_select(0, order) for t in (
                        cand.static_i, cand.static_a, cand.static_u, cand.static_inv_len2,
                        cand.static_open, cand.static_dist,
                    )
                ), n_segments=n_segments,
            )  # fmt: skip
        self.n_segments = n_segments
        self.n_pillars = int(cand.static_i.shape[0]) - n_segments
        self.n_statics = self.n_segments + self.n_pillars
        static_agent = cand.static_i
        self.seg_agent = static_agent[:n_segments]  # [Ws] flat agent index
        self.pillar_agent = static_agent[n_segments:]  # [Wp] flat agent index
        cplx = torch.view_as_complex
        if self.n_statics:  # (their geometry is only read by _statics)
            static_start = cand.static_a.to(real_dtype)
            self.seg_start = cplx(static_start[:n_segments].contiguous())  # a, complex [Ws]
            self.seg_dir = cplx(cand.static_u[:n_segments].to(real_dtype).contiguous())  # u [Ws]
            # t = Re((x - a) conj(u)) / |u|^2: keep -conj(u) / |u|^2 to get -t in one product
            seg_inv_len2 = cand.static_inv_len2[:n_segments].to(real_dtype)
            self.seg_neg_t_factor = -self.seg_dir.conj().resolve_conj() * seg_inv_len2  # [Ws]
            self.pillar_centre = cplx(static_start[n_segments:].contiguous())  # complex [Wp]
        r = radius
        # distance penalty of a constraint whose agents are all alive (see set_alive)
        self.tiny_pen = const(_TINY, alive)
        # pairs: the push of each agent is off (2r - dist) / (2 dist) = off (r / dist - 1/2),
        # where dist < 2r - tol, i.e. r / dist > pair_hit
        self.radius_t, self.pair_hit = const(r, alive), r / (2 * r - tol)
        self.pair_near = r / (2 * r + ACTIVE_GAP)  # pairs kept after round 0
        # distance beyond which a pair is apart by far more than rounding (may_touch)
        self.pair_clear = const((2 * r - tol) * (1 + CLEAR_MARGIN), alive)
        # limits of what the rounds read back: r / dist of a pair overlapping by `settle`;
        # a static correction f = md / dist - 1 moves by md f / (1 + f), `settle` at
        # f = settle / (md - settle); the squared move a cut pair list allows
        self.limits = {
            "pairs": r / (2 * r - settle),
            "segments": settle / (r - settle),
            "pillars": settle / (2 * r - settle),
            "moved": (ACTIVE_GAP / 2) ** 2,
        }
        self.half = const(0.5, alive)
        # segments (contact at r): push = off (r / dist - 1), where r / dist > seg_hit
        self.seg_hit = r / (r - tol)
        # pillars (contact at 2r): push = off (2r / dist - 1), where 2r / dist > pillar_hit
        self.diameter_t, self.pillar_hit = const(2 * r, alive), 2 * r / (2 * r - tol)
        self.one = const(1.0, alive)
        # round-0 push factors per substep, for contacts(): (pairs, segments, pillars)
        self.hits: tuple[list, list, list] = ([], [], [])
        self.set_alive(alive, changed=not lists_alive and bool((alive <= 0).any()))

    def set_alive(self, alive: torch.Tensor, changed: bool = True) -> None:
        """Agents that take part ``[B * N]`` (> 0); others leave every constraint."""
        if not changed:  # everyone in the lists is alive (the lists only hold live agents)
            self.pair_pen = self.seg_pen = self.pillar_pen = self.tiny_pen
            return
        # a constraint with a done agent gets a huge distance: r / dist ~ 0, never a push
        dead_pen = (alive <= 0).to(alive.dtype) * _DEAD  # [B * N]
        self.pair_pen = (
            dead_pen.index_select(0, self.pair_i)
            + dead_pen.index_select(0, self.pair_j)
            + self.tiny_pen
        )  # [E]
        self.seg_pen = dead_pen.index_select(0, self.seg_agent) + self.tiny_pen  # [Ws]
        self.pillar_pen = dead_pen.index_select(0, self.pillar_agent) + self.tiny_pen  # [Wp]

    def _statics(self, x: torch.Tensor, record: bool, keep_top: bool) -> None:
        """One static round: segments and pillars, both from the same ``x``, then applied.

        keep_top: keep ``static_top``, the largest correction factor of each kind (0-dim).
        """
        pushes, tops = [], []
        if self.n_segments:
            # offset from the closest point of the segment to the agent, then r / dist
            from_start = x.index_select(0, self.seg_agent) - self.seg_start  # [Ws]
            # -clamp(t, 0, 1), or -FAR where the closest point is the (excluded) end vertex
            neg_t = torch.threshold(
                (from_start * self.seg_neg_t_factor).real, -1.0, -_FAR
            ).clamp_max_(0.0)
            off = from_start + neg_t * self.seg_dir
            r_over_dist = torch.div(self.radius_t, _norm(off).add_(self.seg_pen))  # r / dist
            # push factor r / dist - 1 where in contact, 0 elsewhere
            factor = torch.threshold(r_over_dist, self.seg_hit, 1.0).sub_(self.one)
            pushes.append((self.seg_agent, off * factor))
            if keep_top:
                tops.append(("segments", factor.max()))
            if record:
                self.hits[1].append(factor)
        if self.n_pillars:
            off = x.index_select(0, self.pillar_agent) - self.pillar_centre  # [Wp]
            two_r_over_dist = torch.div(self.diameter_t, _norm(off).add_(self.pillar_pen))
            # push factor 2r / dist - 1 where in contact, 0 elsewhere
            factor = torch.threshold(two_r_over_dist, self.pillar_hit, 1.0).sub_(self.one)
            pushes.append((self.pillar_agent, off * factor))
            if keep_top:
                tops.append(("pillars", factor.max()))
            if record:
                self.hits[2].append(factor)
        # apply both kinds only now: segments and pillars see the same positions (Jacobi)
        for agent, push in pushes:
            x.index_add_(0, agent, push)
        self.static_top = dict(tops)

    def may_touch(self, xs: torch.Tensor) -> torch.Tensor:
        """Whether a listed pair may be in contact at positions ``xs [K, B * N]`` (complex, K
        substeps before their projection): ``[K]`` bool, False only where every pair is farther
        apart than ``2r - tol`` by a margin far above rounding (``CLEAR_MARGIN``). There
        :meth:`solve` finds no contact and changes nothing, provided the lists hold agent pairs
        only and every listed agent is alive. NaN positions may touch."""
        off = xs.index_select(1, self.pair_i) - xs.index_select(1, self.pair_j)  # [K, E]
        return ~(off.abs() >= self.pair_clear).all(1)

    def _pair_eval(self, x, pair_i, pair_j, pair_pen):
        """Offsets ``[E]`` (j -> i) and r / dist ``[E]`` (tiny where an agent is done)."""
        off = x.index_select(0, pair_i) - x.index_select(0, pair_j)
        return off, torch.div(self.radius_t, _norm(off).add_(pair_pen))

    def solve(self, x: torch.Tensor) -> None:
        """Project ``x [B * N]`` (complex, in place) for one substep; records round-0 contacts.

        After ``min_rounds`` the rounds stop once no pair overlaps by more than ``settle`` and
        the last static round corrected no agent by more than ``settle``. One host sync per
        round from then on. With pairs only, the round before the first test reads too: if no
        pair touches then, the next round would see the same offsets and stop, so it is skipped.

        Long pair lists are cut after round 0 to the pairs within ``ACTIVE_GAP`` of contact; the
        others cannot touch while no agent has moved more than half that since round 0, which is
        checked each round (else the full list comes back), so the result is the same.
        """
        n_statics = self.n_segments + self.n_pillars
        # the pair list in use: the full one, or after round 0 possibly the cut one
        pair_i, pair_j, pair_pen, n_pairs = self.pair_i, self.pair_j, self.pair_pen, self.n_pairs
        x_round0 = None  # positions at round 0 while a cut pair list is in use
        self.static_top = {}
        for it in range(self.max_rounds):
            may_stop = it >= self.min_rounds
            idle = it == 0 and not n_statics  # pairs only: no contact -> nothing to do
            # pairs only, the round before the first stopping test: with no contact now, this
            # round's pushes are zero, the next round sees the same offsets and stops
            before_stop = it + 1 == self.min_rounds and it and not n_statics and x_round0 is None
            done_after = False  # stop after this round's (zero) pushes
            # 1. pair offsets and r / dist from the current positions
            if n_pairs:
                off, r_over_dist = self._pair_eval(x, pair_i, pair_j, pair_pen)
            elif not n_statics:
                break
            # 2. stopping tests (and the check of a cut list), read back in one sync; each
            # value has its limit in self.limits
            if may_stop or idle or x_round0 is not None or (before_stop and n_pairs):
                reads = {}
                if n_pairs:
                    reads["pairs"] = r_over_dist.max()
                if may_stop and n_statics:
                    reads.update(self.static_top)
                if x_round0 is not None:
                    reads["moved"] = sq(x - x_round0).max()
                got = _read(reads)
                if got.get("moved", 0.0) > self.limits["moved"]:  # back to the full list
                    pair_i, pair_j, pair_pen = self.pair_i, self.pair_j, self.pair_pen
                    n_pairs, x_round0 = self.n_pairs, None
                    off, r_over_dist = self._pair_eval(x, pair_i, pair_j, pair_pen)
                    got["pairs"] = r_over_dist.max().item()
                if idle and got.get("pairs", 0.0) <= self.pair_hit:
                    break  # no contact and nothing else to do: the rounds change nothing
                done_after = before_stop and got["pairs"] <= self.pair_hit
                if may_stop and all(got[k] < self.limits[k] for k in got if k != "moved"):
                    break  # settled: no overlap and no static correction beyond `settle`
            # 3. pairs: each agent of an overlapping pair moves by half the overlap
            if n_pairs:
                # push factor r / dist - 1/2 where in contact, 0 if apart [E]
                factor = torch.threshold(r_over_dist, self.pair_hit, 0.5).sub_(self.half)
                if it == 0:
                    self.hits[0].append(factor)  # the substep's contacts
                    if n_pairs >= ACTIVE_MIN_PAIRS:  # cut the list to the pairs near contact
                        keep = (r_over_dist > self.pair_near).nonzero().squeeze(1)
                        pair_i = pair_i.index_select(0, keep)
                        pair_j = pair_j.index_select(0, keep)
                        pair_pen = pair_pen.index_select(0, keep) if pair_pen.dim() else pair_pen
                        off, factor = off.index_select(0, keep), factor.index_select(0, keep)
                        n_pairs, x_round0 = keep.shape[0], x.clone()
                if n_pairs:
                    push = off * factor
                    x.index_add_(0, pair_i, push)
                    x.index_add_(0, pair_j, push.neg_())
                if done_after:
                    break  # zero pushes, applied all the same (x + 0 turns -0.0 into +0.0)
            # 4. statics after the pairs, so that no agent ends the round inside a wall
            if n_statics:
                self._statics(x, it == 0, it + 1 >= self.min_rounds)

    def contacts(self, n: int) -> torch.Tensor:
        """Contacts per agent ``[n]`` (n = B * N) summed over the recorded substeps (float
        counts): a pair counts for both its agents."""
        pair_flags, seg_flags, pillar_flags = self.hits
        out = self.one.new_zeros(n)
        for agent, flags in (
            (self.pair_i, pair_flags),
            (self.pair_j, pair_flags),
            (self.seg_agent, seg_flags),
            (self.pillar_agent, pillar_flags),
        ):
            if flags and agent.shape[0]:
                count = (torch.stack(flags) > 0).sum(0) if len(flags) > 1 else flags[0] > 0
                out.index_add_(0, agent, count.to(out.dtype))
        return out


def resolve_contacts(
    pos: torch.Tensor,
    live: torch.Tensor,
    cand: Candidates,
    radius: float,
    min_rounds: int = 2,
    max_rounds: int = 20,
    settle: float = 0.002,
    tol: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project live agents out of each other, walls and pillars.

    Args:
        pos: ``[B, N, 2]`` positions after integration.
        live: ``[B, N]`` agents that take part (> 0); done agents are removed from the world.
        cand: the pairs that may touch (:func:`find_candidates`).
        min_rounds, max_rounds: Jacobi rounds (pairs, then statics); after ``min_rounds`` the
            rounds stop once no pair overlaps by more than ``settle`` [m] and the last static
            round moved no agent by more than ``settle``. Free-flowing crowds settle in 2
            rounds; a crush (a crowd driven into a wall) or an agent wedged between two
            pillars takes more.
        tol: overlaps shallower than this are neither corrected nor counted.
    Returns:
        corrected positions ``[B, N, 2]`` and contacts per agent ``[B, N]`` (float counts).
    """
    shape = pos.shape
    x = torch.view_as_complex(pos.reshape(-1, 2).clone())  # [B * N]
    solver = ContactSolver(
        cand, live.reshape(-1).to(pos.dtype), radius, min_rounds, max_rounds, settle, tol
    )
    solver.solve(x)
    return torch.view_as_real(x).view(shape), solver.contacts(x.shape[0]).view(shape[:-1])
