"""Training recipes: the M3Net paper's settings vs the public release's, as named config overrides.

The presets (``m3net-data``, ``naive-joint``, ``single-*`` ...) follow the public release
(youquanl/M3Net) where it differs from the paper. A recipe is a named list of ``key=value``
overrides applied on top of any preset, before the user's own overrides::

    m3net-train --config m3net-data --recipe paper
    load_config("m3net-data", recipe_overrides("paper") + ["train.epochs=10"])

| key | ``release`` (preset defaults) | ``paper`` (Sec. 4 / appendix) |
|---|---|---|
| scheduler | OneCycle (pct_start 0.04, cosine anneal) | cosine |
| rotation about z | U(-pi, pi) with p = 0.5 | U(0, 2 pi), always (p = 1) |
| Mix3D | off | on (p = 0.5: the paper gives no probability; base.yaml's default) |
| MinkUNet decoder / stem | 256, 128, 96, 96, stem kernel 5 | 256, 128, 64, 64, kernel 3 |
| L_cma (feature alignment) | weight 1 | off (eq. overall-loss has L_v2p, not L_cma) |
| test-time augmentation | off | on (eval.tta: scales x flips) |

``experiment.recipe`` records the recipe's name in the run's config and ``metrics.json``, so every
table made from a run can say which recipe ran (null: the preset's own settings).

Everything else (AdamW 0.002 / 0.005, 50 epochs, flips, scale [0.9, 1.1], jitter) is shared.
Neither recipe sets ``feature_alignment.domain_aware.output``: the presets' ``mlp`` (the paper's
eq. fea-forward2) stays under both; ``feature_alignment.domain_aware.output=residual`` (F_vf = F_v +
MLP, see m3net.models.domain_aware) is an option on top of either.
"""
from __future__ import annotations

__all__ = ["RECIPES", "recipe_overrides"]

RECIPES: dict[str, dict[str, object]] = {
    "release": {
        "scheduler.name": "onecycle",
        "augment.rotate_z.p": 0.5,
        "augment.mix3d.enabled": False,
        "model.backbone.channels": [32, 64, 128, 256, 256, 128, 96, 96],
        "model.backbone.stem_kernel": 5,
        "feature_alignment.weights.cma": 1.0,
        "eval.tta.enabled": False,
    },
    "paper": {
        "scheduler.name": "cosine",
        "augment.rotate_z.p": 1.0,
        "augment.mix3d.enabled": True,
        "model.backbone.channels": [32, 64, 128, 256, 256, 128, 64, 64],
        "model.backbone.stem_kernel": 3,
        # The paper's objective (eq. overall-loss) is L_v2p + L_label + L_ce + L_lovasz + L_l1: no L_cma.
        "feature_alignment.weights.cma": 0.0,
        "eval.tta.enabled": True,
    },
}


def _yaml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    return str(value)


def recipe_overrides(name: str | None) -> list[str]:
    """The ``key=value`` overrides of recipe ``name`` (``[]`` for None); ``ValueError`` naming the known ones."""
    if name is None:
        return []
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; known recipes: {', '.join(RECIPES)}")
    return [f"{key}={_yaml_value(value)}" for key, value in RECIPES[name].items()] + [f"experiment.recipe={name}"]
