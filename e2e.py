"""The driving stack on the CRISP backbone: UniAD's chain of heads in miniature.

    B_t^fused = CRISP backbone (camera branch, radar encoder, BEV encoder; no decoder)
      -> detection (heads.detect.CenterHead) -> tracking (heads.track.Tracker, through a scene in time order)
      -> per tracked agent: its BEV feature at its centre (heads.detect.bev_at), carried with its track
      -> map segmentation (heads.mapseg.MapHead) on B_t^fused
      -> motion forecasting (heads.motion.MotionHead: agent feature + BEV + the map head's probabilities)
      -> future occupancy (heads.occupancy.OccHead: agent feature + its position, one mask per tracked vehicle,
         5 frames)
      -> planning (heads.plan.PlanHead: the ego's own query, from the current ego state and the command, over
         the BEV and the agents)

UniAD trains the chain end to end with track queries; in miniature the heads are trained jointly with the
backbone on ground-truth agents (teacher forcing: the agent feature is read at each GT box centre, the agent
state is the GT box), and at inference they run on the tracker's agents. docs/differences.md lists this.
Loss (DownstreamConfig's weights, all 1 unless stated; not tuned):
    L = L_det + w_map L_map + w_motion L_motion + w_occ L_occ + w_plan L_plan
"""
from dataclasses import dataclass
from typing import Tuple

import torch
import torch.nn as nn

from crisp import CRISP, CRISPConfig
from heads.detect import CenterHead, attribute_mask, bev_at, concat_targets, decode, detection_loss, detection_targets
from heads.track import CENTERPOINT_DIST, Tracker
from heads.mapseg import MapHead, decode_map, map_loss
from heads.motion import MotionHead, agent_state, motion_loss
from heads.occupancy import OCC_FRAMES, OccHead, agent_masks, decode_occupancy, grid_pos, occ_loss
from heads.plan import PlanHead, plan_loss
from targets import MAP_CLASSES, NUSCENES_CLASSES, vehicle_labels

# matching distances (m per frame) of the detection classes that are not CenterPoint tracking classes, our
# choice: construction vehicles as trucks, the static barrier and traffic cone as a pedestrian's 1 m
EXTRA_MATCH_DIST = {"construction_vehicle": 4.0, "barrier": 1.0, "traffic_cone": 1.0}


def motion_groups(class_names):
    """UniAD's motion class groups as label tuples: "car" = the vehicle classes, "pedestrian"; the other
    classes (barrier, traffic_cone) are in neither, so UniAD's motion evaluation does not score them."""
    return {"car": vehicle_labels(class_names),
            "pedestrian": tuple(i for i, n in enumerate(class_names) if n == "pedestrian")}


# --------------------------------------------------------------------------- the detector

# CRISPConfig fields that determine backbone weights or the meaning of the BEV grid: a checkpoint
# that differs in any of them cannot initialise the detector. Input-side fields (image size, cameras,
# history, radar sweeps) may differ, as in any finetuning; load_pretrained reports them.
BACKBONE_FIELDS = ("pc_range", "bev_h", "bev_w", "dim", "heads", "layers", "n_levels", "n_heights",
                   "tsa_points", "sca_points", "rca_points", "ffn_dim", "modality", "radar_prime",
                   "temporal_gate", "rendering", "fusion", "mig_groups", "latent_bins", "ego_aware", "calibrate",
                   "radar_pfn_dim", "radar_max_points", "img_backbone", "render_layer")
INPUT_FIELDS = ("img_h", "img_w", "n_cam", "history", "n_sweeps")


