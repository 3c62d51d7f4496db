// The CPU backend: projection, tile binning and compositing with explicit forward and backward
// passes, tiles in parallel (OpenMP), any channel count at run time.
//
// Gradients are written per (Gaussian, tile) key into their own slot and summed per Gaussian
// afterwards, so the backward pass is deterministic for any thread count and needs no atomics.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include "genls_constants.h"
#include "genls_math.h"
#include "genls_camera.h"

using torch::Tensor;

namespace {

constexpr int TS = GENLS_TILE_SIZE;
// Below these sizes a loop runs on one thread: waking the team costs more than it saves, and on a
// busy machine threads that wait at a barrier for a descheduled peer waste whole time slices.
constexpr int64_t PAR_MIN_GAUSSIANS = 20000;
constexpr int64_t PAR_MIN_KEYS = 20000;

void check_cpu_f32(const Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// ---------------------------------------------------------------------------- 8-lane vectors
// A tile row is two 8-lane vectors ("half rows"). GCC/Clang vector extensions of 32 bytes are
// native on AVX2 and split cleanly into SSE or NEON pairs; on x86 the tile functions are
// compiled for AVX2 and for the baseline ISA and picked at run time.
typedef float vf __attribute__((vector_size(32)));
typedef int vi __attribute__((vector_size(32)));
typedef double vd __attribute__((vector_size(32)));     // 4 lanes
typedef long long vl __attribute__((vector_size(32)));  // 4 lanes
typedef float vf4 __attribute__((vector_size(16)));
typedef int vi4 __attribute__((vector_size(16)));
constexpr int LANES = 8;
static_assert(TS == 2 * LANES, "the CPU kernel maps a tile row to two 8-lane vectors");

#define VINLINE static inline __attribute__((always_inline))
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define TILE_KERNEL __attribute__((target_clones("avx2", "default"))) static
#else
#define TILE_KERNEL static
#endif

VINLINE vf vsplat(float x) { return vf{} + x; }
VINLINE vf vload(const float* p) { vf v; std::memcpy(&v, p, sizeof v); return v; }
VINLINE void vstore(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
VINLINE vi viload(const int* p) { vi v; std::memcpy(&v, p, sizeof v); return v; }
VINLINE void vistore(int* p, vi v) { std::memcpy(p, &v, sizeof v); }
VINLINE vd vdload(const double* p) { vd v; std::memcpy(&v, p, sizeof v); return v; }
VINLINE void vdstore(double* p, vd v) { std::memcpy(p, &v, sizeof v); }
// Lane reductions as shuffle trees.
VINLINE vi vreduce_or(vi m) {
  m = m | __builtin_shufflevector(m, m, 4, 5, 6, 7, 0, 1, 2, 3);
  m = m | __builtin_shufflevector(m, m, 2, 3, 0, 1, 6, 7, 4, 5);
  return m | __builtin_shufflevector(m, m, 1, 0, 3, 2, 5, 4, 7, 6);
}
VINLINE vi vreduce_add(vi m) {
  m = m + __builtin_shufflevector(m, m, 4, 5, 6, 7, 0, 1, 2, 3);
  m = m + __builtin_shufflevector(m, m, 2, 3, 0, 1, 6, 7, 4, 5);
  return m + __builtin_shufflevector(m, m, 1, 0, 3, 2, 5, 4, 7, 6);
}
VINLINE vf vreduce_addf(vf m) {
  m = m + __builtin_shufflevector(m, m, 4, 5, 6, 7, 0, 1, 2, 3);
  m = m + __builtin_shufflevector(m, m, 2, 3, 0, 1, 6, 7, 4, 5);
  return m + __builtin_shufflevector(m, m, 1, 0, 3, 2, 5, 4, 7, 6);
}
VINLINE bool vany(vi m) { return vreduce_or(m)[0] != 0; }
VINLINE int vcount(vi m) { return -vreduce_add(m)[0]; }  // lanes of a mask are 0 or -1
VINLINE float vsum(vf v) { return vreduce_addf(v)[0]; }
VINLINE vd lo_d(vf a) { return __builtin_convertvector(__builtin_shufflevector(a, a, 0, 1, 2, 3), vd); }
VINLINE vd hi_d(vf a) { return __builtin_convertvector(__builtin_shufflevector(a, a, 4, 5, 6, 7), vd); }
VINLINE vl lo_m(vi m) { return __builtin_convertvector(__builtin_shufflevector(m, m, 0, 1, 2, 3), vl); }
VINLINE vl hi_m(vi m) { return __builtin_convertvector(__builtin_shufflevector(m, m, 4, 5, 6, 7), vl); }
VINLINE vf join_f(vd lo, vd hi) {
  const vf4 a = __builtin_convertvector(lo, vf4), b = __builtin_convertvector(hi, vf4);
  return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7);
}
VINLINE vi join_m(vl lo, vl hi) {
  const vi4 a = __builtin_convertvector(lo, vi4), b = __builtin_convertvector(hi, vi4);
  return __builtin_shufflevector(a, b, 0, 1, 2, 3, 4, 5, 6, 7);
}

// genls_exp (genls_math.h) on 8 lanes, the same operations in the same order.
VINLINE vf vexp(vf x) {
  x = x < GENLS_EXP_LO ? vsplat(GENLS_EXP_LO) : x;
  x = x > GENLS_EXP_HI ? vsplat(GENLS_EXP_HI) : x;
  const vf n = (x * GENLS_LOG2E + GENLS_ROUND_MAGIC) - GENLS_ROUND_MAGIC;
  vf r = x - n * GENLS_LN2_HI;
  r = r - n * GENLS_LN2_LO;
  const vf z = r * r;
  vf p = vsplat(GENLS_EXP_P0);
  p = p * r + GENLS_EXP_P1;
  p = p * r + GENLS_EXP_P2;
  p = p * r + GENLS_EXP_P3;
  p = p * r + GENLS_EXP_P4;
  p = p * r + GENLS_EXP_P5;
  const vf y = p * z + r + 1.0f;
  const vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
  vf scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return y * scale;
}

// A Gaussian's rows [i0, i1] and columns [j0, j1] inside a tile: its screen extent plus one pixel
// of margin (outside it alpha < ALPHA_MIN for certain), clipped to the tile.
inline void pixel_rect(float mx, float my, int rx, int ry, int px0, int px1, int py0, int py1,
                       int& j0, int& j1, int& i0, int& i1) {
  j0 = std::max(px0, (int)floorf(mx - (float)rx) - 1);
  j1 = std::min(px1 - 1, (int)ceilf(mx + (float)rx) + 1);
  i0 = std::max(py0, (int)floorf(my - (float)ry) - 1);
  i1 = std::min(py1 - 1, (int)ceilf(my + (float)ry) + 1);
}

// sigma above this bound certainly gives alpha < ALPHA_MIN: such rows are skipped before the exp.
inline float sigma_bound(float opacity) {
  return (float)(std::log((double)opacity / (double)GENLS_ALPHA_MIN) + 1e-3);
}

struct Gauss {
  float mx, my, ca, cb, cc, o, bound;
  int j0, j1, i0, i1;
  const float* f;
};

inline Gauss load_gauss(int64_t g, const float* m, const float* con, const float* op, const int* rad,
                        const float* feat, int64_t C, int px0, int px1, int py0, int py1) {
  Gauss q;
  q.mx = m[2 * g]; q.my = m[2 * g + 1];
  q.ca = con[3 * g]; q.cb = con[3 * g + 1]; q.cc = con[3 * g + 2];
  q.o = op[g];
  q.bound = sigma_bound(q.o);
  q.f = feat + g * C;
  pixel_rect(q.mx, q.my, rad[2 * g], rad[2 * g + 1], px0, px1, py0, py1, q.j0, q.j1, q.i0, q.i1);
  return q;
}

// Lanes of half row h (tile columns 8h..8h+7) a Gaussian covers, and the pixel-centre x of every lane.
VINLINE vi col_mask(const Gauss& q, int x0) {
  vi lane;
  for (int l = 0; l < LANES; ++l) lane[l] = x0 + l;
  return (lane >= q.j0) & (lane <= q.j1);
}
VINLINE vf centre_x(int x0) {
  vi lane;
  for (int l = 0; l < LANES; ++l) lane[l] = x0 + l;
  return __builtin_convertvector(lane, vf) + 0.5f;
}

// A Gaussian on one half row of a tile (columns x0..x0+7, pixel centres cx): the lanes it covers,
// their dx, and the parts of sigma that do not change from row to row. The forward and the
// backward pass both evaluate sigma through row_sigma, so they decide skip and stop from the same
// float operations.
struct HalfRow {
  vi cols;
  vf dx, adxdx, bdx;
};
VINLINE bool misses_half(const Gauss& q, int x0) { return q.j1 < x0 || q.j0 >= x0 + LANES; }
VINLINE HalfRow half_row(const Gauss& q, int x0, vf cx) {
  const vf dx = vsplat(q.mx) - cx;
  return {col_mask(q, x0), dx, q.ca * dx * dx, q.cb * dx};
}
VINLINE vf row_sigma(const Gauss& q, const HalfRow& r, float dy) {
  return 0.5f * (r.adxdx + q.cc * dy * dy) + r.bdx * dy;
}
}  // namespace

std::vector<Tensor> project_forward(Tensor means, Tensor quats, Tensor scales, Tensor opacities,
                                    Tensor viewmat, Tensor K, int64_t width, int64_t height, bool antialias) {
  check_cpu_f32(means, "means");
  check_cpu_f32(quats, "quats");
  check_cpu_f32(scales, "scales");
  check_cpu_f32(opacities, "opacities");
  const int64_t n = means.size(0);
  const genls::Camera cam = make_camera(viewmat, K, width, height);
  auto f32 = means.options();
  Tensor means2d = torch::zeros({n, 2}, f32), conics = torch::zeros({n, 3}, f32);
  Tensor depths = torch::zeros({n}, f32), opac = torch::zeros({n}, f32);
  Tensor radii = torch::zeros({n, 2}, f32.dtype(torch::kInt32));
  const float *pm = means.data_ptr<float>(), *pq = quats.data_ptr<float>(), *ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  float *om = means2d.data_ptr<float>(), *oc = conics.data_ptr<float>(), *od = depths.data_ptr<float>();
  float* oo = opac.data_ptr<float>();
  int* orad = radii.data_ptr<int>();
#pragma omp parallel for schedule(static) if (n >= PAR_MIN_GAUSSIANS)
  for (int64_t g = 0; g < n; ++g) {
    genls::ProjCache k;
    genls::Projected p;
    const bool ok = genls::project_core(pm + 3 * g, pq + 4 * g, ps + 3 * g, po[g], cam, antialias, k, p);
    od[g] = k.z;  // depth is reported for every Gaussian
    if (ok) genls::store_projected(p, g, om, oc, oo, orad);
  }
  return {means2d, conics, depths, radii, opac};
}

std::vector<Tensor> project_backward(Tensor means, Tensor quats, Tensor scales, Tensor opacities,
                                     Tensor viewmat, Tensor K, int64_t width, int64_t height, bool antialias,
                                     Tensor radii, Tensor v_means2d, Tensor v_conics, Tensor v_depths,
                                     Tensor v_opac) {
  const int64_t n = means.size(0);
  const genls::Camera cam = make_camera(viewmat, K, width, height);
  Tensor v_means = torch::zeros_like(means), v_quats = torch::zeros_like(quats);
  Tensor v_scales = torch::zeros_like(scales), v_opacities = torch::zeros_like(opacities);
  const float *pm = means.data_ptr<float>(), *pq = quats.data_ptr<float>(), *ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const int* rad = radii.data_ptr<int>();
  const float *gm = v_means2d.data_ptr<float>(), *gc = v_conics.data_ptr<float>();
  const float *gd = v_depths.data_ptr<float>(), *go = v_opac.data_ptr<float>();
  float *vm = v_means.data_ptr<float>(), *vq = v_quats.data_ptr<float>(), *vs = v_scales.data_ptr<float>();
  float* vo = v_opacities.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n >= PAR_MIN_GAUSSIANS)
  for (int64_t g = 0; g < n; ++g) {
    if (rad[2 * g] <= 0 || rad[2 * g + 1] <= 0) continue;
    genls::ProjCache k;
    genls::Projected p;
    if (!genls::project_core(pm + 3 * g, pq + 4 * g, ps + 3 * g, po[g], cam, antialias, k, p)) continue;
    genls::project_backward_core(ps + 3 * g, po[g], cam, antialias, k, gm[2 * g], gm[2 * g + 1], gc[3 * g],
                                 gc[3 * g + 1], gc[3 * g + 2], gd[g], go[g], vm + 3 * g, vq + 4 * g, vs + 3 * g,
                                 vo + g);
  }
  return {v_means, v_quats, v_scales, v_opacities};
}

