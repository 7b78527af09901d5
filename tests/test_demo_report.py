"""The demo's report.md explains itself: a caption under every figure, one line per metric,
what each model's time covers, and a verdict on each model in words."""

from potmap.experiments.demo import CAPTIONS, TIME_INCLUDES, DemoConfig, _report


def _results(ece: bool) -> dict:
    def row(auc, nll, s=1.0):
        d = {"auc": auc, "nll": nll, "acc": 0.9, "nll_balanced": nll + 0.1, "train_s": s,
             "ms_per_scan": 10 * s}
        if ece:
            d["ece"] = 0.05
        return d

    r = {"POT": row(0.93, 0.21), "RePOT": row(0.995, 0.08), "BHM": row(0.994, 0.1),
         "kNN floor": row(0.989, 0.0956)}
    r["POT"]["adapt_ms_per_scan_median"] = 40.0
    return r


def _write(tmp_path, results, figs=None):
    figs = figs or {name: str(tmp_path / f"{name}.png") for name in CAPTIONS}
    timings = {"simulate_s": 1.25, "atoms_s": 2.0, "pot_s": 3.0, "total_s": 9.0}
    path = _report(tmp_path, DemoConfig(), results, timings, figs, 1234, 6)
    return path.read_text().splitlines()


def test_report_captions_metrics_and_verdicts(tmp_path):
    lines = _write(tmp_path, _results(ece=True))
    for name, caption in CAPTIONS.items():  # the caption comes right after its image
        i = lines.index(f"![{name}]({name}.png)")
        assert lines[i + 2] == f"*{caption}*"
    for metric in ("AUC", "NLL", "balanced NLL", "ACC", "ECE", "time on town2"):
        assert sum(x.startswith(f"- **{metric}**: ") for x in lines) == 1, metric
    assert any(x.startswith("| model | AUC | NLL | balanced NLL | ACC | ECE |") for x in lines)
    for model in ("POT", "RePOT", "BHM"):
        assert f"- {model}: {TIME_INCLUDES[model]}." in lines
    verdict = {m: next(x for x in lines if x.startswith(f"- **{m}** ")) for m in
               ("POT", "RePOT", "BHM", "kNN floor")}
    assert "is below the kNN floor (a lower AUC and a higher NLL" in verdict["POT"]
    assert "trained nothing on town2" in verdict["POT"]
    assert "beats the kNN floor" in verdict["RePOT"]
    assert "best AUC" in verdict["RePOT"] and "best NLL" in verdict["RePOT"]
    # BHM: a higher AUC than the floor but a higher NLL too: below it, for the NLL only
    assert "is below the kNN floor (a higher NLL:" in verdict["BHM"]
    assert "best" not in verdict["BHM"]
    assert "simulate the towns 1.2 s" in "\n".join(lines)


def test_report_without_ece_has_no_ece_column(tmp_path):
    lines = _write(tmp_path, _results(ece=False))
    assert not any("ECE" in x for x in lines)


def test_report_says_where_transfer_pays(tmp_path):
    from potmap.experiments.demo import TRANSFER_VERDICT

    lines = _write(tmp_path, _results(ece=True))
    i = lines.index("## Where transfer pays")
    # this run's RePOT and POT against BHM, then the verdict of the shared logs
    assert "RePOT's AUC is +0.0010 and its NLL -0.0200 against BHM's, at 1x" in lines[i + 2]
    assert "POT's AUC is -0.0640" in lines[i + 2]
    assert lines[i + 4] == TRANSFER_VERDICT