class CRISPDetector(nn.Module):
    """CRISP backbone (camera branch, radar encoder, BEV encoder; no decoder) + CenterHead.
    forward(batch) -> head outputs on B_t^fused; LiDAR is never read (the batch may omit it)."""

    def __init__(self, cfg: CRISPConfig, n_classes=None, head_dim=64, class_names=NUSCENES_CLASSES):
        super().__init__()
        n_classes = len(class_names) if n_classes is None else n_classes
        if n_classes != len(class_names):
            raise ValueError(f"n_classes {n_classes} != len(class_names) {len(class_names)} ({class_names})")
        attribute_mask(class_names)                                       # fail early on an unknown class
        self.cfg, self.class_names = cfg, tuple(class_names)
        self.crisp = CRISP(cfg, with_decoder=False)
        self.head = CenterHead(cfg.dim, n_classes, head_dim)

    def forward(self, batch):
        return self.head(self.crisp.backbone(batch))

    def loss(self, batch, pred=None):
        pred = self(batch) if pred is None else pred
        t = detection_targets(batch["boxes"], batch["labels"], self.cfg.pc_range, (self.cfg.bev_h, self.cfg.bev_w),
                              self.head.n_classes, attributes=batch.get("attributes"))
        return detection_loss(pred, t)

    @torch.no_grad()
    def predict(self, batch, score_thresh=0.05, top_k=100):
        return decode(self(batch), self.cfg.pc_range, score_thresh, top_k, self.class_names)

    def load_pretrained(self, path):
        """Initialise self.crisp from a pretraining checkpoint (train.py's save_checkpoint: key "model" =
        CRISP state dict, "config" = CRISPConfig dict). Loads every key starting with CRISP.BACKBONE_PREFIXES,
        strictly: each backbone weight of the detector must be in the checkpoint with the same shape, and
        the checkpoint may hold no backbone weight the detector lacks. Decoder keys are skipped. Raises
        ValueError on a config that differs in BACKBONE_FIELDS or on any key / shape mismatch.
        Returns dict(loaded, skipped_decoder, skipped_other, loaded_keys, input_differences)."""
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
            raise ValueError(f"{path}: expected a pretraining checkpoint with keys 'model' and 'config'")
        pre = CRISPConfig.from_dict(ckpt["config"])
        diff = {f: (getattr(pre, f), getattr(self.cfg, f)) for f in BACKBONE_FIELDS
                if getattr(pre, f) != getattr(self.cfg, f)}
        if diff:
            raise ValueError(f"{path}: backbone config differs from the detector's (checkpoint vs detector): " +
                             ", ".join(f"{k}: {a!r} vs {b!r}" for k, (a, b) in diff.items()))
        state = ckpt["model"]
        back = {k: v for k, v in state.items() if k.startswith(CRISP.BACKBONE_PREFIXES)}
        own = self.crisp.state_dict()
        missing, unexpected = sorted(set(own) - set(back)), sorted(set(back) - set(own))
        bad = [k for k in own if k in back and back[k].shape != own[k].shape]
        if missing or unexpected or bad:
            raise ValueError(f"{path}: backbone weights do not match the detector: missing {missing[:5]} "
                             f"({len(missing)}), unexpected {unexpected[:5]} ({len(unexpected)}), "
                             f"shape mismatch {bad[:5]} ({len(bad)})")
        self.crisp.load_state_dict(back, strict=True)
        n_dec = sum(k.startswith("decoder.") for k in state)
        return {"loaded": len(back), "skipped_decoder": n_dec, "skipped_other": len(state) - len(back) - n_dec,
                "loaded_keys": sorted(back),
                "input_differences": {f: (getattr(pre, f), getattr(self.cfg, f)) for f in INPUT_FIELDS
                                      if getattr(pre, f) != getattr(self.cfg, f)}}


# --------------------------------------------------------------------------- the stack

@dataclass
class DownstreamConfig:
    map_hw: Tuple[int, int] = (64, 64)    # map / occupancy / collision grid over pc_range (tiny: 0.8 m cells)
    w_map: float = 1.0
    w_motion: float = 0.1                 # the motion loss is in metres (ADE of 6 s futures): scaled to ~1
    w_occ: float = 1.0
    w_plan: float = 0.5                   # masked L2 of 3 s of waypoints, metres
    score_thresh: float = 0.1             # decoded detections handed to the tracker
    # the tracker's life cycle (track.py): UniAD's birth / miss scores are 0.4 / 0.35; both lowered by 0.1 for
    # the miniature's CenterHead scores, picked on the tuning seed (docs/downstream.md)
    new_score: float = 0.3
    miss_score: float = 0.25


