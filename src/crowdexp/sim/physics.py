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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from crowdexp.sim import spatial

EPS = 1e-12  # sqrt(0) takes a slow path on CPU: keep squared distances away from 0
_DEAD = 1e20  # distance penalty that takes a constraint with a done agent out of the world
_TINY = 1e-30  # added to distances: coincident discs get a zero push, not 0 * inf
_FAR = 1e6  # how far an excluded segment end vertex is pushed (as ``static_offsets`` does)
ACTIVE_MIN_PAIRS = 512  # pair lists at least this long are cut to the pairs near contact
ACTIVE_GAP = 0.04  # [m] the cut keeps pairs closer than 2r + this


def _sq(z: torch.Tensor) -> torch.Tensor:
    """|z|^2 of a complex tensor (a strided real view)."""
    return (z * z.conj()).real


def _norm(z: torch.Tensor) -> torch.Tensor:
    """|z| of a complex tensor: ``abs`` is one op, but hypot is slow on long CPU vectors."""
    if z.shape[0] > 2048:
        return _sq(z).add_(_TINY).sqrt_()  # never sqrt(0), which takes a slow path on CPU
    return z.abs()


@dataclass
class Candidates:
    """Pairs that may touch during one decision (flat agent index = b * N + i).

    pair_i, pair_j ``[E]`` (i < j, same environment); static_i ``[W]`` with the static body's
    start point a ``[W, 2]``, direction u = b - a ``[W, 2]`` (zero for pillars), 1 / |u|^2
    ``[W]`` (0 for pillars), end-vertex exclusion flag ``[W]`` and contact distance ``[W]``.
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
    """
    d = p - a
    t = (d * u).sum(-1) * inv_len2
    off = d - t.clamp(0, 1)[..., None] * u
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
    b, n, _ = pos.shape
    dev, dt = pos.device, pos.dtype
    # done agents sit at NaN: every distance test with them fails
    pr = pos.masked_fill(~live[..., None], math.nan).contiguous()  # [B, N, 2]
    p = torch.view_as_complex(pr)  # [B, N]
    # agent pairs: dense for small crowds, cell lists for large ones (the same list)
    if n >= spatial.PAIRS_GRID_MIN:
        row, pair_j = spatial.close_pairs(pr, 2 * radius + reach)
    else:
        row, pair_j = _dense_pairs(pr, 2 * radius + reach)
    # wall segments (contact at r): agents inside the grown bounding box
    tab = _segment_table(segments, dev, dt)
    if tab is not None:
        lo, hi = tab.lo - (radius + reach), tab.hi + (radius + reach)  # [S, 2]
        box = torch.view_as_complex(torch.clamp(pr[:, :, None], lo, hi))  # [B, N, S]
        flat = (box == p[:, :, None]).view(-1).nonzero().squeeze(1)
        s_cnt = lo.shape[0]
        srow, sk = flat // s_cnt, flat % s_cnt
        seg_a, seg_u = tab.a.index_select(0, sk), tab.u.index_select(0, sk)  # complex [Ws]
        seg_inv = tab.inv.index_select(0, sk)
    else:
        srow = row.new_zeros(0)
        seg_a = seg_u = p.new_zeros(0)
        seg_inv = pos.new_zeros(0)
    w_s = srow.shape[0]
    # pillars: points, contact at 2r
    p_cnt = pillars.shape[1]
    if p_cnt:
        pc = torch.view_as_complex(pillars.to(dt).contiguous())  # [B, P]
        near = _sq(p[:, :, None] - pc[:, None]) < (2 * radius + reach) ** 2  # [B, N, P]
        flat = near.view(-1).nonzero().squeeze(1)
        prow = flat // p_cnt
        pa = pc.view(-1).index_select(0, prow // n * p_cnt + flat % p_cnt)
        w_p = prow.shape[0]
        static_i, static_a = torch.cat([srow, prow]), torch.cat([seg_a, pa])
        static_u = torch.cat([seg_u, torch.zeros_like(pa)])
        inv = torch.cat([seg_inv, seg_inv.new_zeros(w_p)])
    else:
        w_p = 0
        static_i, static_a, static_u, inv = srow, seg_a, seg_u, seg_inv
    return Candidates(
        pair_i=row,
        pair_j=pair_j,
        static_i=static_i,
        static_a=torch.view_as_real(static_a),
        static_u=torch.view_as_real(static_u),
        static_inv_len2=inv,
        static_open=torch.arange(w_s + w_p, device=dev) < w_s,
        static_dist=torch.cat([pos.new_full((w_s,), radius), pos.new_full((w_p,), 2 * radius)]),
        n_segments=w_s,
    )


def _dense_pairs(pr: torch.Tensor, cutoff: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs i < j closer than ``cutoff`` from all ``[B, N, N]`` distances (NaN = done), as flat
    indices ``[E]`` ordered by (i, j)."""
    b, n, _ = pr.shape
    dev, dt = pr.device, pr.dtype
    p = torch.view_as_complex(pr)  # [B, N]
    # upper triangle (inf on and below the diagonal)
    if n <= 32:
        d2 = _sq(p[:, :, None] - p[:, None]).add(_lower_inf(n, dt, dev))  # [B, N, N]
    else:  # |a|^2 + |b|^2 - 2 a.b as one batched matmul of [x, y, |p|^2, 1] and
        # [-2x, -2y, 1, |p|^2]: exact enough for a test with a 0.5 m margin
        sq = _sq(p)[..., None]
        one = torch.ones_like(sq)
        lhs, rhs = torch.cat([pr, sq, one], -1), torch.cat([pr * -2.0, one, sq], -1)  # [B, N, 4]
        d2 = torch.baddbmm(_lower_inf(n, dt, dev), lhs, rhs.transpose(1, 2))  # [B, N, N]
    flat = (d2 < cutoff**2).view(-1).nonzero().squeeze(1)  # (b N + i) N + j
    row = flat // n  # b * N + i
    return row, row - row % n + flat % n


@dataclass
class _SegmentTable:
    """Per-segment constants, complex: start a, direction u, 1 / |u|^2 and the bounding box."""

    a: torch.Tensor
    u: torch.Tensor
    inv: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    source: torch.Tensor  # held, so that its id is not reused while cached
    version: int


_SEGMENTS: dict = {}


def _segment_table(segments: torch.Tensor, device, dtype) -> _SegmentTable | None:
    """Constants of a segment set, cached per tensor (the walls of an env never change)."""
    if segments.shape[0] == 0:
        return None
    key = (id(segments), device, dtype)
    tab = _SEGMENTS.get(key)
    if tab is None or tab.source is not segments or tab.version != segments._version:
        seg = segments.to(device=device, dtype=dtype)
        a, u = seg[:, :2], seg[:, 2:] - seg[:, :2]
        len2 = (u * u).sum(-1)
        inv = torch.where(len2 > 0, 1 / len2.clamp_min(EPS), 0.0)
        tab = _SegmentTable(
            torch.view_as_complex(a.contiguous()), torch.view_as_complex(u.contiguous()), inv,
            torch.minimum(seg[:, :2], seg[:, 2:]), torch.maximum(seg[:, :2], seg[:, 2:]),
            segments, segments._version,
        )  # fmt: skip
        if len(_SEGMENTS) > 64:
            _SEGMENTS.clear()
        _SEGMENTS[key] = tab
    return tab


_LOWER: dict = {}


def _lower_inf(n: int, dtype, device) -> torch.Tensor:
    """``[N, N]``: 0 above the diagonal, inf on and below it (cached)."""
    key = (n, dtype, device)
    if key not in _LOWER:
        _LOWER[key] = torch.full((n, n), math.inf, dtype=dtype, device=device).tril_()
    return _LOWER[key]


_CONSTS: dict = {}


def _const(value: float, like: torch.Tensor) -> torch.Tensor:
    """A cached 0-dim tensor: arithmetic with it dispatches ~2x faster than with a Python float."""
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
    contact flags of round 0 (the push factors ``f``, > 0 where in contact) are recorded per
    substep; :meth:`contacts` turns them into counts per agent.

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
        real = alive.dtype
        self.min_rounds, self.max_rounds = min_rounds, max_rounds
        self.pi, self.pj = cand.pair_i, cand.pair_j
        self.e = int(self.pi.shape[0])
        ns = cand.n_segments
        if ns is None:  # hand-made lists: split segments (half-open) from pillars
            order = torch.argsort((~cand.static_open).to(torch.int8), stable=True)
            ns = int(cand.static_open.sum())
            cand = Candidates(
                cand.pair_i, cand.pair_j, *(
                    t.index_select(0, order) for t in (
                        cand.static_i, cand.static_a, cand.static_u, cand.static_inv_len2,
                        cand.static_open, cand.static_dist,
                    )
                ), n_segments=ns,
            )  # fmt: skip
        self.ns, self.np = ns, int(cand.static_i.shape[0]) - ns
        si, a = cand.static_i, cand.static_a.to(real)
        self.si, self.pli = si[:ns], si[ns:]
        cplx = torch.view_as_complex
        self.sa = cplx(a[:ns].contiguous())
        self.su = cplx(cand.static_u[:ns].to(real).contiguous())
        # t = Re((x - a) conj(u)) / |u|^2: keep -conj(u) / |u|^2 to get -t in one product
        self.snuc = -self.su.conj().resolve_conj() * cand.static_inv_len2[:ns].to(real)
        self.pa = cplx(a[ns:].contiguous())
        r = radius
        self.pen0 = _const(_TINY, alive)
        # pairs: the push of each agent is off (2r - dist) / (2 dist) = off (r / dist - 1/2),
        # where dist < 2r - tol, i.e. r / dist > p_hit
        self.r, self.p_hit = _const(r, alive), r / (2 * r - tol)
        self.p_near = r / (2 * r + ACTIVE_GAP)  # pairs kept after round 0
        # limits of what the rounds read back: r / dist of a pair overlapping by `settle`;
        # a static correction f = md / dist - 1 moves by md f / (1 + f), `settle` at
        # f = settle / (md - settle); the squared move a cut pair list allows
        self.limits = {
            "pairs": r / (2 * r - settle),
            "segments": settle / (r - settle),
            "pillars": settle / (2 * r - settle),
            "moved": (ACTIVE_GAP / 2) ** 2,
        }
        self.half = _const(0.5, alive)
        # segments (contact at r): push = off (r / dist - 1), where r / dist > s_hit
        self.s_hit = r / (r - tol)
        # pillars (contact at 2r): push = off (2r / dist - 1), where 2r / dist > l_hit
        self.d, self.l_hit = _const(2 * r, alive), 2 * r / (2 * r - tol)
        self.one = _const(1.0, alive)
        self.hits: tuple[list, list, list] = ([], [], [])
        self.set_alive(alive, changed=not lists_alive and bool((alive <= 0).any()))

    def set_alive(self, alive: torch.Tensor, changed: bool = True) -> None:
        """Agents that take part ``[B * N]`` (> 0); others leave every constraint."""
        if not changed:  # everyone in the lists is alive (the lists only hold live agents)
            self.p_pen = self.s_pen = self.l_pen = self.pen0
            return
        dead = (alive <= 0).to(alive.dtype) * _DEAD  # [B * N]
        self.p_pen = dead.index_select(0, self.pi) + dead.index_select(0, self.pj) + self.pen0
        self.s_pen = dead.index_select(0, self.si) + self.pen0
        self.l_pen = dead.index_select(0, self.pli) + self.pen0

    def _statics(self, x: torch.Tensor, record: bool, keep_top: bool) -> None:
        """One static round: segments and pillars, both from the same ``x``, then applied.

        keep_top: keep ``static_top``, the largest correction factor of each kind (0-dim).
        """
        pushes, tops = [], []
        if self.ns:
            d = x.index_select(0, self.si) - self.sa  # [Ws]
            # -clamp(t, 0, 1), or -FAR where the closest point is the (excluded) end vertex
            nt = torch.threshold((d * self.snuc).real, -1.0, -_FAR).clamp_max_(0.0)
            off = d + nt * self.su
            rs = torch.div(self.r, _norm(off).add_(self.s_pen))  # r / dist
            f = torch.threshold(rs, self.s_hit, 1.0).sub_(self.one)
            pushes.append((self.si, off * f))
            if keep_top:
                tops.append(("segments", f.max()))
            if record:
                self.hits[1].append(f)
        if self.np:
            off = x.index_select(0, self.pli) - self.pa  # [Wp]
            rs = torch.div(self.d, _norm(off).add_(self.l_pen))  # 2r / dist
            f = torch.threshold(rs, self.l_hit, 1.0).sub_(self.one)
            pushes.append((self.pli, off * f))
            if keep_top:
                tops.append(("pillars", f.max()))
            if record:
                self.hits[2].append(f)
        for idx, push in pushes:
            x.index_add_(0, idx, push)
        self.static_top = dict(tops)

    def _pair_eval(self, x, pi, pj, pen):
        """Offsets ``[E]`` (j -> i) and r / dist ``[E]`` (tiny where an agent is done)."""
        off = x.index_select(0, pi) - x.index_select(0, pj)
        return off, torch.div(self.r, _norm(off).add_(pen))

    def solve(self, x: torch.Tensor) -> None:
        """Project ``x [B * N]`` (complex, in place) for one substep; records round-0 contacts.

        After ``min_rounds`` the rounds stop once no pair overlaps by more than ``settle`` and
        the last static round corrected no agent by more than ``settle``. One host sync per
        round from then on.

        Long pair lists are cut after round 0 to the pairs within ``ACTIVE_GAP`` of contact; the
        others cannot touch while no agent has moved more than half that since round 0, which is
        checked each round (else the full list comes back), so the result is the same.
        """
        statics = self.ns + self.np
        pi, pj, pen, e = self.pi, self.pj, self.p_pen, self.e
        x0 = None  # positions at round 0 while a cut pair list is in use
        self.static_top = {}
        for it in range(self.max_rounds):
            check = it >= self.min_rounds
            idle = it == 0 and not statics  # pairs only: no contact -> nothing to do
            if e:
                off, rs = self._pair_eval(x, pi, pj, pen)
            elif not statics:
                break
            if check or idle or x0 is not None:
                # read back in one sync; each value has its limit in self.limits
                reads = {}
                if e:
                    reads["pairs"] = rs.max()
                if check and statics:
                    reads.update(self.static_top)
                if x0 is not None:
                    reads["moved"] = _sq(x - x0).max()
                got = _read(reads)
                if got.get("moved", 0.0) > self.limits["moved"]:  # back to the full list
                    pi, pj, pen, e, x0 = self.pi, self.pj, self.p_pen, self.e, None
                    off, rs = self._pair_eval(x, pi, pj, pen)
                    got["pairs"] = rs.max().item()
                if idle and got.get("pairs", 0.0) <= self.p_hit:
                    break  # no contact and nothing else to do: the rounds change nothing
                if check and all(got[k] < self.limits[k] for k in got if k != "moved"):
                    break  # settled: no overlap and no static correction beyond `settle`
            if e:
                f = torch.threshold(rs, self.p_hit, 0.5).sub_(self.half)  # [E], 0 if apart
                if it == 0:
                    self.hits[0].append(f)
                    if e >= ACTIVE_MIN_PAIRS:  # cut the list to the pairs near contact
                        keep = (rs > self.p_near).nonzero().squeeze(1)
                        pi, pj = pi.index_select(0, keep), pj.index_select(0, keep)
                        pen = pen.index_select(0, keep) if pen.dim() else pen
                        off, f = off.index_select(0, keep), f.index_select(0, keep)
                        e, x0 = keep.shape[0], x.clone()
                if e:
                    push = off * f
                    x.index_add_(0, pi, push)
                    x.index_add_(0, pj, push.neg_())
            if statics:
                self._statics(x, it == 0, it + 1 >= self.min_rounds)

    def contacts(self, n: int) -> torch.Tensor:
        """Contacts per agent ``[n]`` summed over the recorded substeps (float counts)."""
        fp, fs, fl = self.hits
        out = self.one.new_zeros(n)
        for idx, flags in ((self.pi, fp), (self.pj, fp), (self.si, fs), (self.pli, fl)):
            if flags and idx.shape[0]:
                count = (torch.stack(flags) > 0).sum(0) if len(flags) > 1 else flags[0] > 0
                out.index_add_(0, idx, count.to(out.dtype))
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
