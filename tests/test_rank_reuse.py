"""Incremental ranking: re-score a sector's previous best candidates, fall back to
the full ranking on schedule, on a new sector or when the score degrades."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.errors import ValidationError
from potmap.transport import ParameterTransport, RankingConfig, RankReuse


def _reuse(**kw) -> RankingConfig:
    """The default ranking with incremental ranking ``RankReuse(**kw)``."""
    return RankingConfig(rank_reuse=RankReuse(**kw))


def _by_scan(pt):
    out: dict[int, dict[int, tuple]] = {}
    for c in pt.choices_:
        out.setdefault(c.scan, {})[c.sector] = (c.atom, c.rotation)
    return out


def test_refresh_one_is_the_full_ranking(town_transfer):
    atoms, tgt = town_transfer
    scans = list(tgt)[:6]
    full = ParameterTransport(atoms).fit(scans)
    always = ParameterTransport(atoms, ranking=_reuse(refresh=1)).fit(scans)
    assert _by_scan(always) == _by_scan(full)
    assert always.ranking_stats_["reused"] == 0 and always.ranking_stats_["full"] == 6
    np.testing.assert_array_equal(always.kernel_map_.hinges, full.kernel_map_.hinges)


def test_reused_scans_choose_among_the_last_full_rankings_best(town_transfer):
    """With one candidate and no fallback on degradation, a re-scored scan keeps every
    sector's choice of the last full ranking; the full ranking runs every ``refresh`` scans."""
    atoms, tgt = town_transfer
    scans = list(tgt)[:8]
    pt = ParameterTransport(atoms, ranking=_reuse(candidates=1, refresh=4, degrade=1e9))
    pt.fit(scans)
    st = pt.ranking_stats_
    assert st["full"] + st["reused"] == len(scans)
    assert st["full"] >= 2 and st["reused"] >= 4  # scans 0 and 4 in full (more on a new sector)
    ch = _by_scan(pt)
    full = ParameterTransport(atoms).fit(scans)
    fch = _by_scan(full)
    assert ch[0] == fch[0]  # the first scan is always ranked in full
    last_full = dict(ch[0])
    n_kept = 0
    for s in range(1, len(scans)):
        if s % 4 == 0 or any(k not in last_full for k in ch.get(s, {})):
            last_full.update(ch.get(s, {}))
            continue
        for k, choice in ch.get(s, {}).items():
            assert choice == last_full[k]
            n_kept += 1
    assert n_kept > 0


def test_degradation_falls_back_to_the_full_ranking(town_transfer):
    """degrade=1 re-ranks whenever a re-scored best is worse than the last full best."""
    atoms, tgt = town_transfer
    scans = list(tgt)[:8]
    pt = ParameterTransport(atoms, ranking=_reuse(degrade=1.0, refresh=100)).fit(scans)
    st = pt.ranking_stats_
    assert st["degraded"] >= 1
    # every full ranking here is a fallback: the first scan's (no sector seen) or a degradation
    assert st["full"] == st["degraded"] + st["new_sector"] and st["new_sector"] >= 1


def test_identical_scans_still_give_the_map_of_one(town_transfer):
    atoms, tgt = town_transfer
    scan = tgt[5]
    Q = scan.hits()[::3]
    one = ParameterTransport(atoms, ranking=_reuse()).fit([scan]).kernel_map_
    many = ParameterTransport(atoms, ranking=_reuse()).fit([scan] * 4)
    assert many.ranking_stats_["reused"] == 3
    np.testing.assert_allclose(many.kernel_map_.predict_logit(Q)[0], one.predict_logit(Q)[0],
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kw, match", [
    (dict(candidates=0), "rank_reuse.candidates"),
    (dict(refresh=0), "rank_reuse.refresh"),
    (dict(degrade=0.5), "rank_reuse.degrade must be >= 1"),
    (dict(degrade=float("nan")), "rank_reuse.degrade"),
])
def test_bad_rank_reuse_names_the_field(town_transfer, kw, match):
    atoms, tgt = town_transfer
    with pytest.raises(ValidationError, match=match):
        ParameterTransport(atoms, ranking=_reuse(**kw)).fit([tgt[0]])


def test_rank_reuse_must_be_a_setting(town_transfer):
    atoms, tgt = town_transfer
    with pytest.raises(ValidationError, match="ranking.rank_reuse must be None or a RankReuse"):
        ParameterTransport(atoms, ranking=RankingConfig(rank_reuse=3)).fit([tgt[0]])


def test_rank_reuse_round_trips_json_and_is_refused_by_distributed(town_transfer):
    from potmap.mapping.distributed import distributed_transfer

    cfg = _reuse(candidates=2, degrade=1.5)
    assert RankingConfig.from_dict(cfg.to_dict()) == cfg
    atoms, tgt = town_transfer
    with pytest.raises(ValidationError, match="rank_reuse"):
        distributed_transfer(list(tgt)[:2], atoms, scheduler="sync", ranking=cfg)
