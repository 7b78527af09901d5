"""Step 2 of parameter transport: which atom x rotation serves each target sector.

:class:`Ranker`, built from a :class:`~potmap.transport.config.RankingConfig`, scores every
atom x rotation against each sector of a scan with one batched Sinkhorn (successive halving,
optionally incremental re-scoring) and holds the fixed, rotated ranking subsamples of every
atom. The pipeline is described in :mod:`potmap.transport.pot`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .._validation import check_int
from .atoms import AtomDictionary, rotation_matrix
from .config import RankingConfig
from .sinkhorn import sinkhorn_points

#: L1 marginal error of the first (screening) round of successive halving
_COARSE_TOL = 1e-2


def default_rotations(n: int = 9) -> np.ndarray:
    """``n`` rotation angles evenly spaced over the circle, centred on 0 (9: 0, +-40, ..., +-160 deg).

    (The authors use 0, +-45, +-90, +-135 and both +-180 deg, i.e. 8 distinct rotations.)
    """
    n = check_int("n_rotations", n, minimum=1)
    k = np.arange(n) - (n - 1) // 2
    return 2 * math.pi * k / n


def _subsample(P: np.ndarray, n: int, rng=None) -> np.ndarray:
    """At most ``n`` points, evenly strided in beam order (deterministic: identical inputs give
    identical subsamples; the authors draw at random)."""
    if P.shape[0] <= n:
        return P
    return P[np.linspace(0, P.shape[0] - 1, n).round().astype(np.int64)]


def _pad(arrs: list[np.ndarray], n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    n = max((a.shape[0] for a in arrs), default=0) if n is None else n
    n = max(n, 1)
    X = np.zeros((len(arrs), n, 2))
    w = np.zeros((len(arrs), n))
    for i, a in enumerate(arrs):
        X[i, : a.shape[0]] = a
        w[i, : a.shape[0]] = 1.0
    return X, w


def rotations_of(angles: np.ndarray) -> np.ndarray:
    """The rotation matrices ``(R, 2, 2)`` of ``angles``."""
    return np.stack([rotation_matrix(t) for t in angles])


def _rotated(R: np.ndarray, arrs: list[np.ndarray], dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded point sets, each rotated by every rotation: ``(A * R, n, 2)`` and weights."""
    X, w = _pad(arrs)
    Xr = np.einsum("anc,rdc->arnd", X, R)  # (A, R, n, 2)
    wr = np.repeat(w[:, None, :], R.shape[0], axis=1)
    return (torch.as_tensor(Xr.reshape(-1, X.shape[1], 2), dtype=dtype),
            torch.as_tensor(wr.reshape(-1, X.shape[1]), dtype=dtype))


@dataclass(frozen=True)
class SectorChoice:
    """What the ranking chose for one target sector."""

    scan: int
    sector: int
    atom: int
    rotation: float
    score: float
    hit_cost: float
    free_cost: float
    n_kernels: int
    hq_converged: bool
    hq_marginal_error: float
    used: str  # "hits" or "free": which points the HQ solve transported