// Keys are (tile, Gaussian) pairs. Returns tile_offsets (T+1), gauss_ids (M) sorted by
// (tile, depth, index), key_slot (M): each sorted key's position in Gaussian-major order, and
// gauss_offsets (N+1): the Gaussian-major key range of every Gaussian.
std::vector<Tensor> bin_tiles(Tensor means2d, Tensor radii, Tensor depths, int64_t width, int64_t height) {
  const int64_t n = means2d.size(0);
  const int tiles_x = (int)((width + TS - 1) / TS), tiles_y = (int)((height + TS - 1) / TS);
  const int64_t n_tiles = (int64_t)tiles_x * tiles_y;
  const float* m = means2d.data_ptr<float>();
  const int* rad = radii.data_ptr<int>();
  const float* dep = depths.data_ptr<float>();
  auto i64 = torch::TensorOptions().dtype(torch::kInt64);
  Tensor gauss_offsets = torch::zeros({n + 1}, i64);
  int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  std::vector<int> rect(4 * n);
#pragma omp parallel for schedule(static) if (n >= PAR_MIN_GAUSSIANS)
  for (int64_t g = 0; g < n; ++g) {
    int x0 = 0, x1 = 0, y0 = 0, y1 = 0;
    if (rad[2 * g] > 0 && rad[2 * g + 1] > 0) {
      const float rx = (float)rad[2 * g], ry = (float)rad[2 * g + 1];
      x0 = std::clamp((int)floorf((m[2 * g] - rx) / (float)TS), 0, tiles_x);
      x1 = std::clamp((int)ceilf((m[2 * g] + rx) / (float)TS), 0, tiles_x);
      y0 = std::clamp((int)floorf((m[2 * g + 1] - ry) / (float)TS), 0, tiles_y);
      y1 = std::clamp((int)ceilf((m[2 * g + 1] + ry) / (float)TS), 0, tiles_y);
    }
    rect[4 * g] = x0; rect[4 * g + 1] = x1; rect[4 * g + 2] = y0; rect[4 * g + 3] = y1;
    goff[g + 1] = (int64_t)std::max(0, x1 - x0) * std::max(0, y1 - y0);
  }
  for (int64_t g = 0; g < n; ++g) goff[g + 1] += goff[g];
  const int64_t total = goff[n];
  std::vector<int32_t> key_tile(total);
  std::vector<int32_t> key_gid(total);
#pragma omp parallel for schedule(static) if (n >= PAR_MIN_GAUSSIANS)
  for (int64_t g = 0; g < n; ++g) {
    int64_t k = goff[g];
    for (int ty = rect[4 * g + 2]; ty < rect[4 * g + 3]; ++ty)
      for (int tx = rect[4 * g]; tx < rect[4 * g + 1]; ++tx, ++k) {
        key_tile[k] = ty * tiles_x + tx;
        key_gid[k] = (int32_t)g;
      }
  }
  Tensor tile_offsets = torch::zeros({n_tiles + 1}, i64);
  int64_t* toff = tile_offsets.data_ptr<int64_t>();
  for (int64_t k = 0; k < total; ++k) toff[key_tile[k] + 1]++;
  for (int64_t t = 0; t < n_tiles; ++t) toff[t + 1] += toff[t];
  Tensor key_slot = torch::empty({total}, i64);
  Tensor gauss_ids = torch::empty({total}, i64);
  int64_t* slot = key_slot.data_ptr<int64_t>();
  int64_t* gids = gauss_ids.data_ptr<int64_t>();
  {
    std::vector<int64_t> cursor(toff, toff + n_tiles);
    for (int64_t k = 0; k < total; ++k) slot[cursor[key_tile[k]]++] = k;  // stable: index order
  }
#pragma omp parallel for schedule(dynamic, 16) if (total >= PAR_MIN_KEYS)
  for (int64_t t = 0; t < n_tiles; ++t) {
    std::stable_sort(slot + toff[t], slot + toff[t + 1], [&](int64_t a, int64_t b) {
      return dep[key_gid[a]] < dep[key_gid[b]];
    });
    for (int64_t k = toff[t]; k < toff[t + 1]; ++k) gids[k] = key_gid[slot[k]];
  }
  return {tile_offsets, gauss_ids, key_slot, gauss_offsets};
}

