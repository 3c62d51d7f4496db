// The CUDA backend's kernels: projection, tile binning and compositing, with the semantics of
// cpu_raster.cpp decision for decision (docs/design.md, "Rasterizer numerics").
//
// This file includes no torch header, so nvcc compiles only the kernels; cuda_raster.cpp holds the
// bindings, allocates every tensor and calls the launchers below on the current stream.
//
// Exactness: the extension is compiled with --fmad=false (see build.py), so every float expression
// here and in genls_math.h is rounded operation by operation as the CPU kernel (-ffp-contract=off)
// and the torch reference round it. Division and sqrt are IEEE (nvcc's default -prec-div/-prec-sqrt)
// and transmittance is kept in double, so given the same projected inputs the skip and stop
// decisions, t_final, last, and (accumulation order being the same per pixel) the image agree
// bit for bit with the CPU kernel. Only logf in the projection's screen extent is not correctly
// rounded on the GPU; it can move a radius by one pixel in rare cases (which can change `last`
// counts and tile lists, never an image pixel by more than a below-1/255 alpha).
#include <cstdint>

#include <cuda_runtime.h>

#include "genls_constants.h"
#include "genls_math.h"

// Every launch goes through this macro, so that tests/cuda_emu can run this file's kernels on the
// host (fibers for threads) to check their logic on machines without a GPU.
#ifndef GENLS_LAUNCH
#define GENLS_LAUNCH(kernel, grid, block, stream) kernel<<<(grid), (block), 0, (stream)>>>
#endif

