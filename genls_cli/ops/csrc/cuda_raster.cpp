// The CUDA backend's bindings: the same five functions, signatures and return tuples as
// cpu_raster.cpp (genls_cli/ops/kernels.py drives both). Inputs are checked here, every tensor is
// allocated here, and the kernels of cuda_raster.cu run on the current stream of the inputs' device.
#include <torch/extension.h>

#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>

#include <vector>

#include "genls_constants.h"
#include "genls_math.h"
#include "genls_camera.h"

using torch::Tensor;

namespace genls_cuda {
int channel_capacity(int C);
cudaError_t project_forward(int64_t n, const float* means, const float* quats, const float* scales,
                            const float* opacities, const genls::Camera& cam, bool antialias, float* means2d,
                            float* conics, float* depths, int* radii, float* opac, cudaStream_t s);
cudaError_t project_backward(int64_t n, const float* means, const float* quats, const float* scales,
                             const float* opacities, const genls::Camera& cam, bool antialias, const int* radii,
                             const float* v_means2d, const float* v_conics, const float* v_depths,
                             const float* v_opac, float* v_means, float* v_quats, float* v_scales,
                             float* v_opacities, cudaStream_t s);
cudaError_t tile_rects(int64_t n, const float* means2d, const int* radii, int tiles_x, int tiles_y, int* rects,
                       int64_t* counts, cudaStream_t s);
cudaError_t fill_keys(int64_t n, const int* rects, const int64_t* gauss_offsets, const float* depths, int tiles_x,
                      int64_t* keys, int64_t* key_gid, cudaStream_t s);
cudaError_t tile_offsets(int64_t m, const int64_t* sorted_keys, int64_t n_tiles, int64_t* offsets, cudaStream_t s);
cudaError_t rasterize_forward(int n_tiles, const float* means2d, const float* conics, const float* opac,
                              const float* feat, const float* bg, const int64_t* tile_offsets,
                              const int64_t* gauss_ids, int C, int W, int H, int tiles_x, float* image,
                              double* t_final, int* last, cudaStream_t s);
cudaError_t rasterize_backward(int n_tiles, const float* means2d, const float* conics, const float* opac,
                               const float* feat, const float* bg, const int64_t* tile_offsets,
                               const int64_t* gauss_ids, int C, int W, int H, int tiles_x, const double* t_final,
                               const int* last, const float* v_image, const float* v_alpha, float* behind,
                               float* v_means2d, float* v_conics, float* v_opac, float* v_features,
                               cudaStream_t s);
}  // namespace genls_cuda

