"""CRISP: camera-radar spatiotemporal BEV backbone pretrained by forecasting future LiDAR.

    images ---> image encoder ---------------------------.
    radar  ---> RadarEncoder (Eq. 3-4) --> F_rad --------+--> BEVEncoder x L (Eq. 1, 2, 5-15) --> B_t^fused
    B_{t-1}^fused --> ego_align (Eq. 2) --> B_{t-1}^ego -'                                         |
                                                  FutureDecoder (Eq. 16-17) <----------------------'
                                                        |--> occupancy logits, tau = 0..T --> losses (Eq. 18)

`CRISPConfig` holds every knob; `CRISPConfig.preset(name)` gives `tiny` (CPU quick start), `paper`
(the paper's main configuration) and `ablation` (the BEVFormer-small-like ablation setting).
Count the parameters of a preset with `python crisp.py --preset paper`.
"""
import argparse
from dataclasses import asdict, dataclass, field, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from backbone import ResNetFPN, TinyImageEncoder
from bev import BEVEncoder, ego_align
from bev_fast import use_fast
from decoder import FutureDecoder
from losses import DENSE_LOSSES, occupancy_to_points, pretrain_loss, pretrain_targets, thin_points
from radar import RadarEncoder

IMG_MEAN, IMG_STD = 0.5, 0.25   # the synthetic images are normalised as (rgb - 0.5) / 0.25


