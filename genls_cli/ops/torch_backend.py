"""The pure-PyTorch rasterizer: the readable specification of docs/design.md ("Rasterizer numerics").

Differentiable by autograd.

Three stages, as the C++ and CUDA kernels have them:

1. :func:`project` — EWA projection of 3D Gaussians to 2D means, conics, depths, radii.
2. :func:`bin_tiles` — the (tile, depth)-sorted list of Gaussians touching each 16x16 tile.
3. :func:`rasterize_pixels` — front-to-back alpha compositing, evaluated densely per tile (every
   pixel of a tile against every Gaussian of its list) with the stop rule reproduced exactly.

Exactness notes, so the kernels can match this bit for bit given the same stage inputs: ``exp``
is the polynomial ``genls_exp`` of ``csrc/genls_math.h`` evaluated with the same float32
operations, and transmittance is accumulated in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from genls_cli.ops import constants as C


@dataclass
class Projection:
    means2d: torch.Tensor  # (N, 2) pixels
    conics: torch.Tensor  # (N, 3) inverse 2D covariance (a, b, c) = [[a, b], [b, c]]
    depths: torch.Tensor  # (N,) camera-space z
    radii: torch.Tensor  # (N, 2) int32 screen extent in pixels; 0 = culled
    opacities: torch.Tensor  # (N,) opacity used for compositing (antialiasing applied)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz quaternions (normalised here) to (N, 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def project(
    means, quats, scales, opacities, viewmat, K, width: int, height: int, antialias: bool = False
) -> Projection:
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    depth_ok = (z > C.NEAR_PLANE) & (z < C.FAR_PLANE)
    zs = torch.where(depth_ok, z, torch.ones_like(z))  # safe divisor: culled rows get no gradient

    M = quat_to_rotmat(quats) * scales[:, None, :]  # R S
    cov3d = M @ M.transpose(1, 2)
    cov_cam = R @ cov3d @ R.T

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + C.FOV_MARGIN * tan_fovx
    lim_x_neg = cx / fx + C.FOV_MARGIN * tan_fovx
    lim_y_pos = (height - cy) / fy + C.FOV_MARGIN * tan_fovy
    lim_y_neg = cy / fy + C.FOV_MARGIN * tan_fovy
    tx = zs * torch.clamp(x / zs, min=-lim_x_neg, max=lim_x_pos)
    ty = zs * torch.clamp(y / zs, min=-lim_y_neg, max=lim_y_pos)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], -1).reshape(-1, 2, 3)
    cov2d = J @ cov_cam @ J.transpose(1, 2)
    a0, b, c0 = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det_orig = a0 * c0 - b * b
    a, c = a0 + C.EPS2D, c0 + C.EPS2D
    det = a * c - b * b
    det_ok = det > 0
    dets = torch.where(det_ok, det, torch.ones_like(det))
    conics = torch.stack([c / dets, -b / dets, a / dets], -1)
    if antialias:
        ratio = torch.where(det_ok, det_orig / dets, zero)
        pos = ratio > 0
        opac = opacities * torch.where(pos, torch.sqrt(torch.where(pos, ratio, torch.ones_like(ratio))), zero)
    else:
        opac = opacities

    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    with torch.no_grad():
        valid = depth_ok & det_ok & (opac >= C.ALPHA_MIN)
        o = torch.where(valid, opac, torch.ones_like(opac))
        extent = torch.clamp(torch.sqrt(2.0 * torch.log(o / C.ALPHA_MIN)), max=C.EXTENT_MAX)
        rx = torch.ceil(extent * torch.sqrt(torch.where(valid, a, zero)))
        ry = torch.ceil(extent * torch.sqrt(torch.where(valid, c, zero)))
        mx, my = means2d[:, 0], means2d[:, 1]
        valid &= (rx > 0) & (ry > 0)
        valid &= (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        radii = torch.stack([torch.where(valid, rx, zero), torch.where(valid, ry, zero)], -1).to(torch.int32)
    return Projection(means2d, conics, z, radii, opac)


def tile_ranges(means2d: torch.Tensor, radii: torch.Tensor, width: int, height: int):
    """Per Gaussian the tiles [x0, x1) x [y0, y1) it covers (empty for culled ones)."""
    ts = C.TILE_SIZE
    tiles_x, tiles_y = (width + ts - 1) // ts, (height + ts - 1) // ts
    m = means2d.detach()
    r = radii.to(m.dtype)
    x0 = torch.clamp(torch.floor((m[:, 0] - r[:, 0]) / ts), 0, tiles_x).long()
    x1 = torch.clamp(torch.ceil((m[:, 0] + r[:, 0]) / ts), 0, tiles_x).long()
    y0 = torch.clamp(torch.floor((m[:, 1] - r[:, 1]) / ts), 0, tiles_y).long()
    y1 = torch.clamp(torch.ceil((m[:, 1] + r[:, 1]) / ts), 0, tiles_y).long()
    visible = (radii[:, 0] > 0) & (radii[:, 1] > 0)
    x1 = torch.where(visible, x1, x0)
    return x0, x1, y0, y1, tiles_x, tiles_y


def bin_tiles(means2d, radii, depths, width: int, height: int):
    """(tile_offsets (T+1,), gauss_ids (M,)): for each tile, its Gaussians sorted by depth
    (ties by index), tiles in row-major order."""
    x0, x1, y0, y1, tiles_x, tiles_y = tile_ranges(means2d, radii, width, height)
    nx, ny = (x1 - x0).clamp(min=0), (y1 - y0).clamp(min=0)
    counts = nx * ny
    n_tiles = tiles_x * tiles_y
    dev = means2d.device
    gid = torch.repeat_interleave(torch.arange(len(counts), device=dev), counts)
    if gid.numel() == 0:
        return torch.zeros(n_tiles + 1, dtype=torch.long, device=dev), gid
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(gid.numel(), device=dev) - start[gid]
    tx = x0[gid] + local % nx[gid]
    ty = y0[gid] + local // nx[gid]
    tile = ty * tiles_x + tx
    # lexicographic (tile, depth, index): stable sorts from the least significant key
    order = torch.sort(depths.detach()[gid], stable=True).indices
    order = order[torch.sort(tile[order], stable=True).indices]
    gauss_ids = gid[order]
    tile_counts = torch.bincount(tile, minlength=n_tiles)
    offsets = torch.zeros(n_tiles + 1, dtype=torch.long, device=dev)
    offsets[1:] = torch.cumsum(tile_counts, 0)
    return offsets, gauss_ids


# genls_exp of csrc/genls_math.h, operation for operation (float32, each step rounded).
_EXP = C.parse_header(C.HEADER.with_name("genls_math.h"), prefix="GENLS_")


def _genls_exp_f32(x: torch.Tensor) -> torch.Tensor:
    e = _EXP
    x = torch.clamp(x, e["EXP_LO"], e["EXP_HI"])
    n = (x * e["LOG2E"] + e["ROUND_MAGIC"]) - e["ROUND_MAGIC"]
    r = x - n * e["LN2_HI"]
    r = r - n * e["LN2_LO"]
    z = r * r
    p = torch.full_like(r, e["EXP_P0"])
    for key in ("EXP_P1", "EXP_P2", "EXP_P3", "EXP_P4", "EXP_P5"):
        p = p * r + e[key]
    y = p * z + r + 1.0
    scale = ((n.to(torch.int32) + 127) << 23).view(torch.float32)
    return y * scale


class _Exp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        y = _genls_exp_f32(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, g):
        (y,) = ctx.saved_tensors
        return g * y


def _exp(x: torch.Tensor) -> torch.Tensor:
    """The rasterizer's exp: genls_exp for float32 (bit-identical to the kernels), torch.exp otherwise."""
    return _Exp.apply(x) if x.dtype == torch.float32 else torch.exp(x)


