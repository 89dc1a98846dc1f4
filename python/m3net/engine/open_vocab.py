"""Open-vocabulary prediction: label scans in a class list the model was never trained on.

A model with the text classifier (``model.head.type: text``) scores points against text
embeddings; swapping them for the embeddings of other class names (same text encoder, templates
and cache as training) gives a classifier over those names, with no retraining::

    ov = OpenVocabularyPredictor.from_run(run, "road, car, person, tree")   # or a YAML class -> prompts
    ids = ov.predict_scan(scan)           # [N] int64 index into ov.class_names

Every point may take any of the given classes (there is no dataset mask over a free class list).
A scan of one of the run's datasets goes through that dataset's trained pipeline. A scan of a
dataset the model was not trained on keeps its own geometry -- its voxel size (the run's
``data.voxel_size`` entry, else :class:`~m3net.data.datasets.DatasetInfo`'s) and the run's ground
alignment applied with its own sensor height (or estimated on the scan itself for ``ransac``) --
and borrows the per-dataset parts of the model (decoupled BatchNorm statistics) from the trained
dataset named by ``as_dataset``.

This is a best-effort extrapolation, not a trained classifier: names close to a trained class's
prompts inherit its quality; names the text encoder places between trained classes, or classes
the training taxonomies merged or split differently, are guesses (README "Open-vocabulary
prediction" has the measured zero-shot numbers on the synthetic hold-out).
"""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence, Union

import numpy as np
import torch
from torch import nn

from m3net.data.collate import collate_samples

from .inference import Predictor, predict_points

if TYPE_CHECKING:  # pragma: no cover
    from m3net.data.scan import Scan

    from .loaded_run import LoadedRun

__all__ = ["OpenVocabularyPredictor", "open_vocabulary_model", "predict_file_open_vocabulary"]


NOT_A_TEXT_HEAD = ("open-vocabulary prediction (--classes) needs a model trained with the text classifier "
                   "(model.head.type: text, e.g. the quickstart-dl, m3net-dl or zeroshot-dl presets); this model has "
                   "a fixed-class (linear) classifier")


def _text_head(model: nn.Module):
    """The model's text classifier head; a linear-head model is refused (before any text is embedded)."""
    from m3net.models.text_head import TextClassifierHead

    head = getattr(model, "head", None)
    if not isinstance(head, TextClassifierHead):
        raise ValueError(NOT_A_TEXT_HEAD)
    return head


def open_vocabulary_model(model: nn.Module, class_embeddings: torch.Tensor) -> nn.Module:
    """A copy of ``model`` whose text classifier scores ``class_embeddings`` [Q', D], every class allowed.

    The original model is left untouched (its classes, masks and weights).
    """
    head = _text_head(model)
    embeddings = torch.as_tensor(class_embeddings, dtype=torch.float32)
    if embeddings.dim() != 2 or embeddings.shape[0] == 0:
        raise ValueError(f"class embeddings must be [Q, D] with Q >= 1, got {tuple(embeddings.shape)}")
    # A shallow copy sharing the backbone (no second copy of its weights): only the head (small) is
    # copied and swapped, the class masks replaced, and the auxiliary heads dropped (prediction
    # needs the logits only; pixel heads would run the image encoder for nothing).
    swapped = copy.copy(model)
    swapped._parameters = dict(model._parameters)
    swapped._buffers = dict(model._buffers)
    swapped._modules = dict(model._modules)
    swapped._modules["head"] = copy.deepcopy(head)
    swapped._modules["aux_heads"] = nn.ModuleDict()
    swapped.head.set_class_embeddings(embeddings)
    num_domains = int(model.class_masks.shape[0])
    swapped._buffers["class_masks"] = torch.ones(num_domains, int(embeddings.shape[0]), dtype=torch.bool,
                                                 device=model.class_masks.device)
    swapped.num_classes = int(embeddings.shape[0])
    return swapped


