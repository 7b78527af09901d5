"""Parameter transport: geometry, ranking, aggregation and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from potmap.data import Scan, ScanSequence
from potmap.errors import NotFittedError, ValidationError
from potmap.models import BayesianHilbertMap
from potmap.models.kernel_map import KernelMap
from potmap.sim import simulate
from potmap.transport import (
    AggregatorConfig,
    AtomDictionary,
    CouplingConfig,
    HingeMapConfig,
    KernelAggregator,
    ParameterTransport,
    RankingConfig,
    build_atoms,
    transfer,
)
from potmap.transport.atoms import Atom


@pytest.fixture(scope="module")
def source():
    seq = simulate("town1", n_scans=30, n_beams=360, seed=0)
    km = BayesianHilbertMap(hinge_spacing=1.0).fit_scans(seq[8:13]).to_kernel_map()
    return seq, km


def _own_atoms(scan, km, n_sectors=5):
    return AtomDictionary([Atom.from_scan(scan, k, km, n_sectors=n_sectors, source="self",
                                          scan_index=0, random_state=k)
                           for k in range(n_sectors)])


def _by_weight(moved: KernelMap, atoms: AtomDictionary, expected):
    """Pair each transported kernel with its source kernel (weights are copied exactly)."""
    errs = []
    for a_idx in np.unique(moved.extra["atom"]).astype(int):
        m = moved.extra["atom"] == a_idx
        src = expected(atoms[a_idx].world_hinges())
        lut = {w: i for i, w in enumerate(atoms[a_idx].weight_mean.tolist())}
        idx = np.array([lut[w] for w in moved.weight_mean[m].tolist()])
        errs.append(np.linalg.norm(moved.hinges[m] - src[idx], axis=1))
    return np.concatenate(errs)


def test_identity_transfer_leaves_hinges_in_place(source):
    seq, km = source
    scan = seq[10]
    atoms = _own_atoms(scan, km)
    pt = ParameterTransport(atoms, hinge_map=HingeMapConfig(anchor_radius=None))
    moved = pt.transfer_scan(scan)
    # every sector chose its own atom, unrotated
    pt.fit([scan])
    assert [(c.sector, c.atom) for c in pt.choices_] == [(k, k) for k in range(5)]
    assert all(c.rotation == 0.0 and c.hq_converged for c in pt.choices_)
    err = _by_weight(moved, atoms, lambda h: h)
    assert len(moved) >= 0.9 * atoms.n_kernels
    assert np.median(err) < 0.1 and np.quantile(err, 0.9) < 0.5
    assert set(moved.extra) >= {"time", "scan", "sector", "atom", "rotation"}
    # with the default anchor radius, the hinges that are kept are also in place
    kept = ParameterTransport(atoms).transfer_scan(scan)
    assert 0 < len(kept) < len(moved)
    assert np.median(_by_weight(kept, atoms, lambda h: h)) < 0.05


def test_rotated_and_shifted_target_moves_hinges_rigidly(source):
    seq, km = source
    scan = seq[10]
    atoms = _own_atoms(scan, km)
    phi, shift = 0.7, np.array([35.0, -12.0])
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    pose = np.r_[R @ scan.pose[:2] + shift, scan.pose[2] + phi]
    moved_scan = Scan(pose, scan.angles, scan.ranges, scan.max_range, time=7.0)
    pt = ParameterTransport(atoms, random_state=0)
    out = pt.transfer_scan(moved_scan, scan_index=3)
    err = _by_weight(out, atoms, lambda h: h @ R.T + shift)
    assert np.median(err) < 0.1 and np.quantile(err, 0.9) < 0.5
    assert (out.extra["time"] == 7.0).all() and (out.extra["scan"] == 3).all()
    # the gammas and weight distributions are carried along unchanged
    assert set(np.round(out.gammas, 9)) <= set(np.round(km.gammas, 9))


def test_ranking_picks_the_right_atom_among_decoys(source):
    seq, km = source
    scan = seq[10]
    decoy_src = simulate("indoor", n_scans=20, n_beams=360, seed=3)
    decoys = build_atoms([decoy_src], n_atoms=6, source_model="bhm", hinge_spacing=1.5)
    own = _own_atoms(scan, km)
    atoms = AtomDictionary(list(decoys) + list(own))
    jitter = Scan(scan.pose + [0.3, -0.2, 0.02], scan.angles, scan.ranges, scan.max_range)
    pt = ParameterTransport(atoms, random_state=1).fit([jitter])
    picked = {c.sector: c.atom for c in pt.choices_}
    assert picked == {k: len(decoys) + k for k in range(5)}
    # successive halving (the default) and the full ranking make the same choices here, and
    # only the kept candidates get a full-size hit cost
    full = ParameterTransport(atoms, random_state=1, ranking=RankingConfig(rank_keep=None)).fit([jitter])
    assert [(c.atom, c.rotation) for c in full.choices_] == \
        [(c.atom, c.rotation) for c in pt.choices_]
    assert pt.stage_iters_["rank_hits_coarse"] > 0 and full.stage_iters_["rank_hits_coarse"] == 0
    sectors = [pt._ranker.subsample(s)
               for s in pt._sectors.cut(jitter, np.random.default_rng(0))]
    scores, d_hit, _ = pt._ranker.rank(sectors)
    kept = np.isfinite(d_hit).reshape(len(sectors), -1).sum(1)
    assert (kept <= pt.ranking.rank_keep).all() and (kept > 0).all()
    _, d_full, _ = full._ranker.rank(sectors)
    ok = np.isfinite(d_hit)
    np.testing.assert_allclose(d_hit[ok], d_full[ok], rtol=1e-2)  # both solved to tol 1e-3
    with pytest.raises(ValidationError, match="rank_keep"):
        ParameterTransport(atoms, ranking=RankingConfig(rank_keep=0)).fit([jitter])


def test_halving_without_free_points_in_the_atoms(source):
    """Atoms with hits but no free points: no coarse score is finite, and the screen falls
    back to the hit costs, so halving still finds the atoms the full ranking finds."""
    import dataclasses

    seq, km = source
    scan = seq[10]
    decoys = [Atom.from_scan(seq[25], k, km, source="decoy", scan_index=0, random_state=k)
              for k in range(5)]
    own = list(_own_atoms(scan, km))
    atoms = AtomDictionary([dataclasses.replace(a, free=np.zeros((0, 2)))
                            for a in decoys + own if a.hits.shape[0]])
    picks = {}
    for keep in (8, None):
        pt = ParameterTransport(atoms, ranking=RankingConfig(rank_keep=keep), random_state=1).fit([scan])
        picks[keep] = [(c.sector, c.atom, c.rotation) for c in pt.choices_]
    assert picks[8] == picks[None]
    assert all(atoms[a].source == "self" for _, a, _ in picks[8])


def test_fusion_keeps_probabilities_bounded_where_scans_overlap(source):
    seq, km = source
    atoms = _own_atoms(seq[10], km)
    rng = np.random.default_rng(0)
    base = seq[10]
    overlapping = [Scan(base.pose + [*rng.normal(0, 0.15, 2), 0.0], base.angles, base.ranges,
                        base.max_range, time=float(t)) for t in range(8)]
    Q = base.hits()[::4]
    logits = {}
    for mode in ("fuse", "concat"):
        one = ParameterTransport(atoms, aggregator=AggregatorConfig(aggregation=mode)).fit(overlapping[:1]).kernel_map_
        many = ParameterTransport(atoms, aggregator=AggregatorConfig(aggregation=mode)).fit(overlapping).kernel_map_
        logits[mode] = (np.abs(one.predict_logit(Q)[0]).max(),
                        np.abs(many.predict_logit(Q)[0]).max(), one, many)
    f1, f8, one, many = logits["fuse"]
    c1, c8, _, _ = logits["concat"]
    assert c8 > 4 * c1          # the authors' concatenation inflates logits with overlap
    assert f8 < 2.5 * f1        # fusion does not (about 2x; concatenation: > 4x)
    # the fused map is no more certain than one scan: variances are averaged, not summed
    p1 = one.predict_proba(Q)[:, 1]
    p8 = many.predict_proba(Q)[:, 1]
    assert np.abs(p8 - 0.5).max() <= np.abs(p1 - 0.5).max() + 0.02
    assert many.weight_var.min() >= 0.5 * one.weight_var.min()


def test_precision_average_vs_sum_and_window():
    km = KernelMap([[0.0, 0.0], [5.0, 0.0]], [2.0, 2.0], [2.0, -1.0], [0.5, 0.5])
    avg, tot = KernelAggregator(), KernelAggregator(precision="sum")
    for t in range(4):
        avg.add(km, scan=t, time=float(t))
        tot.add(km, scan=t, time=float(t))
    np.testing.assert_allclose(avg.kernel_map().weight_var, 0.5)
    np.testing.assert_allclose(tot.kernel_map().weight_var, 0.5 / 4)
    np.testing.assert_allclose(avg.kernel_map().weight_mean, [2.0, -1.0])
    # sliding window: only the last 2 scans remain, exactly
    win = KernelAggregator(window=2)
    for t in range(5):
        moved = KernelMap(km.hinges + [0.0, 3.0 * t], km.gammas, km.weight_mean + t, km.weight_var)
        win.add(moved, scan=t, time=10.0 + t)
    out = win.kernel_map()
    assert sorted(out.extra["scan"].tolist()) == [3, 3, 4, 4]
    np.testing.assert_allclose(sorted(out.weight_mean), [2.0, 3.0, 5.0, 6.0])
    assert set(out.extra["time"].tolist()) == {13.0, 14.0}
    cat = KernelAggregator(mode="concat", window=2)
    for t in range(5):
        cat.add(km, scan=t, time=float(t))
    assert cat.n_kernels == 4 and set(cat.kernel_map().extra["scan"].tolist()) == {3, 4}


def test_sliding_window_map_of_a_drive(source):
    seq, km = source
    atoms = _own_atoms(seq[10], km)
    pt = ParameterTransport(atoms, aggregator=AggregatorConfig(window=3)).fit(seq[5:11])
    scans = pt.kernel_map_.extra["scan"]
    assert len(scans) and scans.min() >= 3 and pt.n_scans_ == 6
    assert len(pt.adapt_ms_per_scan_) == 6 and pt.adapt_ms_per_scan_median_ > 0


def test_bad_input_errors_and_fallbacks(source):
    seq, km = source
    scan = seq[10]
    atoms = _own_atoms(scan, km)
    # an empty sector (the rear half of the scan has no beams) is skipped
    front = np.abs(scan.angles) < math.pi / 2
    half = Scan(scan.pose, scan.angles[front], scan.ranges[front], scan.max_range)
    pt = ParameterTransport(atoms).fit([half])
    assert 0 < len(pt.choices_) < 5 and len(pt.kernel_map_) > 0
    # a target without a single return observed nothing: nothing is transported, the map is
    # its prior
    blind = Scan(scan.pose, scan.angles, np.full(scan.n_beams, scan.max_range), scan.max_range)
    pt = ParameterTransport(atoms).fit([blind])
    assert pt.choices_ == [] and len(pt.kernel_map_) == 0
    p, sd = pt.kernel_map_.predict_std(scan.hits()[:5])
    assert np.allclose(p, 0.5) and (sd > 0.25).all()
    # a dictionary with no atoms
    with pytest.raises(ValidationError, match="no atoms"):
        ParameterTransport(AtomDictionary([])).fit([scan])
    with pytest.raises(ValidationError, match="AtomDictionary"):
        ParameterTransport([1, 2]).fit([scan])
    # NaN points
    with pytest.raises(ValidationError, match="finite|NaN"):
        Atom(np.array([[np.nan, 0.0]]), np.zeros((0, 2)), np.zeros((0, 2)), [], [], [],
             [0, 0], 0.0, 50.0, 20.0, (0.0, 1.0), [0, 0, 0])
    with pytest.raises(ValidationError, match="NaN"):
        Scan(scan.pose, scan.angles, np.where(front, np.nan, scan.ranges), scan.max_range)
    with pytest.raises(ValidationError, match="Scan"):
        ParameterTransport(atoms).fit([scan, "not a scan"])
    # epsilon <= 0
    for cfg in (RankingConfig(rank_eps=0.0), CouplingConfig(hq_eps=0.0),
                CouplingConfig(hq_free_eps=0.0)):
        name = next(k for k, v in cfg.to_dict().items() if v == 0.0)
        with pytest.raises(ValidationError,
                           match=rf"{cfg.group}\.{name} must be (.* )?> 0.*got 0\.0"):
            ParameterTransport(atoms, **{cfg.group: cfg}).fit([scan])
    with pytest.raises(ValidationError, match="n_threads"):
        ParameterTransport(atoms, n_threads=0).fit([scan])
    # the scans run with one torch thread, and torch's setting is restored afterwards
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    seen = []
    pt = ParameterTransport(atoms)
    orig = pt._transfer_scan_impl
    pt._transfer_scan_impl = lambda *a: (seen.append(torch.get_num_threads()), orig(*a))[1]
    pt.fit([scan])
    assert seen == [1] and torch.get_num_threads() == 2
    torch.set_num_threads(before)
    with pytest.raises(NotFittedError):
        _ = ParameterTransport(atoms).kernel_map_
    with pytest.raises(ValidationError, match="no scans"):
        transfer(ScanSequence([]), atoms)


def test_transfer_function_and_transform(source):
    seq, km = source
    atoms = _own_atoms(seq[10], km)
    out = transfer(seq[9:12], atoms)
    assert isinstance(out, KernelMap) and len(out) > 0
    assert set(out.extra) >= {"time", "scan"}
    # refine=True is online RePOT: the map of OnlineRePOT's BHM lattice, not POT's kernels
    from potmap.transport import OnlineRePOT

    refined = transfer(seq[9:12], atoms, refine=True)
    direct = OnlineRePOT(atoms).fit(seq[9:12]).to_kernel_map()
    np.testing.assert_array_equal(refined.hinges, direct.hinges)
    np.testing.assert_array_equal(refined.weight_mean, direct.weight_mean)
    assert len(refined) != len(out) and np.isfinite(refined.weight_mean).all()
    pt = ParameterTransport(atoms)
    both = pt.transform(seq[9:11])
    assert set(np.unique(both.extra["scan"]).tolist()) == {0, 1}
