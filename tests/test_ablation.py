"""benchmarks/ablation.py: the table, the claims and the resumable, concurrent driver (SYNTHETIC data)."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "ablation.py"


@pytest.fixture(scope="module")
def ablation():
    spec = importlib.util.spec_from_file_location("ablation_driver", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cell(skm, nus, way):
    return {"datasets": {"semantickitti": {"mIoU": skm, "mAcc": skm + 0.1}, "nuscenes": {"mIoU": nus, "mAcc": nus + 0.1},
                         "waymo": {"mIoU": way, "mAcc": way + 0.1}},
            "sim_to_real": {"mIoU_present": skm / 4}}


def test_table_claims_and_radar_from_results(ablation, tmp_path):
    rows = [r for r in ablation.DEFAULT_ROWS if r["name"] in ("naive", "D", "D+F")]
    cells = {}
    for seed, (naive_nus, d_nus) in enumerate([(0.40, 0.50), (0.42, 0.52), (0.44, 0.54)]):
        # SemanticKITTI: D clearly better; nuScenes: D better by 10 points; Waymo: D worse by 0.1 point
        cells[f"naive/s{seed}"] = _cell(0.30 + 0.01 * seed, naive_nus, 0.600 + 0.02 * seed)
        cells[f"D/s{seed}"] = _cell(0.50 + 0.01 * seed, d_nus, 0.599 + 0.02 * seed)
    cells["D+F/s0"] = {"skipped": "preset 'm3net-df' does not exist"}
    data = {"meta": {"recipe": "paper", "scale": "tiny", "budget": "b"}, "cells": cells}
    report = ablation.write_report(tmp_path, rows, data)
    table = (tmp_path / "table.md").read_text()
    naive_line = next(line for line in table.splitlines() if line.startswith("| naive |"))
    assert "| 3 | 31.0 ± 1.0 | 41.0 ± 1.0 | 42.0 ± 2.0 |" in naive_line  # SK mIoU, SK mAcc, nuS mIoU
    assert "54.0 / 59.8 / 65.4" in naive_line  # the paper's Table 1 row beside it
    assert "skipped: preset 'm3net-df' does not exist" in table
    claims = (tmp_path / "claims.md").read_text()
    d_claim = next(line for line in claims.splitlines() if "(D - naive)" in line)
    assert "SemKITTI +20.0 mIoU" in d_claim and "nuScenes +10.0 mIoU" in d_claim
    assert d_claim.count("reproduced") == 2 and "Waymo -0.1 mIoU" in d_claim and "not resolved" in d_claim
    reversed_case = ablation.format_claims({"D": {"data": {"nuscenes": {"mIoU": [40.0, 41.0]}}},
                                            "naive": {"data": {"nuscenes": {"mIoU": [50.0, 51.0]}}}})
    assert "reversed" in reversed_case.splitlines()[1]
    assert (tmp_path / "radar.png").stat().st_size > 1000 and report.startswith(table.splitlines()[0])


def test_rows_file_is_checked(ablation, tmp_path):
    bad = tmp_path / "rows.yaml"
    bad.write_text("- {name: a}\n")
    with pytest.raises(SystemExit, match="must be a list"):
        ablation.load_rows(str(bad))
    bad.write_text("- {name: a, preset: m3net-data}\n- {name: a, preset: naive-joint}\n")
    with pytest.raises(SystemExit, match="repeats a row name"):
        ablation.load_rows(str(bad))


def _driver(out: Path, rows: Path, *extra: str) -> str:
    cmd = [sys.executable, str(SCRIPT), "--scale", "tiny", "--rows", str(rows), "--seeds", "0", "--device", "cpu",
           "--threads", "1", "--out", str(out), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_driver_trains_resumes_and_skips_missing_presets(tmp_path):
    """2 iterations per cell: two cells trained at once, a finished cell never rerun, a lost one redone."""
    rows = tmp_path / "rows.yaml"
    rows.write_text("- {name: naive, preset: naive-joint, overrides: ['data.shared_voxel_size={shared_voxel}']}\n"
                    "- {name: D, preset: m3net-data}\n- {name: later, preset: no-such-preset-yet}\n")
    out = tmp_path / "out"
    first = _driver(out, rows, "--jobs", "2")
    assert "started naive/s0" in first and "started D/s0" in first
    results = json.loads((out / "results.json").read_text())
    for key in ("naive/s0", "D/s0"):
        cell = results["cells"][key]
        assert set(cell["datasets"]) == {"semantickitti", "nuscenes", "waymo"} and cell["steps"] == 2
        assert all(0.0 <= v["mIoU"] <= 1.0 for v in cell["datasets"].values())
        sim = cell["sim_to_real"]  # the real SemanticKITTI scan, through the Predictor
        assert sim["num_points"] == 123389 and sim["classes_present"] == 13 and 0.0 <= sim["mIoU_present"] <= 1.0
    assert results["cells"]["later/s0"]["skipped"].startswith("preset 'no-such-preset-yet'")
    assert (out / "radar.png").is_file() and "| D | 1 |" in (out / "table.md").read_text()
    assert not (out / "runs" / "D-s0" / "checkpoints").exists()  # deleted once the cell is scored

    second = _driver(out, rows)  # everything finished: nothing is trained again
    assert "started" not in second
    # a bare machine given the earlier call's results.json trains nothing either
    fresh = _driver(tmp_path / "fresh", rows, "--previous", str(out / "results.json"))
    assert "started" not in fresh and "| naive | 1 |" in (tmp_path / "fresh" / "table.md").read_text()
    lost = results["cells"].pop("naive/s0")  # a cell lost (e.g. the call ended): only it is trained again
    (out / "results.json").write_text(json.dumps(results))
    third = _driver(out, rows)
    assert "started naive/s0" in third and "started D/s0" not in third
    again = json.loads((out / "results.json").read_text())["cells"]
    assert again["D/s0"] == results["cells"]["D/s0"]
    # CPU training is deterministic: the redone cell gets the first run's scores
    assert again["naive/s0"]["datasets"] == lost["datasets"]


def test_a_different_budget_needs_another_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"meta": {"recipe": "release", "scale": "tiny", "budget": "x"},
                                                  "cells": {}}))
    proc = subprocess.run([sys.executable, str(SCRIPT), "--scale", "tiny", "--out", str(out), "--device", "cpu"],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode != 0 and "use another --out" in proc.stderr
