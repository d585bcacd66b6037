"""One vectorised ray caster for the synthetic world's sensors (data.py): the first hit of rays from one
origin against oriented boxes and the ground plane, for the cameras, the LiDAR and the radars' visibility.
Boxes are culled per ray by their azimuth interval (`box_azimuths`) against the rays sorted by azimuth
(`azimuth_sort`), so each ray is tested only against the boxes in its direction.
"""
import numpy as np

from world import box_corners_xy, wrap_angle

F32 = np.float32


def box_azimuths(origin, center, half, yaw, margin=1e-3, corners=None):
    """Azimuth interval [lo, hi] (K,), lo in [-pi, pi), 0 < hi - lo <= 2 pi, that each box
    footprint covers as seen from origin (3,); the full circle when origin is inside. corners: the
    footprints' box_corners_xy, if already computed."""
    rel = (box_corners_xy(center, half, yaw) if corners is None else corners) - origin[:2]   # (K, 4, 2)
    az_c = np.arctan2(center[:, 1] - origin[1], center[:, 0] - origin[0])
    dev = wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - az_c[:, None])  # (K, 4)
    lo, width = az_c + dev.min(1) - margin, dev.max(1) - dev.min(1) + 2 * margin
    c, s = np.cos(yaw), np.sin(yaw)
    d = origin[:2] - center[:, :2]
    inside = (np.abs(c * d[:, 0] + s * d[:, 1]) <= half[:, 0]) & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= half[:, 1])
    return np.where(inside, -np.pi, wrap_angle(lo)), np.where(inside, np.pi, wrap_angle(lo) + width)


def azimuth_sort(dirs):
    """Precomputable ray ordering for `cast_rays`: (ray index, azimuth) sorted, twice around."""
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(az, kind="stable")
    return np.concatenate([order, order]), np.concatenate([az[order], az[order] + 2 * np.pi])


def cast_rays(origin, dirs, center, half, yaw, max_dist=np.inf, sort=None, az=None):
    """First hit of rays from one origin against oriented boxes and the ground plane z = 0.

    origin (3,) above the ground, dirs (R, 3) unit directions; boxes: center (K, 3),
    half extents (K, 3), yaw (K,) about z; all in one frame. Slab test in each box's frame,
    only for (ray, box) pairs whose azimuths overlap (boxes sorted-interval culling).
    Returns t (R,) hit distance (inf for none), idx (R,) int64 box index / -1 ground /
    -2 sky (nothing within max_dist), normal (R, 3) unit outward normal of the hit face.
    A box that contains the origin is not seen. az: the boxes' box_azimuths from origin, if known.
    """
    R, K = len(dirs), len(center)
    if dirs.shape != (R, 3) or center.shape != (K, 3) or half.shape != (K, 3) or yaw.shape != (K,):
        raise ValueError(f"need dirs (R, 3), center/half (K, 3), yaw (K,); got {dirs.shape}, {center.shape}, "
                         f"{half.shape}, {yaw.shape}")
    o = np.asarray(origin, F32)
    t_best = np.full(R, np.inf, F32)
    idx = np.full(R, -2, np.int64)
    normal = np.zeros((R, 3), F32)
    if K:
        r, b = _ray_box_pairs(o, dirs, center, half, yaw, max_dist, sort, az)
        c, s = np.cos(yaw).astype(F32), np.sin(yaw).astype(F32)
        rel = (o - center).astype(F32)                              # (K, 3) origin in box frames
        o_loc = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        slab_lo, slab_hi = (-half - o_loc).astype(F32), (half - o_loc).astype(F32)
        d = dirs[r]
        cb, sb = c[b], s[b]
        d_loc = np.stack([cb * d[:, 0] + sb * d[:, 1], -sb * d[:, 0] + cb * d[:, 1], d[:, 2]], 1)  # (P, 3)
        d_loc[np.abs(d_loc) < 1e-9] = 1e-9                          # no 0 * inf = nan
        t1, t2 = slab_lo[b] / d_loc, slab_hi[b] / d_loc
        t_near = np.minimum(t1, t2)                                 # (P, 3) entry per slab
        axis = t_near.argmax(1)
        tn = np.take_along_axis(t_near, axis[:, None], 1)[:, 0]
        hit = (tn <= np.maximum(t1, t2).min(1)) & (tn > 1e-4) & (tn <= max_dist)
        r, b, tn, axis, d_loc = r[hit], b[hit], tn[hit], axis[hit], d_loc[hit]
        np.minimum.at(t_best, r, tn)
        win = tn == t_best[r]
        r, b, axis = r[win], b[win], axis[win]
        sign = -np.sign(d_loc[win][np.arange(len(r)), axis])        # face looks back at the ray
        n_loc = np.zeros((len(r), 3), F32)
        n_loc[np.arange(len(r)), axis] = sign
        idx[r] = b
        normal[r] = np.stack([c[b] * n_loc[:, 0] - s[b] * n_loc[:, 1],
                              s[b] * n_loc[:, 0] + c[b] * n_loc[:, 1], n_loc[:, 2]], 1)
    down = dirs[:, 2] < -1e-6
    t_g = np.where(down, -o[2] / np.where(down, dirs[:, 2], -1), np.inf).astype(F32)
    ground = (t_g < t_best) & (t_g <= max_dist)
    t_best[ground], idx[ground], normal[ground] = t_g[ground], -1, (0, 0, 1)
    return t_best, idx, normal


def _ray_box_pairs(o, dirs, center, half, yaw, max_dist, sort, az):
    """cast_rays' culling: the (ray, box) pairs whose azimuths overlap, boxes within max_dist of o only
    -> ray index r (P,), box index b (P,)."""
    R, K = len(dirs), len(center)
    order_ext, az_ext = azimuth_sort(dirs) if sort is None else sort
    near = np.hypot(center[:, 0] - o[0], center[:, 1] - o[1]) - np.hypot(half[:, 0], half[:, 1]) <= max_dist
    if az is not None:
        lo, hi = az
    elif near.all():
        lo, hi = box_azimuths(o, center, half, yaw)
    else:                                                       # boxes out of reach get no pairs
        lo, hi = np.zeros(K), np.zeros(K)
        lo[near], hi[near] = box_azimuths(o, center[near], half[near], yaw[near])
    start, end = np.searchsorted(az_ext, lo), np.searchsorted(az_ext, hi, side="right")
    count = np.where(near, np.minimum(end - start, R), 0)
    b = np.repeat(np.arange(K), count)                          # (P,) box of each pair
    first = np.cumsum(count) - count
    return order_ext[start[b] + np.arange(len(b)) - first[b]], b   # (P,) ray of each pair, its box
