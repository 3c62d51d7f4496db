// genls_cli/ops/csrc/cuda_raster.cpp compiled for host tensors: the bindings' checks and the
// binning's torch calls run as written, with CPU tensors standing in for CUDA ones.
#include <torch/extension.h>

#include "cuda_runtime.h"

#define is_cuda is_cpu
#include "cuda_raster.cpp"