class Ranker:
    """Step 2: score every atom x rotation against the sectors of a scan.

    Parameters
    ----------
    config : RankingConfig
    atoms : AtomDictionary
    pair : callable
        ``pair(first, second)`` runs two independent solves and returns both results (in
        two threads with ``ParameterTransport(n_jobs=2)``).

    Attributes
    ----------
    rotations : (R,) rotation angles tried per atom
    stats : dict, rankings run in full and re-scored, and the fallbacks
        (:class:`~potmap.transport.config.RankReuse`)
    iterations : dict, Sinkhorn iterations per kind of ranking solve
    n_unconverged : int, ranking batches that did not converge

    Examples
    --------
    >>> from potmap.transport.config import RankingConfig
    >>> Ranker(RankingConfig(n_rotations=4), atoms, lambda f, g: (f(), g())).rotations.shape
    ... # doctest: +SKIP
    (4,)
    """

    def __init__(self, config: RankingConfig, atoms: AtomDictionary, pair) -> None:
        c = config.check()
        self.config = config
        self._dtype = c["rank_dtype"]
        self._pair = pair
        self.rotations = default_rotations(c["n_rotations"])
        R = rotations_of(self.rotations)
        n_cand = len(atoms) * len(self.rotations)
        self._halving = (c["rank_keep"] is not None and c["rank_keep"] < n_cand
                         and c["rank_coarse_hits"] < c["rank_hits"])
        self.n_atoms, self.n_rot = len(atoms), len(self.rotations)
        self.has_hits = np.array([a.hits.shape[0] > 0 for a in atoms])
        self.has_free = np.array([a.free.shape[0] > 0 for a in atoms])
        rh = [_subsample(a.hits, c["rank_hits"]) for a in atoms]
        rf = [_subsample(a.free, c["rank_free"]) for a in atoms]
        self._bank = {"hits": _rotated(R, rh, self._dtype),
                      "free": _rotated(R, rf, self._dtype)}
        if self._halving:
            ch = [_subsample(h, c["rank_coarse_hits"]) for h in rh]  # nested in the subsample
            self._bank["coarse_hits"] = _rotated(R, ch, self._dtype)
        self._warm: dict = {}
        self._reuse_state: dict = {}
        self._since_full = 0
        self.stats = {"full": 0, "reused": 0, "degraded": 0, "new_sector": 0}
        self.iterations = {"rank_hits": 0, "rank_free": 0, "rank_hits_coarse": 0}
        self.n_unconverged = 0

    def subsample(self, sector: dict) -> dict:
        """``sector`` (normalised ``hits`` and ``free``) with the ranking subsamples added."""
        c = self.config
        H = sector["hits"]
        sector["rank_hits"] = _subsample(H, c.rank_hits)
        sector["coarse_hits"] = _subsample(_subsample(H, c.rank_hits), c.rank_coarse_hits)
        sector["rank_free"] = _subsample(sector["free"], c.rank_free)
        return sector

    def choose(self, sectors, scores, d_hit, d_free) -> list[tuple]:
        """Per sector the chosen ``(sector, atom, rotation, score, hit cost, free cost,
        used)``, ``used`` being the class the coupling transports (``"hits"``, or ``"free"``
        where the sector or the atom has no hits); a sector no atom can serve is left out."""
        plan = []
        for i, s in enumerate(sectors):
            sc = scores[i]
            if not np.isfinite(sc).any():
                # no atom has the class the sector has: rank on whatever is finite
                sc = np.where(np.isfinite(d_free[i]), d_free[i], np.inf)
                if not np.isfinite(sc).any():
                    sc = np.where(np.isfinite(d_hit[i]), d_hit[i], np.inf)
                if not np.isfinite(sc).any():
                    continue
            a, r = np.unravel_index(int(np.argmin(sc)), sc.shape)
            use_hits = s["hits"].shape[0] > 0 and self.has_hits[a]
            if not use_hits and (s["free"].shape[0] == 0 or not self.has_free[a]):
                continue
            plan.append((i, int(a), int(r), float(sc[a, r]), float(d_hit[i, a, r]),
                         float(d_free[i, a, r]), "hits" if use_hits else "free"))
        return plan

    def warning(self) -> str | None:
        """What to tell the user about unconverged ranking solves (None: nothing)."""
        if not self.n_unconverged:
            return None
        c = self.config
        return (f"{self.n_unconverged} ranking Sinkhorn batches did not converge to "
                f"ranking.tol={c.tol:g} (screening round: {_COARSE_TOL:g}) in "
                f"ranking.rank_max_iter={c.rank_max_iter}; increase rank_max_iter or "
                "rank_eps, or raise tol")

    def _rank_costs(self, sectors, kind: str, cand: np.ndarray | None = None
                    ) -> tuple[np.ndarray, bool, int]:
        """``(S, A, R)`` transport costs of one class (``"hits"``, ``"coarse_hits"`` or
        ``"free"``); +inf where the atom lacks the class, 0 where the sector lacks it.

        ``cand`` (``(S, K)`` flat candidate indices ``atom * R + rotation``) restricts the
        solves to those candidates per sector; the others get +inf.
        """
        S, A, R = len(sectors), self.n_atoms, self.n_rot
        has_atom = self.has_free if kind == "free" else self.has_hits
        Xa, wa = self._bank[kind]
        key = {"hits": "rank_hits", "free": "rank_free", "coarse_hits": "coarse_hits"}[kind]
        out = np.zeros((S, A * R))
        ok = np.repeat(has_atom, R)
        out[:, ~ok] = np.inf
        if cand is not None:
            mask = np.zeros((S, A * R), dtype=bool)
            np.put_along_axis(mask, cand, True, axis=1)
            out[~mask] = np.inf
        with_pts = [i for i, s in enumerate(sectors) if s[key].shape[0] > 0]
        for i, s in enumerate(sectors):
            if s[key].shape[0] == 0:
                out[i] = 0.0
        sel = [np.flatnonzero(ok & (True if cand is None else mask[i])) for i in with_pts]
        if not with_pts or sum(x.size for x in sel) == 0:
            return out.reshape(S, A, R), True, 0
        counts = np.array([x.size for x in sel])
        flat = torch.as_tensor(np.concatenate(sel))
        X, a = Xa[flat], wa[flat]
        Yt, wt = _pad([sectors[i][key] for i in with_pts])
        rep = torch.as_tensor(counts)
        Y = torch.as_tensor(Yt, dtype=self._dtype).repeat_interleave(rep, dim=0)
        b = torch.as_tensor(wt, dtype=self._dtype).repeat_interleave(rep, dim=0)
        init = None
        warm = self.config.warm_start and cand is None
        if warm:
            rows = [self._warm.get((kind, sectors[i]["k"])) for i in with_pts]
            if any(r is not None for r in rows):
                init = torch.cat([torch.zeros(c, X.shape[1], dtype=self._dtype)
                                  if r is None else r for r, c in zip(rows, counts, strict=True)])
        if kind == "coarse_hits":
            # a screen: its costs only decide which candidates the full solve sees
            cost, conv, n_iter, f = self._solve_rank(X, Y, a, b, init,
                                                     tol=max(self.config.tol, _COARSE_TOL))
        else:
            cost, conv, n_iter, f = self._solve_rank(X, Y, a, b, init)
        starts = np.r_[0, np.cumsum(counts)]
        for j, i in enumerate(with_pts):
            out[i, sel[j]] = cost[starts[j]:starts[j + 1]]
            if warm and f is not None:
                self._warm[(kind, sectors[i]["k"])] = f[starts[j]:starts[j + 1]]
        return out.reshape(S, A, R), conv, n_iter

    @staticmethod
    def _divisors(d_hit: np.ndarray, d_free: np.ndarray, hit_scale: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Each class's divisor per sector: its largest finite cost over the sector's
        candidates (``hit_scale`` overrides it for the hits); 1 where that is not > 0."""
        S = d_hit.shape[0]
        out = []
        for D, given in ((d_hit, hit_scale), (d_free, None)):
            if given is None:
                mx = np.where(np.isfinite(D), D, -np.inf).reshape(S, -1).max(1)
            else:
                mx = np.asarray(given, dtype=np.float64)
            out.append(np.where(mx > 0, mx, 1.0))
        return out[0], out[1]

    @staticmethod
    def _scores(d_hit: np.ndarray, d_free: np.ndarray, divisors: tuple[np.ndarray, np.ndarray]
                ) -> np.ndarray:
        """Each class's cost divided by its divisor (:meth:`_divisors`), summed."""
        hs, fs = divisors
        return d_hit / hs[:, None, None] + d_free / fs[:, None, None]

    def rank(self, sectors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scores, hit costs and free costs ``(S, A, R)`` of every candidate (+inf for
        candidates that successive halving or incremental ranking did not score)."""
        reuse = self.config.rank_reuse
        if reuse is not None:
            out = self._rank_reused(sectors, reuse)
            if out is not None:
                self.stats["reused"] += 1
                return out
        scores, d_hit, d_free, div = self._rank_full(sectors)
        self.stats["full"] += 1
        if reuse is not None:
            self._since_full = 0
            S = len(sectors)
            flat = np.where(np.isfinite(scores), scores, np.inf).reshape(S, -1)
            k = min(reuse.candidates, flat.shape[1])
            order = np.argsort(flat, axis=1, kind="stable")[:, :k]
            # only this ranking's sectors: one absent now is new when it comes back
            self._reuse_state = {}
            for i, s in enumerate(sectors):
                best = flat[i, order[i, 0]]
                if np.isfinite(best):
                    self._reuse_state[s["k"]] = (order[i], div[0][i], div[1][i], float(best))
        return scores, d_hit, d_free

    def _rank_reused(self, sectors, reuse):
        """The incremental ranking (:class:`RankReuse`), or None where the full one is due."""
        self._since_full += 1
        if self._since_full >= reuse.refresh:
            return None
        states = [self._reuse_state.get(s["k"]) for s in sectors]
        if any(st is None for st in states):
            self.stats["new_sector"] += 1
            return None
        cand = np.stack([st[0] for st in states])
        (d_hit, c_h, it_h), (d_free, c_f, it_f) = self._pair(
            lambda: self._rank_costs(sectors, "hits", cand),
            lambda: self._rank_costs(sectors, "free", cand))
        self.n_unconverged += int(not c_h) + int(not c_f)
        self.iterations["rank_hits"] += it_h
        self.iterations["rank_free"] += it_f
        div = (np.array([st[1] for st in states]), np.array([st[2] for st in states]))
        scores = self._scores(d_hit, d_free, div)
        S = len(sectors)
        best = np.where(np.isfinite(scores), scores, np.inf).reshape(S, -1).min(1)
        prev = np.array([st[3] for st in states])
        if not np.all(best <= reuse.degrade * np.maximum(prev, 1e-12)):
            self.stats["degraded"] += 1
            return None
        return scores, d_hit, d_free

    def _rank_full(self, sectors):
        """Every candidate ranked (successive halving where set): scores, hit costs, free costs
        ``(S, A, R)`` and the two classes' divisors per sector."""
        if not self._halving:
            (d_hit, c_h, it_h), (d_free, c_f, it_f) = self._pair(
                lambda: self._rank_costs(sectors, "hits"),
                lambda: self._rank_costs(sectors, "free"))
            self.n_unconverged += int(not c_h) + int(not c_f)
            self.iterations["rank_hits"] += it_h
            self.iterations["rank_free"] += it_f
            div = self._divisors(d_hit, d_free)
            return self._scores(d_hit, d_free, div), d_hit, d_free, div
        (d_c, c_c, it_c), (d_free, c_f, it_f) = self._pair(
            lambda: self._rank_costs(sectors, "coarse_hits"),
            lambda: self._rank_costs(sectors, "free"))
        S = len(sectors)
        coarse = self._scores(d_c, d_free, self._divisors(d_c, d_free)).reshape(S, -1)
        keep = min(self.config.rank_keep, coarse.shape[1])
        # +inf (impossible) candidates sort last; they stay +inf in the second round. A
        # sector without any finite score (e.g. no atom with hits has free points) is
        # screened on the same fallback the final choice uses: free costs, else hit costs.
        key = np.where(np.isfinite(coarse), coarse, np.inf)
        for i in np.flatnonzero(~np.isfinite(key).any(1)):
            for alt in (d_free[i].reshape(-1), d_c[i].reshape(-1)):
                if np.isfinite(alt).any():
                    key[i] = np.where(np.isfinite(alt), alt, np.inf)
                    break
        cand = np.argsort(key, axis=1, kind="stable")[:, :keep]
        d_hit, c_h, it_h = self._rank_costs(sectors, "hits", cand)
        self.n_unconverged += int(not c_c) + int(not c_h) + int(not c_f)
        self.iterations["rank_hits_coarse"] += it_c
        self.iterations["rank_hits"] += it_h
        self.iterations["rank_free"] += it_f
        # the hits' divisor: the largest coarse cost over all candidates, times how much the
        # full subsample's cost differs from the coarse one on the survivors (so the hit and
        # free terms keep the weights they have in the full ranking)
        fin_c = np.where(np.isfinite(d_c), d_c, -np.inf).reshape(S, -1).max(1)
        both = np.isfinite(d_hit) & np.isfinite(d_c) & (d_c > 0)
        ratio = np.array([np.median(d_hit[i][both[i]] / d_c[i][both[i]]) if both[i].any()
                          else 1.0 for i in range(S)])
        div = self._divisors(d_hit, d_free, hit_scale=fin_c * ratio)
        return self._scores(d_hit, d_free, div), d_hit, d_free, div

    def _solve_rank(self, X: torch.Tensor, Y: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                    init: torch.Tensor | None = None, tol: float | None = None
                    ) -> tuple[np.ndarray, bool, int, torch.Tensor | None]:
        """Ranking costs ``<C, P>`` of a padded batch:
        ``(costs (B,), all converged, n_iter, source potentials or None)``."""
        c = self.config
        res = sinkhorn_points(X, Y, a, b, eps=c.rank_eps, cost_norm=None,
                              max_iter=c.rank_max_iter, tol=c.tol if tol is None else tol,
                              eps_scaling=False, dtype=self._dtype, init=init, warn=False)
        return res.cost.double().numpy(), res.all_converged, res.n_iter, res.f