namespace {

constexpr int TS = GENLS_TILE_SIZE;

const char* dtype_name(torch::ScalarType t) {  // as Python spells them
  switch (t) {
    case torch::kFloat32: return "float32";
    case torch::kFloat64: return "float64";
    case torch::kInt32: return "int32";
    case torch::kInt64: return "int64";
    default: return c10::toString(t);
  }
}

void check_cuda(const Tensor& t, const char* name, torch::ScalarType dtype, const Tensor& like) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor");
  TORCH_CHECK(t.device() == like.device(), name, " is on ", t.device(), " but the inputs are on ", like.device());
  TORCH_CHECK(t.scalar_type() == dtype, name, " must be ", dtype_name(dtype), ", got ", dtype_name(t.scalar_type()));
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

void check_shape(const Tensor& t, const char* name, std::vector<int64_t> shape) {
  TORCH_CHECK(t.sizes().vec() == shape, name, " must have shape ", c10::IntArrayRef(shape), ", got ", t.sizes());
}

void check_launch(cudaError_t err, const char* what) {
  TORCH_CHECK(err == cudaSuccess, "genls CUDA kernel ", what, " failed: ", cudaGetErrorString(err));
}

void check_gaussians(const Tensor& means, const Tensor& quats, const Tensor& scales, const Tensor& opacities) {
  check_cuda(means, "means", torch::kFloat32, means);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must have shape (N, 3), got ", means.sizes());
  const int64_t n = means.size(0);
  check_cuda(quats, "quats", torch::kFloat32, means);
  check_shape(quats, "quats", {n, 4});
  check_cuda(scales, "scales", torch::kFloat32, means);
  check_shape(scales, "scales", {n, 3});
  check_cuda(opacities, "opacities", torch::kFloat32, means);
  check_shape(opacities, "opacities", {n});
}

struct Raster {
  int64_t n;
  int C, W, H, tiles_x, n_tiles;
  const float* bg;
};

// Checks shared by rasterize_forward and rasterize_backward.
Raster check_raster(const Tensor& means2d, const Tensor& conics, const Tensor& opac, const Tensor& features,
                    const Tensor& background, const Tensor& radii, const Tensor& tile_offsets,
                    const Tensor& gauss_ids, int64_t width, int64_t height) {
  check_cuda(means2d, "means2d", torch::kFloat32, means2d);
  TORCH_CHECK(means2d.dim() == 2 && means2d.size(1) == 2, "means2d must have shape (N, 2), got ", means2d.sizes());
  Raster r;
  r.n = means2d.size(0);
  check_cuda(conics, "conics", torch::kFloat32, means2d);
  check_shape(conics, "conics", {r.n, 3});
  check_cuda(opac, "opac", torch::kFloat32, means2d);
  check_shape(opac, "opac", {r.n});
  check_cuda(features, "features", torch::kFloat32, means2d);
  TORCH_CHECK(features.dim() == 2 && features.size(0) == r.n && features.size(1) >= 1,
              "features must have shape (N, C) with C >= 1, got ", features.sizes());
  check_cuda(radii, "radii", torch::kInt32, means2d);
  check_shape(radii, "radii", {r.n, 2});
  TORCH_CHECK(width > 0 && height > 0, "width and height must be positive");
  TORCH_CHECK(features.size(1) <= INT32_MAX && width <= INT32_MAX && height <= INT32_MAX, "sizes out of range");
  r.C = (int)features.size(1);
  r.W = (int)width;
  r.H = (int)height;
  r.tiles_x = (r.W + TS - 1) / TS;
  const int64_t n_tiles = (int64_t)r.tiles_x * ((r.H + TS - 1) / TS);
  TORCH_CHECK(n_tiles <= INT32_MAX, "too many tiles");
  r.n_tiles = (int)n_tiles;
  check_cuda(tile_offsets, "tile_offsets", torch::kInt64, means2d);
  check_shape(tile_offsets, "tile_offsets", {n_tiles + 1});
  check_cuda(gauss_ids, "gauss_ids", torch::kInt64, means2d);
  TORCH_CHECK(gauss_ids.dim() == 1, "gauss_ids must be 1-D");
  r.bg = nullptr;
  if (background.numel() > 0) {
    check_cuda(background, "background", torch::kFloat32, means2d);
    check_shape(background, "background", {(int64_t)r.C});
    r.bg = background.data_ptr<float>();
  }
  return r;
}

}  // namespace

std::vector<Tensor> project_forward(Tensor means, Tensor quats, Tensor scales, Tensor opacities,
                                    Tensor viewmat, Tensor K, int64_t width, int64_t height, bool antialias) {
  check_gaussians(means, quats, scales, opacities);
  const c10::cuda::CUDAGuard guard(means.device());
  const int64_t n = means.size(0);
  const genls::Camera cam = make_camera(viewmat, K, width, height);
  auto f32 = means.options();
  Tensor means2d = torch::zeros({n, 2}, f32), conics = torch::zeros({n, 3}, f32);
  Tensor depths = torch::zeros({n}, f32), opac = torch::zeros({n}, f32);
  Tensor radii = torch::zeros({n, 2}, f32.dtype(torch::kInt32));
  check_launch(genls_cuda::project_forward(n, means.data_ptr<float>(), quats.data_ptr<float>(),
                                           scales.data_ptr<float>(), opacities.data_ptr<float>(), cam, antialias,
                                           means2d.data_ptr<float>(), conics.data_ptr<float>(),
                                           depths.data_ptr<float>(), radii.data_ptr<int>(), opac.data_ptr<float>(),
                                           c10::cuda::getCurrentCUDAStream()),
               "project_forward");
  return {means2d, conics, depths, radii, opac};
}