@dataclass
class CRISPConfig:
    # grid (see bev.py for the convention)
    pc_range: list = field(default_factory=lambda: [-25.6, -25.6, -2.0, 25.6, 25.6, 4.0])
    bev_h: int = 32
    bev_w: int = 32
    # BEV backbone
    dim: int = 64
    heads: int = 8
    layers: int = 2
    n_levels: int = 2                # image feature levels fed to SCA
    n_heights: int = 4               # pillar reference heights in SCA
    tsa_points: int = 4
    sca_points: int = 8              # 2 per pillar height, as BEVFormer
    rca_points: int = 4
    ffn_dim: int = 128
    dropout: float = 0.1
    # which model: the switches are the rows of the paper's ablation tables
    modality: str = "camera_radar"   # "camera_radar" | "camera" (no radar anywhere)
    radar_prime: bool = True         # Eq. (5)-(6)
    temporal_gate: bool = True       # Eq. (8)-(9); off = fixed average of Eq. (2)
    rendering: str = "multimodal"    # "multimodal" (MIG, Eq. 11-14) | "latent" (ViDAR)
    fusion: str = "innovation"       # "innovation" | "scalar" | "full"
    mig_groups: int = 8
    latent_bins: int = 16            # Z of ViDAR's latent rendering; must divide 16 and dim
    # encoder layer of ViDAR's latent rendering (rendering="latent"), at ViDAR's depth relative to the
    # encoder: ViDAR renders after layer 2 of 6 (latent_render_layer_idx = (2,)), half the layers before
    # it and half after, reading the cameras again. Paper preset (6 layers): 2; ablation (3): 1, one
    # camera-reading layer after it; tiny (2): 0, one layer before and one after
    render_layer: int = 0
    ego_aware: bool = True           # Eq. (3)
    calibrate: bool = True           # Eq. (4)
    radar_pfn_dim: int = 32
    radar_max_points: int = 10
    radar_pillar: float = 0.0        # radar pillar size in m (x and y); 0 = one pillar per BEV cell
    # image encoder
    img_backbone: str = "tiny"       # "tiny" | "resnet50" | "resnet101"
    img_style: str = "pytorch"       # ResNet: "pytorch" (stride on the 3x3) | "caffe" (on the first 1x1; FCOS3D)
    img_dcn: bool = False            # ResNet: DCNv2 in the 3x3 convs of stages 3 and 4 (mmdet stage_with_dcn)
    img_out_indices: list = field(default_factory=lambda: [1, 2, 3])   # ResNet stages into the FPN (C2..C5 = 0..3)
    img_h: int = 48
    img_w: int = 96
    n_cam: int = 4
    # decoder and loss
    occ_bins: int = 8                # Z of Eq. (17)
    dec_layers: int = 1
    dec_points: int = 4
    w_tau: list = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0])    # tau = 0..n_future
    lambda_dense: float = 1.0
    dense_loss: str = "vidar"        # L_dense: "vidar" (ViDAR's dense voxel loss: Gumbel-max depths on rays to every
                                     # 4th voxel, Chamfer to the LiDAR points) | "bce" (per-voxel BCE on ray-traversal
                                     # occupancy targets, our alternative)
    target_thin: float = 1.0         # training targets thinned to one LiDAR point per 1 m voxel (ViDAR)
    # data / schedule (shared with the data loader)
    history: int = 1                 # history frames (0.5 s apart); 0 = single frame
    n_future: int = 3                # supervised future frames
    n_future_eval: int = 6           # rolled out at evaluation (0.5 s ... 3.0 s)
    n_sweeps: int = 3                # radar sweeps aggregated per frame
    radar_doppler: str = "compensated"  # radar velocity fields fed to the encoder: "compensated" (vx_comp,
                                     # vy_comp, the usual choice) | "raw" (vx, vy, relative to the moving
                                     # sensor: only the ego state c_t of Eq. (3) can explain them)
    history_grad: bool = False       # BEVFormer/ViDAR: history frames run without gradient
    grad_checkpoint: bool = False    # activation checkpointing (BEVFormer's with_cp) of the image backbone
                                     # blocks, the encoder layers and the decoder layers: recompute in
                                     # backward, same gradients

    def __post_init__(self):
        checks = {"modality": ("camera_radar", "camera"), "rendering": ("multimodal", "latent"),
                  "fusion": ("innovation", "scalar", "full"), "img_backbone": ("tiny", "resnet50", "resnet101"),
                  "img_style": ("pytorch", "caffe"), "radar_doppler": ("compensated", "raw"),
                  "dense_loss": DENSE_LOSSES}
        for name, allowed in checks.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        if len(self.w_tau) != self.n_future + 1:
            raise ValueError(f"w_tau: expected n_future + 1 = {self.n_future + 1} weights (tau = 0..n_future), "
                             f"got {len(self.w_tau)}")
        if self.rendering == "latent" and not 0 <= self.render_layer < self.layers:
            raise ValueError(f"render_layer: expected an encoder layer index in [0, layers = {self.layers}), "
                             f"got {self.render_layer}")
        if len(self.pc_range) != 6:
            raise ValueError(f"pc_range: expected [x_min, y_min, z_min, x_max, y_max, z_max], got {self.pc_range}")
        self.img_out_indices = [int(i) for i in self.img_out_indices]     # the CLI parses lists as floats
        self.radar_hw                                                        # validates radar_pillar

    @property
    def bev_hw(self):
        """(H, W) of the BEV grid over pc_range, from the flags bev_h, bev_w: the one name the model uses."""
        return (self.bev_h, self.bev_w)

    @property
    def radar_hw(self):
        """(H_r, W_r) of the radar pillar grid over pc_range: the BEV grid when radar_pillar = 0, else
        span / radar_pillar, which must be a whole number of pillars in x and y."""
        if not self.radar_pillar:
            return self.bev_hw
        x_min, y_min, _, x_max, y_max, _ = self.pc_range
        n = [(y_max - y_min) / self.radar_pillar, (x_max - x_min) / self.radar_pillar]
        if self.radar_pillar < 0 or any(abs(v - round(v)) > 1e-6 or round(v) < 1 for v in n):
            raise ValueError(f"radar_pillar: expected a positive size dividing the pc_range spans "
                             f"{y_max - y_min:g} x {x_max - x_min:g} m, got {self.radar_pillar}")
        return (int(round(n[0])), int(round(n[1])))

    @property
    def use_radar(self):
        return self.modality == "camera_radar"

    @staticmethod
    def preset(name, **overrides):
        """`tiny`, `paper` or `ablation`, then any field overrides."""
        if name not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
        return replace(CRISPConfig(**PRESETS[name]), **overrides)

    def to_dict(self):
        return asdict(self)

    @staticmethod
    def from_dict(d):
        known = {f.name for f in fields(CRISPConfig)}
        return CRISPConfig(**{k: v for k, v in d.items() if k in known})


# the paper's main configuration; the image backbone is FCOS3D's R101-DCN (caffe style, DCNv2 in stages 3-4)
# + FPN over C3-C5 with one extra level, as BEVFormer-base; radar pillars 0.512 m (= the 200 x 200 BEV cell)
PAPER = dict(pc_range=[-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], bev_h=200, bev_w=200, dim=256, heads=8,
             layers=6, n_levels=4, n_heights=4, ffn_dim=512, mig_groups=8, radar_pfn_dim=64, radar_pillar=0.512,
             img_backbone="resnet101", img_style="caffe", img_dcn=True, img_out_indices=[1, 2, 3],
             img_h=928, img_w=1600, n_cam=6, occ_bins=16, dec_layers=3,
             w_tau=[1.0] * 4, n_future=3, n_future_eval=6, n_sweeps=6, history=2, render_layer=2)