struct RasterInputs {
  const float *m, *con, *op, *feat, *bg;
  const int* rad;
  const int64_t *toff, *gids;
  int64_t C;
  int W, H, tiles_x;
  int64_t n_tiles;
};

RasterInputs raster_inputs(const Tensor& means2d, const Tensor& conics, const Tensor& opac, const Tensor& features,
                           const Tensor& background, const Tensor& radii, const Tensor& tile_offsets,
                           const Tensor& gauss_ids, int64_t width, int64_t height) {
  check_cpu_f32(features, "features");
  RasterInputs in;
  in.C = features.size(1);
  in.W = (int)width;
  in.H = (int)height;
  in.tiles_x = (in.W + TS - 1) / TS;
  in.n_tiles = (int64_t)in.tiles_x * ((in.H + TS - 1) / TS);
  in.m = means2d.data_ptr<float>();
  in.con = conics.data_ptr<float>();
  in.op = opac.data_ptr<float>();
  in.feat = features.data_ptr<float>();
  in.bg = background.numel() > 0 ? background.data_ptr<float>() : nullptr;
  in.rad = radii.data_ptr<int>();
  in.toff = tile_offsets.data_ptr<int64_t>();
  in.gids = gauss_ids.data_ptr<int64_t>();
  return in;
}

