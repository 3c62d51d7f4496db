// The rasterizer's numerical constants (docs/design.md, "Rasterizer numerics"): the single source for all three
// backends. The C++ and CUDA kernels include this header; genls_cli/ops/constants.py parses it
// for the torch backend. Keep every value a plain literal or a quotient of two literals.
#pragma once

#define GENLS_TILE_SIZE 16             // tiles are TILE_SIZE x TILE_SIZE pixels
#define GENLS_NEAR_PLANE 0.01          // cull unless NEAR_PLANE < depth < FAR_PLANE
#define GENLS_FAR_PLANE 1e10
#define GENLS_EPS2D 0.3f               // low-pass blur added to the 2D covariance diagonal
#define GENLS_FOV_MARGIN 0.3f          // clamp x/z to the view frustum widened by this * tan(fov/2)
#define GENLS_ALPHA_MIN (1.0f / 255.0f)  // skip a Gaussian at a pixel when alpha < ALPHA_MIN
#define GENLS_ALPHA_MAX 0.99f          // alpha is clamped to at most ALPHA_MAX
#define GENLS_T_MIN 1e-4               // stop when transmittance * (1 - alpha) <= T_MIN (compared in double)
#define GENLS_EXTENT_MAX 3.33f         // screen extent: min(EXTENT_MAX, sqrt(2 ln(opacity / ALPHA_MIN))) sigmas