class OpenVocabularyPredictor:
    """Per-point classes over a free class list, through a run's trained pipeline (module docstring).

    Args:
        predictor: the run's :class:`~m3net.engine.inference.Predictor` (model, data setup, device, TTA).
        class_names: the Q' class names.
        class_embeddings: ``[Q', D]`` text embeddings with the run's text encoder.
    """

    def __init__(self, predictor: Predictor, class_names: Sequence[str], class_embeddings: torch.Tensor,
                 cfg: Mapping[str, Any] | None = None):
        if len(class_names) != int(class_embeddings.shape[0]):
            raise ValueError(f"{len(class_names)} class names for {int(class_embeddings.shape[0])} embeddings")
        self.base = predictor
        self.cfg = cfg or {"data": {}}  # the run's config: held-out scans use its data.* settings
        self.class_names = [str(n) for n in class_names]
        self.model = open_vocabulary_model(predictor.model, class_embeddings.to(predictor.device))

    @classmethod
    def from_run(cls, run: "LoadedRun", classes: Union[str, Path, Sequence, Mapping], log: Any = print) -> "OpenVocabularyPredictor":
        """``classes``: ``"road, car, person"``, a YAML file of class -> prompts, or the parsed structures."""
        from m3net.models.encoders import open_vocabulary_embeddings

        _text_head(run.predictor.model)  # before loading a text encoder for nothing
        embedded = open_vocabulary_embeddings(run.cfg.model.text_encoder, classes, log=log)
        return cls(run.predictor, embedded.names, embedded.embeddings, cfg=run.cfg)

    def _domain_scan(self, scan: "Scan", as_dataset: str | None) -> "Scan":
        """``scan`` itself if the model knows its dataset; else checks ``as_dataset`` (see :meth:`sample_from_scan`)."""
        names = self.base.setup.names
        if scan.dataset in names:
            return scan
        if as_dataset is None:
            raise ValueError(f"the model was trained on {names}, not {scan.dataset!r} (pass as_dataset / --as-dataset: "
                             "the trained dataset whose BatchNorm statistics read it)")
        if as_dataset not in names:
            raise ValueError(f"as_dataset must be one of the model's datasets {names}, got {as_dataset!r}")
        return scan

    def sample_from_scan(self, scan: "Scan", as_dataset: str | None = None) -> dict:
        """The model-ready sample: the run's eval pipeline, or the held-out geometry (module docstring),
        both made by the one sample path (``JointDataset.sample_from_scan`` + ``finalize``)."""
        scan = self._domain_scan(scan, as_dataset)
        if scan.dataset in self.base.setup.names:
            return self.base.sample_from_scan(scan)
        from m3net.data.sampler import JointDataset

        # The held-out dataset takes as_dataset's slot: its samples carry that domain index, so the
        # decoupled BatchNorm reads them with as_dataset's statistics.
        domain = self.base.setup.names.index(as_dataset)
        domains = list(self.base.samples.domains)
        domains[domain] = self.base.setup.held_out_domain(self.cfg["data"], scan.dataset)
        samples = JointDataset(domains, self.base.samples.feature_keys)
        unlabelled = dataclasses.replace(scan, semantic=None, instance=None)
        return samples.finalize(samples.sample_from_scan(domain, unlabelled, np.random.default_rng(0)))

    @torch.no_grad()
    def predict_probs(self, scans: Sequence["Scan"], as_dataset: str | None = None) -> list[torch.Tensor]:
        """``[N_i, Q']`` float32 class probabilities (TTA-averaged) of every point of every scan (on the device)."""
        samples = [self.sample_from_scan(scan, as_dataset) for scan in scans]
        batch = collate_samples(samples).to(self.base.device)
        with self.base.evaluating(self.model):  # shares the run model's backbone: both modes come back after
            probs = predict_points(self.model, batch, self.base.views, self.base.samples.xyz_columns, self.base.autocast)
        offsets = batch.offsets.tolist()
        return [probs[a:b] for a, b in zip(offsets[:-1], offsets[1:])]

    def predict_scans(self, scans: Sequence["Scan"], as_dataset: str | None = None) -> list[np.ndarray]:
        """``[N_i]`` int64 index into :attr:`class_names` for every point of every scan."""
        return [p.argmax(dim=1).cpu().numpy() for p in self.predict_probs(scans, as_dataset)]

    def predict_scan(self, scan: "Scan", as_dataset: str | None = None) -> np.ndarray:
        return self.predict_scans([scan], as_dataset)[0]


def predict_file_open_vocabulary(run: "LoadedRun", scan_file: Union[str, Path], dataset: str,
                                 classes: Union[str, Path, Sequence, Mapping], out_dir: Path, stem: str,
                                 as_dataset: str | None = None, png: bool = True,
                                 bev: tuple[float, float] = (50.0, 0.1), log: Any = print) -> int:
    """``m3net-predict ... --classes``: read ``scan_file`` (``dataset``'s format), label it in ``classes``.

    Writes ``<stem>_open_vocab.npy`` (int32 class index per point), ``<stem>_open_vocab_classes.txt``
    (the class names, one per line, in index order) and, with ``png``, ``<stem>_open_vocab_bev.png``.
    Returns the exit status (0).
    """
    from m3net.data.datasets import read_scan_file
    from m3net.viz import class_palette
    from m3net.viz.bev import bev_class_picture

    ov = OpenVocabularyPredictor.from_run(run, classes, log=log)
    scan = read_scan_file(dataset, str(scan_file))
    ids = ov.predict_scan(scan, as_dataset=as_dataset)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{stem}_open_vocab.npy"
    np.save(path, ids.astype(np.int32))
    (out_dir / f"{stem}_open_vocab_classes.txt").write_text("".join(f"{n}\n" for n in ov.class_names), encoding="utf-8")
    log(f"{scan.num_points} points -> {path} (open vocabulary: {len(ov.class_names)} classes, "
        f"index order in {stem}_open_vocab_classes.txt)")
    counts = np.bincount(ids, minlength=len(ov.class_names))
    top = ", ".join(f"{ov.class_names[i]} {100 * counts[i] / max(len(ids), 1):.1f}%" for i in np.argsort(-counts)[:5] if counts[i])
    log(f"most frequent predicted classes: {top}")
    if png:
        picture = bev_class_picture(scan.points, ids, ov.class_names, class_palette(ov.class_names), bev[0], bev[1],
                                    f"{Path(scan_file).name}: open vocabulary, {len(ov.class_names)} classes")
        log(f"bird's-eye view -> {picture.save(out_dir / f'{stem}_open_vocab_bev.png')}")
    box = run.setup.point_ranges.get(as_dataset or dataset)
    if box is not None:
        low, high = np.asarray(box[:3]), np.asarray(box[3:])
        outside = int((~((scan.points >= low) & (scan.points <= high)).all(axis=1)).sum())
        if outside:
            log(f"note: {outside} of {scan.num_points} points ({100 * outside / scan.num_points:.1f}%) lie outside "
                f"the training clip box {list(box)}; they are labelled too, by a model that never saw points there")
    return 0