// Per-tile channel buffers (accumulated colour in the forward pass; v_image and the colour
// behind in the backward pass) hold C x 256 floats each. While a tile's buffers fit a 32 KiB L1
// data cache they are channel-major (c * 256 + p), and one vector spans 8 pixels of a channel;
// beyond that they are pixel-major (p * C + c), one vector spans 8 channels of a pixel, and only
// the pixels a Gaussian really reaches are touched (measured on the garden scene: the crossover
// is near C = 32 forward and C = 16-24 backward). Both orders do the same operations per element
// in the same sequence, so the forward image is the same either way.
constexpr int64_t L1_FLOATS = 32 * 1024 / 4;
inline bool pixel_major(int64_t C, int buffers) { return C * 256 * buffers > L1_FLOATS; }
inline int64_t chan_index(bool pm, int64_t C, int p, int64_t c) { return pm ? p * C + c : c * 256 + p; }

struct FwdScratch {
  alignas(64) double T[256];
  alignas(64) int last[256];
  alignas(64) int done[256];
  std::vector<float> acc;  // C x 256, channel-major
};

TILE_KERNEL void forward_tile(const RasterInputs& in, int64_t t, FwdScratch& s, float* img, double* tfin,
                              int* lst) {
  const int64_t C = in.C;
  const bool pm = pixel_major(C, 1);
  const int px0 = (int)(t % in.tiles_x) * TS, py0 = (int)(t / in.tiles_x) * TS;
  const int px1 = std::min(px0 + TS, in.W), py1 = std::min(py0 + TS, in.H);
  const int n_pix = (px1 - px0) * (py1 - py0);
  std::fill(s.T, s.T + 256, 1.0);
  std::fill(s.last, s.last + 256, 0);
  std::fill(s.done, s.done + 256, 0);
  std::fill(s.acc.begin(), s.acc.end(), 0.f);
  const vf cx[2] = {centre_x(px0), centre_x(px0 + LANES)};
  int n_done = 0;
  const int64_t start = in.toff[t], end = in.toff[t + 1];
  for (int64_t k = start; k < end && n_done < n_pix; ++k) {
    const Gauss q = load_gauss(in.gids[k], in.m, in.con, in.op, in.rad, in.feat, C, px0, px1, py0, py1);
    const vi rank = vi{} + (int)(k - start + 1);
    for (int h = 0; h < 2; ++h) {
      const int x0 = px0 + h * LANES;
      if (misses_half(q, x0)) continue;
      const HalfRow r = half_row(q, x0, cx[h]);
      for (int i = q.i0; i <= q.i1; ++i) {
        const int p0 = (i - py0) * TS + h * LANES;
        const float dy = q.my - ((float)i + 0.5f);
        const vf sigma = row_sigma(q, r, dy);
        const vi done = viload(s.done + p0);
        const vi ok = r.cols & ~done & (sigma >= 0.f) & (sigma <= q.bound);
        if (!vany(ok)) continue;
        const vf og = q.o * vexp(-sigma);
        const vf alpha = og > GENLS_ALPHA_MAX ? vsplat(GENLS_ALPHA_MAX) : og;
        const vi valid = ok & (alpha >= GENLS_ALPHA_MIN);
        const vf om = 1.0f - alpha;
        const vd t_lo = vdload(s.T + p0), t_hi = vdload(s.T + p0 + 4);
        const vd n_lo = t_lo * lo_d(om), n_hi = t_hi * hi_d(om);
        const vi stop = valid & join_m(n_lo <= GENLS_T_MIN, n_hi <= GENLS_T_MIN);
        const vi inc = valid & ~stop;
        const vf w = inc ? alpha * join_f(t_lo, t_hi) : vsplat(0.f);
        if (pm) {
          for (int l = 0; l < LANES; ++l) {
            if (!inc[l]) continue;  // w = 0 there: adding 0 * f changes nothing
            float* acc = s.acc.data() + (int64_t)(p0 + l) * C;
            const float wl = w[l];
            const vf ws = vsplat(wl);
            int64_t c = 0;
            for (; c + LANES <= C; c += LANES) vstore(acc + c, vload(acc + c) + ws * vload(q.f + c));
            for (; c < C; ++c) acc[c] += wl * q.f[c];
          }
        } else {
          float* acc = s.acc.data() + p0;
          for (int64_t c = 0; c < C; ++c) vstore(acc + c * 256, vload(acc + c * 256) + w * q.f[c]);
        }
        vdstore(s.T + p0, lo_m(inc) ? n_lo : t_lo);
        vdstore(s.T + p0 + 4, hi_m(inc) ? n_hi : t_hi);
        vistore(s.last + p0, inc ? rank : viload(s.last + p0));
        vistore(s.done + p0, done | stop);
        n_done += vcount(stop);
      }
    }
  }
  for (int i = py0; i < py1; ++i)
    for (int j = px0; j < px1; ++j) {
      const int p = (i - py0) * TS + (j - px0);
      const int64_t pix = (int64_t)i * in.W + j;
      const float tf = (float)s.T[p];
      float* out = img + pix * C;
      for (int64_t c = 0; c < C; ++c) {
        const float a = s.acc[chan_index(pm, C, p, c)];
        out[c] = in.bg ? a + tf * in.bg[c] : a;
      }
      tfin[pix] = s.T[p];
      lst[pix] = s.last[p];
    }
}

