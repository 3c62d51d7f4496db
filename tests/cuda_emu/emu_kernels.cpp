// genls_cli/ops/csrc/cuda_raster.cu compiled by the host compiler against the emulation header.
#include "cuda_runtime.h"

#include "cuda_raster.cu"
