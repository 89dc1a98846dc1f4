"""Does L_v2p alone (no L_cma) collapse? Train quickstart-df + oracle (point MLP) on the tiny synthetic
data, then measure how much class information F_vf (domain-aware output) and F^_p keep."""
import sys, json, pathlib, torch, numpy as np
from m3net.config import load_config
from m3net.engine import Trainer
# usage: python collapse.py SYNTHETIC_ROOT CMA_WEIGHT STEPS [key=value ...]  (SYNTHETIC_ROOT: a 2 + 1 scan
# synthetic folder, e.g. m3net-synth DIR --num-train 2 --num-val 1 or the --scale tiny ablation run's
# <out>/synthetic; the extra overrides come last, e.g. feature_alignment.domain_aware.output=mlp)
root, cma, steps, extra = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4:]
ov = [f"data.synthetic.root={root}", "data.synthetic.num_train=2", "data.synthetic.num_val=1", "data.num_workers=0",
      "data.eval_max_scans=1", ORACLE := "model.image_encoder.name=oracle-synthetic", "model.image_encoder.input_hw=[112, 208]",
      "model.backbone.name=point_mlp", "model.backbone.channels=[32, 32]", f"feature_alignment.weights.cma={cma}",
      "train.epochs=1", f"train.iters_per_epoch={steps}", "train.batch_size=2", "train.eval_interval=0", "train.log_interval=10",
      "experiment.progress_bar=false", "experiment.tensorboard=false", "experiment.num_threads=1",
      "experiment.output_dir=runs/oracle-collapse", "model.head.type=text", "model.head.label_space=per_dataset",
      "data.voxel_size={semantickitti: 0.3, nuscenes: 0.6, waymo: 0.3}", "data.max_points=8000"] + extra
cfg = load_config("quickstart-df", ov)
output = cfg["feature_alignment"]["domain_aware"].get("output", "mlp")
t = Trainer(cfg)
probe = []
orig = t.criterion.forward
def spy(batch, out):
    if "fused_image_maps" in out.extras and out.extras["fused_image_maps"].shape[0]:
        probe.append((out.extras["image_feature_maps"].detach(), out.extras["fused_image_maps"].detach(),
                      out.extras["pair_image_features"].detach(), out.extras["point_projection"].detach(),
                      out.extras["pixel_pairs"], out.point2voxel.detach(), batch.segment))
    return orig(batch, out)
t.criterion.forward = spy
t.train()
def spread(x):  # mean cosine of rows to their mean direction: 1 = collapsed to one vector
    x = torch.nn.functional.normalize(x.float(), dim=1); m = torch.nn.functional.normalize(x.mean(0), dim=0)
    return float((x @ m).mean())
def class_info(target, feats):  # how well a nearest-class-mean classifier on feats recovers the oracle's class
    t_ = torch.nn.functional.normalize(target.float(), dim=1); keys, lab = torch.unique(t_.round(decimals=2), dim=0, return_inverse=True)
    f = torch.nn.functional.normalize(feats.float(), dim=1)
    means = torch.stack([f[lab == k].mean(0) for k in range(len(keys))]); means = torch.nn.functional.normalize(means, dim=1)
    return float(((f @ means.t()).argmax(1) == lab).float().mean()), len(keys)
for name, rec in (("first", probe[0]), ("last", probe[-1])):
    fv, fvf, pair_fv, proj, pairs, p2v, segment = rec
    vox = p2v.index_select(0, pairs.point_index)
    acc_p, k = class_info(pair_fv, proj.index_select(0, vox))
    # the pairs' oracle features are bilinear samples (thousands of distinct "classes" above), so also
    # score F^_p at the pairs against the paired point's ground-truth class
    label = segment.index_select(0, pairs.point_index); keep = label >= 0
    f_lab = torch.nn.functional.normalize(proj.index_select(0, vox)[keep].float(), dim=1); lab = label[keep]
    classes = torch.unique(lab); means = torch.nn.functional.normalize(torch.stack([f_lab[lab == c].mean(0) for c in classes]), dim=1)
    acc_lab = float((classes[(f_lab @ means.t()).argmax(1)] == lab).float().mean())
    fvf_flat = fvf.permute(0, 2, 3, 1).reshape(-1, fvf.shape[1]); fv_flat = fv.permute(0, 2, 3, 1).reshape(-1, fv.shape[1])
    acc_f, k2 = class_info(fv_flat, fvf_flat)
    print(json.dumps({"output": output, "cma": cma, "step": name, "spread_F_vf": round(spread(fvf_flat), 4), "spread_F_v": round(spread(fv_flat), 4),
                      "spread_Fp_at_pairs": round(spread(proj.index_select(0, vox)), 4), "spread_F_v_at_pairs": round(spread(pair_fv), 4),
                      # 1 - L_cma at the pairs: does F^_p point where the image features do?
                      "cos_Fp_to_F_v_at_pairs": round(float(torch.nn.functional.cosine_similarity(
                          proj.index_select(0, vox).float(), pair_fv.float(), dim=1).mean()), 4),
                      "class_acc_of_F_vf_cells": round(acc_f, 3), "classes_cells": k2,
                      "class_acc_of_Fp_at_pairs": round(acc_p, 3), "classes_pairs": k,
                      "class_acc_of_Fp_by_point_label": round(acc_lab, 3), "point_label_classes": len(classes)}))
log = (t.run_dir / "train.log").read_text().splitlines()
print("\n".join(l[l.index("step"):][:260] for l in log if "loss=" in l))
