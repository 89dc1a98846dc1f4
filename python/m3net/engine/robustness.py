"""The corruption benchmark of a trained run: mIoU under the 8 Robo3D corruptions x 3 severities,
CE / RR / mCE / mRR against a baseline, the per-corruption table and the radar chart.

Corruptions are applied on the fly: every validation sample passes through
:class:`~m3net.data.corruptions.CorruptionTransform` before the run's own eval pipeline (ground
alignment needs the sensor frame the physics works in), so the data the model sees is the
SemanticKITTI-C / nuScenes-C style scan of each frame, a deterministic function of (seed,
corruption, severity, frame). Predictions come from the run's :class:`~m3net.engine.inference.Predictor`
through the shared :class:`~m3net.engine.evaluator.Evaluator`::

    run = load_run("runs/m3net-data-...")
    results = corruption_results(run, ["fog", "snow"])          # {dataset: {"clean": .., "corruptions": ..}}
    reports = robustness_reports(results, baseline_results, model="m3net-data", baseline="single-kitti")

CE needs a baseline evaluated on the same corrupted data: Robo3D's MinkUNet-18 numbers for the
real SemanticKITTI-C / nuScenes-C, else (the SYNTHETIC benchmark in particular) a run the user
names, evaluated here the same way. Without one, CE / mCE are NaN and the table says so.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import torch.utils.data

from m3net.data.corruptions import CORRUPTIONS, SEVERITIES, CorruptionTransform, parse_corruptions
from m3net.metrics.robustness import (ROBO3D_MINKUNET, Baseline, RobustnessReport, baseline_from_results,
                                      format_robustness_table, robustness_report)

from .checkpoint import run_folder_of
from .evaluator import Evaluator

__all__ = [
    "RESULTS_FILE",
    "corruption_results",
    "parse_severities",
    "robustness_reports",
    "run_robustness",
]

RESULTS_FILE = "corruptions.json"  # under <run>/robustness/


def parse_severities(spec: str | Sequence[str] | None) -> list[str]:
    """``"1,2,3"``, ``"light,heavy"``, ``"all"`` or None (all three) -> severity names in order."""
    if spec is None:
        return list(SEVERITIES)
    items = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if str(s).strip()]
    if items == ["all"]:
        return list(SEVERITIES)
    out = []
    for item in items:
        if item in SEVERITIES:
            out.append(item)
        elif item.isdigit() and 1 <= int(item) <= len(SEVERITIES):
            out.append(SEVERITIES[int(item) - 1])
        else:
            raise ValueError(f"unknown severity {item!r}; use 1, 2, 3 or {', '.join(SEVERITIES)}")
    if not out:
        raise ValueError("no severities given")
    return [s for s in SEVERITIES if s in out]


def _corrupted_evaluator(run: Any, split: str, corruption: str | None, severity: str | None, seed: int,
                         synthetic: Mapping[str, bool]) -> Evaluator:
    dataset = run.setup.joint_dataset(split, train=False, max_scans=run.cfg.data.eval_max_scans)
    for spec in dataset.domains:
        if spec.name not in synthetic:  # not asked for: no scans (domain indices stay those of training)
            spec.dataset = torch.utils.data.Subset(spec.dataset, [])
    if corruption is not None:
        for spec in (d for d in dataset.domains if d.name in synthetic):
            # First in the pipeline: the corruption works in the dataset's own sensor frame.
            spec.transform.transforms.insert(0, CorruptionTransform(corruption, severity, spec.name, seed=seed,
                                                                    synthetic=synthetic[spec.name]))
    return Evaluator.from_config(run.cfg, run.predictor, dataset)


def corruption_results(run: Any, corruptions: Sequence[str] | str = "all", severities: Sequence[str] | None = None,
                       split: str | None = None, seed: int = 0, log: Callable[[str], None] = lambda m: None,
                       done: Mapping[str, Any] | None = None, datasets: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """``{dataset: {"clean": mIoU, "corruptions": {corruption: {severity: mIoU}}, "synthetic": bool}}``
    (percentages) of a :class:`~m3net.engine.loaded_run.LoadedRun` on ``split`` (default data.val_split).

    ``datasets``: only these of the run's datasets (default all). ``done`` (an earlier result of
    the same run, split and seed) is reused cell by cell.
    """
    corruptions = parse_corruptions(corruptions) if isinstance(corruptions, str) else list(corruptions)
    severities = list(severities or SEVERITIES)
    split = split or run.cfg.data.val_split
    names = [n for n in run.setup.names if datasets is None or n in datasets]
    if not names:  # asked-for datasets the run was not trained on are left out; none at all is an error
        raise ValueError(f"none of the datasets {list(datasets or ())} is among the run's {run.setup.names}")
    synthetic = {name: bool(getattr(run.setup.reader(name, split), "synthetic", False)) for name in names}
    results: dict[str, dict[str, Any]] = {
        name: {"clean": None, "corruptions": {}, "synthetic": synthetic[name]} for name in names}
    for name in names:
        old = (done or {}).get(name) or {}
        results[name]["clean"] = old.get("clean")
        for k, by_sev in (old.get("corruptions") or {}).items():
            results[name]["corruptions"][k] = dict(by_sev)

    def score(corruption: str | None, severity: str | None) -> None:
        missing = [n for n in names if (results[n]["clean"] is None if corruption is None else
                                                  results[n]["corruptions"].get(corruption, {}).get(severity) is None)]
        if not missing:
            return
        evaluator = _corrupted_evaluator(run, split, corruption, severity, seed, synthetic)
        scores, seconds = evaluator.evaluate()
        scores = {n: s for n, s in scores.items() if n in results}
        for name, s in scores.items():
            miou = 100.0 * float(s.miou) if not math.isnan(s.miou) else float("nan")
            if corruption is None:
                results[name]["clean"] = miou
            else:
                results[name]["corruptions"].setdefault(corruption, {})[severity] = miou
        what = "clean" if corruption is None else f"{corruption}/{severity}"
        log(f"{what}: " + ", ".join(f"{n} {100.0 * float(s.miou):.2f}" for n, s in scores.items()) + f" ({seconds:.1f} s)")

    score(None, None)
    for corruption in corruptions:
        if corruption not in CORRUPTIONS:
            raise ValueError(f"unknown corruption {corruption!r}")
        for severity in severities:
            score(corruption, severity)
    return results


def _complete(by_sev: Mapping[str, float]) -> bool:
    return all(by_sev.get(s) is not None for s in SEVERITIES)


def robustness_reports(results: Mapping[str, Mapping[str, Any]], baseline: Mapping[str, Mapping[str, Any]] | None = None,
                       model: str = "model", baseline_name: str = "baseline",
                       use_robo3d: bool = True) -> dict[str, RobustnessReport]:
    """One :class:`RobustnessReport` per dataset (corruptions with all three severities only).

    CE baseline: ``baseline`` (another run's :func:`corruption_results`) where given; else Robo3D's
    MinkUNet-18 for REAL SemanticKITTI / nuScenes; else none (CE = NaN, noted in the report).
    """
    reports: dict[str, RobustnessReport] = {}
    for name, res in results.items():
        per = {k: v for k, v in res["corruptions"].items() if _complete(v)}
        if not per:
            continue
        synthetic = bool(res.get("synthetic", False))
        base: Baseline | None = None
        note = ""
        if baseline is not None and name in baseline:
            bper = {k: v for k, v in baseline[name]["corruptions"].items() if _complete(v)}
            lacking = sorted(set(per) - set(bper))
            if lacking:
                raise ValueError(f"baseline {baseline_name!r} has no complete results on {name} for {lacking}")
            base = baseline_from_results(baseline_name, {k: bper[k] for k in per}, baseline[name].get("clean"))
        elif baseline is not None:
            note = f"the baseline {baseline_name!r} was not trained on {name}: no CE"
        elif use_robo3d and not synthetic and name in ROBO3D_MINKUNET:
            base = ROBO3D_MINKUNET[name]
        else:
            note = ("no CE baseline for the SYNTHETIC benchmark: name one with --baseline RUN" if synthetic
                    else f"no published CE baseline for {name}: name one with --baseline RUN")
        clean = float(res["clean"]) if res.get("clean") is not None else float("nan")
        usable_clean = clean if clean > 0 else 1.0  # RR is undefined for a clean mIoU of 0 (set to NaN below)
        if base is not None:
            report = robustness_report(per, usable_clean, base, model=f"{model} [{name}]", synthetic=synthetic)
        else:
            report = robustness_report(per, usable_clean, Baseline("none", {k: 0.0 for k in per}),
                                       model=f"{model} [{name}]", synthetic=synthetic)
            report.baseline = "none"
            report.ce = {k: float("nan") for k in report.ce}
        report.clean_miou = clean
        if not clean > 0:
            report.rr = {k: float("nan") for k in report.rr}
            report.notes.append(f"clean mIoU is {clean}: no RR")
        if note:
            report.notes.append(note)
        reports[name] = report
    return reports


def _load_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: cannot read stored corruption results ({err}); delete it to recompute") from err


def _stored_results(folder: Path, split: str, seed: int) -> dict | None:
    data = _load_json(folder / "robustness" / RESULTS_FILE)
    if not data or data.get("split") != split or int(data.get("seed", -1)) != seed:
        return None
    return data.get("datasets")


def _store_results(folder: Path, checkpoint: Path, split: str, seed: int, results: Mapping) -> Path:
    from m3net._io import atomic_write_text

    out = folder / "robustness" / RESULTS_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps({"checkpoint": str(checkpoint), "split": split, "seed": seed,
                                       "datasets": results}, indent=2))
    return out


def evaluate_run_corruptions(run_or_ckpt: str | Path, corruptions: Sequence[str], severities: Sequence[str],
                             overrides: Sequence[str] = (), device: str | None = None, split: str | None = None,
                             seed: int = 0, log: Callable[[str], None] = print, reuse: bool = True,
                             datasets: Sequence[str] | None = None) -> tuple[Any, dict]:
    """Load a run, evaluate (or reuse from ``<run>/robustness/corruptions.json``) its corruption
    results; returns ``(LoadedRun, results)`` and stores the results in the run folder."""
    from .loaded_run import load_run

    run = load_run(run_or_ckpt, overrides, device=device)
    folder = run_folder_of(run.checkpoint_path)
    split = split or run.cfg.data.val_split
    done = _stored_results(folder, split, seed) if reuse else None
    results = corruption_results(run, corruptions, severities, split=split, seed=seed, log=log, done=done, datasets=datasets)
    _store_results(folder, run.checkpoint_path, split, seed, {**(done or {}), **results})
    return run, results


def run_robustness(run_or_ckpt: str | Path, corruptions: str | Sequence[str] = "all", severities: str | Sequence[str] | None = None,
                   baseline: str | Path | None = None, overrides: Sequence[str] = (), device: str | None = None,
                   split: str | None = None, seed: int = 0, out_dir: str | Path | None = None,
                   log: Callable[[str], None] = print, datasets: Sequence[str] | None = None) -> dict[str, Any]:
    """The whole ``m3net-eval RUN --corruptions ...``: evaluate the run (and the baseline run, if
    named and not already evaluated), build the reports, write ``report.json`` and one radar PNG per
    dataset into ``<run>/robustness/`` (or ``out_dir``). Returns ``{"reports", "tables", "files"}``."""
    names = parse_corruptions(corruptions) if isinstance(corruptions, str) else list(corruptions)
    sev = parse_severities(severities)
    run, results = evaluate_run_corruptions(run_or_ckpt, names, sev, overrides, device, split, seed, log, datasets=datasets)
    folder = run_folder_of(run.checkpoint_path)
    model_name = str(run.cfg.experiment.get("name") or folder.name)
    base_results, base_name = None, None
    if baseline is not None:
        data_overrides = [o for o in overrides if o.startswith("data.roots.") or o.startswith("data.synthetic.")]
        brun, base_results = evaluate_run_corruptions(baseline, names, sev, data_overrides, device, split, seed,
                                                      log=lambda m: log(f"baseline {m}"), datasets=list(results))
        base_name = str(brun.cfg.experiment.get("name") or run_folder_of(brun.checkpoint_path).name)
    reports = robustness_reports(results, base_results, model=model_name, baseline_name=base_name or "baseline")
    out = Path(out_dir) if out_dir is not None else folder / "robustness"
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    tables = {}
    from m3net.viz.radar import robustness_radar

    for dataset, report in reports.items():
        tables[dataset] = format_robustness_table(report)
        if len(report.miou) >= 3:
            series = [report]
            if base_results is not None and dataset in base_results:
                series += list(robustness_reports({dataset: base_results[dataset]}, {dataset: base_results[dataset]},
                                                  model=base_name, baseline_name=base_name).values())
            files.append(robustness_radar(series, out / f"radar-{dataset}.png",
                                          title=f"{dataset}: mIoU under corruptions (mean of 3 severities, %)"))
    incomplete = len(sev) < len(SEVERITIES)
    if incomplete:
        tables["note"] = (f"severities {sev} only: CE / RR need all three ({', '.join(SEVERITIES)}); "
                          f"mIoU per cell is in {folder / 'robustness' / RESULTS_FILE}")
    from m3net._io import atomic_write_text

    report_path = out / "report.json"
    atomic_write_text(report_path, json.dumps({"checkpoint": str(run.checkpoint_path), "baseline": str(baseline) if baseline else None,
                                               "results": results, "reports": {k: _finite(v.to_dict()) for k, v in reports.items()}},
                                              indent=2))
    files.insert(0, report_path)
    return {"reports": reports, "tables": tables, "files": files, "results": results, "run": run}


def _finite(obj: Any) -> Any:
    """NaN -> None for JSON."""
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def mean_over(values: Iterable[float]) -> float:
    values = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(values)) if values else float("nan")