def occupancy_path(xy, mot):
    """Where each agent is in the occupancy frames 0 .. OCC_FRAMES - 1 (now, then every MOTION_DT): its centre
    xy (B, A, 2), then the motion head's highest-scoring mode -> (B, A, OCC_FRAMES, 2), detached (the
    occupancy loss does not train motion through it)."""
    best = mot["logits"].argmax(-1)                                                 # (B, A)
    traj = mot["traj"].detach()                                                     # (B, A, K, T, 2)
    path = traj.gather(2, best[..., None, None, None].expand(-1, -1, 1, *traj.shape[3:]))[:, :, 0]   # (B, A, T, 2)
    return torch.cat([xy[:, :, None], path[:, :, :OCC_FRAMES - 1]], 2)


def pad_agents(rows, width):
    """list of B tensors (K_b, *width) -> (B, A, *width) zero-padded, mask (B, A) bool; A = max(1, max K_b)
    (one padded agent when no sample has any, so the heads see a non-empty set)."""
    B, A = len(rows), max([1] + [len(r) for r in rows])
    ref = next((r for r in rows if len(r)), None)
    dtype = ref.dtype if ref is not None else torch.float32
    device = ref.device if ref is not None else "cpu"
    out = torch.zeros((B, A) + tuple(width), dtype=dtype, device=device)
    mask = torch.zeros(B, A, dtype=torch.bool, device=device)
    for b, r in enumerate(rows):
        if len(r):
            out[b, :len(r)] = r
            mask[b, :len(r)] = True
    return out, mask


def check_batch(batch):
    """Every float tensor of a batch finite (stacked fields (B, ...) and per-sample lists alike), else a
    ValueError naming the field and the sample: a NaN that enters the stack would surface as a head's
    "expected finite values" naming its own argument, or as a silent NaN loss term (a float map mask)."""
    def finite(x):
        if torch.is_tensor(x):
            return not x.is_floating_point() or bool(torch.isfinite(x).all())
        return all(finite(v) for v in x) if isinstance(x, (list, tuple)) else True
    for k, v in batch.items():
        rows = v if isinstance(v, (list, tuple)) or (torch.is_tensor(v) and v.dim()) else ()
        for b, r in enumerate(rows):
            if not finite(r):
                raise ValueError(f"batch {k}: sample {b}: expected finite values, got NaN or inf")


def diverged_terms(bev):
    """The loss terms of a step whose BEV is not finite: each NaN, with a graph back to the weights."""
    nan = bev.sum() * float("nan")
    return {k: nan for k in ("det", "map", "motion", "occ", "plan", "loss")}


