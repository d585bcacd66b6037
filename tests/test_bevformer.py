"""BEVFormer checkpoints in our encoder: TSA and SCA read BEVFormer's weight layouts, and
`load_bevformer_state_dict` puts every encoder tensor where BEVFormer uses it.

The naive references below are transcriptions of BEVFormer's released modules, written from their
definitions (projects/mmdet3d_plugin/bevformer/modules/): the view shapes they give the linears'
outputs, in float64 with explicit loops and naive.py's bilinear sampler, linear and LayerNorm.
"""
import math
from types import SimpleNamespace

import pytest
import torch

from bev import BEVEncoder, DeformAttn, TemporalSelfAttention, bev_ref_points, load_bevformer_state_dict
from naive import DT, bilinear, layer_norm, lin, ref_2d

PC = [-6.0, -4.0, -5.0, 6.0, 4.0, 3.0]


def rand(g, *shape, scale=1.0):
    return torch.randn(*shape, generator=g, dtype=DT) * scale


def entry(sd, name):
    """The state-dict tensors name.weight and name.bias, read as a module's (LayerNorm eps 1e-5, BEVFormer's)."""
    return SimpleNamespace(weight=sd[name + ".weight"], bias=sd[name + ".bias"], eps=1e-5)


# --------------------------------------------------------------------------- TSA

def bevformer_tsa_state(g, C, heads, points):
    """BEVFormer's TemporalSelfAttention (num_levels=1, num_bev_queue=2) and the layer's norms.0,
    under their checkpoint names, random non-trivial values."""
    q, L = 2, 1
    return {"attentions.0.sampling_offsets.weight": rand(g, q * heads * L * points * 2, q * C, scale=0.2),
            "attentions.0.sampling_offsets.bias": rand(g, q * heads * L * points * 2, scale=1.5),
            "attentions.0.attention_weights.weight": rand(g, q * heads * L * points, q * C, scale=0.3),
            "attentions.0.attention_weights.bias": rand(g, q * heads * L * points),
            "attentions.0.value_proj.weight": rand(g, C, C, scale=0.3), "attentions.0.value_proj.bias": rand(g, C),
            "attentions.0.output_proj.weight": rand(g, C, C, scale=0.3), "attentions.0.output_proj.bias": rand(g, C),
            "norms.0.weight": 1 + rand(g, C, scale=0.1), "norms.0.bias": rand(g, C, scale=0.1)}


def bevformer_tsa(sd, heads, points, query, bev_pos, prev_bev, bev_query, H, W, shift):
    """BEVFormer's TSA (TemporalSelfAttention.forward) followed by the layer's norms.0, written out.

    query (bs, N, C): the layer input; bev_pos (1, N, C); prev_bev (bs, N, C) the rotated previous BEV;
    bev_query (bs, N, C): the encoder's initial query, the current queue entry in every layer
    (BEVFormerEncoder stacks [prev_bev, bev_query] once); shift (bs, 2): the can_bus shift of the
    history entry's reference points (hybird_ref_2d = [ref_2d + shift, ref_2d]).

        z = concat(value_hist, query + bev_pos)                                        (bs, N, 2C)
        sampling_offsets(z).view(bs, N, heads, queue=2, levels=1, points, 2)
        attention_weights(z).view(bs, N, heads, queue=2, levels * points), softmax over the last
        loc_e = ref_e + offset / (W, H);  out_e = sum_p w * bilinear(value_proj(value_e), loc_e)
        out = norms.0(query + output_proj(mean_e out_e))        (dropout off; the residual is the
              query without bev_pos; the LayerNorm sits in the layer, after the residual)

    BEVFormer takes value_hist = value[:bs] of the (bs * 2)-stacked queue, which is the history
    only for bs = 1 (for bs = 2 it is [prev_0, cur_0]); here, as in our TSA, each sample's offsets
    read its own history.
    """
    bs, N, C = query.shape
    d = C // heads
    z = torch.cat([prev_bev, query + bev_pos], -1)
    off = lin(z, entry(sd, "attentions.0.sampling_offsets")).view(bs, N, heads, 2, 1, points, 2)
    w = lin(z, entry(sd, "attentions.0.attention_weights")).view(bs, N, heads, 2, points).softmax(-1)
    ref = ref_2d(H, W)                                                      # (N, 2) as (x, y)
    out = torch.zeros(bs, N, C, dtype=DT)
    for e, value in enumerate((prev_bev, bev_query)):                       # queue: history, current
        v = lin(value, entry(sd, "attentions.0.value_proj"))
        for b in range(bs):
            ref_e = ref + shift[b] if e == 0 else ref
            img = v[b].T.reshape(C, H, W)
            for k in range(heads):
                loc = ref_e[:, None] + off[b, :, k, e, 0] / torch.tensor([W, H], dtype=DT)   # (N, P, 2)
                s = bilinear(img[k * d:(k + 1) * d], loc)                     # (N, P, d)
                out[b, :, k * d:(k + 1) * d] += 0.5 * (w[b, :, k, e][..., None] * s).sum(1)
    return layer_norm(query + lin(out, entry(sd, "attentions.0.output_proj")), entry(sd, "norms.0"))


