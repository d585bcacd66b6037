"""CRISP's future prediction decoder (ViDAR's, Eq. (16)-(17)).

The decoder rolls the backbone's B_t^fused forward in time, one future frame per step, and predicts
the occupancy logits O^_{t+tau} (Z, H, W) of each frame. Reading points from them along rays
(ViDAR's protocol) is losses.occupancy_to_points. Depends on torch and bev.py.
"""
import torch
import torch.nn as nn
import torch.utils.checkpoint

from bev import DeformAttn, bev_cell_centres, bev_ref_points


# ---- future prediction decoder (Eq. 16-17) ----

def ego_motion_vector(cur_to_prev):
    """e_ego input of Eq. (16): [dx, dy, dz, dyaw] of frame b's origin and heading in frame a,
    (B, 4), from cur_to_prev (B, 4, 4) mapping frame b into frame a (the decoder passes dT_{t -> t+tau},
    b = t + tau, a = t)."""
    t = cur_to_prev[:, :3, 3]
    dyaw = torch.atan2(cur_to_prev[:, 1, 0], cur_to_prev[:, 0, 0])
    return torch.cat([t, dyaw[:, None]], -1)


class FutureDecoderLayer(nn.Module):
    """Deformable self-attention over the future queries -> LN -> deformable cross-attention over
    the previous BEV state -> LN -> FFN -> LN (ViDAR's layer; post-norm like BEVFormer). As in
    ViDAR, the BEV positional encoding `query_pos` is added to the query that predicts the offsets
    and weights of both attentions; values and residuals are taken without it."""

    def __init__(self, dim, heads, points=4, ffn_dim=None, dropout=0.1):
        super().__init__()
        self.self_attn, self.self_proj = DeformAttn(dim, heads, 1, points), nn.Linear(dim, dim)
        self.cross_attn, self.cross_proj = DeformAttn(dim, heads, 1, points), nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim or 2 * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dim or 2 * dim, dim))
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(3)])
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, prev, query_pos, shapes, ref_self, ref_cross):
        """query (B, N, C); prev (B, N, C); query_pos (1|B, N, C); ref_self (B, N, 1, 2),
        ref_cross (B, N, 1, 2) in [0, 1]."""
        q = self.norms[0](query + self.dropout(self.self_proj(
            self.self_attn(query + query_pos, query, shapes, ref_self))))
        q = self.norms[1](q + self.dropout(self.cross_proj(self.cross_attn(q + query_pos, prev, shapes, ref_cross))))
        return self.norms[2](q + self.dropout(self.ffn(q)))


