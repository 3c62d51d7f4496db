// Emulation stand-in (tests/cuda_emu): the "current stream" of the host-emulated kernels.
#pragma once
#include "cuda_runtime.h"

namespace c10::cuda {
struct EmulatedStream {
  operator cudaStream_t() const { return nullptr; }
};
inline EmulatedStream getCurrentCUDAStream() { return {}; }
}  // namespace c10::cuda
