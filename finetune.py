"""Finetune the pretrained backbone for 3D detection (heads/detect.py's CenterPoint-style head), and evaluate it.

    python finetune.py --tiny --init out/tiny/ckpt.pt --label_fraction 0.25      # one finetuning run
    python finetune.py --tiny --label_efficiency --init out/tiny/ckpt.pt --steps 60 --warmup 10 \
        --val_scenes 48 --out_dir out/tiny_det      # scratch vs CRISP at 1/4, 1/2 and all labels, ~5 min
    python finetune.py --eval_only --init out/tiny/ckpt_detect.pt [--data nuscenes ...]   # + nuScenes submission

The camera branch, the radar encoder and the BEV backbone load from a pretraining checkpoint (--init);
the decoder is dropped, checked by name. LiDAR is never read. The flags are FinetuneConfig's (below, with
cli.RunConfig and cli.DataConfig) and CRISPConfig's; the training loop is train.fit, with its NaN guard.
"""
import os
import time
from dataclasses import asdict, dataclass, field

import torch

from checkpoint import (CHECKPOINT_FORMAT, CheckpointError, atomic_save, atomic_write_json, check_format,
                        describe_file, describe_loaded, load_checkpoint, run_main, write_json)
from cli import ABLATION_RECIPE, PAPER_RECIPE, DataConfig, RunConfig, positive, setup_run, without
from cli import parse_args as parse_flags
from crisp import CRISPConfig, param_count
from data import collate
from e2e import CRISPDetector
from heads.nuscenes_eval import evaluate_detections, nuscenes_submission
from pools import make_pool, nuscenes_source, to_device
from road_users import CLASSES
from train import fit, with_epochs


@dataclass
class DetectSetup:
    """How detection finetuning draws its labels and sets its learning rates: finetune.py's runs and ablate.py's
    rows."""
    detect_interval: int = 1         # nuScenes detection finetuning: every k-th train sample
    label_fraction: float = 1.0      # only the first round(f * train_scenes) scenes carry labels
    backbone_lr_mult: float = 1.0    # lr multiplier of a pretrained backbone (the new head gets 1)

    def check(self):
        positive("detect_interval", self.detect_interval)
        if not 0 < self.label_fraction <= 1:
            raise SystemExit(f"--label_fraction: expected 0 < f <= 1, got {self.label_fraction}")
        if not self.backbone_lr_mult >= 0:
            raise SystemExit(f"--backbone_lr_mult: expected >= 0, got {self.backbone_lr_mult}")


@dataclass
class FinetuneConfig:
    """finetune.py's flags besides CRISPConfig's."""
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    det: DetectSetup = field(default_factory=DetectSetup)
    init: str = ""                   # a pretraining checkpoint ("" = scratch); with --eval_only a ckpt_detect.pt
    eval_only: bool = False
    label_efficiency: bool = False   # scratch vs --init at 1/4, 1/2 and all labels, --steps steps each

    def check(self, cfg, over=()):
        """Refuse flags that cannot work, before anything is trained or written -> (cfg, notes)."""
        self.run.check()
        cfg, notes = self.data.check(cfg, over, rig=not self.eval_only)   # --eval_only: the checkpoint's n_cam
        self.det.check()
        if self.init and not os.path.isfile(self.init):
            raise SystemExit(f"--init {self.init}: no such file (expected a checkpoint written by train.py)")
        if self.eval_only and not self.init:
            raise SystemExit("finetune.py --eval_only needs --init CKPT (a ckpt_detect.pt written by finetune.py)")
        if self.label_efficiency and not self.init:
            raise SystemExit("--label_efficiency needs --init CKPT (a pretraining checkpoint)")
        if self.init and not self.eval_only:
            load_checkpoint(self.init, flag="--init")   # a pretraining checkpoint, else a one-line error
        return cfg, notes


# budget per preset (flags override): tiny is RunConfig's, 200 steps x batch 4 at lr 1e-3
FINETUNE_BUDGET = {"tiny": {}, "paper": without(PAPER_RECIPE, "ckpt_every"),
                   "ablation": without(ABLATION_RECIPE, "ckpt_every", "pretrain_interval")}


def parse_args(argv=None):
    """-> (preset, model flags given, FinetuneConfig): finetune.py's command line (cli.parse_args)."""
    return parse_flags(argv, FinetuneConfig, FINETUNE_BUDGET, "finetune.py", __doc__)


def without_lidar(batch):
    """The detector's inputs: LiDAR and future poses are dropped, so finetuning and evaluation provably
    never see them."""
    return {k: v for k, v in batch.items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}


def detector_collate(samples):
    return without_lidar(collate(samples))