namespace {

constexpr int TS = GENLS_TILE_SIZE;
constexpr int BLOCK = TS * TS;  // one thread per pixel of a tile; also the shared-memory batch size
constexpr unsigned FULL_MASK = 0xffffffffu;

__device__ __forceinline__ float warp_sum(float v) {
  for (int off = 16; off > 0; off >>= 1) v += __shfl_down_sync(FULL_MASK, v, off);
  return v;
}

// ---------------------------------------------------------------------------- projection

__global__ void project_forward_kernel(int64_t n, const float* __restrict__ means, const float* __restrict__ quats,
                                       const float* __restrict__ scales, const float* __restrict__ opacities,
                                       genls::Camera cam, bool antialias, float* __restrict__ means2d,
                                       float* __restrict__ conics, float* __restrict__ depths,
                                       int* __restrict__ radii, float* __restrict__ opac) {
  const int64_t g = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (g >= n) return;
  genls::ProjCache k;
  genls::Projected p;
  const bool ok = genls::project_core(means + 3 * g, quats + 4 * g, scales + 3 * g, opacities[g], cam, antialias, k, p);
  depths[g] = k.z;  // reported for every Gaussian, as on the CPU
  if (ok) genls::store_projected(p, g, means2d, conics, opac, radii);  // else the outputs stay zero
}

__global__ void project_backward_kernel(int64_t n, const float* __restrict__ means, const float* __restrict__ quats,
                                        const float* __restrict__ scales, const float* __restrict__ opacities,
                                        genls::Camera cam, bool antialias, const int* __restrict__ radii,
                                        const float* __restrict__ v_means2d, const float* __restrict__ v_conics,
                                        const float* __restrict__ v_depths, const float* __restrict__ v_opac,
                                        float* __restrict__ v_means, float* __restrict__ v_quats,
                                        float* __restrict__ v_scales, float* __restrict__ v_opacities) {
  const int64_t g = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (g >= n) return;
  if (radii[2 * g] <= 0 || radii[2 * g + 1] <= 0) return;
  genls::ProjCache k;
  genls::Projected p;
  if (!genls::project_core(means + 3 * g, quats + 4 * g, scales + 3 * g, opacities[g], cam, antialias, k, p)) return;
  // one thread owns Gaussian g's outputs: plain adds, no atomics
  genls::project_backward_core(scales + 3 * g, opacities[g], cam, antialias, k, v_means2d[2 * g], v_means2d[2 * g + 1],
                               v_conics[3 * g], v_conics[3 * g + 1], v_conics[3 * g + 2], v_depths[g], v_opac[g],
                               v_means + 3 * g, v_quats + 4 * g, v_scales + 3 * g, v_opacities + g);
}

// ---------------------------------------------------------------------------- tile binning

// The tiles [x0, x1) x [y0, y1) of every Gaussian, exactly as cpu_raster.cpp's bin_tiles computes
// them, and the number of keys it contributes.
__global__ void tile_rects_kernel(int64_t n, const float* __restrict__ means2d, const int* __restrict__ radii,
                                  int tiles_x, int tiles_y, int* __restrict__ rects, int64_t* __restrict__ counts) {
  const int64_t g = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (g >= n) return;
  int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
  if (radii[2 * g] > 0 && radii[2 * g + 1] > 0) {
    const float rx = (float)radii[2 * g], ry = (float)radii[2 * g + 1];
    const float mx = means2d[2 * g], my = means2d[2 * g + 1];
    x0 = min(max((int)floorf((mx - rx) / (float)TS), 0), tiles_x);
    x1 = min(max((int)ceilf((mx + rx) / (float)TS), 0), tiles_x);
    y0 = min(max((int)floorf((my - ry) / (float)TS), 0), tiles_y);
    y1 = min(max((int)ceilf((my + ry) / (float)TS), 0), tiles_y);
  }
  rects[4 * g] = x0;
  rects[4 * g + 1] = x1;
  rects[4 * g + 2] = y0;
  rects[4 * g + 3] = y1;
  counts[g] = (int64_t)max(0, x1 - x0) * max(0, y1 - y0);
}

// Keys in Gaussian-major order (Gaussian g's keys at gauss_offsets[g] ..): (tile << 32) | depth
// bits. Depths of visible Gaussians are > NEAR_PLANE > 0, and the bits of positive floats order
// like the floats, so a stable sort of these keys orders by (tile, depth, Gaussian index).
__global__ void fill_keys_kernel(int64_t n, const int* __restrict__ rects, const int64_t* __restrict__ gauss_offsets,
                                 const float* __restrict__ depths, int tiles_x, int64_t* __restrict__ keys,
                                 int64_t* __restrict__ key_gid) {
  const int64_t g = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (g >= n) return;
  const int x0 = rects[4 * g], x1 = rects[4 * g + 1], y0 = rects[4 * g + 2], y1 = rects[4 * g + 3];
  const uint64_t dbits = (uint64_t)__float_as_uint(depths[g]);
  int64_t k = gauss_offsets[g];
  for (int ty = y0; ty < y1; ++ty)
    for (int tx = x0; tx < x1; ++tx, ++k) {
      const uint64_t tile = (uint64_t)((int64_t)ty * tiles_x + tx);
      keys[k] = (int64_t)((tile << 32) | dbits);
      key_gid[k] = g;
    }
}

// tile_offsets[t] = the first sorted key of tile >= t; tile_offsets[n_tiles] = M. The array starts
// zeroed, which is right for the tiles before the first key (and everywhere when M = 0).
__global__ void tile_offsets_kernel(int64_t m, const int64_t* __restrict__ sorted_keys, int64_t n_tiles,
                                    int64_t* __restrict__ tile_offsets) {
  const int64_t k = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (k >= m) return;
  const int64_t tile = sorted_keys[k] >> 32;
  const int64_t prev = k == 0 ? -1 : (sorted_keys[k - 1] >> 32);
  for (int64_t t = prev + 1; t <= tile; ++t) tile_offsets[t] = k;
  if (k == m - 1)
    for (int64_t t = tile + 1; t <= n_tiles; ++t) tile_offsets[t] = m;
}

// ---------------------------------------------------------------------------- compositing

struct RasterArgs {
  const float* __restrict__ means2d;
  const float* __restrict__ conics;
  const float* __restrict__ opac;
  const float* __restrict__ feat;
  const float* __restrict__ bg;  // nullptr: no background
  const int64_t* __restrict__ tile_offsets;
  const int64_t* __restrict__ gauss_ids;
  int C, W, H, tiles_x;
};

// One block per 16x16 tile, one thread per pixel. The tile's Gaussians are walked front to back in
// batches of BLOCK: each thread loads one Gaussian's mean, conic, opacity and id into shared
// memory, then every thread walks the batch for its pixel with the CPU kernel's rules.
//
// CM > 0: the C <= CM channels are accumulated in registers (the loops unroll to CM). CM == 0: any
// C, accumulated in the output row in global memory (image must be zeroed). Both use one sort and
// one alpha walk; the per-pixel accumulation order, hence the result, is the same in both.
template <int CM>
__global__ void __launch_bounds__(BLOCK) rasterize_forward_kernel(RasterArgs a, float* __restrict__ image,
                                                                  double* __restrict__ t_final,
                                                                  int* __restrict__ last) {
  __shared__ int s_id[BLOCK];
  __shared__ float2 s_mean[BLOCK];
  __shared__ float4 s_cono[BLOCK];  // conic a, b, c and opacity

  const int tile = blockIdx.x;
  const int tid = threadIdx.x;
  const int i = (tile / a.tiles_x) * TS + tid / TS, j = (tile % a.tiles_x) * TS + tid % TS;
  const bool inside = i < a.H && j < a.W;
  const int64_t pix = inside ? (int64_t)i * a.W + j : 0;  // pixels past the edge touch no memory
  const int C = a.C;
  const float px = (float)j + 0.5f, py = (float)i + 0.5f;

  const int64_t start = a.tile_offsets[tile], end = a.tile_offsets[tile + 1];
  double T = 1.0;
  int lst = 0;
  bool done = !inside;  // pixels past the image edge take part in loading only
  float acc[CM > 0 ? CM : 1];
#pragma unroll
  for (int c = 0; c < (CM > 0 ? CM : 1); ++c) acc[c] = 0.f;
  float* out = image + pix * C;

  for (int64_t b0 = start; b0 < end; b0 += BLOCK) {
    // barrier: the previous batch is no longer read; and stop when every pixel of the tile is done
    if (__syncthreads_count(done) == BLOCK) break;
    const int64_t idx = b0 + tid;
    if (idx < end) {
      const int g = (int)a.gauss_ids[idx];
      s_id[tid] = g;
      s_mean[tid] = make_float2(a.means2d[2 * g], a.means2d[2 * g + 1]);
      s_cono[tid] = make_float4(a.conics[3 * g], a.conics[3 * g + 1], a.conics[3 * g + 2], a.opac[g]);
    }
    __syncthreads();
    const int nb = (int)min((int64_t)BLOCK, end - b0);
    for (int b = 0; b < nb && !done; ++b) {
      const float2 mu = s_mean[b];
      const float4 co = s_cono[b];
      const float dx = mu.x - px, dy = mu.y - py;
      const float sigma = genls::gauss_sigma(co.x, co.y, co.z, dx, dy);
      if (!(sigma >= 0.f)) continue;
      const float og = co.w * genls::genls_exp(-sigma);
      const float alpha = og > GENLS_ALPHA_MAX ? GENLS_ALPHA_MAX : og;
      if (!(alpha >= GENLS_ALPHA_MIN)) continue;
      const float om = 1.0f - alpha;
      const double t_next = T * (double)om;
      if (t_next <= GENLS_T_MIN) {  // this Gaussian is excluded and the pixel is finished
        done = true;
        break;
      }
      const float w = alpha * (float)T;
      const float* __restrict__ f = a.feat + (int64_t)s_id[b] * C;
      if constexpr (CM > 0) {
#pragma unroll
        for (int c = 0; c < CM; ++c)
          if (c < C) acc[c] = acc[c] + w * f[c];
      } else {
        for (int c = 0; c < C; ++c) out[c] = out[c] + w * f[c];
      }
      T = t_next;
      lst = (int)(b0 - start) + b + 1;
    }
  }
  if (!inside) return;
  const float tf = (float)T;
  if constexpr (CM > 0) {
#pragma unroll
    for (int c = 0; c < CM; ++c)
      if (c < C) out[c] = a.bg ? acc[c] + tf * a.bg[c] : acc[c];
  } else {
    if (a.bg)
      for (int c = 0; c < C; ++c) out[c] = out[c] + tf * a.bg[c];
  }
  t_final[pix] = T;
  last[pix] = lst;
}

struct BackwardArgs {
  const double* __restrict__ t_final;
  const int* __restrict__ last;
  const float* __restrict__ v_image;
  const float* __restrict__ v_alpha;
  float* __restrict__ behind;  // CM == 0 only: (H*W, C) zeroed scratch for the colour behind
  float* __restrict__ v_means2d;
  float* __restrict__ v_conics;
  float* __restrict__ v_opac;
  float* __restrict__ v_features;
};

// The same tiling, back to front from each pixel's last included Gaussian. Alpha is recomputed
// exactly as in the forward pass, transmittance recovered by division in double, and the colour
// behind B accumulated as B = alpha f + (1 - alpha) B. Per Gaussian, the 6 + C gradient terms are
// summed over the warp with shuffles and added to the outputs with one atomicAdd per warp.
//
// CM > 0: v_image and B of the pixel live in registers (C <= CM). CM == 0: v_image is read from
// global memory and B lives in the `behind` scratch rows.
template <int CM>
__global__ void __launch_bounds__(BLOCK) rasterize_backward_kernel(RasterArgs a, BackwardArgs o) {
  __shared__ int s_id[BLOCK];
  __shared__ float2 s_mean[BLOCK];
  __shared__ float4 s_cono[BLOCK];
  __shared__ int s_kmax;

  const int tile = blockIdx.x;
  const int tid = threadIdx.x, lane = tid & 31;
  const int i = (tile / a.tiles_x) * TS + tid / TS, j = (tile % a.tiles_x) * TS + tid % TS;
  const bool inside = i < a.H && j < a.W;
  const int64_t pix = inside ? (int64_t)i * a.W + j : 0;  // pixels past the edge touch no memory
  const int C = a.C;
  const float px = (float)j + 0.5f, py = (float)i + 0.5f;
  const int64_t start = a.tile_offsets[tile];

  double T = inside ? o.t_final[pix] : 1.0;
  const int lst = inside ? o.last[pix] : 0;  // pixels past the edge never match a Gaussian
  const float* __restrict__ dout_g = o.v_image + pix * C;
  float* __restrict__ behind_g = CM > 0 ? nullptr : o.behind + pix * C;
  float dout[CM > 0 ? CM : 1], B[CM > 0 ? CM : 1];
  float bgdot = 0.f;
  if constexpr (CM > 0) {
#pragma unroll
    for (int c = 0; c < CM; ++c) {
      dout[c] = (inside && c < C) ? dout_g[c] : 0.f;
      B[c] = 0.f;
      if (a.bg && c < C) bgdot = bgdot + a.bg[c] * dout[c];
    }
  } else {
    dout[0] = B[0] = 0.f;
    if (inside && a.bg)
      for (int c = 0; c < C; ++c) bgdot = bgdot + a.bg[c] * dout_g[c];
  }
  // dL/dalpha through T_final: (v_alpha - background . v_image) * T_final
  const float extra = inside ? (o.v_alpha[pix] - bgdot) * (float)o.t_final[pix] : 0.f;

  if (tid == 0) s_kmax = 0;
  __syncthreads();
  if (lst > 0) atomicMax(&s_kmax, lst);
  __syncthreads();
  const int kmax = s_kmax;

  for (int hi = kmax; hi > 0; hi -= BLOCK) {
    const int lo = max(0, hi - BLOCK), nb = hi - lo;
    __syncthreads();  // the previous batch is no longer read
    if (tid < nb) {
      const int g = (int)a.gauss_ids[start + lo + tid];
      s_id[tid] = g;
      s_mean[tid] = make_float2(a.means2d[2 * g], a.means2d[2 * g + 1]);
      s_cono[tid] = make_float4(a.conics[3 * g], a.conics[3 * g + 1], a.conics[3 * g + 2], a.opac[g]);
    }
    __syncthreads();
    for (int b = nb - 1; b >= 0; --b) {  // uniform over the block: shuffles below see full warps
      const float2 mu = s_mean[b];
      const float4 co = s_cono[b];
      const float dx = mu.x - px, dy = mu.y - py;
      bool valid = lo + b < lst;
      float G = 0.f, og = 0.f, alpha = 0.f;
      if (valid) {
        const float sigma = genls::gauss_sigma(co.x, co.y, co.z, dx, dy);
        valid = sigma >= 0.f;
        if (valid) {
          G = genls::genls_exp(-sigma);
          og = co.w * G;
          alpha = og > GENLS_ALPHA_MAX ? GENLS_ALPHA_MAX : og;
          valid = alpha >= GENLS_ALPHA_MIN;
        }
      }
      if (!__any_sync(FULL_MASK, valid)) continue;
      const int g = s_id[b];
      const float* __restrict__ f = a.feat + (int64_t)g * C;
      float* __restrict__ vf_out = o.v_features + (int64_t)g * C;
      float om = 1.f, tb = 0.f, w = 0.f;
      if (valid) {
        om = 1.0f - alpha;
        T = T / (double)om;  // transmittance before this Gaussian
        tb = (float)T;
        w = alpha * tb;
      }
      float v_a = 0.f;
      if constexpr (CM > 0) {
#pragma unroll
        for (int c = 0; c < CM; ++c) {
          if (c >= C) break;
          float vf = 0.f;
          if (valid) {
            const float fc = f[c], bc = B[c];
            vf = w * dout[c];
            v_a = v_a + (fc - bc) * dout[c];
            B[c] = alpha * fc + om * bc;
          }
          vf = warp_sum(vf);
          if (lane == 0) atomicAdd(vf_out + c, vf);
        }
      } else {
        for (int c = 0; c < C; ++c) {
          float vf = 0.f;
          if (valid) {
            const float fc = f[c], bc = behind_g[c], d = dout_g[c];
            vf = w * d;
            v_a = v_a + (fc - bc) * d;
            behind_g[c] = alpha * fc + om * bc;
          }
          vf = warp_sum(vf);
          if (lane == 0) atomicAdd(vf_out + c, vf);
        }
      }
      float g_mx = 0.f, g_my = 0.f, g_ca = 0.f, g_cb = 0.f, g_cc = 0.f, g_o = 0.f;
      if (valid) {
        v_a = v_a * tb + extra / om;
        if (og <= GENLS_ALPHA_MAX) {  // a clamped alpha passes no gradient to opacity or shape
          g_o = v_a * G;
          const float v_sigma = -v_a * og;
          g_mx = v_sigma * (co.x * dx + co.y * dy);
          g_my = v_sigma * (co.y * dx + co.z * dy);
          g_ca = v_sigma * 0.5f * dx * dx;
          g_cb = v_sigma * dx * dy;
          g_cc = v_sigma * 0.5f * dy * dy;
        }
      }
      g_mx = warp_sum(g_mx);
      g_my = warp_sum(g_my);
      g_ca = warp_sum(g_ca);
      g_cb = warp_sum(g_cb);
      g_cc = warp_sum(g_cc);
      g_o = warp_sum(g_o);
      if (lane == 0) {
        atomicAdd(o.v_means2d + 2 * g, g_mx);
        atomicAdd(o.v_means2d + 2 * g + 1, g_my);
        atomicAdd(o.v_conics + 3 * g, g_ca);
        atomicAdd(o.v_conics + 3 * g + 1, g_cb);
        atomicAdd(o.v_conics + 3 * g + 2, g_cc);
        atomicAdd(o.v_opac + g, g_o);
      }
    }
  }
}

// The register path's channel capacities; C above the largest takes the generic path.
template <int CM>
cudaError_t launch_forward_cm(int n_tiles, const RasterArgs& a, float* image, double* t_final, int* last,
                              cudaStream_t s) {
  GENLS_LAUNCH(rasterize_forward_kernel<CM>, n_tiles, BLOCK, s)(a, image, t_final, last);
  return cudaGetLastError();
}

template <int CM>
cudaError_t launch_backward_cm(int n_tiles, const RasterArgs& a, const BackwardArgs& o, cudaStream_t s) {
  GENLS_LAUNCH(rasterize_backward_kernel<CM>, n_tiles, BLOCK, s)(a, o);
  return cudaGetLastError();
}

inline int blocks_for(int64_t n, int threads) { return (int)((n + threads - 1) / threads); }

}  // namespace