std::vector<Tensor> project_backward(Tensor means, Tensor quats, Tensor scales, Tensor opacities,
                                     Tensor viewmat, Tensor K, int64_t width, int64_t height, bool antialias,
                                     Tensor radii, Tensor v_means2d, Tensor v_conics, Tensor v_depths,
                                     Tensor v_opac) {
  check_gaussians(means, quats, scales, opacities);
  const int64_t n = means.size(0);
  check_cuda(radii, "radii", torch::kInt32, means);
  check_shape(radii, "radii", {n, 2});
  check_cuda(v_means2d, "v_means2d", torch::kFloat32, means);
  check_shape(v_means2d, "v_means2d", {n, 2});
  check_cuda(v_conics, "v_conics", torch::kFloat32, means);
  check_shape(v_conics, "v_conics", {n, 3});
  check_cuda(v_depths, "v_depths", torch::kFloat32, means);
  check_shape(v_depths, "v_depths", {n});
  check_cuda(v_opac, "v_opac", torch::kFloat32, means);
  check_shape(v_opac, "v_opac", {n});
  const c10::cuda::CUDAGuard guard(means.device());
  const genls::Camera cam = make_camera(viewmat, K, width, height);
  Tensor v_means = torch::zeros_like(means), v_quats = torch::zeros_like(quats);
  Tensor v_scales = torch::zeros_like(scales), v_opacities = torch::zeros_like(opacities);
  check_launch(genls_cuda::project_backward(
                   n, means.data_ptr<float>(), quats.data_ptr<float>(), scales.data_ptr<float>(),
                   opacities.data_ptr<float>(), cam, antialias, radii.data_ptr<int>(), v_means2d.data_ptr<float>(),
                   v_conics.data_ptr<float>(), v_depths.data_ptr<float>(), v_opac.data_ptr<float>(),
                   v_means.data_ptr<float>(), v_quats.data_ptr<float>(), v_scales.data_ptr<float>(),
                   v_opacities.data_ptr<float>(), c10::cuda::getCurrentCUDAStream()),
               "project_backward");
  return {v_means, v_quats, v_scales, v_opacities};
}

// tile_offsets (T+1), gauss_ids (M) sorted by (tile, depth, index), key_slot (M): each sorted key's
// position in Gaussian-major order, gauss_offsets (N+1): the Gaussian-major key range of every
// Gaussian -- the CPU kernel's outputs, element for element.
std::vector<Tensor> bin_tiles(Tensor means2d, Tensor radii, Tensor depths, int64_t width, int64_t height) {
  check_cuda(means2d, "means2d", torch::kFloat32, means2d);
  TORCH_CHECK(means2d.dim() == 2 && means2d.size(1) == 2, "means2d must have shape (N, 2), got ", means2d.sizes());
  const int64_t n = means2d.size(0);
  check_cuda(radii, "radii", torch::kInt32, means2d);
  check_shape(radii, "radii", {n, 2});
  check_cuda(depths, "depths", torch::kFloat32, means2d);
  check_shape(depths, "depths", {n});
  TORCH_CHECK(width > 0 && height > 0, "width and height must be positive");
  TORCH_CHECK(n <= INT32_MAX, "too many Gaussians for the CUDA kernel");
  const c10::cuda::CUDAGuard guard(means2d.device());
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int tiles_x = (int)((width + TS - 1) / TS), tiles_y = (int)((height + TS - 1) / TS);
  const int64_t n_tiles = (int64_t)tiles_x * tiles_y;
  TORCH_CHECK(n_tiles < (int64_t(1) << 31), "too many tiles");
  auto i64 = means2d.options().dtype(torch::kInt64);

  Tensor rects = torch::empty({n, 4}, means2d.options().dtype(torch::kInt32));
  Tensor counts = torch::empty({n}, i64);
  check_launch(genls_cuda::tile_rects(n, means2d.data_ptr<float>(), radii.data_ptr<int>(), tiles_x, tiles_y,
                                      rects.data_ptr<int>(), counts.data_ptr<int64_t>(), stream),
               "tile_rects");
  Tensor gauss_offsets = torch::zeros({n + 1}, i64);
  if (n > 0) gauss_offsets.slice(0, 1).copy_(counts.cumsum(0));
  const int64_t total = gauss_offsets[n].item<int64_t>();  // one sync: the key count sizes everything below

  Tensor keys = torch::empty({total}, i64), key_gid = torch::empty({total}, i64);
  check_launch(genls_cuda::fill_keys(n, rects.data_ptr<int>(), gauss_offsets.data_ptr<int64_t>(),
                                     depths.data_ptr<float>(), tiles_x, keys.data_ptr<int64_t>(),
                                     key_gid.data_ptr<int64_t>(), stream),
               "fill_keys");
  // A stable sort of Gaussian-major keys: equal (tile, depth) keep Gaussian order, and the returned
  // permutation is exactly key_slot.
  auto sorted = torch::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  Tensor sorted_keys = std::get<0>(sorted).contiguous();
  Tensor key_slot = std::get<1>(sorted).contiguous();
  Tensor gauss_ids = key_gid.index_select(0, key_slot);
  Tensor tile_offsets = torch::zeros({n_tiles + 1}, i64);
  check_launch(genls_cuda::tile_offsets(total, sorted_keys.data_ptr<int64_t>(), n_tiles,
                                        tile_offsets.data_ptr<int64_t>(), stream),
               "tile_offsets");
  return {tile_offsets, gauss_ids, key_slot, gauss_offsets};
}