std::vector<Tensor> rasterize_forward(Tensor means2d, Tensor conics, Tensor opac, Tensor features,
                                      Tensor background, Tensor radii, Tensor tile_offsets, Tensor gauss_ids,
                                      int64_t width, int64_t height) {
  const RasterInputs in = raster_inputs(means2d, conics, opac, features, background, radii, tile_offsets, gauss_ids,
                                        width, height);
  const int64_t n_tiles = in.n_tiles;
  auto f32 = features.options();
  // every pixel is written by its tile
  Tensor image = torch::empty({in.H, in.W, in.C}, f32);
  Tensor t_final = torch::empty({in.H, in.W}, f32.dtype(torch::kFloat64));
  Tensor last = torch::empty({in.H, in.W}, f32.dtype(torch::kInt32));
  float* img = image.data_ptr<float>();
  double* tfin = t_final.data_ptr<double>();
  int* lst = last.data_ptr<int>();
#pragma omp parallel if (gauss_ids.numel() >= PAR_MIN_KEYS)
  {
    FwdScratch s;
    s.acc.resize(in.C * 256);
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t) forward_tile(in, t, s, img, tfin, lst);
  }
  return {image, t_final, last};
}

struct BwdScratch {
  alignas(64) double T[256];
  alignas(64) int last[256];
  alignas(64) float extra[256];  // (v_alpha - background . v_image) * T_final: dL/dalpha terms through T_final
  std::vector<float> B;          // C x 256: colour accumulated behind the current Gaussian
  std::vector<float> dout;       // C x 256: v_image, channel-major
  std::vector<float> vfeat;      // C x LANES accumulators of the current Gaussian's feature gradient
};

