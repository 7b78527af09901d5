"""POT that does not inflate, is calibrated by its match, skips seen views, and takes bad
input without NaN."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.data import Scan
from potmap.errors import FileFormatError, ValidationError
from potmap.evaluation import evaluate_transfer
from potmap.io.atomic import load_npz, save_npz
from potmap.transport import (
    AggregatorConfig,
    AtomDictionary,
    HingeMapConfig,
    KeyframeConfig,
    OnlineRePOT,
    ParameterTransport,
)
from potmap.transport.aggregate import default_delta
from potmap.transport.calibrate import shrink_factor


def test_the_map_of_n_identical_scans_is_the_map_of_one(town_transfer):
    atoms, tgt = town_transfer
    scan = tgt[5]
    Q = np.vstack([scan.hits()[::3], scan.endpoints(4.0)[::3]])
    one = ParameterTransport(atoms).fit([scan]).kernel_map_
    many = ParameterTransport(atoms).fit([scan] * 6).kernel_map_
    assert len(many) == len(one) > 0
    for a, b in zip(one.predict_logit(Q), many.predict_logit(Q), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    # the authors' concatenation does inflate: six copies, six times the logit
    cat1 = ParameterTransport(atoms, aggregator=AggregatorConfig(aggregation="concat")).fit([scan]).kernel_map_
    cat6 = ParameterTransport(atoms, aggregator=AggregatorConfig(aggregation="concat")).fit([scan] * 6).kernel_map_
    np.testing.assert_allclose(cat6.predict_logit(Q)[0], 6 * cat1.predict_logit(Q)[0],
                               rtol=1e-9, atol=1e-9)


def test_overlapping_scans_fuse_at_the_source_spacing(town_transfer):
    """Jittered copies of one source kernel share a cell of one hinge spacing (the new default);
    at half a spacing (the old default) they spread over cells and their logits add up."""
    atoms, tgt = town_transfer
    assert default_delta([a.hinges * a.scale_m for a in atoms]) == pytest.approx(1.0)
    # the view as the transport saw it with free space to the range limit: the beams without a
    # return end just inside it (beyond the sectors' radius, so they give free space only)
    t5 = tgt[5]
    base = Scan(t5.pose, t5.angles, np.minimum(t5.ranges, 0.999 * t5.max_range), t5.max_range)
    rng = np.random.default_rng(0)
    scans = [Scan(base.pose + [*rng.normal(0, 0.1, 2), 0.0], base.angles, base.ranges,
                  base.max_range) for _ in range(12)]
    Q = t5.hits()[::3]
    ratio = {}
    for delta in (None, 0.5):
        one = ParameterTransport(atoms, aggregator=AggregatorConfig(delta=delta)).fit(scans[:1]).kernel_map_
        many = ParameterTransport(atoms, aggregator=AggregatorConfig(delta=delta)).fit(scans).kernel_map_
        ratio[delta] = (np.median(np.abs(many.predict_logit(Q)[0]))
                        / np.median(np.abs(one.predict_logit(Q)[0])))
    assert ratio[None] < 1.5 and ratio[None] < ratio[0.5], ratio


def test_a_badly_matched_sector_predicts_near_one_half():
    H = np.array([[0.0, 0.0], [1.0, 0.0]])
    g, m = np.full(2, 2.0), np.array([6.0, 6.0])
    on, off = np.repeat(H + 0.05, 3, axis=0), np.repeat(H + [0.0, 1.5], 3, axis=0)
    walls_where_walls = shrink_factor(H, g, m, 3.5, hits=on, free=off)
    walls_in_free_space = shrink_factor(H, g, m, 3.5, hits=off, free=on)
    assert walls_where_walls >= 0.7 and walls_in_free_space == 0.0
    assert shrink_factor(H[:0], g[:0], m[:0], 3.5, hits=H, free=H) == 1.0


def test_calibration_turns_a_wrong_wall_into_one_half(town_transfer):
    """Walls transported into a view with no return at all (free space to the range limit):
    uncalibrated they are confident walls in free space; ``calibrate="walls"`` removes them."""
    atoms, tgt = town_transfer
    s = tgt[5]
    # every beam ends at the range limit, beyond the sectors' radius: free space only
    blind = Scan(s.pose, s.angles, np.full(s.n_beams, 0.999 * s.max_range), s.max_range)
    raw = ParameterTransport(atoms).fit([blind]).kernel_map_
    cal = ParameterTransport(atoms, hinge_map=HingeMapConfig(calibrate="walls")).fit([blind]).kernel_map_
    Q = raw.hinges[raw.weight_mean > 0]       # every wall here is a wrong one
    assert len(Q) > 10
    p_raw, p_cal = raw.predict_proba(Q)[:, 1], cal.predict_proba(Q)[:, 1]
    # uncalibrated: confident walls in free space; calibrated: no wall left (the free
    # kernels around them, which are right, still say free)
    assert np.quantile(p_raw, 0.95) > 0.9 and p_cal.max() <= 0.5 + 1e-9, (
        np.quantile(p_raw, 0.95), p_cal.max())


def test_keyframes_skip_a_view_already_transported(town_transfer):
    atoms, tgt = town_transfer
    pt = ParameterTransport(atoms, keyframes=KeyframeConfig(keyframe_novelty=0.1))
    pt.fit([tgt[5]] * 4 + [tgt[0]])
    assert pt.n_scans_ == 5 and pt.n_transported_ == 2     # the repeats are skipped
    assert len(pt.adapt_ms_per_scan_) == 5
    one = ParameterTransport(atoms).fit([tgt[5], tgt[0]]).kernel_map_
    np.testing.assert_allclose(pt.kernel_map_.predict_logit(tgt[5].hits())[0],
                               one.predict_logit(tgt[5].hits())[0], rtol=1e-9, atol=1e-12)
    for bad in (-0.1, 1.5, "x"):
        with pytest.raises(ValidationError, match="keyframe_novelty"):
            ParameterTransport(atoms, keyframes=KeyframeConfig(keyframe_novelty=bad)).fit(
                [tgt[0]])
    with pytest.raises(ValidationError, match="calibrate"):
        ParameterTransport(atoms, hinge_map=HingeMapConfig(calibrate="platt")).fit([tgt[0]])


def test_sector_keyframes_transport_only_the_sectors_that_see_new_space(town_transfer):
    atoms, tgt = town_transfer
    full = tgt[5]
    width = 2 * np.pi / 5
    a0 = full.angles.min()
    # the first two of the full scan's five sectors only: same sector boundaries (same a0)
    part = full.angles < a0 + 2 * width - 1e-6
    wedge = Scan(full.pose, full.angles[part], full.ranges[part], full.max_range)
    kf = KeyframeConfig(keyframe_novelty=0.5, keyframe_unit="sector")
    pt = ParameterTransport(atoms, keyframes=kf).fit([wedge, full, full])
    by_scan = {i: {c.sector for c in pt.choices_ if c.scan == i} for i in range(3)}
    assert by_scan[0] == {0, 1}
    # the full scan: its sectors 0 and 1 see only covered cells, the other three new space
    assert by_scan[1] and by_scan[1] <= {2, 3, 4} and len(by_scan[1]) >= 2, by_scan
    assert by_scan[2] == set()                        # all of it covered now: not transported
    assert pt.n_scans_ == 3 and pt.n_transported_ == 2 and len(pt.adapt_ms_per_scan_) == 3
    assert pt.keyframe_stats_["transported"] == 2 + len(by_scan[1])
    assert len(pt.last_scan_map_) == 0
    # a transported sector gets the atom, rotation and kernels of the whole scan's transport
    every = ParameterTransport(atoms).fit([full])
    ref = {c.sector: (c.atom, c.rotation, c.n_kernels) for c in every.choices_}
    for c in pt.choices_:
        if c.scan == 1:
            assert (c.atom, c.rotation, c.n_kernels) == ref[c.sector]
    # the whole-scan rule transports the full scan with all its sectors, or not at all
    pt_scan = ParameterTransport(atoms, keyframes=KeyframeConfig(keyframe_novelty=0.5)).fit(
        [wedge, full])
    assert {c.sector for c in pt_scan.choices_ if c.scan == 1} in (set(), {0, 1, 2, 3, 4})
    with pytest.raises(ValidationError, match="keyframe_unit"):
        ParameterTransport(atoms, keyframes=KeyframeConfig(keyframe_novelty=0.5,
                                                           keyframe_unit="beam")).fit([full])


def test_bad_input_is_an_error_or_a_map_never_nan(town_transfer, tmp_path):
    atoms, tgt = town_transfer
    # an atom dictionary from another version: a clear error naming the version
    path = atoms.save(tmp_path / "atoms.npz")
    meta, arr = load_npz(path, kind="atom-dictionary", versions=(1,))
    save_npz(tmp_path / "v9.npz", kind="atom-dictionary", version=9, meta=meta, arrays=arr)
    with pytest.raises(FileFormatError, match="version 9 is not supported"):
        AtomDictionary.load(tmp_path / "v9.npz")
    s = tgt[3]
    # empty sectors: beams in one 60-degree wedge only; no beams at all; no return at all
    wedge = np.abs(s.angles) < 0.5
    cases = {"wedge": Scan(s.pose, s.angles[wedge], s.ranges[wedge], s.max_range),
             "no beams": Scan(s.pose, np.zeros(0), np.zeros(0), s.max_range),
             "no return": Scan(s.pose, s.angles, np.full(s.n_beams, s.max_range), s.max_range)}
    Q = s.hits()[::5]
    for name, scan in cases.items():
        pt = ParameterTransport(atoms).fit([scan])
        p = pt.predict_proba(Q)
        assert np.isfinite(p).all(), name
        rep = OnlineRePOT(atoms).fit([scan, s])          # then a normal scan
        assert np.isfinite(rep.predict_proba(Q)).all(), name
    assert {c.sector for c in ParameterTransport(atoms).fit([cases["wedge"]]).choices_} <= {0, 1}
    # a target with one scan
    r = evaluate_transfer(tgt[:1], atoms, "repot", "beams", seed=0, measure_query=False)
    assert np.isfinite([r["auc"], r["nll"]]).all()
    # NaN poses never make a scan
    with pytest.raises(ValidationError, match="pose must be finite"):
        Scan([0.0, np.nan, 0.0], s.angles, s.ranges, s.max_range)