std::vector<Tensor> rasterize_forward(Tensor means2d, Tensor conics, Tensor opac, Tensor features,
                                      Tensor background, Tensor radii, Tensor tile_offsets, Tensor gauss_ids,
                                      int64_t width, int64_t height) {
  const Raster r = check_raster(means2d, conics, opac, features, background, radii, tile_offsets, gauss_ids,
                                width, height);
  const c10::cuda::CUDAGuard guard(means2d.device());
  auto f32 = features.options();
  // Every pixel is written by its tile's thread; only the generic channel path accumulates in place.
  const bool generic = genls_cuda::channel_capacity(r.C) == 0;
  Tensor image = generic ? torch::zeros({r.H, r.W, r.C}, f32) : torch::empty({r.H, r.W, r.C}, f32);
  Tensor t_final = torch::empty({r.H, r.W}, f32.dtype(torch::kFloat64));
  Tensor last = torch::empty({r.H, r.W}, f32.dtype(torch::kInt32));
  check_launch(genls_cuda::rasterize_forward(r.n_tiles, means2d.data_ptr<float>(), conics.data_ptr<float>(),
                                             opac.data_ptr<float>(), features.data_ptr<float>(), r.bg,
                                             tile_offsets.data_ptr<int64_t>(), gauss_ids.data_ptr<int64_t>(), r.C,
                                             r.W, r.H, r.tiles_x, image.data_ptr<float>(),
                                             t_final.data_ptr<double>(), last.data_ptr<int>(),
                                             c10::cuda::getCurrentCUDAStream()),
               "rasterize_forward");
  return {image, t_final, last};
}

std::vector<Tensor> rasterize_backward(Tensor means2d, Tensor conics, Tensor opac, Tensor features,
                                       Tensor background, Tensor radii, Tensor tile_offsets, Tensor gauss_ids,
                                       Tensor key_slot, Tensor gauss_offsets, Tensor t_final, Tensor last,
                                       Tensor v_image, Tensor v_alpha, int64_t width, int64_t height) {
  // key_slot and gauss_offsets are the CPU kernel's means to a deterministic reduction; the GPU
  // adds per-Gaussian gradients with atomics and takes them only for the shared interface.
  (void)key_slot;
  (void)gauss_offsets;
  const Raster r = check_raster(means2d, conics, opac, features, background, radii, tile_offsets, gauss_ids,
                                width, height);
  check_cuda(t_final, "t_final", torch::kFloat64, means2d);
  check_shape(t_final, "t_final", {r.H, r.W});
  check_cuda(last, "last", torch::kInt32, means2d);
  check_shape(last, "last", {r.H, r.W});
  check_cuda(v_image, "v_image", torch::kFloat32, means2d);
  check_shape(v_image, "v_image", {r.H, r.W, r.C});
  check_cuda(v_alpha, "v_alpha", torch::kFloat32, means2d);
  check_shape(v_alpha, "v_alpha", {r.H, r.W});
  const c10::cuda::CUDAGuard guard(means2d.device());
  auto f32 = features.options();
  Tensor v_means2d = torch::zeros({r.n, 2}, f32), v_conics = torch::zeros({r.n, 3}, f32);
  Tensor v_opac = torch::zeros({r.n}, f32), v_features = torch::zeros({r.n, (int64_t)r.C}, f32);
  Tensor behind;  // the generic path's per-pixel colour behind the current Gaussian
  if (genls_cuda::channel_capacity(r.C) == 0) behind = torch::zeros({r.H, r.W, r.C}, f32);
  check_launch(genls_cuda::rasterize_backward(
                   r.n_tiles, means2d.data_ptr<float>(), conics.data_ptr<float>(), opac.data_ptr<float>(),
                   features.data_ptr<float>(), r.bg, tile_offsets.data_ptr<int64_t>(), gauss_ids.data_ptr<int64_t>(),
                   r.C, r.W, r.H, r.tiles_x, t_final.data_ptr<double>(), last.data_ptr<int>(),
                   v_image.data_ptr<float>(), v_alpha.data_ptr<float>(),
                   behind.defined() ? behind.data_ptr<float>() : nullptr, v_means2d.data_ptr<float>(),
                   v_conics.data_ptr<float>(), v_opac.data_ptr<float>(), v_features.data_ptr<float>(),
                   c10::cuda::getCurrentCUDAStream()),
               "rasterize_backward");
  return {v_means2d, v_conics, v_opac, v_features};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project_forward", &project_forward);
  m.def("project_backward", &project_backward);
  m.def("bin_tiles", &bin_tiles);
  m.def("rasterize_forward", &rasterize_forward);
  m.def("rasterize_backward", &rasterize_backward);
}
