"""``m3net-eval RUN --corruptions``: on-the-fly corrupted evaluation of a tiny run, CE / RR bookkeeping."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest


def test_severity_parsing():
    from m3net.engine.robustness import parse_severities

    assert parse_severities(None) == ["light", "moderate", "heavy"]
    assert parse_severities("3,1") == ["light", "heavy"] and parse_severities("moderate") == ["moderate"]
    with pytest.raises(ValueError, match="unknown severity"):
        parse_severities("4")


def test_corrupted_evaluation_applies_the_corruption(tiny_run):
    from m3net.engine.loaded_run import load_run
    from m3net.engine.robustness import _corrupted_evaluator

    run = load_run(tiny_run, device="cpu")
    synthetic = {n: True for n in run.setup.names}
    clean = _corrupted_evaluator(run, "val", None, None, 0, synthetic).dataset
    heavy = _corrupted_evaluator(run, "val", "beam_missing", "heavy", 0, synthetic).dataset
    light = _corrupted_evaluator(run, "val", "beam_missing", "light", 0, synthetic).dataset
    for domain in range(len(run.setup.names)):
        n_clean, n_light, n_heavy = (len(d[(domain, 0, 0)]["coord"]) for d in (clean, light, heavy))
        assert n_heavy < n_light < n_clean  # 75 % / 25 % of the rings dropped
        assert 0.1 < n_heavy / n_clean < 0.45
    # Deterministic: the same corrupted sample twice.
    a, b = heavy[(0, 0, 0)], _corrupted_evaluator(run, "val", "beam_missing", "heavy", 0, synthetic).dataset[(0, 0, 0)]
    assert np.array_equal(a["coord"], b["coord"]) and np.array_equal(a["segment"], b["segment"])


def test_run_robustness_tables_baseline_and_radar(tiny_run, tmp_path, monkeypatch, capsys):
    from m3net.cli.evaluate import main as eval_main
    from m3net.engine import robustness

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    base = tmp_path / "base"
    shutil.copytree(tiny_run, base)
    out = robustness.run_robustness(run, "beam_missing,motion_blur,cross_sensor", None, baseline=base, device="cpu",
                                    log=lambda m: None, datasets=["semantickitti"])
    stored = json.loads((run / "robustness" / "corruptions.json").read_text())["datasets"]
    assert list(stored) == list(out["reports"]) == ["semantickitti"]
    for name, report in out["reports"].items():
        res = stored[name]
        assert res["synthetic"] is True
        clean = res["clean"]
        for k, by_sev in res["corruptions"].items():
            values = [by_sev[s] for s in ("light", "moderate", "heavy")]
            if clean > 0:
                assert report.rr[k] == pytest.approx(100 * sum(values) / (3 * clean))
            else:  # a 2-iteration model may score 0: RR undefined
                assert np.isnan(report.rr[k]) and any("no RR" in n for n in report.notes)
            # The baseline is evaluated on the same corrupted data: its copy of this model scores the same.
            assert report.ce[k] == pytest.approx(100.0)
        assert report.mce == pytest.approx(100.0)
        assert (run / "robustness" / f"radar-{name}.png").stat().st_size > 10_000
    # The clean mIoU is the plain evaluation's.
    from m3net.engine.loaded_run import load_run

    scores, _ = load_run(run, device="cpu").evaluator().evaluate()
    assert stored["semantickitti"]["clean"] == pytest.approx(100 * scores["semantickitti"].miou)

    # A second call reuses the stored cells (no evaluation at all), and the CLI prints the table.
    calls = []
    real = robustness._corrupted_evaluator
    monkeypatch.setattr(robustness, "_corrupted_evaluator", lambda *a, **k: calls.append(a[2:4]) or real(*a, **k))
    assert eval_main([str(run), "--corruptions", "beam_missing,motion_blur,cross_sensor", "--device", "cpu",
                      "--datasets", "semantickitti"]) == 0
    printed = capsys.readouterr().out
    assert calls == [] and "mCE" in printed and "beam_missing" in printed and "SYNTHETIC" in printed
    assert "no CE baseline for the SYNTHETIC benchmark" in printed  # no --baseline: no CE
    assert eval_main([str(run), "--corruptions", "fog", "--severities", "1", "--device", "cpu", "--datasets", "semantickitti"]) == 0
    assert calls == [("fog", "light")] and "CE / RR need all three" in capsys.readouterr().out