class FutureDecoder(nn.Module):
    """ViDAR-style autoregressive future decoder, Eq. (16)-(17).

    Eq. (16)  B^_{t+tau} = Psi_pred(B_{t+tau-1}, e_ego(dT_{t -> t+tau})),  tau = 1..T_fut
    Eq. (17)  O^_{t+tau} in R^{H x W x Z}  (stored as logits (B, Z, H, W))

    Step 1 reads the backbone's B_t^fused, each later step the previous step's prediction (plus a
    learned "previous frame" embedding). Queries are a learned BEV embedding plus an MLP of the
    ego motion e_ego = [dx, dy, dz, dyaw] of dT_{t -> t+tau}, the cumulative motion from the current
    frame t to the future frame, as Eq. (16) writes (ViDAR feeds the one-step motion instead; see
    README). The BEV handed from step to step is the previous frame's, so the cross-attention
    reference points are the future frame's cell centres mapped into frame t+tau-1 by the one-step
    motion dT_{t+tau-1 -> t+tau} (ViDAR): the decoder reasons in each future ego frame. A learned
    row/column positional encoding is the query_pos of both attentions (ViDAR). One occupancy head
    Linear(C, Z) serves every frame, tau = 0 (the auxiliary current frame, on B_t^fused) included,
    as ViDAR's.
    """

    def __init__(self, dim, heads, pc_range, bev_hw, n_bins=16, layers=3, points=4, ffn_dim=None,
                 dropout=0.1):
        super().__init__()
        H, W = bev_hw
        self.pc_range, self.bev_hw, self.n_bins = list(pc_range), (H, W), n_bins
        self.query_embed = nn.Embedding(H * W, dim)
        self.row_embed = nn.Embedding(H, dim // 2)                          # query_pos (ViDAR's
        self.col_embed = nn.Embedding(W, dim - dim // 2)                    # learned encoding)
        self.prev_embed = nn.Parameter(torch.zeros(dim))
        self.ego_mlp = nn.Sequential(nn.Linear(4, 128), nn.ReLU(inplace=True), nn.Linear(128, dim),
                                     nn.ReLU(inplace=True), nn.LayerNorm(dim))
        self.layers = nn.ModuleList([FutureDecoderLayer(dim, heads, points, ffn_dim, dropout)
                                     for _ in range(layers)])
        self.occ_head = nn.Linear(dim, n_bins)                              # every frame, tau = 0..T
        self.register_buffer("ref_2d", bev_ref_points(H, W), persistent=False)
        self.grad_checkpoint = False      # recompute each layer in backward (the paper preset's 40k queries
                                          # x 3 layers x 3 steps of attention samples are GBs of activations)
        # float64 (cast at use): the reference points of a float64 model are exact, not float32-rounded
        self.register_buffer("centres", bev_cell_centres(pc_range, H, W, dtype=torch.float64).view(H * W, 2),
                             persistent=False)

    def query_pos(self):
        """query_pos (1, N, C): concat(row_embed[h], col_embed[w]) at index h * W + w."""
        H, W = self.bev_hw
        pos = torch.cat([self.row_embed.weight[:, None].expand(H, W, -1),
                         self.col_embed.weight[None].expand(H, W, -1)], -1)  # (H, W, C)
        return pos.view(1, H * W, -1)

    def cross_ref_points(self, cur_to_prev):
        """Cross-attention reference points (B, N, 1, 2) in [0, 1]: the cell centres of frame k
        mapped into frame k-1 by cur_to_prev (B, 4, 4) (frame k -> frame k-1), normalised."""
        x_min, y_min, _, x_max, y_max, _ = self.pc_range
        T = cur_to_prev.to(torch.float64)
        xy_prev = torch.einsum("bij,nj->bni", T[:, :2, :2], self.centres.to(T)) + T[:, None, :2, 3]
        lo, span = T.new_tensor([x_min, y_min]), T.new_tensor([x_max - x_min, y_max - y_min])
        return ((xy_prev - lo) / span)[:, :, None].to(cur_to_prev.dtype)     # (B, N, 1, 2)

    def _to_logits(self, x):
        B, N, _ = x.shape
        H, W = self.bev_hw
        return self.occ_head(x).transpose(1, 2).reshape(B, self.n_bins, H, W)   # (B, Z, H, W)

    def forward(self, bev, fut_cur_to_prev, n_future):
        """bev (B, C, H, W) = B_t^fused; fut_cur_to_prev (B, >= n_future, 4, 4), entry k maps frame
        t+k+1 into frame t+k. Returns a list of n_future + 1 occupancy logits (B, Z, H, W), tau = 0..n_future."""
        B, C, H, W = bev.shape
        if (H, W) != self.bev_hw:
            raise ValueError(f"bev: expected (B, C, {self.bev_hw[0]}, {self.bev_hw[1]}), got {tuple(bev.shape)}")
        if fut_cur_to_prev.dim() != 4 or fut_cur_to_prev.shape[0] != B or fut_cur_to_prev.shape[1] < n_future \
                or fut_cur_to_prev.shape[2:] != (4, 4):
            raise ValueError(f"fut_cur_to_prev: expected shape ({B}, >= {n_future}, 4, 4), "
                             f"got {tuple(fut_cur_to_prev.shape)}")
        state = bev.flatten(2).transpose(1, 2)                               # (B, N, C)
        logits = [self._to_logits(state)]                                    # tau = 0, same head
        shapes = torch.tensor([[H, W]], device=bev.device)
        ref_self = self.ref_2d[None, :, None].to(bev.dtype).expand(B, -1, -1, -1)   # (B, N, 1, 2)
        pos = self.query_pos()
        cum = torch.eye(4, dtype=bev.dtype, device=bev.device).expand(B, 4, 4)   # frame t -> t
        for tau in range(n_future):
            step = fut_cur_to_prev[:, tau].to(bev.dtype)                     # frame t+tau+1 -> t+tau
            cum = cum @ step                                                 # frame t+tau+1 -> t
            ref_cross = self.cross_ref_points(step)
            query = self.query_embed.weight[None] + self.ego_mlp(ego_motion_vector(cum))[:, None]
            prev = state + self.prev_embed
            for layer in self.layers:
                if self.grad_checkpoint and torch.is_grad_enabled():         # CRISPConfig.grad_checkpoint
                    query = torch.utils.checkpoint.checkpoint(layer, query, prev, pos, shapes, ref_self,
                                                              ref_cross, use_reentrant=False)
                else:
                    query = layer(query, prev, pos, shapes, ref_self, ref_cross)
            state = query                                                    # Eq. (16): B^_{t+tau}
            logits.append(self._to_logits(state))                           # Eq. (17)
        return logits
