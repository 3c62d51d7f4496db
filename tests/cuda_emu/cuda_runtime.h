// Host emulation of the part of CUDA that genls_cli/ops/csrc/cuda_raster.cu uses, so that the
// kernels' own source can be compiled by g++ and run on a machine without a GPU (tests only).
//
// Each CUDA thread of a block is a fiber (ucontext) on one OS thread; blocks run one after the
// other. Fibers switch only at synchronisation points (__syncthreads, __syncthreads_count, the
// warp shuffles and votes), so a missing barrier shows up as wrong results, and a barrier that
// not every thread reaches, or warp lanes at different collectives, abort with a message instead
// of hanging. Atomics are plain read-modify-writes (one OS thread). What this cannot show: GPU
// memory-model effects, and the GPU's own float functions (logf differs in the last bit).
#pragma once

#include <ucontext.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(n)
#define __shared__ static  // blocks run one at a time, so a static is the block's shared memory

using std::max;
using std::min;

typedef void* cudaStream_t;
enum cudaError_t { cudaSuccess = 0, cudaErrorLaunchFailure = 719 };
inline const char* cudaGetErrorString(cudaError_t e) {
  return e == cudaSuccess ? "no error" : "emulated kernel failed";
}
inline cudaError_t cudaGetLastError() { return cudaSuccess; }  // failures throw instead

struct dim3 {
  unsigned x = 1, y = 1, z = 1;
};
struct float2 {
  float x, y;
};
struct float4 {
  float x, y, z, w;
};
inline float2 make_float2(float x, float y) { return {x, y}; }
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }
inline unsigned __float_as_uint(float f) {
  unsigned u;
  std::memcpy(&u, &f, sizeof u);
  return u;
}