class CRISPStack(nn.Module):
    """CRISPDetector (backbone + CenterHead) + the map, motion, occupancy and planning heads."""

    def __init__(self, cfg: CRISPConfig, class_names, dc: DownstreamConfig = DownstreamConfig()):
        super().__init__()
        self.cfg, self.dc, self.class_names = cfg, dc, tuple(class_names)
        self.vehicles = vehicle_labels(class_names)
        self.detector = CRISPDetector(cfg, class_names=class_names)
        self.map = MapHead(cfg.dim, dc.map_hw, n_classes=len(MAP_CLASSES))
        self.motion = MotionHead(cfg.dim, map_dim=len(MAP_CLASSES))
        self.occ = OccHead(cfg.dim, dc.map_hw, n_frames=OCC_FRAMES, motion_dim=self.motion.hidden)
        self.plan = PlanHead(cfg.dim)

    def load_pretrained(self, path):
        return self.detector.load_pretrained(path)

    def tracker(self):
        """A fresh track.Tracker with this stack's life-cycle scores (one per scene)."""
        dist = {**CENTERPOINT_DIST, "cyclist": CENTERPOINT_DIST["bicycle"], **EXTRA_MATCH_DIST}
        return Tracker(self.class_names, new_score=self.dc.new_score, miss_score=self.dc.miss_score,
                       match_dist={n: dist[n] for n in self.class_names})

    def run_heads(self, bev, xy, state, mask, command, ego_state, feat=None):
        """The heads after detection, on agents at xy (B, A, 2) metres with box states `state` (B, A, 8)
        (motion.agent_state), mask (B, A) bool (False: padding), command (B,) int64, ego_state (B, 5) the
        current (vx, vy, ax, ay, yaw_rate). feat (B, A, C): the agents' features; None reads them from the BEV
        at xy. -> dict(feat (B, A, C), map (B, 4, Hm, Wm) logits, motion (MotionHead's dict), occ (B, A, F, Hm,
        Wm) logits, plan (B, 6, 2))."""
        pr = self.cfg.pc_range
        feat = bev_at(bev, xy, pr) if feat is None else feat                   # (B, A, C)
        map_logits = self.map(bev)                                              # (B, 4, Hm, Wm)
        mot = self.motion(feat, state, bev, pr, mask, map_probs=torch.sigmoid(map_logits))
        occ_logits = self.occ(feat, bev, grid_pos(occupancy_path(xy, mot), pr), mot["query"])  # (B, A, F, Hm, Wm)
        way = self.plan(bev, command, ego_state, feat, mask)                    # (B, 6, 2)
        return {"feat": feat, "map": map_logits, "motion": mot, "occ": occ_logits, "plan": way}

    def target_key(self):
        """What sample_targets depends on besides the sample: the detection grid and classes, the occupancy
        grid and frames (the code's constants, as min_radius, go with the code)."""
        cfg = self.cfg
        return ("CRISPStack", tuple(cfg.pc_range), cfg.bev_h, cfg.bev_w, self.class_names, tuple(self.dc.map_hw),
                OCC_FRAMES)

    def sample_targets(self, sample):
        """The joint loss's targets that depend on one sample alone (its GT agents), a function of the sample
        and target_key(): dict(det = its detection_targets (a batch of one), occ = bool (K, OCC_FRAMES, Hm, Wm)
        each GT agent's occupancy masks, by its instance id, in the order of its boxes (pad_agents' order)).
        pools.TrainCollate builds them once per sample; loss builds them in the step otherwise."""
        cfg, boxes = self.cfg, sample["boxes"]
        att = sample.get("attributes")
        det = detection_targets([boxes], [sample["labels"]], cfg.pc_range, (cfg.bev_h, cfg.bev_w),
                                self.detector.head.n_classes, attributes=None if att is None else [att])
        occ = torch.zeros((0, OCC_FRAMES, *self.dc.map_hw), dtype=torch.bool, device=boxes.device)
        if len(boxes):                                  # rasterised in numpy: from CPU copies
            occ_boxes = [torch.as_tensor(b).cpu() for b in sample["occ_boxes"][:OCC_FRAMES]]
            occ_ids = [torch.as_tensor(i).cpu() for i in sample["occ_ids"][:OCC_FRAMES]]
            m = agent_masks(occ_boxes, occ_ids, torch.as_tensor(sample["track_ids"]).cpu(), cfg.pc_range,
                            self.dc.map_hw)                     # (K, F, Hm, Wm)
            occ = torch.as_tensor(m, device=boxes.device)
        return {"det": det, "occ": occ}

    def batch_targets(self, batch):
        """The batch's sample_targets: prebuilt (batch["targets"] when batch["target_key"] is this stack's),
        else built here from the batch's per-sample fields."""
        if batch.get("target_key") == self.target_key():
            return batch["targets"]
        fields = [k for k in ("boxes", "labels", "attributes", "track_ids", "occ_boxes", "occ_ids") if k in batch]
        return [self.sample_targets({k: batch[k][b] for k in fields}) for b in range(len(batch["boxes"]))]

    def loss(self, batch):
        """Joint loss on ground-truth agents (teacher forcing); returns the terms with "loss" the total. The
        batch is checked first (check_batch), so a non-finite BEV can only come from diverged weights: then no
        head runs (their input checks would stop the run, naming a symptom) and every term is NaN, which
        stops train.fit at its NaN guard, the one place that names the step and the last good checkpoint.
        The sample-only targets come from batch_targets (built once per sample by pools.TrainCollate)."""
        dc = self.dc
        check_batch(batch)
        bev = self.detector.crisp.backbone(batch)
        if not bool(torch.isfinite(bev).all()):
            return diverged_terms(bev)
        targets = self.batch_targets(batch)
        det = concat_targets([t["det"] for t in targets])
        out = {"det": detection_loss(self.detector.head(bev), det)["loss"]}
        boxes, mask = pad_agents(batch["boxes"], (9,))                          # (B, A, 9)
        h = self.run_heads(bev, boxes[..., :2], agent_state(boxes), mask, batch["command"], batch["ego_state"][:, -1])
        map_logits, mot, occ_logits, way = h["map"], h["motion"], h["occ"], h["plan"]
        out["map"] = map_loss(map_logits, batch["map_masks"][:, :len(MAP_CLASSES)])["loss"]
        fut, _ = pad_agents(batch["future_centres"], (mot["traj"].shape[-2], 2))
        fut_ok, _ = pad_agents(batch["future_valid"], (mot["traj"].shape[-2],))
        out["motion"] = motion_loss(mot, fut, fut_ok, mask)["loss"]
        # occupancy targets: each GT vehicle's footprint in frames 0..4, by its instance id
        labels, _ = pad_agents(batch["labels"], ())
        veh = mask & torch.isin(labels, torch.tensor(self.vehicles, device=labels.device))
        tgt = torch.zeros(occ_logits.shape, dtype=torch.bool, device=bev.device)   # (B, A, F, Hm, Wm)
        for b, t in enumerate(targets):
            tgt[b, :len(t["occ"])] = t["occ"]
        out["occ"] = occ_loss(occ_logits, tgt, veh, batch["occ_valid"][:, :OCC_FRAMES])["loss"]
        out["plan"] = plan_loss(way, batch["ego_future"], batch["ego_future_valid"])["loss"]
        out["loss"] = (out["det"] + dc.w_map * out["map"] + dc.w_motion * out["motion"] + dc.w_occ * out["occ"]
                       + dc.w_plan * out["plan"])
        return out

    @torch.no_grad()
    def infer(self, batch, tracker, cur_to_prev, dt, frame=None):
        """One frame of one scene (batch of 1, frames in time order): detect, track, then the heads on the
        tracked agents. tracker: a track.Tracker reset at the scene's start; cur_to_prev (4, 4): this frame's
        ego frame -> the previous frame's (ignored on a scene's first frame). Returns a dict of numpy-free
        CPU tensors: dets, tracks (track.Tracker.step's output), map (4, Hm, Wm) bool, traj (M, K, T, 2),
        mode_scores (M, K), occ (F, Hm, Wm) int64 instance ids (-1 empty), plan (6, 2)."""
        if len(batch["boxes"]) != 1:
            raise ValueError(f"infer: expected one sample per call (a scene frame by frame), got {len(batch['boxes'])}")
        check_batch(batch)
        pr = self.cfg.pc_range
        bev = self.detector.crisp.backbone(batch)
        dets = decode(self.detector.head(bev), pr, self.dc.score_thresh, 100, self.class_names)[0]
        feats = bev_at(bev, dets["boxes"][None, :, :2], pr)[0]                  # (N, C)
        tr = tracker.step(dets, cur_to_prev, dt, feats=feats, frame=frame)
        boxes = tr["boxes"][None]                                               # (1, M, 9)
        mask = torch.ones(boxes.shape[:2], dtype=torch.bool, device=bev.device)
        if boxes.shape[1] == 0:                                                 # no agent: one padded
            boxes, mask = torch.zeros(1, 1, 9, device=bev.device), torch.zeros(1, 1, dtype=torch.bool, device=bev.device)
        # the tracked agents' features, carried with their tracks (= the BEV feature at the current box)
        feat = tr["feats"][None] if tr["feats"] is not None and len(tr["feats"]) else bev_at(bev, boxes[..., :2], pr)
        h = self.run_heads(bev, boxes[..., :2], agent_state(boxes), mask, batch["command"], batch["ego_state"][:, -1],
                           feat=feat)
        map_logits, mot, occ_logits, way = h["map"], h["motion"], h["occ"][0], h["plan"][0]   # occ (M, F, Hm, Wm)
        M = len(tr["boxes"])
        veh = torch.isin(tr["labels"], torch.tensor(self.vehicles, device=tr["labels"].device))
        occ = decode_occupancy(occ_logits[:M][veh], tr["scores"][veh], tr["track_ids"][veh])
        return {"dets": {k: v.cpu() for k, v in dets.items()}, "tracks": {k: (v.cpu() if v is not None else None)
                for k, v in tr.items()}, "map": decode_map(map_logits)[0].cpu(), "traj": mot["traj"][0, :M].cpu(),
                "mode_scores": mot["logits"][0, :M].softmax(-1).cpu(), "occ": torch.as_tensor(occ).cpu(),
                "plan": way.cpu()}
