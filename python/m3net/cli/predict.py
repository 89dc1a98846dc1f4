"""``m3net-predict CKPT SCAN_FILE --dataset NAME``: label one scan, write it in the dataset's format.

Outputs (in ``--out``, default next to nothing: ``./predictions``):

- SemanticKITTI-style datasets (semantickitti, semanticposs, rellis3d, semanticstf, synlidar,
  daps3d): ``<stem>.label`` with the **raw** label ids of the dataset (uint32, instance bits 0;
  SemanticSTF: int32), as ``semantic-kitti-api`` expects for submissions;
- nuScenes: ``<stem>_lidarseg.bin`` uint8 with the lidarseg challenge ids 1..16 (0 = ignore), the
  submission format of the nuScenes-lidarseg benchmark;
- Waymo: ``<stem>_segment.npy`` int32 raw ``Segmentation.Type`` ids (1..22) per point (the official
  submission is a protobuf; this is the per-point content it needs);
- ``<stem>_bev.png``: a bird's-eye view coloured by predicted class.

Examples::

    m3net-predict runs/x/checkpoints/best.pt 000000.bin --dataset semantickitti
    m3net-predict runs/x scan.pcd.bin --dataset nuscenes --tta --out preds/
    m3net-predict runs/x 000000.bin --dataset semantickitti --classes "road, car, person, tree"
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np


def _stem(path: Path) -> str:
    name = path.name if path.is_file() else path.name or "scan"
    for suffix in (".pcd.bin", ".bin", ".npy"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def write_official_labels(dataset: str, train_ids: np.ndarray, out_dir: Path, stem: str) -> Path:
    """Predicted train ids -> the dataset's raw / submission ids, written in its file format."""
    from m3net.data.datasets import dataset_info
    from m3net.data.labels import load_labelmaps

    info = dataset_info(dataset)
    if info.file_format == "nuscenes":
        path = out_dir / f"{stem}_lidarseg.bin"
        (train_ids + 1).astype(np.uint8).tofile(path)  # challenge ids 1..16 (learning_map_official)
        return path
    label_map = load_labelmaps([dataset])[dataset]
    train_to_raw = np.array([label_map.raw_id_of(name) for name in label_map.class_names], dtype=np.int64)
    raw = train_to_raw[train_ids]
    if info.file_format == "waymo":
        path = out_dir / f"{stem}_segment.npy"
        np.save(path, raw.astype(np.int32))
        return path
    path = out_dir / f"{stem}.label"
    raw.astype(info.label_dtype).tofile(path)
    return path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="m3net-predict",
        description="Predict per-point labels of one scan with a trained m3net model.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    parser.add_argument("checkpoint", metavar="CKPT", help="a checkpoint file or a run folder")
    parser.add_argument("scan", metavar="SCAN_FILE", help="point-cloud file in the dataset's format")
    parser.add_argument("--dataset", required=True, help="which dataset's label space / format (e.g. semantickitti)")
    parser.add_argument("--out", default="predictions", help="output folder (default: ./predictions)")
    parser.add_argument("--tta", action="store_true", help="average eval.tta.scales x eval.tta.flips views")
    parser.add_argument("--device", default=None, help="cpu | cuda | auto (default: the run's experiment.device)")
    parser.add_argument("--bev-extent", type=float, default=50.0, help="half-size of the BEV render in metres")
    parser.add_argument("--bev-resolution", type=float, default=0.1, help="metres per BEV pixel")
    parser.add_argument("--no-png", action="store_true", help="skip the BEV render")
    parser.add_argument("--classes", default=None,
                        help="open vocabulary (text-classifier models): label the scan in these classes instead, "
                             "'road, car, person, tree' or a YAML of class -> prompts; writes <stem>_open_vocab.npy")
    parser.add_argument("--as-dataset", default=None,
                        help="with --classes, for a scan of a dataset the model was not trained on: the trained dataset "
                             "whose BatchNorm statistics read it (its voxel size and ground offset stay its own)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    from m3net.cli._errors import cli_errors

    with cli_errors("m3net-predict"):
        from m3net.data.datasets import read_scan_file
        from m3net.engine.loaded_run import load_run
        from m3net.viz import class_palette, render_bev, write_png

        run = load_run(args.checkpoint, ["eval.tta.enabled=true"] if args.tta else [], device=args.device, need_data=False)
        if args.classes is not None:
            from m3net.engine.open_vocab import predict_file_open_vocabulary
            from m3net.models.encoders import TextCacheError

            try:
                return predict_file_open_vocabulary(run, args.scan, args.dataset, args.classes, Path(args.out),
                                                    _stem(Path(args.scan)), as_dataset=args.as_dataset, png=not args.no_png,
                                                    bev=(args.bev_extent, args.bev_resolution))
            except (ValueError, TextCacheError) as exc:  # a linear-head model, a bad class list, no text encoder
                print(f"m3net-predict: error: {exc}", file=sys.stderr)
                return 2
        if args.dataset not in run.setup.names:
            print(f"m3net-predict: error: the model was trained on {run.setup.names}, not {args.dataset!r}", file=sys.stderr)
            return 2
        scan = read_scan_file(args.dataset, args.scan)
        local = run.predictor.predict_scan(scan)
        out_dir = Path(args.out)
        out_dir.mkdir(parents=True, exist_ok=True)
        stem = _stem(Path(args.scan))
        label_path = write_official_labels(args.dataset, local, out_dir, stem)
        print(f"{scan.num_points} points -> {label_path}")
        names = run.setup.class_names[args.dataset]
        counts = np.bincount(local, minlength=len(names))
        top = ", ".join(f"{names[i]} {100 * counts[i] / max(len(local), 1):.1f}%" for i in np.argsort(-counts)[:5] if counts[i])
        print(f"most frequent predicted classes: {top}")
        if not args.no_png:
            image = render_bev(scan.points, local, class_palette(names), args.bev_extent, args.bev_resolution)
            png = write_png(out_dir / f"{stem}_bev.png", image)
            print(f"bird's-eye view -> {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