def test_standard_tsa_loads_bevformer_tsa():
    """A plain load_state_dict of BEVFormer's TSA (and norms.0 into our TSA's own LayerNorm) gives
    BEVFormer's TSA: batch 2, a 3 x 5 grid, history present, the current entry Q^(0) != the layer
    input (our `cur_value`). Our history is ego-aligned before the TSA, so BEVFormer's shift is 0."""
    g = torch.Generator().manual_seed(0)
    C, heads, points, H, W, B = 16, 2, 3, 3, 5, 2
    sd = bevformer_tsa_state(g, C, heads, points)
    tsa = TemporalSelfAttention(C, heads, points, dropout=0.0, radar_prime=False, temporal_gate=False).double()
    ours = {k.replace("attentions.0.", ""): v for k, v in sd.items() if k.startswith("attentions.0.")}
    ours.update({"norm.weight": sd["norms.0.weight"], "norm.bias": sd["norms.0.bias"]})
    tsa.load_state_dict(ours)                                               # strict: every key ours
    N = H * W
    query, pos, hist, q0 = rand(g, B, N, C), rand(g, 1, N, C), rand(g, B, N, C), rand(g, B, N, C)
    out = tsa(query, pos, hist, None, (H, W), bev_ref_points(H, W, dtype=DT), cur_value=q0)
    ref = bevformer_tsa(sd, heads, points, query, pos, hist, q0, H, W, shift=torch.zeros(B, 2, dtype=DT))
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- SCA's deformable attention

def bevformer_msda3d_state(g, C, heads, levels, points):
    return {"sampling_offsets.weight": rand(g, heads * levels * points * 2, C, scale=0.2),
            "sampling_offsets.bias": rand(g, heads * levels * points * 2, scale=1.5),
            "attention_weights.weight": rand(g, heads * levels * points, C, scale=0.3),
            "attention_weights.bias": rand(g, heads * levels * points),
            "value_proj.weight": rand(g, C, C, scale=0.3), "value_proj.bias": rand(g, C)}