namespace genls_emu {

constexpr int STACK = 128 * 1024;

struct Fiber {
  ucontext_t ctx;
  dim3 tid;
  bool finished = false;
};

enum WarpOp { NONE, SHFL_DOWN, ANY };

struct Warp {
  long gen = 0;
  int arrived = 0;
  WarpOp op = NONE;
  unsigned arg = 0;
  float f[32];
  float fres[32];
  int ires = 0;
};

struct State {
  std::vector<Fiber> fibers;
  std::vector<std::vector<char>> stacks;
  std::vector<Warp> warps;
  ucontext_t sched;
  int current = 0, nthreads = 0;
  long events = 0;  // arrivals and exits: a round of the scheduler without one is a deadlock
  long bar_gen = 0;
  int bar_arrived = 0, bar_sum = 0, bar_result = 0, bar_line = 0;
  std::string failure;
  std::function<void()> body;
};

inline State& st() {
  static State s;
  return s;
}

inline dim3 g_block_idx, g_block_dim;
inline dim3* g_tid = nullptr;

[[noreturn]] inline void fail(const std::string& why) {
  State& s = st();
  s.failure = why;
  swapcontext(&s.fibers[s.current].ctx, &s.sched);  // never resumed
  std::abort();
}

inline void yield() {
  State& s = st();
  swapcontext(&s.fibers[s.current].ctx, &s.sched);
}

inline int linear_tid() { return (int)(g_tid->x + g_block_dim.x * (g_tid->y + g_block_dim.y * g_tid->z)); }

inline int block_sync(int pred, int line) {
  State& s = st();
  if (s.bar_arrived == 0) s.bar_line = line;
  else if (s.bar_line != line)
    fail("threads of a block wait at different __syncthreads (lines " + std::to_string(s.bar_line) + " and " +
         std::to_string(line) + ")");
  const long gen = s.bar_gen;
  s.bar_sum += pred;
  s.events++;
  if (++s.bar_arrived == s.nthreads) {
    s.bar_result = s.bar_sum;
    s.bar_sum = 0;
    s.bar_arrived = 0;
    s.bar_gen++;
  } else {
    while (s.bar_gen == gen) yield();
  }
  return s.bar_result;  // not overwritten before every thread has arrived at the next barrier
}

// One warp collective: every lane deposits its value; the last lane to arrive computes the results.
inline Warp& warp_arrive(unsigned mask, WarpOp op, unsigned arg, float v) {
  State& s = st();
  if (mask != 0xffffffffu) fail("only full-warp masks are emulated");
  const int t = linear_tid();
  Warp& w = s.warps[t / 32];
  const int lane = t % 32;
  if (w.arrived == 0) {
    w.op = op;
    w.arg = arg;
  } else if (w.op != op || w.arg != arg) {
    fail("lanes of a warp are at different collectives");
  }
  w.f[lane] = v;
  const long gen = w.gen;
  s.events++;
  if (++w.arrived == 32) {
    if (op == SHFL_DOWN) {
      for (int l = 0; l < 32; ++l) w.fres[l] = l + (int)arg < 32 ? w.f[l + arg] : w.f[l];
    } else {
      int any = 0;
      for (int l = 0; l < 32; ++l) any |= w.f[l] != 0.f;
      w.ires = any;
    }
    w.arrived = 0;
    w.gen++;
  } else {
    while (w.gen == gen) yield();
  }
  return w;
}

inline void trampoline() {
  State& s = st();
  s.body();
  s.fibers[s.current].finished = true;
  s.events++;
}  // returns to s.sched through uc_link

// Runs `body` as every thread of every block of a 1-D grid.
inline void run_grid(int grid, int block, const std::function<void()>& body) {
  State& s = st();
  if (block % 32 != 0) throw std::runtime_error("emulated blocks must be whole warps");
  s.body = body;
  s.nthreads = block;
  s.fibers.assign(block, Fiber());
  if ((int)s.stacks.size() < block) s.stacks.resize(block, std::vector<char>(STACK));
  g_block_dim = dim3{(unsigned)block, 1, 1};
  for (int b = 0; b < grid; ++b) {
    g_block_idx = dim3{(unsigned)b, 0, 0};
    s.warps.assign(block / 32, Warp());
    s.bar_gen = 0;
    s.bar_arrived = s.bar_sum = s.bar_result = 0;
    s.failure.clear();
    for (int t = 0; t < block; ++t) {
      Fiber& f = s.fibers[t];
      f.finished = false;
      f.tid = dim3{(unsigned)t, 0, 0};
      getcontext(&f.ctx);
      f.ctx.uc_stack.ss_sp = s.stacks[t].data();
      f.ctx.uc_stack.ss_size = STACK;
      f.ctx.uc_link = &s.sched;
      makecontext(&f.ctx, trampoline, 0);
    }
    int alive = block;
    while (alive > 0) {
      const long before = s.events;
      for (int t = 0; t < block; ++t) {
        Fiber& f = s.fibers[t];
        if (f.finished) continue;
        s.current = t;
        g_tid = &f.tid;
        swapcontext(&s.sched, &f.ctx);
        if (!s.failure.empty()) throw std::runtime_error("emulated kernel: " + s.failure);
        if (f.finished) --alive;
      }
      if (alive > 0 && s.events == before)
        throw std::runtime_error("emulated kernel: deadlock (threads wait at a barrier that others never reach)");
    }
  }
}

template <class... P>
struct Launch {
  void (*kernel)(P...);
  int grid, block;
  template <class... A>
  void operator()(A&&... a) const {
    std::tuple<P...> args(std::forward<A>(a)...);
    auto k = kernel;
    run_grid(grid, block, [&]() { std::apply(k, args); });
  }
};

template <class... P>
Launch<P...> launcher(int grid, int block, void (*kernel)(P...)) {
  return Launch<P...>{kernel, grid, block};
}

}  // namespace genls_emu

#define threadIdx (*::genls_emu::g_tid)
#define blockIdx (::genls_emu::g_block_idx)
#define blockDim (::genls_emu::g_block_dim)
#define __syncthreads() ((void)::genls_emu::block_sync(0, __LINE__))
#define __syncthreads_count(pred) (::genls_emu::block_sync((pred) ? 1 : 0, __LINE__))
#define GENLS_LAUNCH(kernel, grid, block, stream) ::genls_emu::launcher((grid), (block), kernel)

inline float __shfl_down_sync(unsigned mask, float v, unsigned delta) {
  const int lane = ::genls_emu::linear_tid() % 32;
  return ::genls_emu::warp_arrive(mask, ::genls_emu::SHFL_DOWN, delta, v).fres[lane];
}
inline bool __any_sync(unsigned mask, int pred) {
  return ::genls_emu::warp_arrive(mask, ::genls_emu::ANY, 0, pred ? 1.f : 0.f).ires != 0;
}
inline float atomicAdd(float* p, float v) {
  const float old = *p;
  *p = old + v;
  return old;
}
inline int atomicMax(int* p, int v) {
  const int old = *p;
  if (v > old) *p = v;
  return old;
}