PRESETS = {
    "tiny": {},
    "paper": PAPER,
    # the paper's ablation setting (BEVFormer-small-like): 160 x 160 BEV (0.64 m cells), 3 layers,
    # single-scale features from C5 (out_indices (3,), one FPN output), images x 0.8 (1280 x 720 padded
    # to 736); the radar pillar stays 0.512 m, so the radar grid (200 x 200) differs from the BEV grid.
    # Its data recipe (1/8 pretraining, 1/4 finetuning subsets, full val) is train.py's PRESET_TRAIN.
    "ablation": {**PAPER, "bev_h": 160, "bev_w": 160, "layers": 3, "n_levels": 1, "img_out_indices": [3],
                 "img_h": 736, "img_w": 1280, "render_layer": 1},
}


# --------------------------------------------------------------------------- the model

def image_encoder(cfg):
    """The camera branch's image encoder of a config: the tiny CNN, or ResNet-50/101 (+ DCNv2) + FPN."""
    if cfg.img_backbone == "tiny":
        return TinyImageEncoder(cfg.dim, cfg.n_levels)
    return ResNetFPN(cfg.dim, int(cfg.img_backbone[6:]), cfg.n_levels, cfg.img_style,
                     (False, False, cfg.img_dcn, cfg.img_dcn), cfg.img_out_indices)


