"""Autograd wrappers around the compiled kernels. The CPU and CUDA modules expose the same five
functions (project_forward/backward, bin_tiles, rasterize_forward/backward), so one pair of
autograd Functions serves both."""

from __future__ import annotations

import torch


def _zeros_if_none(grad, like):
    return torch.zeros_like(like) if grad is None else grad.contiguous()


class ProjectFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, antialias, mod):
        means2d, conics, depths, radii, opac = mod.project_forward(
            means, quats, scales, opacities, viewmat, K, width, height, antialias
        )
        ctx.save_for_backward(means, quats, scales, opacities, viewmat, K, radii)
        ctx.meta = (width, height, antialias, mod)
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, radii, opac

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_radii, v_opac):
        means, quats, scales, opacities, viewmat, K, radii = ctx.saved_tensors
        width, height, antialias, mod = ctx.meta
        n = means.shape[0]
        v_means2d = _zeros_if_none(v_means2d, means[:, :2])
        v_conics = _zeros_if_none(v_conics, means)
        v_depths = _zeros_if_none(v_depths, opacities)
        v_opac = _zeros_if_none(v_opac, opacities)
        assert v_means2d.shape == (n, 2)
        v_means, v_quats, v_scales, v_opacities = mod.project_backward(
            means,
            quats,
            scales,
            opacities,
            viewmat,
            K,
            width,
            height,
            antialias,
            radii,
            v_means2d,
            v_conics,
            v_depths,
            v_opac,
        )
        return v_means, v_quats, v_scales, v_opacities, None, None, None, None, None, None


class RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, features, background, radii, depths, width, height, mod):
        tile_offsets, gauss_ids, key_slot, gauss_offsets = mod.bin_tiles(means2d, radii, depths, width, height)
        bg = background if background is not None else features.new_zeros(0)
        image, t_final, last = mod.rasterize_forward(
            means2d, conics, opac, features, bg, radii, tile_offsets, gauss_ids, width, height
        )
        ctx.save_for_backward(
            means2d, conics, opac, features, bg, radii, tile_offsets, gauss_ids, key_slot, gauss_offsets, t_final, last
        )
        ctx.meta = (width, height, mod, background is not None)
        alpha = (1.0 - t_final).to(features.dtype).unsqueeze(-1)
        return image, alpha

    @staticmethod
    def backward(ctx, v_image, v_alpha):
        (
            means2d,
            conics,
            opac,
            features,
            bg,
            radii,
            tile_offsets,
            gauss_ids,
            key_slot,
            gauss_offsets,
            t_final,
            last,
        ) = ctx.saved_tensors
        width, height, mod, has_bg = ctx.meta
        v_image = _zeros_if_none(v_image, features.new_zeros(height, width, features.shape[1]))
        v_alpha = _zeros_if_none(v_alpha, features.new_zeros(height, width, 1))[..., 0].contiguous()
        v_means2d, v_conics, v_opac, v_features = mod.rasterize_backward(
            means2d,
            conics,
            opac,
            features,
            bg,
            radii,
            tile_offsets,
            gauss_ids,
            key_slot,
            gauss_offsets,
            t_final,
            last,
            v_image,
            v_alpha,
            width,
            height,
        )
        v_bg = None
        if has_bg and ctx.needs_input_grad[4]:
            v_bg = (t_final.to(v_image.dtype)[..., None] * v_image).sum((0, 1))
        return v_means2d, v_conics, v_opac, v_features, v_bg, None, None, None, None, None


def project(mod, means, quats, scales, opacities, viewmat, K, width, height, antialias):
    return ProjectFn.apply(means, quats, scales, opacities, viewmat, K, width, height, antialias, mod)


def rasterize_pixels(mod, means2d, conics, opac, features, background, radii, depths, width, height):
    return RasterizeFn.apply(means2d, conics, opac, features, background, radii, depths, width, height, mod)
