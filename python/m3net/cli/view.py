"""``m3net-view SCAN_FILE --dataset NAME``: one self-contained HTML 3-D viewer of a scan (opens offline).

Labels are read in the dataset's own formats:

- SemanticKITTI-style datasets: ``.label`` files, for ``--labels`` (ground truth) and ``--pred``
  (the submission format ``m3net-predict`` writes: the same raw ids);
- nuScenes: ``--labels`` takes a ``<token>_lidarseg.bin`` (uint8 general-class ids 0..31) or a
  ``_panoptic.npz``; ``--pred`` takes the lidarseg **submission** format, ``_lidarseg.bin`` with
  challenge ids 1..16 (0 = none), or a panoptic submission ``.npz``;
- Waymo: ``--labels`` takes a Pointcept ``segment.npy`` (raw id - 1), ``--pred`` the
  ``<stem>_segment.npy`` of raw ``Segmentation.Type`` ids that ``m3net-predict`` writes.

The page colours points by prediction, ground truth or error (with both), toggles each class,
orbits (drag), pans (shift-drag), zooms (wheel); scans above ``--max-points`` are subsampled.
``--pictures DIR`` also writes the bird's-eye-view PNGs (classes, and errors with both files).

Examples::

    m3net-view 000000.bin --dataset semantickitti --labels 000000.label
    m3net-view 000000.bin --dataset semantickitti --pred predictions/000000.label --labels 000000.label --out view.html
    m3net-view scan.pcd.bin --dataset nuscenes --pred preds/<token>_lidarseg.bin
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from m3net.cli._errors import count_arg

PROG = "m3net-view"


def _read_scan_file(dataset: str, path: str):
    from m3net.data.datasets import read_scan_file

    return read_scan_file(dataset, path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Write a self-contained HTML 3-D viewer (no network) of one scan, coloured by predicted "
                    "class, ground truth or error.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    parser.add_argument("scan", metavar="SCAN_FILE", help="point-cloud file in the dataset's format")
    parser.add_argument("--dataset", required=True, help="whose format and label space (e.g. semantickitti)")
    parser.add_argument("--pred", metavar="P", help="predicted labels (the submission format m3net-predict writes)")
    parser.add_argument("--labels", metavar="L", help="ground-truth labels in the dataset's own format")
    parser.add_argument("--out", metavar="HTML", help="output file (default: ./<scan stem>_view.html)")
    parser.add_argument("--max-points", type=count_arg(1), default=None,
                        help="subsample scans above this many points (default: 300000)")
    parser.add_argument("--title", help="page title (default: the scan file name)")
    parser.add_argument("--pictures", metavar="DIR", help="also write the bird's-eye-view PNGs into DIR")
    return parser


def run(args: argparse.Namespace) -> Path:
    from m3net.data.datasets import file_format, read_label_file
    from m3net.data.labels import load_labelmaps
    from m3net.viz import DEFAULT_MAX_POINTS, class_palette, write_scan_html
    from m3net.viz import bev_class_picture
    from m3net.viz.pictures import write_scan_pictures

    scan = _read_scan_file(args.dataset, args.scan)
    n = scan.num_points
    if args.pred or args.labels:
        class_names = list(load_labelmaps([args.dataset])[args.dataset].class_names)
        colors = class_palette(class_names, args.dataset)
    else:
        class_names, colors = [], np.zeros((0, 3), np.uint8)
    pred = read_label_file(args.dataset, args.pred, n, submission=True) if args.pred else None
    gt = read_label_file(args.dataset, args.labels, n, submission=False) if args.labels else None
    scan_path = Path(args.scan)
    stem = file_format(args.dataset).file_key(scan_path, None).stem or "scan"  # 000000.bin -> 000000
    out = Path(args.out) if args.out else Path(f"{stem}_view.html")
    title = args.title or scan_path.name
    html = write_scan_html(scan.points, pred, class_names, colors, gt=gt, path=out, title=title,
                           max_points=args.max_points or DEFAULT_MAX_POINTS)
    shown = min(n, args.max_points or DEFAULT_MAX_POINTS)
    print(f"{n:,} points ({shown:,} shown) -> {html}")
    if args.pictures and pred is not None:
        for path in write_scan_pictures(args.pictures, stem, scan.points, pred, class_names, colors, gt=gt,
                                        title=title).values():
            print(f"picture -> {path}")
    elif args.pictures and gt is not None:
        picture = bev_class_picture(scan.points, gt, class_names, colors, title=f"{title}: ground truth")
        print(f"picture -> {picture.save(Path(args.pictures) / f'{stem}_bev_labels.png')}")
    return html


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from m3net.data.scan import DataFormatError

    if args.max_points is not None and args.max_points < 1:
        print(f"{PROG}: error: --max-points must be >= 1, got {args.max_points}", file=sys.stderr)
        return 2
    from m3net.cli._errors import cli_errors

    try:
        with cli_errors(PROG):
            run(args)
    except SystemExit as stop:  # the one-line error is printed: return its status like the errors below
        return int(stop.code)
    except (DataFormatError, FileNotFoundError, KeyError, ValueError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
