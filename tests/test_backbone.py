"""Tests of the image backbone (backbone.py: DCNv2, caffe / pytorch bottlenecks, ResNetFPN out_indices),
of --img_ckpt's refusals (backbone.load_image_backbone), and of a radar pillar grid that differs from
the BEV grid (the ablation preset: 0.512 m pillars, 0.64 m BEV cells)."""
import math

import pytest
import torch
import torch.nn.functional as F

from bev import RadarCrossAttention, bev_ref_points, radar_on_bev_grid
import backbone
from backbone import Bottleneck, ModulatedDeformConv2d, ResNetFPN, deform_conv2d
from crisp import CRISP, CRISPConfig
from naive import batch_norm_eval, randomize
from radar import pillarize


# --------------------------------------------------------------------------- DCNv2

def floor_cell(x, b, c, y, xq):
    """The kernels' bilinear cell of sample p = (y, xq) in channel c of image b: (ly, lx, v00, v01, v10, v11),
    the fractions past floor(p) and the four corners (a corner outside the image reads zero); None when
    p_y <= -1, p_y >= H, p_x <= -1 or p_x >= W (the sample is zero there, and so is its gradient)."""
    H, W = x.shape[-2:]
    if y <= -1 or y >= H or xq <= -1 or xq >= W:
        return None
    y0, x0 = math.floor(y), math.floor(xq)

    def pix(yy, xx):
        return float(x[b, c, yy, xx]) if 0 <= yy < H and 0 <= xx < W else 0.0
    return y - y0, xq - x0, pix(y0, x0), pix(y0, x0 + 1), pix(y0 + 1, x0), pix(y0 + 1, x0 + 1)


def naive_deform_conv2d(x, offset, weight, bias, stride, padding, dilation, mask):
    """Loop transcription of modulated deformable convolution (DCNv2, torchvision / mmcv layout), float64:
    per output pixel and kernel tap the sampling point p = base + (dy, dx), bilinear sampling over the
    cell of floor(p) (the kernels' convention) with each corner outside the image read as zero, zero
    when p_y <= -1, p_y >= H, p_x <= -1 or p_x >= W, times the mask."""
    B, C, H, W = x.shape
    C_out, C_g, kh, kw = weight.shape
    K = kh * kw
    G = offset.shape[1] // (2 * K)
    Ho, Wo = offset.shape[-2:]
    n_wg = C // C_g

    def bilinear(b, c, y, xq):
        cell = floor_cell(x, b, c, y, xq)
        if cell is None:
            return 0.0
        ly, lx, v00, v01, v10, v11 = cell
        return (1 - ly) * (1 - lx) * v00 + (1 - ly) * lx * v01 + ly * (1 - lx) * v10 + ly * lx * v11

    out = torch.zeros(B, C_out, Ho, Wo, dtype=torch.float64)
    for b in range(B):
        for o in range(C_out):
            wg = o // (C_out // n_wg)
            for i in range(Ho):
                for j in range(Wo):
                    acc = float(bias[o]) if bias is not None else 0.0
                    for ci in range(C_g):
                        c = wg * C_g + ci
                        g = c // (C // G)
                        for a in range(kh):
                            for bb in range(kw):
                                k = a * kw + bb
                                dy = float(offset[b, 2 * (g * K + k), i, j])
                                dx = float(offset[b, 2 * (g * K + k) + 1, i, j])
                                m = float(mask[b, g * K + k, i, j]) if mask is not None else 1.0
                                y = i * stride[0] - padding[0] + a * dilation[0] + dy
                                xq = j * stride[1] - padding[1] + bb * dilation[1] + dx
                                acc += float(weight[o, ci, a, bb]) * m * bilinear(b, c, y, xq)
                    out[b, o, i, j] = acc
    return out