def bevformer_msda3d(sd, heads, levels, points, query, maps, ref):
    """BEVFormer's MSDeformableAttention3D (no output projection), written out.

    query (B, N, C); maps: per level (B, C, H_l, W_l); ref (B, N, A, 2): the A = num_Z_anchors
    projected pillar points.

        sampling_offsets(query).view(B, N, heads, levels, points, 2) / (W_l, H_l)
            .view(B, N, heads, levels, points // A, A, 2) + ref[:, :, None, None, None]    anchors inner
        attention_weights(query).view(B, N, heads, levels * points), softmax, .view(.., levels, points)
    """
    B, N, C = query.shape
    A = ref.shape[2]
    d = C // heads
    norm = torch.tensor([[m.shape[-1], m.shape[-2]] for m in maps], dtype=DT)  # (L, 2) as (W_l, H_l)
    off = lin(query, entry(sd, "sampling_offsets")).view(B, N, heads, levels, points, 2) / norm[:, None]
    loc = off.view(B, N, heads, levels, points // A, A, 2) + ref[:, :, None, None, None]
    loc = loc.view(B, N, heads, levels, points, 2)
    w = lin(query, entry(sd, "attention_weights")).view(B, N, heads, levels * points).softmax(-1)
    w = w.view(B, N, heads, levels, points)
    out = torch.zeros(B, N, C, dtype=DT)
    for b in range(B):
        for lvl, m in enumerate(maps):
            Hl, Wl = m.shape[-2:]
            v = lin(m[b].flatten(1).T, entry(sd, "value_proj")).T.reshape(C, Hl, Wl)
            for k in range(heads):
                s = bilinear(v[k * d:(k + 1) * d], loc[b, :, k, lvl])          # (N, P, d)
                out[b, :, k * d:(k + 1) * d] += (w[b, :, k, lvl][..., None] * s).sum(1)
    return out


def test_sca_deform_attn_loads_msdeformable_attention_3d():
    """SCA's DeformAttn (4 pillar anchors, 8 points, 2 levels) with a plain load_state_dict of
    MSDeformableAttention3D's weights is MSDeformableAttention3D."""
    g = torch.Generator().manual_seed(1)
    C, heads, levels, points, A, B, N = 16, 2, 2, 8, 4, 2, 7
    sd = bevformer_msda3d_state(g, C, heads, levels, points)
    da = DeformAttn(C, heads, levels, points, n_anchors=A).double()
    da.load_state_dict(sd)
    maps = [rand(g, B, C, 4, 6), rand(g, B, C, 2, 3)]
    query = rand(g, B, N, C)
    ref = torch.rand(B, N, A, 2, generator=g, dtype=DT)
    value = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], 1)
    shapes = torch.tensor([m.shape[-2:] for m in maps])
    torch.testing.assert_close(da(query, value, shapes, ref), bevformer_msda3d(sd, heads, levels, points, query, maps, ref),
                               rtol=1e-10, atol=1e-10)