def train_detector(cfg, run, pool, val_pool, init="", label_fraction=1.0, log=print, backbone_lr_mult=1.0,
                   name=None, class_names=CLASSES):
    """Finetune CRISPDetector for run.steps steps (run: a cli.RunConfig; --epochs > 0: epochs of the whole
    pool) with train.fit (AdamW, lr_at's warm-up + cosine schedule, the NaN guard), then evaluate on val_pool.

    label_fraction f: only the first round(f * len(pool)) scenes are labelled and used, so smaller
    fractions are subsets of larger ones; the step count is the same for every f. The model is built after
    torch.manual_seed(run.seed), so a run is deterministic and scratch / pretrained runs share the head's
    initialisation. init: a pretraining checkpoint ("" = scratch). backbone_lr_mult: lr multiplier of the
    backbone parameters (the new head always gets 1). class_names: the label set (data.CLASSES, or
    NUSCENES_CLASSES). Returns (model, result) with result = dict(task, metrics (evaluate_detections),
    label_fraction, init, labelled_scenes, steps, backbone_lr_mult, train_seconds, load)."""
    if not 0 < label_fraction <= 1:
        raise ValueError(f"label_fraction: expected 0 < f <= 1, got {label_fraction}")
    n_lab = max(1, round(label_fraction * len(pool)))                  # scenes 0 .. n_lab - 1 are labelled
    name = name or f"detect {'pretrained' if init else 'scratch'} f={label_fraction:g}"
    run = with_epochs(run, len(pool), name, log)
    torch.manual_seed(run.seed)
    model = CRISPDetector(cfg, class_names=class_names)
    load = None
    if init:
        load = model.load_pretrained(init)
        load.pop("loaded_keys")
        log(f"[{name}] loaded {load['loaded']} backbone tensors from {init}; skipped {load['skipped_decoder']} "
            f"decoder and {load['skipped_other']} other tensors"
            + (f"; input settings differ: {load['input_differences']}" if load["input_differences"] else ""))
    model.to(torch.device(run.device))
    groups = [{"params": list(model.crisp.parameters()), "lr_mult": backbone_lr_mult},
              {"params": list(model.head.parameters()), "lr_mult": 1.0}]
    opt = torch.optim.AdamW(groups, lr=run.lr, weight_decay=run.weight_decay)
    log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {run.steps} steps x batch {run.batch_size} "
        f"on {n_lab}/{len(pool)} labelled scenes, backbone lr x {backbone_lr_mult:g}")
    train_s = fit(model, opt, pool, run, name, detector_collate, loss_fn=model.loss, n_pool=n_lab, log=log)
    metrics = evaluate_detector(model, val_pool, log, batch_size=run.batch_size, class_names=class_names)
    return model, {"task": "detect", "metrics": metrics, "label_fraction": label_fraction, "init": init or None,
                   "labelled_scenes": n_lab, "steps": run.steps, "backbone_lr_mult": backbone_lr_mult,
                   "train_seconds": train_s, "load": load}


@torch.no_grad()
def predict_detections(model, val_pool, batch_size=4, score_thresh=0.05, top_k=100):
    """Decode the detector on held-out scenes (score >= score_thresh, at most top_k per scene).
    Returns (preds, gts, extras): per scene the decoded dict, the GT dict (boxes, labels and the
    evaluation fields the samples carry) and dict(sample_token, ego_to_global) where the samples have them."""
    model.eval()
    device = next(model.parameters()).device
    preds, gts, extras = [], [], []
    for s in range(0, len(val_pool), batch_size):
        batch = without_lidar(collate([val_pool[i] for i in range(s, min(s + batch_size, len(val_pool)))]))
        preds += [{k: v.cpu() for k, v in p.items()} for p in model.predict(to_device(batch, device), score_thresh, top_k)]
        for b in range(len(batch["boxes"])):
            gts.append({k: batch[k][b] for k in ("boxes", "labels", "attributes", "num_pts", "velocity_valid",
                                                 "bike_racks") if k in batch})
            extras.append({k: batch[k][b] for k in ("sample_token", "ego_to_global") if k in batch})
    model.train()
    return preds, gts, extras


