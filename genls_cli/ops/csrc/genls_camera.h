// The camera of a rasterizer call, read from torch tensors (host code shared by the CPU and CUDA
// extensions' bindings).
#pragma once

#include <torch/extension.h>

#include "genls_math.h"

inline genls::Camera make_camera(const torch::Tensor& viewmat, const torch::Tensor& K, int64_t width, int64_t height) {
  TORCH_CHECK(viewmat.numel() == 16 && K.numel() == 9, "viewmat must be 4x4 and K 3x3");
  TORCH_CHECK(width > 0 && height > 0, "width and height must be positive");
  auto V = viewmat.to(torch::kCPU, torch::kFloat32).contiguous();
  auto Kf = K.to(torch::kCPU, torch::kFloat32).contiguous();
  const float* v = V.data_ptr<float>();
  const float* k = Kf.data_ptr<float>();
  genls::Camera cam;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) cam.R[i * 3 + j] = v[i * 4 + j];
    cam.t[i] = v[i * 4 + 3];
  }
  cam.fx = k[0];
  cam.fy = k[4];
  cam.cx = k[2];
  cam.cy = k[5];
  cam.width = (int)width;
  cam.height = (int)height;
  return cam;
}