TILE_KERNEL void backward_tile(const RasterInputs& in, int64_t t, BwdScratch& s, const int64_t* slot,
                               const double* tfin, const int* lst, const float* vimg, const float* valpha,
                               float* key_grad) {
  const int64_t C = in.C, stride = 6 + C;
  const bool pm = pixel_major(C, 2);
  const int px0 = (int)(t % in.tiles_x) * TS, py0 = (int)(t / in.tiles_x) * TS;
  const int px1 = std::min(px0 + TS, in.W), py1 = std::min(py0 + TS, in.H);
  std::fill(s.last, s.last + 256, 0);
  std::fill(s.B.begin(), s.B.end(), 0.f);
  int kmax = 0;
  for (int i = py0; i < py1; ++i)
    for (int j = px0; j < px1; ++j) {
      const int p = (i - py0) * TS + (j - px0);
      const int64_t pix = (int64_t)i * in.W + j;
      s.T[p] = tfin[pix];
      s.last[p] = lst[pix];
      kmax = std::max(kmax, lst[pix]);
      float bgdot = 0.f;
      for (int64_t c = 0; c < C; ++c) {
        s.dout[chan_index(pm, C, p, c)] = vimg[pix * C + c];
        if (in.bg) bgdot += in.bg[c] * vimg[pix * C + c];
      }
      s.extra[p] = (valpha[pix] - bgdot) * (float)tfin[pix];
    }
  const vf cx[2] = {centre_x(px0), centre_x(px0 + LANES)};
  const int64_t start = in.toff[t];
  float* vfeat = s.vfeat.data();  // stays all zero between Gaussians
  for (int kk = kmax - 1; kk >= 0; --kk) {
    const int64_t k = start + kk;
    const Gauss q = load_gauss(in.gids[k], in.m, in.con, in.op, in.rad, in.feat, C, px0, px1, py0, py1);
    const vi rank = vi{} + kk;
    vf g_mx{}, g_my{}, g_ca{}, g_cb{}, g_cc{}, g_o{};
    bool touched = false;
    for (int h = 0; h < 2; ++h) {
      const int x0 = px0 + h * LANES;
      if (misses_half(q, x0)) continue;
      const HalfRow r = half_row(q, x0, cx[h]);
      const vf dx = r.dx;
      for (int i = q.i0; i <= q.i1; ++i) {
        const int p0 = (i - py0) * TS + h * LANES;
        const float dy = q.my - ((float)i + 0.5f);
        const vf sigma = row_sigma(q, r, dy);
        const vi ok = r.cols & (rank < viload(s.last + p0)) & (sigma >= 0.f) & (sigma <= q.bound);
        if (!vany(ok)) continue;
        const vf G = vexp(-sigma);
        const vf og = q.o * G;
        const vf alpha = og > GENLS_ALPHA_MAX ? vsplat(GENLS_ALPHA_MAX) : og;
        const vi valid = ok & (alpha >= GENLS_ALPHA_MIN);
        touched = true;
        const vf om = 1.0f - alpha;
        const vd t_lo = vdload(s.T + p0), t_hi = vdload(s.T + p0 + 4);
        const vd b_lo = t_lo / lo_d(om), b_hi = t_hi / hi_d(om);  // transmittance before this Gaussian
        vdstore(s.T + p0, lo_m(valid) ? b_lo : t_lo);
        vdstore(s.T + p0 + 4, hi_m(valid) ? b_hi : t_hi);
        const vf tb = join_f(b_lo, b_hi);
        const vf w = valid ? alpha * tb : vsplat(0.f);
        vf v_a{};
        if (pm) {
          for (int l = 0; l < LANES; ++l) {
            if (!valid[l]) continue;  // nothing flows through an invalid lane (its v_a is masked below)
            const int64_t p = p0 + l;
            float* Bp = s.B.data() + p * C;
            const float* dp = s.dout.data() + p * C;
            const float al = alpha[l], oml = om[l], wl = w[l];
            const vf as = vsplat(al), os = vsplat(oml), ws = vsplat(wl);
            vf va{};
            int64_t c = 0;
            for (; c + LANES <= C; c += LANES) {
              const vf d = vload(dp + c), b = vload(Bp + c), f = vload(q.f + c);
              vstore(vfeat + c, vload(vfeat + c) + ws * d);
              va += (f - b) * d;
              vstore(Bp + c, as * f + os * b);
            }
            float vs = vsum(va);
            for (; c < C; ++c) {
              const float d = dp[c], b = Bp[c], f = q.f[c];
              vfeat[c] += wl * d;
              vs += (f - b) * d;
              Bp[c] = al * f + oml * b;
            }
            v_a[l] = vs;
          }
        } else {
          float* Bp = s.B.data() + p0;
          const float* dp = s.dout.data() + p0;
          for (int64_t c = 0; c < C; ++c) {
            const vf d = vload(dp + c * 256), b = vload(Bp + c * 256);
            vstore(vfeat + c * LANES, vload(vfeat + c * LANES) + w * d);
            v_a += (q.f[c] - b) * d;
            vstore(Bp + c * 256, valid ? alpha * q.f[c] + om * b : b);
          }
        }
        v_a = v_a * tb + vload(s.extra + p0) / om;
        const vi gm = valid & (og <= GENLS_ALPHA_MAX);  // a clamped alpha passes no gradient to opacity or shape
        const vf zero{};
        g_o += gm ? v_a * G : zero;
        const vf v_sigma = gm ? -v_a * og : zero;
        g_mx += v_sigma * (q.ca * dx + q.cb * dy);
        g_my += v_sigma * (q.cb * dx + q.cc * dy);
        g_ca += v_sigma * 0.5f * dx * dx;
        g_cb += v_sigma * dx * dy;
        g_cc += v_sigma * 0.5f * dy * dy;
      }
    }
    if (!touched) continue;
    float* out = key_grad + slot[k] * stride;
    out[0] = vsum(g_mx);
    out[1] = vsum(g_my);
    out[2] = vsum(g_ca);
    out[3] = vsum(g_cb);
    out[4] = vsum(g_cc);
    out[5] = vsum(g_o);
    if (pm) {
      for (int64_t c = 0; c < C; ++c) out[6 + c] = vfeat[c];
      std::fill(vfeat, vfeat + C, 0.f);
    } else {
      for (int64_t c = 0; c < C; ++c) {
        out[6 + c] = vsum(vload(vfeat + c * LANES));
        vstore(vfeat + c * LANES, vf{});
      }
    }
  }
}