def rasterize_pixels(
    means2d,
    conics,
    opacities,
    features,
    background,
    radii,
    depths,
    width: int,
    height: int,
    max_elements: int = 1 << 22,
):
    """Composite (N, C) features front to back. Returns image (H, W, C) and alpha (H, W, 1)."""
    n, ch = features.shape
    dev, dt = features.device, features.dtype
    ts = C.TILE_SIZE
    offsets, gauss_ids = bin_tiles(means2d, radii, depths, width, height)
    tiles_x = (width + ts - 1) // ts
    counts = offsets[1:] - offsets[:-1]

    # pixel offsets inside a tile, row-major
    pix = torch.arange(ts * ts, device=dev)
    pi, pj = pix // ts, pix % ts
    image = torch.zeros(height * width, ch, dtype=dt, device=dev)
    t_final = torch.ones(height * width, dtype=dt, device=dev)

    # tiles sorted by length, so that each chunk pads its lists to similar lengths
    tiles = sorted(torch.nonzero(counts > 0).flatten().tolist(), key=lambda t: -int(counts[t]))
    counts_list = counts.tolist()
    chunks, cur, cur_k = [], [], 0
    for t in tiles:  # group tiles so that tiles x pixels x max-count stays under the budget
        k = max(cur_k, counts_list[t])
        if cur and (len(cur) + 1) * ts * ts * k > max_elements:
            chunks.append(cur)
            cur, k = [], counts_list[t]
        cur.append(t)
        cur_k = k
    if cur:
        chunks.append(cur)

    outs_idx, outs_img, outs_t = [], [], []
    for chunk in chunks:
        tl = torch.tensor(chunk, device=dev)
        cnt = counts[tl]
        kmax = int(cnt.max())
        slot = torch.arange(kmax, device=dev)
        in_list = slot[None, :] < cnt[:, None]  # (T, K)
        key = (offsets[tl][:, None] + slot[None, :]).clamp(max=max(gauss_ids.numel() - 1, 0))
        g = torch.where(in_list, gauss_ids[key], torch.zeros_like(key))  # (T, K)
        row = (tl // tiles_x) * ts
        col = (tl % tiles_x) * ts
        py = row[:, None] + pi[None, :]  # (T, P)
        px = col[:, None] + pj[None, :]
        inside = (py < height) & (px < width)

        m = means2d[g]  # (T, K, 2)
        con = conics[g]
        o = opacities[g]
        dx = m[:, None, :, 0] - (px[:, :, None].to(dt) + 0.5)  # (T, P, K)
        dy = m[:, None, :, 1] - (py[:, :, None].to(dt) + 0.5)
        a, b, c = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(o[:, None, :] * _exp(-sigma), max=C.ALPHA_MAX)
        valid = in_list[:, None, :] & (sigma >= 0) & (alpha >= C.ALPHA_MIN)
        one_minus = 1 - torch.where(valid, alpha, torch.zeros_like(alpha))
        acc = torch.float64 if dt == torch.float32 else dt
        incl = torch.cumprod(one_minus.to(acc), dim=-1)  # transmittance after each Gaussian
        included = valid & (incl > C.T_MIN)  # the stop rule: T (1 - alpha) <= T_MIN ends the pixel
        excl = torch.cat([torch.ones_like(incl[..., :1]), incl[..., :-1]], -1).to(dt)
        w = torch.where(included, alpha * excl, torch.zeros_like(alpha))  # (T, P, K)
        t_fin = torch.prod(torch.where(included, one_minus, torch.ones_like(one_minus)).to(acc), -1).to(dt)
        img = torch.einsum("tpk,tkc->tpc", w, features[g])
        flat = (py * width + px)[inside]
        outs_idx.append(flat)
        outs_img.append(img[inside])
        outs_t.append(t_fin[inside])

    if outs_idx:
        idx = torch.cat(outs_idx)
        image = image.index_put((idx,), torch.cat(outs_img))
        t_final = t_final.index_put((idx,), torch.cat(outs_t))
    if background is not None:
        image = image + t_final[:, None] * background[None, :]
    return image.reshape(height, width, ch), (1 - t_final).reshape(height, width, 1)