def evaluate_detector(model, val_pool, log=print, batch_size=4, score_thresh=0.05, top_k=100,
                      class_names=CLASSES):
    """predict_detections on held-out scenes, scored by detect.evaluate_detections (the official nuScenes
    metrics); logs a summary line and returns the metrics dict."""
    t0 = time.time()
    preds, gts, _ = predict_detections(model, val_pool, batch_size, score_thresh, top_k)
    m = evaluate_detections(preds, gts, class_names=class_names)
    log(f"evaluated detection on {len(val_pool)} held-out scenes in {time.time() - t0:.1f} s: mAP {m['mAP']:.4f} "
        f"mATE {m['mATE']:.3f} mASE {m['mASE']:.3f} mAOE {m['mAOE']:.3f} mAVE {m['mAVE']:.3f} (zero velocity: "
        f"{m['mAVE_zero']:.3f}) mAAE {m['mAAE']:.3f} NDS {m['NDS']:.4f} "
        f"(without attributes {m['NDS_without_attr']:.4f})")
    return m


def label_efficiency(cfg, run, pool, val_pool, ckpt, log=print, fractions=(0.25, 0.5, 1.0), backbone_lr_mult=1.0,
                     class_names=CLASSES):
    """Scratch vs CRISP-pretrained initialisation at each label fraction, run.steps steps each (same seed,
    same batches, same head initialisation). backbone_lr_mult applies to the pretrained runs only (a
    randomly initialised backbone has nothing to preserve; scratch always uses 1). Prints the table and
    returns dict(task, init, steps, backbone_lr_mult, fractions, rows {f: {scratch: ..., pretrained: ...}})."""
    rows = {}
    for f in fractions:
        rows[f] = {}
        for init_name, init, mult in (("scratch", "", 1.0), ("pretrained", ckpt, backbone_lr_mult)):
            _, r = train_detector(cfg, run, pool, val_pool, init, f, log, mult, class_names=class_names)
            m = r["metrics"]
            rows[f][init_name] = {k: m[k] for k in ("mAP", "mATE", "mASE", "mAOE", "mAVE", "mAVE_zero", "mAAE", "NDS")}
            rows[f][init_name]["labelled_scenes"] = r["labelled_scenes"]
    head = (f"{'labels':>14s} | {'scratch mAP':>11s} {'mAVE':>6s} {'0-vel':>6s} {'NDS':>6s} | {'CRISP mAP':>11s} "
            f"{'mAVE':>6s} {'0-vel':>6s} {'NDS':>6s}")
    log(f"Label efficiency: {run.steps} finetuning steps x batch {run.batch_size} each, {len(val_pool)} held-out "
        f"scenes; CRISP = init from {ckpt}, backbone lr x {backbone_lr_mult:g}; 0-vel = the mAVE of the same "
        f"matched boxes with zero predicted velocity")
    log(head)
    log("-" * len(head))
    for f, r in rows.items():
        s, p = r["scratch"], r["pretrained"]
        log(f"{f:>5g} ({s['labelled_scenes']:3d} sc) | {s['mAP']:11.4f} {s['mAVE']:6.3f} {s['mAVE_zero']:6.3f} "
            f"{s['NDS']:6.4f} | {p['mAP']:11.4f} {p['mAVE']:6.3f} {p['mAVE_zero']:6.3f} {p['NDS']:6.4f}")
    return {"task": "detect_label_efficiency", "init": ckpt, "steps": run.steps, "backbone_lr_mult": backbone_lr_mult,
            "fractions": list(fractions), "rows": {str(f): r for f, r in rows.items()}}


def class_names_for(data):
    """The label set of a run's data (a cli.DataConfig): the synthetic world's CLASSES, or the nuScenes classes."""
    if data.data == "nuscenes":
        from targets import NUSCENES_CLASSES
        return NUSCENES_CLASSES
    return CLASSES


def main(argv=None):
    """Finetune CRISPDetector from scratch or from --init, evaluate on the held-out scenes, write
    ckpt_detect.pt and results.json; --label_efficiency runs the scratch-vs-pretrained table instead."""
    t_start = time.time()
    preset, over, tc = parse_args(argv)
    cfg, log = setup_run(preset, over, tc, "finetune.py")
    names = class_names_for(tc.data)
    if tc.eval_only:
        return eval_detector_only(tc, names, log, t_start)
    pool = make_pool(cfg, tc.run.seed, tc.data.train_scenes, log, tc, "train", interval=tc.det.detect_interval)
    val_pool = make_pool(cfg, tc.data.val_seed, tc.data.val_scenes, log, tc, "val")
    if tc.label_efficiency:
        out = label_efficiency(cfg, tc.run, pool, val_pool, tc.init, log, backbone_lr_mult=tc.det.backbone_lr_mult,
                               class_names=names)
    else:
        model, out = train_detector(cfg, tc.run, pool, val_pool, tc.init, tc.det.label_fraction, log,
                                    tc.det.backbone_lr_mult, class_names=names)
        path = os.path.join(tc.run.out_dir, "ckpt_detect.pt")
        atomic_save({"model": model.state_dict(), "config": cfg.to_dict(), "train_config": asdict(tc),
                     "task": "detect", "class_names": list(names), "format": CHECKPOINT_FORMAT}, path)
        log(f"detector -> {path}")
    out.update(config=cfg.to_dict(), train_config=asdict(tc), val_seed=tc.data.val_seed, val_scenes=len(val_pool))
    write_json(out, os.path.join(tc.run.out_dir, "results.json"), log, t_start)


