"""The image backbone: a tiny CNN for the CPU quick start, and BEVFormer's ResNet-50/101 (+ DCNv2) + FPN.

    TinyImageEncoder   small conv net + top-down path, strides 4, 8, ...      (the `tiny` preset)
    ResNetFPN          ResNet with torchvision's / mmdet's parameter names + FPN (`paper`, `ablation`)
    deform_conv2d      DCNv2 in plain torch, torchvision.ops.deform_conv2d's signature and numerics
    load_image_backbone  a torchvision or FCOS3D / mmdet ResNet checkpoint into ResNetFPN, by name

Depends on torch only.
"""
import os

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint


def run_stage(stage, x, grad_checkpoint):
    """stage(x), under activation checkpointing when asked and gradients are on (with_cp): its
    activations are recomputed in backward instead of stored. The RNG state is replayed, so the
    recomputation matches; BatchNorm running statistics are updated by both passes (as mmcv's with_cp)."""
    if grad_checkpoint and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(stage, x, use_reentrant=False)
    return stage(x)


def conv_bn(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class TinyImageEncoder(nn.Module):
    """A small conv net with an FPN-style top-down path: levels at strides 4 and 8 (then 16, ...)."""

    def __init__(self, dim, n_levels=2, width=32):
        super().__init__()
        self.stem = nn.Sequential(conv_bn(3, width // 2, 2), conv_bn(width // 2, width, 2), conv_bn(width, width))
        self.stages = nn.ModuleList([conv_bn(width, width * 2, 2) for _ in range(n_levels - 1)])
        chans = [width] + [width * 2] * (n_levels - 1)
        self.lateral = nn.ModuleList([nn.Conv2d(c, dim, 1) for c in chans])
        self.grad_checkpoint = False

    def forward(self, x):
        """x (B', 3, H, W) -> list of (B', dim, H / 4 / 2^l, W / 4 / 2^l)."""
        feats = [run_stage(self.stem, x, self.grad_checkpoint)]
        for stage in self.stages:
            feats.append(run_stage(stage, feats[-1], self.grad_checkpoint))
        outs = [lat(f) for lat, f in zip(self.lateral, feats)]
        for i in range(len(outs) - 2, -1, -1):                               # top-down
            outs[i] = outs[i] + F.interpolate(outs[i + 1], size=outs[i].shape[-2:], mode="nearest")
        return outs


def _pair(v):
    return (v, v) if isinstance(v, int) else tuple(v)


def _deform_conv_shapes(input, offset, weight, mask, stride, padding, dilation):
    """(G offset groups, H_out, W_out) of deform_conv2d's arguments; ValueError naming what was expected."""
    (sh, sw), (ph, pw), (dh, dw) = stride, padding, dilation
    B, C, H, W = input.shape
    C_g, kh, kw = weight.shape[1:]
    K = kh * kw
    if offset.dim() != 4 or offset.shape[0] != B or offset.shape[1] % (2 * K) or C % (offset.shape[1] // (2 * K)):
        raise ValueError(f"offset: expected (B={B}, 2 * G * {K}, H_out, W_out) with G dividing C_in={C}, "
                         f"got {tuple(offset.shape)}")
    G, (Ho, Wo) = offset.shape[1] // (2 * K), offset.shape[-2:]
    if (Ho, Wo) != ((H + 2 * ph - dh * (kh - 1) - 1) // sh + 1, (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1):
        raise ValueError(f"offset: spatial size {(Ho, Wo)} does not match the convolution's output")
    if C % C_g:
        raise ValueError(f"weight: expected (C_out, C_in / groups, kh, kw) with C_in={C}, got {tuple(weight.shape)}")
    if mask is not None and tuple(mask.shape) != (B, G * K, Ho, Wo):
        raise ValueError(f"mask: expected shape {(B, G * K, Ho, Wo)}, got {tuple(mask.shape)}")
    return G, Ho, Wo


def deform_conv2d(input, offset, weight, bias=None, stride=(1, 1), padding=(0, 0), dilation=(1, 1), mask=None):
    """Modulated deformable convolution (DCNv2) in plain torch, with the signature, the tensor layouts
    and the numerics of `torchvision.ops.deform_conv2d` (and of mmcv's modulated_deform_conv2d), so
    either kernel can be swapped in through `ModulatedDeformConv2d.kernel`.

        out[b, o, i, j] = bias[o] + sum_{c, k} weight[o, c, k] * m_k(i, j) * x_c(p_k(i, j))
        p_k(i, j) = (i s_h - pad_h + a_k dil_h + dy_k(i, j),  j s_w - pad_w + b_k dil_w + dx_k(i, j))

    for kernel tap k = a_k * kw + b_k. x_c(p) is bilinear in pixel coordinates (pixel i at i) over the
    cell of floor(p), a corner outside the image contributing zero; a sample with p_y <= -1, p_y >= H,
    p_x <= -1 or p_x >= W is zero with zero gradients, as in both kernels. Layouts: input (B, C_in, H, W);
    weight (C_out, C_in / groups, kh, kw); offset (B, 2 * G * kh * kw, H_out, W_out), channel
    2 (g kh kw + k) = dy and + 1 = dx of tap k in offset group g (groups of C_in / G consecutive input
    channels); mask (B, G kh kw, H_out, W_out) or None (= 1). Returns (B, C_out, H_out, W_out).
    """
    (sh, sw), (ph, pw), (dh, dw) = _pair(stride), _pair(padding), _pair(dilation)
    B, C, H, W = input.shape
    C_out, C_g, kh, kw = weight.shape
    K = kh * kw
    G, Ho, Wo = _deform_conv_shapes(input, offset, weight, mask, (sh, sw), (ph, pw), (dh, dw))
    # sampling positions p = regular grid + learned offset, in pixels (pixel i at i): (B, G, K, Ho, Wo) each;
    # in float32 at least (torchvision's autocast runs the op in float32): bfloat16 spaces values by 0.5 near 100
    dev, dt = input.device, torch.promote_types(input.dtype, torch.float32)
    a, b = torch.arange(kh, device=dev, dtype=dt) * dh, torch.arange(kw, device=dev, dtype=dt) * dw
    base_y = (torch.arange(Ho, device=dev, dtype=dt) * sh - ph)[None, :, None] + a.repeat_interleave(kw)[:, None, None]
    base_x = (torch.arange(Wo, device=dev, dtype=dt) * sw - pw)[None, None, :] + b.repeat(kh)[:, None, None]
    off = offset.to(dt).view(B, G, K, 2, Ho, Wo)
    py, px = base_y + off[:, :, :, 0], base_x + off[:, :, :, 1]
    # bilinear over the cell of floor(p), as both kernels: at a whole-pixel p that is the cell (p, p + 1),
    # so the offset gradient is the forward difference x(p + 1) - x(p) (a normalised grid_sample
    # coordinate can round to just below p and give the backward one). ly, lx carry the gradient.
    y0, x0 = py.detach().floor(), px.detach().floor()
    ly, lx = py - y0, px - x0
    # a sample with p_y <= -1 or p_y >= H (or so in x) is zero, gradients included (the kernels' early
    # return); inside, a one-pixel zero border makes all four corners rows of the padded map
    inside = (py > -1) & (py < H) & (px > -1) & (px < W)
    Wp, HWp = W + 2, (H + 2) * (W + 2)
    top = ((torch.where(inside, y0, -1) + 1) * Wp + torch.where(inside, x0, -1) + 1).long()  # corner (y0, x0)
    top = top + torch.arange(B * G, device=dev).view(B, G, 1, 1, 1) * HWp     # row in the (b, g) map
    idx = torch.stack([top, top + 1, top + Wp, top + Wp + 1], -1)           # (B, G, K, Ho, Wo, 4)
    wts = torch.stack([(1 - ly) * (1 - lx), (1 - ly) * lx, ly * (1 - lx), ly * lx], -1) * inside[..., None]
    if mask is not None:
        wts = wts * mask.to(dt).view(B, G, K, Ho, Wo, 1)
    # m_k x_c(p_k): the padded (b, g) maps as rows of one table (B G (H+2)(W+2), C/G), and per sample the
    # weighted sum of its four corner rows in one op (embedding_bag: per-sample weights, with their gradient)
    table = F.pad(input.to(dt), (1, 1, 1, 1)).view(B, G, C // G, HWp).transpose(2, 3).reshape(B * G * HWp, C // G)
    cols = F.embedding_bag(idx.view(-1, 4), table, mode="sum", per_sample_weights=wts.view(-1, 4))
    cols = cols.to(input.dtype).view(B, G, K, Ho * Wo, C // G).permute(0, 1, 4, 2, 3)   # (B, G, C/G, K, Ho*Wo)
    n_wg = C // C_g                                                          # weight groups
    # (B, C, K, Ho, Wo) -> (B, groups, C_in/groups * K, Ho*Wo), index c * K + k as weight.flatten(1)
    cols = cols.reshape(B, n_wg, C_g * K, Ho * Wo)
    out = torch.einsum("gok,bgkl->bgol", weight.reshape(n_wg, C_out // n_wg, C_g * K), cols)
    out = out.reshape(B, C_out, Ho, Wo)
    return out if bias is None else out + bias.view(1, -1, 1, 1)


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer with mmcv's `ModulatedDeformConv2dPack` parameter names, so FCOS3D / mmdet checkpoints
    map by name: `weight` (and `bias`), and `conv_offset`, a conv (zero-initialised, so training starts
    from a plain conv with mask 0.5, as mmcv) predicting 3 G kh kw channels: [dy/dx (2 G K, read in
    the kernel's interleaved layout), mask logits (G K)], mask = sigmoid. `kernel` is `deform_conv2d`;
    set `ModulatedDeformConv2d.kernel = staticmethod(torchvision.ops.deform_conv2d)` for the CUDA kernel."""
    kernel = staticmethod(deform_conv2d)

    def __init__(self, cin, cout, kernel_size=3, stride=1, padding=1, dilation=1, deform_groups=1, bias=False):
        super().__init__()
        k = kernel_size
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.weight = nn.Parameter(torch.empty(cout, cin, k, k))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)                   # nn.Conv2d's default
        self.conv_offset = nn.Conv2d(cin, deform_groups * 3 * k * k, k, stride, padding, dilation, bias=True)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x):
        o1, o2, m = self.conv_offset(x).chunk(3, dim=1)                    # mmcv's split of conv_offset
        return self.kernel(x, torch.cat([o1, o2], 1), self.weight, self.bias, self.stride, self.padding,
                           self.dilation, torch.sigmoid(m))


class Bottleneck(nn.Module):
    """ResNet bottleneck with torchvision's / mmdet's parameter names (conv1/bn1/.../downsample.0/1).

    style "pytorch" (torchvision, ResNet v1.5): the stride sits on the 3x3 conv2;
    style "caffe" (mmdet's caffe style, FCOS3D's R101-DCN): the stride sits on the first 1x1 conv1.
    dcn: conv2 is a modulated deformable conv (DCNv2, `ModulatedDeformConv2d`)."""
    expansion = 4

    def __init__(self, cin, width, stride=1, style="pytorch", dcn=False):
        super().__init__()
        if style not in ("pytorch", "caffe"):
            raise ValueError(f"style: expected 'pytorch' or 'caffe', got {style!r}")
        cout = width * 4
        s1, s2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1, self.bn1 = nn.Conv2d(cin, width, 1, s1, bias=False), nn.BatchNorm2d(width)
        self.conv2 = ModulatedDeformConv2d(width, width, 3, s2, 1) if dcn else \
            nn.Conv2d(width, width, 3, s2, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3, self.bn3 = nn.Conv2d(width, cout, 1, bias=False), nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNetFPN(nn.Module):
    """ResNet-50/101 (torchvision / mmdet parameter names) + FPN, as BEVFormer's img_backbone + img_neck.

    style / dcn_stages: mmdet's `style` and `stage_with_dcn` (FCOS3D's R101-DCN: "caffe",
    (False, False, True, True)). out_indices: the stages C2..C5 = 0..3 fed to the FPN (BEVFormer-base
    (1, 2, 3), BEVFormer-small (3,)); n_levels: the FPN's num_outs, the outputs past len(out_indices)
    made by one stride-2 3x3 conv on the last output (mmdet's add_extra_convs="on_output"; the ReLU of
    relu_before_extra_convs applies only from a second extra level on, so none here). Base: 4 levels
    at strides 8, 16, 32, 64; small: 1 level at stride 32."""

    def __init__(self, dim, depth=101, n_levels=4, style="pytorch", dcn_stages=(False,) * 4, out_indices=(1, 2, 3),
                 blocks=None):
        super().__init__()
        out_indices = tuple(int(i) for i in out_indices)
        if not out_indices or list(out_indices) != sorted(set(out_indices)) or not 0 <= out_indices[0] <= out_indices[-1] <= 3:
            raise ValueError(f"out_indices: expected increasing stage indices in 0..3, got {out_indices}")
        if n_levels not in (len(out_indices), len(out_indices) + 1):
            raise ValueError(f"n_levels: expected len(out_indices) = {len(out_indices)} or one extra level, got {n_levels}")
        if len(dcn_stages) != 4:
            raise ValueError(f"dcn_stages: expected 4 booleans (stage_with_dcn), got {dcn_stages}")
        blocks = blocks or {50: [3, 4, 6, 3], 101: [3, 4, 23, 3]}[depth]     # `blocks` per stage: small test nets
        self.style, self.dcn_stages, self.out_indices = style, tuple(bool(d) for d in dcn_stages), out_indices
        self.conv1, self.bn1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64)
        cin = 64
        for i, (n, width) in enumerate(zip(blocks, [64, 128, 256, 512])):
            layer = []
            for j in range(n):
                layer.append(Bottleneck(cin, width, (2 if j == 0 and i > 0 else 1), style, self.dcn_stages[i]))
                cin = width * 4
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
        self.n_levels = n_levels
        self.fpn_lateral = nn.ModuleList([nn.Conv2d(256 * 2 ** i, dim, 1) for i in out_indices])
        self.fpn_output = nn.ModuleList([nn.Conv2d(dim, dim, 3, 1, 1) for _ in out_indices])
        self.fpn_extra = nn.Conv2d(dim, dim, 3, 2, 1) if n_levels > len(out_indices) else None
        self.grad_checkpoint = False

    def _stem(self, x):
        return F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)

    def forward(self, x):
        x = run_stage(self._stem, x, self.grad_checkpoint)
        c = []
        for i in range(self.out_indices[-1] + 1):
            # with_cp as mmdet's ResNet: each bottleneck block is checkpointed on its own, so the
            # backward recomputes one block at a time (a whole stage of ResNet-101, 23 DCNv2 blocks
            # at once, does not fit a 24 GiB paper step)
            for block in getattr(self, f"layer{i + 1}"):
                x = run_stage(block, x, self.grad_checkpoint)
            c.append(x)                                                      # C2, C3, C4, C5
        lat = [l(c[i]) for l, i in zip(self.fpn_lateral, self.out_indices)]
        for i in range(len(lat) - 2, -1, -1):                               # top-down
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        outs = [o(l) for o, l in zip(self.fpn_output, lat)]
        if self.fpn_extra is not None:
            outs.append(self.fpn_extra(outs[-1]))
        return outs


# --------------------------------------------------------------------------- pretrained weights

IMG_CKPT_PREFIXES = ("module.", "backbone.", "img_backbone.", "model.")


def load_image_backbone(img_encoder, path, style=""):
    """Load a torchvision ResNet (or an FCOS3D / mmdet-style `img_backbone.` / `backbone.` checkpoint)
    into the ResNet of the image encoder (ResNetFPN; torchvision's / mmdet's names). Keys are
    matched by name after stripping those prefixes; returns what matched, for the log.

    Refused (ValueError), so that a checkpoint never loads silently into the wrong network:
    - `style` not stated or not the encoder's: caffe- and pytorch-style bottlenecks differ only in
      which conv carries the stride, so their weights have the same names and shapes and the file
      cannot tell (FCOS3D's R101-DCN is caffe; torchvision's ResNets are pytorch style, and a file with
      torchvision's classifier `fc.weight` stated "caffe" is refused);
    - DCN layout: the stages whose conv2 has `conv_offset` (mmcv's DCNv2) differ from the encoder's;
    - a ResNet tensor of the encoder missing from the file, or present with another shape.
    The FPN is not read (FCOS3D's neck is not BEVFormer's)."""
    if not isinstance(img_encoder, ResNetFPN):
        raise ValueError(f"--img_ckpt: expected a ResNet image encoder (--img_backbone resnet50|resnet101), got "
                         f"{type(img_encoder).__name__}")
    if style not in ("pytorch", "caffe"):
        raise ValueError(f"--img_ckpt needs --img_ckpt_style pytorch|caffe (got {style!r}): caffe- and "
                         f"pytorch-style ResNet weights have the same names and shapes, so the file cannot tell")
    if style != img_encoder.style:
        raise ValueError(f"--img_ckpt {path}: a {style}-style checkpoint for a {img_encoder.style}-style encoder "
                         f"(--img_style {style} builds the matching network)")
    expected = "expected a torchvision or FCOS3D / mmdet ResNet checkpoint (a state dict of tensors)"
    if not os.path.isfile(path):
        raise ValueError(f"--img_ckpt {path}: no such file; {expected}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                               # EOFError, RuntimeError, UnpicklingError, OSError, ...
        raise ValueError(f"--img_ckpt {path}: torch.load cannot read it ({type(e).__name__}); {expected}") from None
    state = state.get("state_dict", state.get("model", state)) if isinstance(state, dict) else state
    if not isinstance(state, dict) or not state or not all(torch.is_tensor(v) for v in state.values()):
        raise ValueError(f"--img_ckpt {path}: holds a {type(state).__name__} that is not a state dict of tensors; "
                         f"{expected}")
    stripped = {}
    for k, v in state.items():
        for p in IMG_CKPT_PREFIXES:
            k = k[len(p):] if k.startswith(p) else k
        stripped[k] = v
    if style == "caffe" and "fc.weight" in stripped:
        raise ValueError(f"--img_ckpt {path}: has torchvision's classifier fc.weight, so it is a torchvision "
                         f"(pytorch-style) ResNet, but --img_ckpt_style caffe was stated")
    def dcn_stages(keys):
        return sorted({k.split(".")[0] for k in keys if k.startswith("layer") and ".conv2.conv_offset." in k})
    own = img_encoder.state_dict()
    if dcn_stages(stripped) != dcn_stages(own):
        raise ValueError(f"--img_ckpt {path}: DCNv2 (conv2.conv_offset) in {dcn_stages(stripped) or 'no stage'}, "
                         f"the encoder has it in {dcn_stages(own) or 'no stage'} (--img_dcn)")
    picked = {k: v for k, v in stripped.items() if k in own and own[k].shape == v.shape}
    resnet = [k for k in own if not k.startswith("fpn_") and not k.endswith("num_batches_tracked")]
    bad = [k for k in resnet if k not in picked]
    if bad:
        shapes = [f"{k} {tuple(stripped[k].shape)} vs {tuple(own[k].shape)}" for k in bad if k in stripped]
        raise ValueError(f"--img_ckpt {path}: {len(bad)} ResNet tensors of the encoder are missing or differ in "
                         f"shape (e.g. {(shapes or bad)[:3]}); another depth or architecture?")
    img_encoder.load_state_dict(picked, strict=False)
    return {"loaded": len(picked), "missing": sorted(set(own) - set(picked)), "style": style,
            "unexpected": [k for k in stripped if k not in picked]}