class CRISP(nn.Module):
    """The full pretraining model: image encoder + radar encoder + BEV backbone + future decoder.

    - `forward(batch)` -> dict of named loss terms of Eq. (18) (key "loss" is the total);
    - `backbone(batch)` -> B_t^fused (B, C, H, W), never reads LiDAR;
    - `forecast(batch, n_future)` -> forecast point sets along the batch's query rays;
    - `backbone_state_dict()` -> the weights kept for downstream finetuning (no decoder).
    The batch format is documented in data.py. `fast=True` runs the attention on bev_fast.py's CPU-tuned
    path, `fast=False` on bev.py's plain one: same parameters, same values to float rounding.
    """

    def __init__(self, cfg: CRISPConfig, with_decoder=True, fast=True):
        super().__init__()
        self.cfg = cfg
        self.img_encoder = image_encoder(cfg)
        self.radar_encoder = RadarEncoder(cfg.dim, cfg.pc_range, cfg.radar_hw, cfg.radar_pfn_dim, cfg.radar_max_points,
                                          cfg.ego_aware, cfg.calibrate) if cfg.use_radar else None
        self.encoder = BEVEncoder(
            cfg.dim, cfg.heads, cfg.layers, cfg.pc_range, cfg.bev_hw, cfg.n_levels, cfg.n_heights,
            rendering=cfg.rendering, tsa_points=cfg.tsa_points, sca_points=cfg.sca_points,
            rca_points=cfg.rca_points, ffn_dim=cfg.ffn_dim, dropout=cfg.dropout, use_radar=cfg.use_radar,
            radar_prime=cfg.radar_prime, temporal_gate=cfg.temporal_gate, fusion=cfg.fusion,
            mig_groups=cfg.mig_groups, latent_bins=cfg.latent_bins, render_layer=cfg.render_layer)
        # the decoder exists only for pretraining; downstream models build CRISP(cfg, with_decoder=False)
        self.decoder = FutureDecoder(cfg.dim, cfg.heads, cfg.pc_range, cfg.bev_hw, cfg.occ_bins, cfg.dec_layers,
                                     cfg.dec_points, cfg.ffn_dim, cfg.dropout) if with_decoder else None
        self.img_encoder.grad_checkpoint = self.encoder.grad_checkpoint = cfg.grad_checkpoint
        if self.decoder is not None:
            self.decoder.grad_checkpoint = cfg.grad_checkpoint
        if fast:
            use_fast(self)

    # ---- inputs
    def _check_batch(self, batch):
        """Shapes, dtypes and finiteness of the inputs the backbone reads; ValueError naming the key and
        what was expected. T_in must be history + 1: fewer frames would silently skip the temporal path."""
        cfg = self.cfg
        imgs = batch.get("images")
        if not torch.is_tensor(imgs) or imgs.dim() != 6 or imgs.shape[2:4] != (cfg.n_cam, 3):
            got = tuple(imgs.shape) if torch.is_tensor(imgs) else imgs
            raise ValueError(f"images: expected shape (B, T_in, {cfg.n_cam}, 3, H_img, W_img), got {got}")
        if not imgs.is_floating_point():
            raise ValueError(f"images: expected a floating-point tensor normalised as in data.py, got {imgs.dtype}"
                             + (" (uint8 pixels: convert with (x / 255 - mean) / std)" if imgs.dtype == torch.uint8
                                else ""))
        B, T = imgs.shape[:2]
        if T != cfg.history + 1:
            raise ValueError(f"images: expected T_in = history + 1 = {cfg.history + 1} input frames "
                             f"(config history={cfg.history}), got {T}")
        shape = batch.get("img_shape")
        if shape is None or tuple(shape) != tuple(imgs.shape[-2:]):
            raise ValueError(f"img_shape: expected the images' (H, W) = {tuple(imgs.shape[-2:])} that lidar2img "
                             f"projects to, got {shape} (resize the images and lidar2img together)")
        for name, shape in (("lidar2img", (B, T, cfg.n_cam, 4, 4)), ("ego_state", (B, T, 5)),
                            ("hist_cur_to_prev", (B, T, 4, 4))):
            t = batch.get(name)
            if not torch.is_tensor(t) or tuple(t.shape) != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {None if t is None else tuple(t.shape)}")
        if cfg.use_radar and (len(batch.get("radar", [])) != B or any(len(r) != T for r in batch["radar"])):
            raise ValueError(f"radar: expected a list of {B} lists of {T} point tensors (N, 7)")
        _check_finite(batch, ("images", "lidar2img", "ego_state", "hist_cur_to_prev", "fut_cur_to_prev"))
        return B, T

    def _check_lidar(self, batch, n_future):
        """lidar_points: B lists of >= n_future + 1 (M, 3) finite tensors; lidar_origin (B, >= n_future + 1, 3)."""
        pts, org = batch.get("lidar_points"), batch.get("lidar_origin")
        B = batch["images"].shape[0]
        if not isinstance(pts, (list, tuple)) or len(pts) != B or \
                any(len(p) < n_future + 1 or any(q.dim() != 2 or q.shape[1] != 3 for q in p) for p in pts):
            raise ValueError(f"lidar_points: expected a list of {B} lists of >= {n_future + 1} (M, 3) tensors")
        if not torch.is_tensor(org) or org.dim() != 3 or org.shape[0] != B or org.shape[1] < n_future + 1 \
                or org.shape[2] != 3:
            raise ValueError(f"lidar_origin: expected shape ({B}, >= {n_future + 1}, 3), "
                             f"got {None if org is None else tuple(org.shape)}")
        _check_finite({"lidar_points": [q for p in pts for q in p[:n_future + 1]], "lidar_origin": org},
                      ("lidar_points", "lidar_origin"))

    def image_features(self, images):
        """images (B, N_cam, 3, H, W) -> list of levels (B, N_cam, C, H_l, W_l)."""
        B, N = images.shape[:2]
        feats = self.img_encoder(images.flatten(0, 1))                       # (B*N_cam, C, H_l, W_l)
        return [f.view(B, N, *f.shape[1:]) for f in feats]

    def _frame(self, batch, i, hist):
        """Run the backbone on input frame i with ego-aligned memory `hist` (B, C, H, W) or None."""
        cfg, images = self.cfg, batch["images"][:, i]
        radar_map = None
        if cfg.use_radar:
            pos = self.encoder.bev_pos().view(1, *cfg.bev_hw, -1).permute(0, 3, 1, 2)   # (1, C, H, W)
            if cfg.radar_hw != cfg.bev_hw:
                # P_bev of Eq. (4) on the radar grid: bilinear, cell centres on cell centres (same pc_range)
                pos = F.interpolate(pos, size=cfg.radar_hw, mode="bilinear", align_corners=False)
            radar_map = self.radar_encoder([r[i] for r in batch["radar"]], batch["ego_state"][:, i], pos)   # F_rad
        return self.encoder(self.image_features(images), batch["lidar2img"][:, i], tuple(images.shape[-2:]),
                            batch["ego_state"][:, i], hist=hist, radar_map=radar_map)

    def backbone(self, batch):
        """B_t^fused (B, C, H, W) of the last input frame. History frames run in order, oldest first,
        each frame's B^fused becoming the next frame's memory through ego_align (Eq. 2). LiDAR is
        never read."""
        B, T = self._check_batch(batch)
        hist = None
        for i in range(T):
            if i > 0:
                hist = ego_align(bev, batch["hist_cur_to_prev"][:, i], self.cfg.pc_range)   # B_{t-1}^ego
            last = i == T - 1
            with torch.set_grad_enabled(torch.is_grad_enabled() and (last or self.cfg.history_grad)):
                bev = self._frame(batch, i, hist)
        return bev

    def occupancy(self, batch, n_future):
        """Occupancy logits (B, Z, H, W) for tau = 0..n_future (Eq. 16-17)."""
        return self.decoder(self.backbone(batch), batch["fut_cur_to_prev"], n_future)

    def target_key(self):
        """What the sample-only training targets depend on (see sample_targets)."""
        cfg = self.cfg
        return (tuple(cfg.pc_range), cfg.occ_bins, *cfg.bev_hw, cfg.target_thin, cfg.n_future,
                cfg.dense_loss)

    def sample_targets(self, sample):
        """(thinned LiDAR points per frame, occupancy targets (T+1, Z, H, W) for dense_loss "bce", else None)
        of one sample: a function of the sample and target_key() only, so they can be built once per sample
        (train.py does, with pools.TrainCollate)."""
        cfg, n = self.cfg, self.cfg.n_future + 1
        return pretrain_targets(sample["lidar_points"][:n], sample["lidar_origin"][:n], cfg.pc_range,
                                (cfg.occ_bins, *cfg.bev_hw), cfg.target_thin, cfg.dense_loss == "bce")

    def forward(self, batch):
        """Pretraining loss terms, Eq. (18). Uses the batch's prebuilt "targets" (sample_targets per sample,
        pools.TrainCollate) when its "target_key" is this model's, else builds the targets. The "vidar" L_dense
        draws Gumbel noise in train mode, per sample (its scene_seed) from a key of the global RNG (losses.py:
        sample_generators), and none in eval mode, where, like dropout, it is off."""
        cfg = self.cfg
        self._check_lidar(batch, cfg.n_future)
        logits = self.occupancy(batch, cfg.n_future)
        occ = None
        if batch.get("target_key") == self.target_key():
            lidar, occ = [t[0] for t in batch["targets"]], [t[1] for t in batch["targets"]]
        else:
            lidar = [[thin_points(p, cfg.target_thin) for p in pts[:cfg.n_future + 1]] for pts in batch["lidar_points"]]
        return pretrain_loss(logits, lidar, batch["lidar_origin"][:, :cfg.n_future + 1], cfg.pc_range,
                             cfg.w_tau, cfg.lambda_dense, occ_targets=occ, dense_loss=cfg.dense_loss,
                             noise=self.training, sample_ids=batch.get("scene_seed"))

    @torch.no_grad()
    def forecast(self, batch, n_future=None, logits=None):
        """Forecast point sets, ViDAR's protocol: the occupancy of each future frame is read along the
        query rays of that frame (origins from `lidar_origin`, directions of `lidar_points`).
        Returns a list (B) of lists (n_future) of (M, 3) points, each in its own future ego frame."""
        n_future = n_future or self.cfg.n_future_eval
        self._check_lidar(batch, n_future)
        logits = logits or self.occupancy(batch, n_future)
        out = []
        for b in range(len(batch["lidar_points"])):
            per = []
            for tau in range(1, n_future + 1):
                o = batch["lidar_origin"][b, tau]
                d = batch["lidar_points"][b][tau] - o
                per.append(occupancy_to_points(logits[tau][b], o, d, self.cfg.pc_range)[0])
            out.append(per)
        return out

    BACKBONE_PREFIXES = ("img_encoder.", "radar_encoder.", "encoder.")

    def backbone_state_dict(self):
        """The weights kept for downstream use: camera branch, radar encoder, BEV backbone."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(self.BACKBONE_PREFIXES)}


def _check_finite(batch, names):
    """ValueError naming the first of `names` (tensors or lists of tensors, absent ones skipped) that holds
    a NaN or inf; one device sync for all of them."""
    names = [n for n in names if batch.get(n) is not None]
    parts = [batch[n] if isinstance(batch[n], (list, tuple)) else [batch[n]] for n in names]
    flags = [torch.isfinite(torch.cat([t.reshape(-1) for t in p])).all() for p in parts if len(p)]
    names = [n for n, p in zip(names, parts) if len(p)]
    ok = torch.stack([f.to(flags[0].device) for f in flags]).tolist() if flags else []
    if not all(ok):
        raise ValueError(f"{names[ok.index(False)]}: expected finite values, got NaN or inf")


def param_count(module):
    return sum(p.numel() for p in module.parameters()) if module is not None else 0


def main():
    ap = argparse.ArgumentParser(description="Build a CRISP preset and print its parameter count.")
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    args = ap.parse_args()
    cfg = CRISPConfig.preset(args.preset)
    model = CRISP(cfg)
    print(f"CRISP preset '{args.preset}': {param_count(model) / 1e6:.2f} M parameters")
    for name in ("img_encoder", "radar_encoder", "encoder", "decoder"):
        print(f"  {name:14s} {param_count(getattr(model, name)) / 1e6:8.2f} M")


if __name__ == "__main__":
    main()