namespace genls_cuda {

// The capacity of the register path that serves C channels, or 0 for the generic path.
int channel_capacity(int C) {
  if (C <= 4) return C;
  if (C <= 8) return 8;
  if (C <= 16) return 16;
  if (C <= 32) return 32;
  if (C <= 48) return 48;
  if (C <= 64) return 64;
  return 0;
}

cudaError_t project_forward(int64_t n, const float* means, const float* quats, const float* scales,
                            const float* opacities, const genls::Camera& cam, bool antialias, float* means2d,
                            float* conics, float* depths, int* radii, float* opac, cudaStream_t s) {
  if (n == 0) return cudaSuccess;
  GENLS_LAUNCH(project_forward_kernel, blocks_for(n, 256), 256, s)(n, means, quats, scales, opacities, cam,
                                                                  antialias, means2d, conics, depths, radii, opac);
  return cudaGetLastError();
}

cudaError_t project_backward(int64_t n, const float* means, const float* quats, const float* scales,
                             const float* opacities, const genls::Camera& cam, bool antialias, const int* radii,
                             const float* v_means2d, const float* v_conics, const float* v_depths,
                             const float* v_opac, float* v_means, float* v_quats, float* v_scales,
                             float* v_opacities, cudaStream_t s) {
  if (n == 0) return cudaSuccess;
  GENLS_LAUNCH(project_backward_kernel, blocks_for(n, 256), 256, s)(n, means, quats, scales, opacities, cam,
                                                                   antialias, radii, v_means2d, v_conics, v_depths,
                                                                   v_opac, v_means, v_quats, v_scales, v_opacities);
  return cudaGetLastError();
}

cudaError_t tile_rects(int64_t n, const float* means2d, const int* radii, int tiles_x, int tiles_y, int* rects,
                       int64_t* counts, cudaStream_t s) {
  if (n == 0) return cudaSuccess;
  GENLS_LAUNCH(tile_rects_kernel, blocks_for(n, 256), 256, s)(n, means2d, radii, tiles_x, tiles_y, rects, counts);
  return cudaGetLastError();
}

cudaError_t fill_keys(int64_t n, const int* rects, const int64_t* gauss_offsets, const float* depths, int tiles_x,
                      int64_t* keys, int64_t* key_gid, cudaStream_t s) {
  if (n == 0) return cudaSuccess;
  GENLS_LAUNCH(fill_keys_kernel, blocks_for(n, 256), 256, s)(n, rects, gauss_offsets, depths, tiles_x, keys, key_gid);
  return cudaGetLastError();
}

cudaError_t tile_offsets(int64_t m, const int64_t* sorted_keys, int64_t n_tiles, int64_t* offsets, cudaStream_t s) {
  if (m == 0) return cudaSuccess;
  GENLS_LAUNCH(tile_offsets_kernel, blocks_for(m, 256), 256, s)(m, sorted_keys, n_tiles, offsets);
  return cudaGetLastError();
}

cudaError_t rasterize_forward(int n_tiles, const float* means2d, const float* conics, const float* opac,
                              const float* feat, const float* bg, const int64_t* tile_offsets_,
                              const int64_t* gauss_ids, int C, int W, int H, int tiles_x, float* image,
                              double* t_final, int* last, cudaStream_t s) {
  const RasterArgs a{means2d, conics, opac, feat, bg, tile_offsets_, gauss_ids, C, W, H, tiles_x};
  switch (channel_capacity(C)) {
    case 1: return launch_forward_cm<1>(n_tiles, a, image, t_final, last, s);
    case 2: return launch_forward_cm<2>(n_tiles, a, image, t_final, last, s);
    case 3: return launch_forward_cm<3>(n_tiles, a, image, t_final, last, s);
    case 4: return launch_forward_cm<4>(n_tiles, a, image, t_final, last, s);
    case 8: return launch_forward_cm<8>(n_tiles, a, image, t_final, last, s);
    case 16: return launch_forward_cm<16>(n_tiles, a, image, t_final, last, s);
    case 32: return launch_forward_cm<32>(n_tiles, a, image, t_final, last, s);
    case 48: return launch_forward_cm<48>(n_tiles, a, image, t_final, last, s);
    case 64: return launch_forward_cm<64>(n_tiles, a, image, t_final, last, s);
    default: return launch_forward_cm<0>(n_tiles, a, image, t_final, last, s);
  }
}

cudaError_t rasterize_backward(int n_tiles, const float* means2d, const float* conics, const float* opac,
                               const float* feat, const float* bg, const int64_t* tile_offsets_,
                               const int64_t* gauss_ids, int C, int W, int H, int tiles_x, const double* t_final,
                               const int* last, const float* v_image, const float* v_alpha, float* behind,
                               float* v_means2d, float* v_conics, float* v_opac, float* v_features,
                               cudaStream_t s) {
  const RasterArgs a{means2d, conics, opac, feat, bg, tile_offsets_, gauss_ids, C, W, H, tiles_x};
  const BackwardArgs o{t_final, last, v_image, v_alpha, behind, v_means2d, v_conics, v_opac, v_features};
  switch (channel_capacity(C)) {
    case 1: return launch_backward_cm<1>(n_tiles, a, o, s);
    case 2: return launch_backward_cm<2>(n_tiles, a, o, s);
    case 3: return launch_backward_cm<3>(n_tiles, a, o, s);
    case 4: return launch_backward_cm<4>(n_tiles, a, o, s);
    case 8: return launch_backward_cm<8>(n_tiles, a, o, s);
    case 16: return launch_backward_cm<16>(n_tiles, a, o, s);
    case 32: return launch_backward_cm<32>(n_tiles, a, o, s);
    case 48: return launch_backward_cm<48>(n_tiles, a, o, s);
    case 64: return launch_backward_cm<64>(n_tiles, a, o, s);
    default: return launch_backward_cm<0>(n_tiles, a, o, s);
  }
}

}  // namespace genls_cuda