std::vector<Tensor> rasterize_backward(Tensor means2d, Tensor conics, Tensor opac, Tensor features,
                                       Tensor background, Tensor radii, Tensor tile_offsets, Tensor gauss_ids,
                                       Tensor key_slot, Tensor gauss_offsets, Tensor t_final, Tensor last,
                                       Tensor v_image, Tensor v_alpha, int64_t width, int64_t height) {
  check_cpu_f32(v_image, "v_image");
  check_cpu_f32(v_alpha, "v_alpha");
  const RasterInputs in = raster_inputs(means2d, conics, opac, features, background, radii, tile_offsets, gauss_ids,
                                        width, height);
  const int64_t n = means2d.size(0), C = in.C, stride = 6 + C;
  const int64_t n_tiles = in.n_tiles;
  std::vector<float> key_grad(gauss_ids.numel() * stride, 0.f);
  const int64_t* slot = key_slot.data_ptr<int64_t>();
  const double* tfin = t_final.data_ptr<double>();
  const int* lst = last.data_ptr<int>();
  const float *vimg = v_image.data_ptr<float>(), *valpha = v_alpha.data_ptr<float>();
#pragma omp parallel if (gauss_ids.numel() >= PAR_MIN_KEYS)
  {
    BwdScratch s;
    s.B.resize(C * 256);
    s.dout.assign(C * 256, 0.f);
    s.vfeat.assign(C * LANES, 0.f);
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t) backward_tile(in, t, s, slot, tfin, lst, vimg, valpha, key_grad.data());
  }

  auto f32 = features.options();
  // every Gaussian's sums are written once, zero where it has no keys
  Tensor v_means2d = torch::empty({n, 2}, f32), v_conics = torch::empty({n, 3}, f32);
  Tensor v_opac = torch::empty({n}, f32), v_features = torch::empty({n, C}, f32);
  const int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  float *vm = v_means2d.data_ptr<float>(), *vc = v_conics.data_ptr<float>(), *vo = v_opac.data_ptr<float>();
  float* vfe = v_features.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n >= PAR_MIN_GAUSSIANS)
  for (int64_t g = 0; g < n; ++g) {
    float geo[6] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    float* fg = vfe + g * C;
    std::fill(fg, fg + C, 0.f);
    for (int64_t s = goff[g]; s < goff[g + 1]; ++s) {
      const float* kg = key_grad.data() + s * stride;
      for (int j = 0; j < 6; ++j) geo[j] += kg[j];
      for (int64_t c = 0; c < C; ++c) fg[c] += kg[6 + c];
    }
    vm[2 * g] = geo[0];
    vm[2 * g + 1] = geo[1];
    vc[3 * g] = geo[2];
    vc[3 * g + 1] = geo[3];
    vc[3 * g + 2] = geo[4];
    vo[g] = geo[5];
  }
  return {v_means2d, v_conics, v_opac, v_features};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project_forward", &project_forward);
  m.def("project_backward", &project_backward);
  m.def("bin_tiles", &bin_tiles);
  m.def("rasterize_forward", &rasterize_forward);
  m.def("rasterize_backward", &rasterize_backward);
}
