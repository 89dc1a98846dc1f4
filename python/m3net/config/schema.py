"""The config schema: every key ``configs/base.yaml`` declares, its type and the values it accepts.

A key's type is that of its default in base.yaml; keys whose default is ``null`` (and keys with
a narrower range, such as ``train.epochs >= 1``) have a rule in :data:`RULES`. One method,
:meth:`Schema.check_value`, judges a value -- a command-line override as it is applied, and every value of
a resolved config (files and overrides alike) in :meth:`Schema.validate` -- so a bad value gets
the same message wherever it was written::

    config key 'train.epochs' expects an integer >= 1, got 0 (int)

Keys a config adds on purpose (``+key``) are not in the schema and are not checked.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from .errors import ConfigError
from .recipes import RECIPES

__all__ = ["PER_DATASET", "RULES", "Rule", "Schema"]


@dataclass(frozen=True)
class Rule:
    """``describe``: what the key expects, in words; ``test``: whether a (non-null) value fits."""

    describe: str
    test: Callable[[Any], bool]
    nullable: bool = False

    def or_null(self, meaning: str) -> "Rule":
        return Rule(f"{self.describe}, or null ({meaning})", self.test, nullable=True)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def integer(low: int | None = None) -> Rule:
    return Rule("an integer" + (f" >= {low}" if low is not None else ""), lambda v: _is_int(v) and (low is None or v >= low))


def number(low: float | None = None, high: float | None = None, low_open: bool = False, high_open: bool = False) -> Rule:
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"{'<' if high_open else '<='} {high:g}")

    def test(v: Any) -> bool:
        if not _is_number(v):
            return False
        if low is not None and (v <= low if low_open else v < low):
            return False
        return high is None or (v < high if high_open else v <= high)

    return Rule("a number" + (f" {' and '.join(bounds)}" if bounds else ""), test)


def one_of(*choices: str) -> Rule:
    return Rule("one of " + ", ".join(choices), lambda v: isinstance(v, str) and v in choices)


def list_of(item: Rule, length: int | None = None, min_length: int = 0) -> Rule:
    if length is not None:
        describe = f"a list of {length} values, each {item.describe}"
    else:
        describe = f"a {'non-empty ' if min_length else ''}list, each item {item.describe}"

    def test(v: Any) -> bool:
        return (isinstance(v, list) and (length is None or len(v) == length) and len(v) >= min_length
                and all(item.test(x) for x in v))

    return Rule(describe, test)


def ordered_pair(item: Rule, low_above: float | None = None) -> Rule:
    pair = list_of(item, length=2)
    floor = f" and low > {low_above:g}" if low_above is not None else ""
    return Rule(f"[low, high] with low <= high{floor}, each {item.describe}",
                lambda v: pair.test(v) and v[0] <= v[1] and (low_above is None or v[0] > low_above))


STRING = Rule("a string", lambda v: isinstance(v, str))
BOOL = Rule("true or false", lambda v: isinstance(v, bool))
POSITIVE = number(0, low_open=True)
# Voxel indices are int16 (m3net.ops.voxel): below 5 mm the grid spans less than +-140 m.
VOXEL_METRES = number(0.005)
VOXEL = Rule("a number > 0 or [sx, sy, sz] numbers > 0, each at least 0.005 (metres)",
             lambda v: VOXEL_METRES.test(v) or (isinstance(v, list) and len(v) == 3 and all(VOXEL_METRES.test(x) for x in v)))
FEATURE = Rule("x, y, z, intensity or feat<k>", lambda v: isinstance(v, str) and re.fullmatch(r"[xyz]|intensity|feat\d+", v) is not None)
BOX = Rule("[x_min, y_min, z_min, x_max, y_max, z_max] with each min < max",
           lambda v: list_of(number(), length=6).test(v) and all(v[i] < v[i + 3] for i in range(3)))
DEVICE = Rule("auto, cpu, cuda or cuda:<index>", lambda v: isinstance(v, str) and re.fullmatch(r"auto|cpu|cuda(:\d+)?", v) is not None)
UNIT = number(0, 1)
FLIP = one_of("none", "x", "y", "xy")

# Per-dataset sections: a mapping {dataset: entry}, or one entry for every dataset.
PER_DATASET: dict[str, Rule] = {
    "data.roots": STRING.or_null("the synthetic benchmark"),
    "data.ratios": number(0),
    "data.voxel_size": VOXEL.or_null("the dataset's default"),
    "data.point_range": BOX.or_null("the dataset's default"),
    "data.ground_alignment.sensor_height": number().or_null("the dataset's default"),
    "panoptic.clustering.bandwidth": POSITIVE.or_null("not set"),
    "panoptic.clustering.min_points": integer(1).or_null("not set"),
}

RULES: dict[str, Rule] = {
    "plugins": list_of(STRING),
    "experiment.name": STRING.or_null("the preset name"),
    "experiment.seed": Rule("an integer >= 0 and < 2^32 (numpy's seed range)", lambda v: _is_int(v) and 0 <= v < 2**32),
    "experiment.recipe": one_of(*RECIPES).or_null("the preset's own settings"),
    "experiment.output_dir": STRING,
    "experiment.device": DEVICE,
    "experiment.num_threads": integer(1).or_null("chosen at start from the free cores"),
    "data.datasets": list_of(STRING, min_length=1),
    "data.synthetic.num_train": integer(1),
    "data.synthetic.num_val": integer(1),
    "data.synthetic.seed": integer(0),
    "data.shared_voxel_size": VOXEL.or_null("per-dataset voxel sizes"),
    "data.ground_alignment.mode": Rule("one of none, sensor_height, ransac (the 'percentile' estimator was removed: "
                                       "it misses tilted ground, 1.4 m off on a real SemanticKITTI scan)",
                                       one_of("none", "sensor_height", "ransac").test),
    "data.ground_alignment.scope": one_of("dataset", "scan"),
    "data.ground_alignment.estimate_scans": integer(1),
    "data.features": list_of(FEATURE, min_length=1),
    "data.max_points": integer(1).or_null("all points"),
    "data.num_workers": integer(0),
    "data.eval_max_scans": integer(1).or_null("all scans"),
    "cameras.input_hw": list_of(integer(1), length=2).or_null("the image encoder's input_hw"),
    "cameras.resize": one_of("stretch", "letterbox"),
    "cameras.datasets": list_of(STRING, min_length=1).or_null("every dataset with cameras"),
    "cameras.missing_images": one_of("error", "skip"),
    "cameras.min_depth": number(0),
    "feature_alignment.weights.cma": number(0),
    "feature_alignment.weights.v2p": number(0),
    "feature_alignment.level": one_of("voxel", "pair"),
    "feature_alignment.projection.channels": integer(1).or_null("the image features' channels"),
    "feature_alignment.projection.hidden": integer(1).or_null("one Linear layer"),
    "feature_alignment.domain_aware.other_datasets": one_of("mean", "zeros"),
    "feature_alignment.domain_aware.softmax_over": one_of("channels", "datasets"),
    "feature_alignment.domain_aware.output": one_of("mlp", "residual"),
    "feature_alignment.domain_aware.reduction": integer(1),
    "feature_alignment.domain_aware.hidden": integer(1).or_null("c"),
    "feature_alignment.domain_aware.feature_hw": list_of(integer(1), length=2).or_null("the encoder's size"),
    "augment.rotate_z.p": UNIT,
    "augment.rotate_z.range": ordered_pair(number()),
    "augment.scale.range": ordered_pair(number(), low_above=0),
    "augment.flip.p": UNIT,
    "augment.jitter.sigma": number(0),
    "augment.jitter.clip": number(0),
    "augment.mix3d.p": UNIT,
    "model.backbone.in_channels": integer(1),
    "model.backbone.channels": list_of(integer(1), min_length=1),
    "model.backbone.layers": list_of(integer(0), min_length=1),
    "model.backbone.stem_kernel": integer(1),
    "model.backbone.ptv3.enc_patch_size": list_of(integer(1), min_length=1),
    "model.backbone.ptv3.dec_patch_size": list_of(integer(1)),
    "model.backbone.ptv3.orders": list_of(one_of("z", "z-trans", "hilbert", "hilbert-trans"), min_length=1),
    "model.backbone.ptv3.mlp_ratio": POSITIVE,
    "model.backbone.ptv3.drop_path": number(0, 1, high_open=True),
    "model.norm.type": one_of("batchnorm", "decoupled"),
    "model.norm.eps": POSITIVE,
    "model.norm.momentum": number(0, 1, low_open=True),
    "model.head.dropout": number(0, 1, high_open=True),
    "model.head.label_space": one_of("unified", "per_dataset"),
    "model.head.text.temperature": number(0, 1, low_open=True),
    "model.head.text.projection": one_of("linear", "mlp"),
    "alignment.p2t": number(0),
    "alignment.v2t": number(0),
    "alignment.i2p": number(0),
    "alignment.label.pixel_projection": one_of("linear", "identity"),
    "loss.cross_entropy": number(0),
    "loss.lovasz": number(0),
    "loss.label_smoothing": number(0, 1, high_open=True),
    "panoptic.loss_weight": number(0),
    "panoptic.head.conv_channels": list_of(integer(1), min_length=1).or_null("[C, 64, 32]"),
    "panoptic.head.hidden_channels": integer(1),
    "optimizer.name": one_of("adamw", "sgd"),
    "optimizer.lr": POSITIVE,
    "optimizer.weight_decay": number(0),
    "optimizer.betas": list_of(number(0, 1, high_open=True), length=2),
    "scheduler.name": one_of("onecycle", "cosine", "constant"),
    "scheduler.pct_start": number(0, 1, low_open=True, high_open=True),
    "scheduler.div_factor": POSITIVE,
    "scheduler.final_div_factor": POSITIVE,
    "scheduler.warmup_iters": integer(0),
    "scheduler.min_lr_ratio": UNIT,
    "train.epochs": integer(1),
    "train.iters_per_epoch": integer(1).or_null("one pass over the training scans"),
    "train.batch_size": integer(1),
    "train.grad_clip": POSITIVE.or_null("no clipping"),
    "train.log_interval": integer(1),
    "train.checkpoint_interval": integer(1),
    "train.checkpoint_every_iters": integer(1).or_null("only at epoch ends"),
    "train.eval_interval": integer(0),
    "train.keep_checkpoints": integer(0),
    "eval.batch_size": integer(1),
    "eval.absent_classes": one_of("official", "exclude", "zero"),
    "eval.tta.scales": list_of(POSITIVE, min_length=1),
    "eval.tta.flips": list_of(FLIP, min_length=1),
    # transfer fine-tuning (m3net.engine.transfer, m3net.data.budgets)
    "model.init": STRING.or_null("random initialisation"),
    "data.label_budget": Rule("full, half, a percentage such as 10% or 1%, or a fraction in (0, 1]", lambda v: _budget_ok(v)),
    "data.label_budget_seed": integer(0),
    "transfer.bn_init": STRING,
    "transfer.head_init": one_of("by_name", "fresh"),
}


def _budget_ok(value: Any) -> bool:
    from m3net.data.budgets import budget_fraction

    try:
        budget_fraction(value)
    except ValueError:
        return False
    return True


def _type_rule(default: Any) -> Rule | None:
    if isinstance(default, bool):
        return BOOL
    if isinstance(default, int):
        return integer()
    if isinstance(default, float):
        return number()
    if isinstance(default, str):
        return STRING
    if isinstance(default, list):
        return Rule("a list", lambda v: isinstance(v, list))
    return None  # null without a rule: anything


def _fail(dotted: str, rule_text: str, value: Any) -> ConfigError:
    return ConfigError(f"config key '{dotted}' expects {rule_text}, got {value!r} ({type(value).__name__})")


class Schema:
    """The keys and defaults of ``base.yaml`` (``defaults``) with :data:`RULES` and :data:`PER_DATASET`."""

    def __init__(self, defaults: Mapping[str, Any]):
        self.defaults = defaults

    def _default(self, parts: list[str]) -> tuple[bool, Any]:
        node: Any = self.defaults
        for part in parts:
            if not isinstance(node, Mapping) or part not in node:
                return False, None
            node = node[part]
        return True, node

    def check_value(self, dotted: str, value: Any) -> None:
        """Raise ``ConfigError`` if ``value`` does not fit key ``dotted`` (a mapping: each of its keys)."""
        parent = dotted.rsplit(".", 1)[0] if "." in dotted else ""
        if dotted in PER_DATASET:
            entry = PER_DATASET[dotted]
            if isinstance(value, Mapping):
                for key, item in value.items():
                    if ":" in str(key):
                        # YAML reads a flow mapping written `{semantickitti:0.5}` as the key
                        # 'semantickitti:0.5' with no value, which would silently mean "default".
                        raise ConfigError(f"{dotted}: the dataset name {str(key)!r} holds a ':'; write "
                                          f"{{{str(key).split(':', 1)[0]}: {str(key).split(':', 1)[1]}}} "
                                          "(YAML needs a space after the colon)")
                    self.check_value(f"{dotted}.{key}", item)
                return
            rule = Rule(f"a mapping of dataset -> ({entry.describe}), or one such value for every dataset", entry.test,
                        entry.nullable)
        elif parent in PER_DATASET:
            rule = PER_DATASET[parent]
        else:
            found, default = self._default(dotted.split("."))
            rule = RULES.get(dotted)
            if rule is None:
                if not found:
                    return  # a key added on purpose with '+': not ours to judge
                if isinstance(default, Mapping):
                    if not isinstance(value, Mapping):
                        raise _fail(dotted, "a mapping (a config section)", value)
                    for key, item in value.items():
                        self.check_value(f"{dotted}.{key}", item)
                    return
                rule = _type_rule(default)
                if rule is None:
                    return
        if value is None and rule.nullable:
            return
        if value is None or not rule.test(value):
            raise _fail(dotted, rule.describe, value)

    def _missing(self, config: Mapping, defaults: Mapping, where: str) -> list[str]:
        missing = []
        for key, default in defaults.items():
            dotted = f"{where}.{key}" if where else str(key)
            if key not in config:
                missing.append(dotted)
            elif isinstance(default, Mapping) and isinstance(config[key], Mapping) and dotted not in PER_DATASET:
                missing += self._missing(config[key], default, dotted)
        return missing

    def validate(self, cfg: Mapping[str, Any]) -> None:
        """Check a resolved config: every key of the defaults present, every value valid."""
        missing = self._missing(cfg, self.defaults, "")
        if missing:
            shown = ", ".join(f"'{m}'" for m in missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
            raise ConfigError(f"config is missing key(s) {shown}: every key of configs/base.yaml must be set "
                              f"(start a config file with `_base_: base` or a preset)")
        for key, value in cfg.items():
            self.check_value(str(key), value)
        _check_consistency(cfg)


MAX_BATCH_SIZE = 65536  # scans per step: far above any machine, below sizes that overflow the sampler


def _check_consistency(cfg: Mapping[str, Any]) -> None:
    """Rules across keys, checked with the config (before any folder is made), not when the model is built."""
    data, backbone = cfg.get("data") or {}, (cfg.get("model") or {}).get("backbone") or {}
    features, in_channels = data.get("features"), backbone.get("in_channels")
    if isinstance(features, list) and _is_int(in_channels) and len(features) != in_channels:
        raise ConfigError(f"config keys 'model.backbone.in_channels' ({in_channels}) and 'data.features' ({features}, "
                          f"{len(features)} entries) disagree: the model reads one input channel per feature")
    batch = (cfg.get("train") or {}).get("batch_size")
    if _is_int(batch) and batch > MAX_BATCH_SIZE:
        raise ConfigError(f"config key 'train.batch_size' expects at most {MAX_BATCH_SIZE} scans per step, got {batch}")
    channels, layers = backbone.get("channels"), backbone.get("layers")
    if backbone.get("name") == "minkunet" and isinstance(channels, list) and isinstance(layers, list):
        if len(channels) != len(layers) or len(channels) % 2:
            raise ConfigError(f"config keys 'model.backbone.channels' ({len(channels)} entries) and "
                              f"'model.backbone.layers' ({len(layers)} entries) need the same even length for minkunet "
                              f"(encoder stages, then as many decoder stages)")