def test_deform_attn_init_per_anchor_and_point():
    """Our offset init read in BEVFormer's layout (heads, levels, points // A, A, 2): head k's
    direction times a * (P / A) + i + 1 for point i of anchor a (MSDeformableAttention3D's own init
    would give i * A + a + 1)."""
    heads, levels, points, A = 8, 2, 8, 4
    bias = DeformAttn(16, heads, levels, points, n_anchors=A).sampling_offsets.bias.view(heads, levels, points // A, A, 2)
    for k in range(heads):
        t = 2 * math.pi * k / heads
        direction = torch.tensor([math.cos(t), math.sin(t)])
        direction = direction / direction.abs().max()
        for a in range(A):
            for i in range(points // A):
                torch.testing.assert_close(bias[k, :, i, a], (a * points // A + i + 1) * direction.expand(levels, 2))


# --------------------------------------------------------------------------- load_bevformer_state_dict

def make_encoder(camera_only):
    kw = (dict(rendering="latent", render_layer=1, use_radar=False, radar_prime=False, temporal_gate=False)
          if camera_only else dict(rendering="multimodal"))
    return BEVEncoder(16, 2, 2, PC, (3, 5), n_levels=2, n_heights=4, tsa_points=3, sca_points=8, ffn_dim=24,
                      **kw).double()


def bevformer_encoder_state(g, C=16, heads=2, layers=2, levels=2, tsa_points=3, sca_points=8, ffn=24, N=15):
    """BEVFormer's encoder tensors, named as in its checkpoints (under pts_bbox_head.transformer.),
    with the shapes its modules give them, and the name of our tensor each one should land in."""
    shapes = {"bev_embedding.weight": ("bev_embedding.weight", (N, C))}
    for i in range(layers):
        e, o = f"encoder.layers.{i}.", f"layers.{i}."
        t, s = e + "attentions.0.", e + "attentions.1.deformable_attention."
        rows = {t + "sampling_offsets": (2 * heads * tsa_points * 2, 2 * C), t + "attention_weights": (2 * heads * tsa_points, 2 * C),
                t + "value_proj": (C, C), t + "output_proj": (C, C),
                s + "sampling_offsets": (heads * levels * sca_points * 2, C),
                s + "attention_weights": (heads * levels * sca_points, C), s + "value_proj": (C, C),
                e + "attentions.1.output_proj": (C, C), e + "ffns.0.layers.0.0": (ffn, C), e + "ffns.0.layers.1": (C, ffn),
                e + "norms.0": (C,), e + "norms.1": (C,), e + "norms.2": (C,)}
        ours = {"attentions.0.": "tsa.", "attentions.1.deformable_attention.": "sca.attn.",
                "attentions.1.output_proj": "sca.output_proj", "ffns.0.layers.0.0": "ffn.net.0",
                "ffns.0.layers.1": "ffn.net.3", "norms.0": "tsa.norm", "norms.1": "cross_norm", "norms.2": "norm"}
        for name, shape in rows.items():
            short = name[len(e):]
            prefix = next(p for p in ours if short.startswith(p))
            target = o + ours[prefix] + short[len(prefix):]
            shapes[name + ".weight"] = (target + ".weight", shape if len(shape) == 2 else (C,))
            shapes[name + ".bias"] = (target + ".bias", (shape[0],))
    return {k: (target, rand(g, *shape)) for k, (target, shape) in shapes.items()}


# file keys BEVFormer has and our encoder has no counterpart for
DECOYS = {"pts_bbox_head.positional_encoding.row_embed.weight": (3, 8),
          "pts_bbox_head.transformer.can_bus_mlp.0.weight": (8, 18),
          "pts_bbox_head.transformer.level_embeds": (4, 16),
          "pts_bbox_head.transformer.decoder.layers.0.attentions.1.sampling_offsets.weight": (64, 16),
          "img_backbone.conv1.weight": (4, 3, 7, 7)}


def file_name(key, prefix):
    """BEVFormer's checkpoint name: the BEV embedding belongs to the head, the encoder to the transformer."""
    if key.startswith("bev_embedding"):
        return prefix.replace("transformer.", "") + key
    return prefix + key


@pytest.mark.parametrize("prefix", ["", "pts_bbox_head.transformer.", "module.pts_bbox_head.transformer."])
@pytest.mark.parametrize("camera_only", [True, False])
def test_load_bevformer_state_dict_places_every_tensor(prefix, camera_only):
    g = torch.Generator().manual_seed(2)
    enc = make_encoder(camera_only)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    tensors = bevformer_encoder_state(g)
    sd = {file_name(k, prefix): v for k, (_, v) in tensors.items()}
    sd.update({k: torch.zeros(s, dtype=DT) for k, s in DECOYS.items()})
    report = load_bevformer_state_dict(enc, sd)
    after = enc.state_dict()
    expected = {target: v for target, v in tensors.values() if camera_only or ".cross_norm." not in target}
    for target, v in expected.items():
        assert torch.equal(after[target], v), target
    assert sorted(report["loaded"]) == sorted(expected)
    assert set(report["missing"]) == set(after) - set(expected)
    for name in set(after) - set(expected):
        assert torch.equal(after[name], before[name]), name                 # untouched
    unused = set(DECOYS) | ({file_name(k, prefix) for k in tensors if ".norms.1." in k} if not camera_only else set())
    assert set(report["unused"]) == unused
    missing = report["missing"]
    for ours_only in ("row_embed.weight", "col_embed.weight", "ego_mlp.0.weight"):
        assert ours_only in missing
    if camera_only:
        assert any(".latent." in k for k in missing)                        # ViDAR's rendering: not BEVFormer's
    else:
        for i in range(2):
            for k in (f"layers.{i}.tsa.radar_proj.weight", f"layers.{i}.tsa.radar_gate.weight",
                      f"layers.{i}.tsa.temporal_gate_mlp.0.weight", f"layers.{i}.rca.attn.sampling_offsets.weight",
                      f"layers.{i}.rca.output_proj.weight", f"layers.{i}.mig.phi.cam.0.weight"):
                assert k in missing, k


def test_load_bevformer_state_dict_shape_mismatch_raises():
    g = torch.Generator().manual_seed(3)
    enc = make_encoder(camera_only=True)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    sd = {"pts_bbox_head.transformer." + k: v for k, (_, v) in bevformer_encoder_state(g).items()}
    key = "pts_bbox_head.transformer.encoder.layers.1.attentions.0.sampling_offsets.weight"
    sd[key] = rand(g, 2 * 4 * 3 * 2, 32)                                    # 4 heads: ours has 2
    with pytest.raises(ValueError, match=r"layers\.1\.attentions\.0\.sampling_offsets\.weight.*\(48, 32\).*\(24, 32\)"):
        load_bevformer_state_dict(enc, sd)
    for k, v in enc.state_dict().items():
        assert torch.equal(v, before[k]), k                                 # nothing loaded