def load_detector(path, class_names=CLASSES):
    """A ckpt_detect.pt written by finetune.py -> CRISPDetector (its class_names, else `class_names`);
    CheckpointError naming the file otherwise."""
    expected = "finetune.py --eval_only expects a detector checkpoint (ckpt_detect.pt written by finetune.py)"
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:                                    # torch raises EOFError, KeyError, RuntimeError, ...
        raise CheckpointError(f"--init {path}: {describe_file(path)}; {expected}") from None
    if not isinstance(ckpt, dict) or ckpt.get("task") != "detect":
        what = describe_loaded(ckpt) or "a pretraining checkpoint"
        raise CheckpointError(f"--init {path}: {what}; {expected}")
    if check_format(ckpt):
        raise CheckpointError(f"--init {path}: {check_format(ckpt)}")
    model = CRISPDetector(CRISPConfig.from_dict(ckpt["config"]), class_names=tuple(ckpt.get("class_names", class_names)))
    model.load_state_dict(ckpt["model"])
    return model


def eval_detector_only(tc, names, log, t_start):
    """--eval_only --init ckpt_detect.pt: score the detector on the held-out scenes; with --data nuscenes
    also write nuscenes_submission.json (global frame, keyed by sample token), which the official devkit
    scores as it is. Its DetectionEval needs the submission's sample tokens to be exactly the split's, so
    nuScenes is read with every keyframe of the val split as a sample (nuscenes_pool's every_keyframe:
    history padded at a scene start; the detector reads no future frame); --val_scenes below the split's
    sample count keeps that many, evenly spaced, and the log line says the devkit will refuse the file."""
    model = load_detector(tc.init, names).to(torch.device(tc.run.device))
    cfg, names = model.cfg, model.class_names
    if tc.data.data == "nuscenes":
        from nuscenes_splits import nuscenes_pool
        val_pool = nuscenes_pool(cfg, nuscenes_source(tc.data), "val", tc.data.val_scenes, log, every_keyframe=True)
    else:
        val_pool = make_pool(cfg, tc.data.val_seed, tc.data.val_scenes, log, tc, "val")
    t0 = time.time()
    preds, gts, extras = predict_detections(model, val_pool, tc.run.batch_size)
    metrics = evaluate_detections(preds, gts, class_names=names)
    log(f"evaluated detection on {len(val_pool)} held-out scenes in {time.time() - t0:.1f} s: mAP {metrics['mAP']:.4f} "
        f"NDS {metrics['NDS']:.4f} mATE {metrics['mATE']:.3f} mASE {metrics['mASE']:.3f} mAOE {metrics['mAOE']:.3f} "
        f"mAVE {metrics['mAVE']:.3f} (zero velocity: {metrics['mAVE_zero']:.3f}) mAAE {metrics['mAAE']:.3f}")
    out = {"task": "detect_eval", "init": tc.init, "metrics": metrics, "config": cfg.to_dict(),
           "train_config": asdict(tc), "val_scenes": len(val_pool)}
    if tc.data.data == "nuscenes":
        meta = {"use_camera": True, "use_lidar": False, "use_radar": bool(cfg.use_radar), "use_map": False,
                "use_external": False}
        sub = nuscenes_submission(preds, [e["sample_token"] for e in extras], [e["ego_to_global"] for e in extras],
                                  names, meta)
        path = os.path.join(tc.run.out_dir, "nuscenes_submission.json")
        atomic_write_json(sub, path, indent=None)
        split, missing = val_pool.split_sample_tokens, len(val_pool.split_sample_tokens - set(sub["results"]))
        out.update(submission=path, submission_covers_split=not missing)
        if missing:
            log(f"nuScenes submission ({len(sub['results'])} of the {len(split)} samples of the {tc.data.version} val "
                f"split) -> {path}; NOT every sample of the split, so the devkit's DetectionEval refuses it "
                f"(--val_scenes {len(split)} holds them all)")
        else:
            log(f"nuScenes submission ({len(sub['results'])} samples: every sample of the {tc.data.version} val split, "
                f"as the devkit's DetectionEval requires) -> {path}")
    write_json(out, os.path.join(tc.run.out_dir, "results.json"), log, t_start)


if __name__ == "__main__":
    run_main(main, "finetune.py")