def naive_deform_conv2d_offset_grad(x, offset, weight, stride, padding, dilation, mask, grad_out):
    """Loop transcription of the reference kernels' offset gradient (torchvision's get_coordinate_weight,
    mmcv's dmcn_get_coordinate_weight), float64: d sum(grad_out * out) / d offset. Per sample the
    derivative of the bilinear form over the cell of floor(p) (corners outside the image read as zero),
    zero when p_y <= -1, p_y >= H, p_x <= -1 or p_x >= W. At a whole-pixel p it is the forward
    difference: d/dy = x(y + 1, x) - x(y, x)."""
    B, C, H, W = x.shape
    C_out, C_g, kh, kw = weight.shape
    K = kh * kw
    G = offset.shape[1] // (2 * K)
    Ho, Wo = offset.shape[-2:]
    n_wg = C // C_g

    def d_bilinear(b, c, y, xq):
        cell = floor_cell(x, b, c, y, xq)
        if cell is None:
            return 0.0, 0.0
        ly, lx, v00, v01, v10, v11 = cell
        return (1 - lx) * (v10 - v00) + lx * (v11 - v01), (1 - ly) * (v01 - v00) + ly * (v11 - v10)

    grad = torch.zeros(offset.shape, dtype=torch.float64)
    for b in range(B):
        for c in range(C):
            g, wg, ci = c // (C // G), c // C_g, c % C_g
            outs = range(wg * (C_out // n_wg), (wg + 1) * (C_out // n_wg))
            for a in range(kh):
                for bb in range(kw):
                    k = a * kw + bb
                    cy, cx = 2 * (g * K + k), 2 * (g * K + k) + 1
                    for i in range(Ho):
                        for j in range(Wo):
                            y = i * stride[0] - padding[0] + a * dilation[0] + float(offset[b, cy, i, j])
                            xq = j * stride[1] - padding[1] + bb * dilation[1] + float(offset[b, cx, i, j])
                            m = float(mask[b, g * K + k, i, j]) if mask is not None else 1.0
                            s = m * sum(float(grad_out[b, o, i, j]) * float(weight[o, ci, a, bb]) for o in outs)
                            gy, gx = d_bilinear(b, c, y, xq)
                            grad[b, cy, i, j] += s * gy
                            grad[b, cx, i, j] += s * gx
    return grad


def _dcn_case(B=2, C=4, H=5, W=7, C_out=6, groups=1, G=2, k=(3, 3), stride=(2, 1), padding=(1, 2),
              dilation=(1, 2), seed=0, scale=2.5):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, C, H, W, generator=g, dtype=torch.float64)
    Ho = (H + 2 * padding[0] - dilation[0] * (k[0] - 1) - 1) // stride[0] + 1
    Wo = (W + 2 * padding[1] - dilation[1] * (k[1] - 1) - 1) // stride[1] + 1
    K = k[0] * k[1]
    offset = torch.randn(B, 2 * G * K, Ho, Wo, generator=g, dtype=torch.float64) * scale   # many fall outside
    mask = torch.rand(B, G * K, Ho, Wo, generator=g, dtype=torch.float64)
    weight = torch.randn(C_out, C // groups, *k, generator=g, dtype=torch.float64)
    bias = torch.randn(C_out, generator=g, dtype=torch.float64)
    return x, offset, weight, bias, stride, padding, dilation, mask


@pytest.mark.parametrize("groups,G", [(1, 2), (2, 1), (2, 4)])
def test_deform_conv2d_equals_the_naive_float64_reference(groups, G):
    args = _dcn_case(groups=groups, G=G, seed=groups * 10 + G)
    got = deform_conv2d(*args)
    ref = naive_deform_conv2d(*args)
    assert got.dtype == torch.float64 and got.shape == ref.shape == (2, 6, 3, 7)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)
    x, off, w, b, s, p, d, m = args
    go = torch.randn(ref.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    o = off.clone().requires_grad_()
    deform_conv2d(x, o, w, b, s, p, d, m).backward(go)
    ref_grad = naive_deform_conv2d_offset_grad(x, off, w, s, p, d, m, go)
    torch.testing.assert_close(o.grad, ref_grad, rtol=1e-10, atol=1e-10)
    # the samples outside the image matter: with them the result is not the clamped-border one
    assert (off.abs() > 2).float().mean() > 0.2
    torch.testing.assert_close(deform_conv2d(x, off, w, None, s, p, d, None), naive_deform_conv2d(x, off, w, None, s, p, d, None),
                               rtol=1e-10, atol=1e-10)


def test_deform_conv2d_gradcheck():
    x, off, w, b, s, p, d, m = _dcn_case(B=1, C=2, H=4, W=5, C_out=2, G=1, k=(3, 3), stride=(1, 2), padding=(1, 1),
                                         dilation=(1, 1), seed=3, scale=0.7)
    # keep the sampling points off integer coordinates, where bilinear interpolation has kinks
    off = off + 0.123
    inputs = [t.clone().requires_grad_(True) for t in (x, off, w, b, m)]
    assert torch.autograd.gradcheck(lambda x, off, w, b, m: deform_conv2d(x, off, w, b, s, p, d, m), inputs,
                                    eps=1e-6, atol=1e-6)


# map sizes at which sampling through grid_sample's coordinate (2p + 1) / size - 1 lands some whole-pixel
# samples one rounding step below the pixel, and so takes the backward difference; at 8 x 16 only the
# border taps p = -1 differ (the kernels: zero gradient there)
WHOLE_PIXEL_SIZES = [(5, 7), (11, 12), (8, 16), (13, 23), (20, 29)]


@pytest.mark.parametrize("H,W", WHOLE_PIXEL_SIZES)
def test_deform_conv2d_offset_gradient_at_whole_pixels_is_the_kernels_forward_difference(H, W):
    # every sample on a whole pixel: zero offsets (each DCN layer at init) and whole-pixel offsets, some
    # landing on or beyond the border (p = -1, p = H: zero, zero gradient, as the kernels)
    g = torch.Generator().manual_seed(H * 100 + W)
    x = torch.randn(1, 2, H, W, generator=g, dtype=torch.float64)
    w = torch.randn(3, 2, 3, 3, generator=g, dtype=torch.float64)
    go = torch.randn(1, 3, H, W, generator=g, dtype=torch.float64)
    mask = torch.rand(1, 18, H, W, generator=g, dtype=torch.float64)          # 2 offset groups
    args = ((1, 1), (1, 1), (1, 1))
    for off in (torch.zeros(1, 36, H, W, dtype=torch.float64),
                torch.randint(-2, 3, (1, 36, H, W), generator=g).to(torch.float64)):
        ref = naive_deform_conv2d_offset_grad(x, off, w, *args, mask, go)
        ref_out = naive_deform_conv2d(x, off, w, None, *args, mask)
        for dtype, tol in ((torch.float32, 1e-4), (torch.float64, 1e-10)):
            o = off.to(dtype).requires_grad_()
            out = deform_conv2d(x.to(dtype), o, w.to(dtype), None, *args, mask.to(dtype))
            out.backward(go.to(dtype))
            torch.testing.assert_close(out.double(), ref_out, rtol=tol, atol=tol)
            torch.testing.assert_close(o.grad.double(), ref, rtol=tol, atol=tol)


def test_dcn_layer_gradient_at_init_is_the_kernels():
    # ModulatedDeformConv2d at init (zero conv_offset: offsets 0, mask 0.5): the gradient reaching the
    # conv_offset bias is the kernels' offset gradient summed over the batch and positions
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(2, 3, 3, stride=1, padding=1).double()
    x = torch.randn(2, 2, 13, 23, dtype=torch.float64)
    go = torch.randn(2, 3, 13, 23, dtype=torch.float64)
    layer(x).backward(go)
    zero = torch.zeros(2, 18, 13, 23, dtype=torch.float64)
    ref = naive_deform_conv2d_offset_grad(x, zero, layer.weight.detach(), (1, 1), (1, 1), (1, 1),
                                          torch.full((2, 9, 13, 23), 0.5, dtype=torch.float64), go)
    # conv_offset channels [o1 (9), o2 (9)] are the kernel's offset channels 0..17 in order
    torch.testing.assert_close(layer.conv_offset.bias.grad[:18], ref.sum((0, 2, 3)), rtol=1e-10, atol=1e-10)


def test_deform_conv2d_samples_bfloat16_inputs_at_float32_positions():
    # 1x1 kernel: out = x(j + 0.25). Beyond column 64, j + 0.25 is no bfloat16 number (spacing 0.5)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 1, 2, 128, generator=g).bfloat16()
    off = torch.zeros(1, 2, 2, 128, dtype=torch.bfloat16)
    off[:, 1] = 0.25
    w = torch.ones(1, 1, 1, 1, dtype=torch.bfloat16)
    out = deform_conv2d(x, off, w)
    assert out.dtype == torch.bfloat16
    ref = naive_deform_conv2d(x.double(), off.double(), w.double(), None, (1, 1), (0, 0), (1, 1), None)
    torch.testing.assert_close(out.double(), ref, rtol=1e-2, atol=1e-2)


def test_deform_conv2d_with_zero_offsets_and_unit_mask_is_conv2d():
    x, off, w, b, s, p, d, m = _dcn_case(groups=2, G=2, seed=5)
    zero = torch.zeros_like(off)
    ref = F.conv2d(x, w, b, s, p, d, groups=2)
    torch.testing.assert_close(deform_conv2d(x, zero, w, b, s, p, d, torch.ones_like(m)), ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(deform_conv2d(x, zero, w, b, s, p, d, None), ref, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="offset"):
        deform_conv2d(x, off[:, :5], w, b, s, p, d, m)


def test_modulated_deform_conv_layer_has_mmcv_names_zero_init_and_mmcv_offset_split():
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(4, 6, 3, stride=2, padding=1).double()
    assert sorted(n for n, _ in layer.named_parameters()) == ["conv_offset.bias", "conv_offset.weight", "weight"]
    assert layer.conv_offset.weight.shape == (27, 4, 3, 3)                 # 3 * kh * kw, as FCOS3D's R101-DCN
    x = torch.randn(2, 4, 9, 11, dtype=torch.float64)
    # zero-initialised conv_offset: no offsets, mask sigmoid(0) = 0.5 (mmcv's init)
    torch.testing.assert_close(layer(x), 0.5 * F.conv2d(x, layer.weight, None, 2, 1))
    with torch.no_grad():
        layer.conv_offset.weight.normal_(0, 0.3)
        layer.conv_offset.bias.normal_(0, 0.5)
    o = F.conv2d(x, layer.conv_offset.weight, layer.conv_offset.bias, 2, 1)   # (B, 27, Ho, Wo)
    # mmcv: o1, o2, mask = chunk(3); offset = cat(o1, o2) read interleaved (dy, dx) per tap; mask = sigmoid
    o = o.detach()
    ref = naive_deform_conv2d(x, torch.cat([o[:, :9], o[:, 9:18]], 1), layer.weight.detach(), None, (2, 2), (1, 1),
                              (1, 1), torch.sigmoid(o[:, 18:]))
    torch.testing.assert_close(layer(x), ref, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- bottleneck styles, ResNetFPN

@pytest.mark.parametrize("style", ["pytorch", "caffe"])
def test_bottleneck_style_puts_the_stride_where_it_says(style):
    g = torch.Generator().manual_seed(1)
    blk = randomize(Bottleneck(8, 4, stride=2, style=style).double(), 1).eval()
    x = torch.randn(2, 8, 9, 10, dtype=torch.float64, generator=g)
    bn = lambda t, m: batch_norm_eval(t, m, 1)
    s1, s2 = (2, 1) if style == "caffe" else (1, 2)                        # caffe: the first 1x1; pytorch: the 3x3
    h = F.relu(bn(F.conv2d(x, blk.conv1.weight, stride=s1), blk.bn1))
    h = F.relu(bn(F.conv2d(h, blk.conv2.weight, stride=s2, padding=1), blk.bn2))
    h = bn(F.conv2d(h, blk.conv3.weight), blk.bn3)
    ref = F.relu(h + bn(F.conv2d(x, blk.downsample[0].weight, stride=2), blk.downsample[1]))
    with torch.no_grad():
        got = blk(x)
    torch.testing.assert_close(got, ref)
    other = Bottleneck(8, 4, stride=2, style="caffe" if style == "pytorch" else "pytorch").double().eval()
    other.load_state_dict(blk.state_dict())                                # same names and shapes ...
    with torch.no_grad():
        assert (other(x) - got).abs().max() > 1e-2                         # ... other features
    with pytest.raises(ValueError, match="style"):
        Bottleneck(8, 4, style="mmdet")


def test_resnet_dcn_stages_and_single_scale_c5_features():
    torch.manual_seed(0)
    net = ResNetFPN(16, n_levels=1, style="caffe", dcn_stages=(False, False, True, True), out_indices=(3,),
                    blocks=(2, 1, 2, 2)).eval()
    dcn = {n.split(".")[0] for n, _ in net.named_parameters() if "conv_offset" in n}
    assert dcn == {"layer3", "layer4"}
    assert all(isinstance(b.conv2, ModulatedDeformConv2d) == (i >= 2)
               for i in range(4) for b in getattr(net, f"layer{i + 1}"))
    assert all(b.conv1.stride == ((2, 2) if j == 0 and i > 0 else (1, 1)) and b.conv2.stride == (1, 1)
               for i in range(4) for j, b in enumerate(getattr(net, f"layer{i + 1}")))
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        outs = net(x)
        c = F.max_pool2d(F.relu(net.bn1(net.conv1(x))), 3, 2, 1)
        c5 = net.layer4(net.layer3(net.layer2(net.layer1(c))))
        ref = net.fpn_output[0](net.fpn_lateral[0](c5))                    # BEVFormer-small: FPN on C5 alone
    assert len(outs) == 1 and outs[0].shape == (2, 16, 2, 3)                # stride 32
    torch.testing.assert_close(outs[0], ref)
    base = ResNetFPN(16, n_levels=4, blocks=(1, 1, 1, 1))                   # BEVFormer-base: C3-C5 + 1 extra
    with torch.no_grad():
        shapes = [tuple(o.shape[-2:]) for o in base.eval()(x)]
    assert shapes == [(8, 12), (4, 6), (2, 3), (1, 2)]
    with pytest.raises(ValueError, match="n_levels"):
        ResNetFPN(16, n_levels=3, out_indices=(3,), blocks=(1, 1, 1, 1))


def test_presets_paper_caffe_dcn_and_ablation_c5_with_its_own_radar_grid():
    paper, abl, tiny = (CRISPConfig.preset(n) for n in ("paper", "ablation", "tiny"))
    assert (paper.img_style, paper.img_dcn, paper.img_out_indices, paper.n_levels) == ("caffe", True, [1, 2, 3], 4)
    assert (abl.img_style, abl.img_dcn, abl.img_out_indices, abl.n_levels) == ("caffe", True, [3], 1)
    assert (abl.bev_h, abl.bev_w, abl.layers, abl.img_h, abl.img_w) == (160, 160, 3, 736, 1280)
    assert paper.radar_hw == (200, 200) == (paper.bev_h, paper.bev_w)
    assert abl.radar_hw == (200, 200) != (abl.bev_h, abl.bev_w)             # 0.512 m pillars, 0.64 m cells
    assert tiny.img_backbone == "tiny" and tiny.radar_hw == (tiny.bev_h, tiny.bev_w)
    with pytest.raises(ValueError, match="radar_pillar"):
        CRISPConfig(radar_pillar=0.7)                                       # 51.2 m is not a whole number of 0.7 m
    with pytest.raises(ValueError, match="img_style"):
        CRISPConfig(img_style="detectron")


# --------------------------------------------------------------------------- --img_ckpt

def _save(tmp_path, name, state):
    path = str(tmp_path / name)
    torch.save({"state_dict": state}, path)
    return path


def test_img_ckpt_loads_an_fcos3d_style_caffe_dcn_checkpoint_by_name(tmp_path):
    torch.manual_seed(0)
    small = dict(n_levels=4, blocks=(2, 1, 2, 1))
    dcn = (False, False, True, True)
    src = ResNetFPN(16, style="caffe", dcn_stages=dcn, **small)
    state = {f"backbone.{k}": v for k, v in src.state_dict().items() if not k.startswith("fpn_")}
    state["neck.lateral_convs.0.conv.weight"] = torch.zeros(256, 512, 1, 1)   # FCOS3D's neck: not read
    path = _save(tmp_path, "fcos3d.pth", state)
    dst = ResNetFPN(16, style="caffe", dcn_stages=dcn, **small)
    report = backbone.load_image_backbone(dst, path, "caffe")
    assert report["style"] == "caffe" and report["loaded"] == len(state) - 1
    assert report["unexpected"] == ["neck.lateral_convs.0.conv.weight"]
    for k, v in src.state_dict().items():
        if not k.startswith("fpn_"):
            assert torch.equal(dst.state_dict()[k], v), k
    # refusals: style not stated, style of another network, DCN layout, torchvision file stated caffe
    with pytest.raises(ValueError, match="img_ckpt_style"):
        backbone.load_image_backbone(dst, path, "")
    with pytest.raises(ValueError, match="caffe-style checkpoint for a pytorch-style encoder"):
        backbone.load_image_backbone(ResNetFPN(16, dcn_stages=dcn, **small), path, "caffe")
    plain_net = ResNetFPN(16, style="caffe", **small)
    with pytest.raises(ValueError, match="DCNv2"):                         # conv_offset into a plain encoder
        backbone.load_image_backbone(plain_net, path, "caffe")
    plain = {k: v for k, v in plain_net.state_dict().items() if not k.startswith("fpn_")}
    no_dcn = _save(tmp_path, "caffe_plain.pth", plain)
    with pytest.raises(ValueError, match="DCNv2"):                         # no conv_offset into a DCN encoder
        backbone.load_image_backbone(dst, no_dcn, "caffe")
    tv = _save(tmp_path, "tv.pth", {**plain, "fc.weight": torch.zeros(1000, 2048)})
    with pytest.raises(ValueError, match="fc.weight"):
        backbone.load_image_backbone(plain_net, tv, "caffe")
    with pytest.raises(ValueError, match="missing or differ"):              # a shallower file into a deeper net
        backbone.load_image_backbone(ResNetFPN(16, n_levels=4, blocks=(2, 1, 3, 1)), tv, "pytorch")


# --------------------------------------------------------------------------- radar grid != BEV grid

# non-square range, BEV cells 1.2 m (8 x 10), radar pillars 0.4 m (24 x 30): every BEV cell centre is
# the centre of a radar pillar (ratio 3), so a radar feature at one pillar is read at one BEV query
PC = [-6.0, -4.8, -2.0, 6.0, 4.8, 4.0]
BEV_HW, RAD_HW = (8, 10), (24, 30)


def test_radar_point_at_known_xy_is_read_by_the_bev_query_at_that_xy():
    x, y = 3.0 + 0.13, 1.8 - 0.09                                           # inside BEV cell (h 5, w 7) and its
    h, w = int((y - PC[1]) // 1.2), int((x - PC[0]) // 1.2)                 # centre radar pillar
    assert (h, w) == (5, 7)
    pts = torch.tensor([[x, y, 0.5, 1.0, 0.0, 0.0, 0.0]])
    g = pillarize([torch.zeros(0, 7), pts], PC, RAD_HW)
    hr, wr = int(g["cells"][0] % (24 * 30)) // 30, int(g["cells"][0] % (24 * 30)) % 30
    assert (g["cells"][0] // (24 * 30), hr, wr) == (1, 3 * h + 1, 3 * w + 1)
    C = 8
    v = torch.randn(C, dtype=torch.float64)
    radar = torch.zeros(2, C, *RAD_HW, dtype=torch.float64)
    radar[1, :, hr, wr] = v
    # Eq. (5)'s per-query radar feature: the resampled map holds v at query (h, w) and nowhere else
    on_bev = radar_on_bev_grid(radar, BEV_HW)
    assert on_bev.shape == (2, C, *BEV_HW)
    expect = torch.zeros_like(on_bev)
    expect[1, :, h, w] = v
    torch.testing.assert_close(on_bev, expect)
    # RCA (Eq. 12) over the radar grid: with the sampling offsets at zero every query samples its own
    # reference point; only query h * W + w sees v (through value_proj, then W_rad)
    rca = RadarCrossAttention(C, heads=2, points=2).double()
    with torch.no_grad():
        rca.attn.sampling_offsets.bias.zero_()
        for lin in (rca.attn.value_proj, rca.output_proj):
            lin.bias.zero_()
    q = torch.randn(2, BEV_HW[0] * BEV_HW[1], C, dtype=torch.float64)
    out = rca(q, radar, bev_ref_points(*BEV_HW).double())
    ref = torch.zeros_like(out)
    ref[1, h * BEV_HW[1] + w] = rca.output_proj(rca.attn.value_proj(v))
    torch.testing.assert_close(out, ref)


def test_encoder_and_crisp_run_with_a_radar_grid_other_than_the_bev_grid():
    cfg = CRISPConfig(pc_range=PC, bev_h=BEV_HW[0], bev_w=BEV_HW[1], radar_pillar=0.4, dim=16, heads=2, layers=2,
                      ffn_dim=32, mig_groups=2, occ_bins=4, radar_pfn_dim=8, img_h=32, img_w=48, n_cam=2,
                      n_future=1, n_future_eval=1, w_tau=[1.0, 1.0])
    assert cfg.radar_hw == RAD_HW
    torch.manual_seed(0)
    model = CRISP(cfg)
    assert model.radar_encoder.radar_hw == RAD_HW
    B, T = 2, 2
    batch = {"images": torch.randn(B, T, 2, 3, 32, 48), "img_shape": (32, 48), "lidar2img": torch.eye(4).expand(B, T, 2, 4, 4).clone(),
             "ego_state": torch.randn(B, T, 5), "hist_cur_to_prev": torch.eye(4).expand(B, T, 4, 4).clone(),
             "radar": [[torch.tensor([[3.1, 1.7, 0.5, 1.0, 0.5, 0.0, 0.0]]) for _ in range(T)] for _ in range(B)]}
    f_rad = model.radar_encoder([r[0] for r in batch["radar"]], batch["ego_state"][:, 0],
                                F.interpolate(model.encoder.bev_pos().view(1, *BEV_HW, -1).permute(0, 3, 1, 2),
                                              size=RAD_HW, mode="bilinear", align_corners=False))
    assert f_rad.shape == (B, 16, *RAD_HW)
    bev = model.backbone(batch)
    assert bev.shape == (B, 16, *BEV_HW) and torch.isfinite(bev).all()
    bev.square().mean().backward()
    rca_grad = model.encoder.layers[0].rca.attn.value_proj.weight.grad
    assert rca_grad is not None and rca_grad.abs().sum() > 0
