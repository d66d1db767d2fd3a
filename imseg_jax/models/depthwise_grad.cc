// Kernel gradient of a depthwise convolution, as an XLA:CPU FFI custom call.
//
// For input x [B, Hp, Wp, C] (already padded) and output gradient g [B, Ho, Wo, C] of a k x k
// depthwise convolution with stride s, tap (i, j) of the kernel gradient is
//   out[i * k + j, c] = sum over b, h, w of x[b, s * h + i, s * w + j, c] * g[b, h, w, c].
// XLA:CPU emits these k * k reductions over the major dimensions at about 1.5 GFLOP/s; here the
// k * k accumulators of 8 channels stay in registers along an output row, so each product costs
// one load and one fused multiply-add. Sums go row -> image -> total, which keeps float32
// rounding near that of a pairwise sum. One thread, a fixed order: deterministic.
// Built and loaded by imseg_jax/models/cpu_kernels.py with the machine's C++ compiler.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kLanes = 8;
typedef float Vec __attribute__((vector_size(kLanes * sizeof(float))));

inline Vec Load(const float* p) {
  Vec v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline void AddTo(float* p, Vec v) {
  Vec w = Load(p) + v;
  std::memcpy(p, &w, sizeof(w));
}

// One output row (b, h): row[t * C + c] += sum over w of x[b, s*h + i, s*w + j, c] * g[b, h, w, c].
template <int K>
void Row(const float* x_rows, const float* g_row, float* row, int64_t wp, int64_t wo, int64_t c,
         int64_t s) {
  int64_t cb = 0;
  for (; cb + kLanes <= c; cb += kLanes) {
    Vec acc[K * K] = {};
    for (int64_t w = 0; w < wo; ++w) {
      const Vec gv = Load(g_row + w * c + cb);
      const float* xw = x_rows + (s * w) * c + cb;
      for (int i = 0; i < K; ++i) {
        for (int j = 0; j < K; ++j) {
          acc[i * K + j] += Load(xw + (i * wp + j) * c) * gv;
        }
      }
    }
    for (int t = 0; t < K * K; ++t) AddTo(row + t * c + cb, acc[t]);
  }
  for (; cb < c; ++cb) {  // channels left over from the 8-lane blocks
    float acc[K * K] = {};
    for (int64_t w = 0; w < wo; ++w) {
      const float gv = g_row[w * c + cb];
      const float* xw = x_rows + (s * w) * c + cb;
      for (int i = 0; i < K; ++i) {
        for (int j = 0; j < K; ++j) acc[i * K + j] += xw[(i * wp + j) * c] * gv;
      }
    }
    for (int t = 0; t < K * K; ++t) row[t * c + cb] += acc[t];
  }
}

template <int K>
void KernelGrad(const float* x, const float* g, float* out, int64_t b, int64_t hp, int64_t wp,
                int64_t ho, int64_t wo, int64_t c, int64_t s) {
  const int64_t size = K * K * c;
  std::vector<float> row(size), image(size);
  std::memset(out, 0, sizeof(float) * size);
  for (int64_t n = 0; n < b; ++n) {
    std::fill(image.begin(), image.end(), 0.0f);
    for (int64_t h = 0; h < ho; ++h) {
      std::fill(row.begin(), row.end(), 0.0f);
      Row<K>(x + ((n * hp + s * h) * wp) * c, g + ((n * ho + h) * wo) * c, row.data(), wp, wo, c,
             s);
      for (int64_t t = 0; t < size; ++t) image[t] += row[t];
    }
    for (int64_t t = 0; t < size; ++t) out[t] += image[t];
  }
}

ffi::Error Impl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g,
                ffi::ResultBuffer<ffi::F32> out, int64_t kernel_size, int64_t stride) {
  const auto xd = x.dimensions();
  const auto gd = g.dimensions();
  if (xd.size() != 4 || gd.size() != 4 || xd[0] != gd[0] || xd[3] != gd[3]) {
    return ffi::Error::InvalidArgument("depthwise kernel gradient: x and g must be [B, H, W, C]");
  }
  const int64_t k = kernel_size, s = stride;
  if (s < 1 || (gd[1] - 1) * s + k > xd[1] || (gd[2] - 1) * s + k > xd[2]) {
    return ffi::Error::InvalidArgument("depthwise kernel gradient: x is too small for g");
  }
  const auto od = out->dimensions();
  if (od.size() != 2 || od[0] != k * k || od[1] != xd[3]) {
    return ffi::Error::InvalidArgument("depthwise kernel gradient: out must be [k * k, C]");
  }
  const float* xp = x.typed_data();
  const float* gp = g.typed_data();
  float* op = out->typed_data();
  switch (k) {
    case 1: KernelGrad<1>(xp, gp, op, gd[0], xd[1], xd[2], gd[1], gd[2], xd[3], s); break;
    case 3: KernelGrad<3>(xp, gp, op, gd[0], xd[1], xd[2], gd[1], gd[2], xd[3], s); break;
    case 5: KernelGrad<5>(xp, gp, op, gd[0], xd[1], xd[2], gd[1], gd[2], xd[3], s); break;
    case 7: KernelGrad<7>(xp, gp, op, gd[0], xd[1], xd[2], gd[1], gd[2], xd[3], s); break;
    default:
      return ffi::Error::InvalidArgument("depthwise kernel gradient: kernel size not 1, 3, 5 or 7");
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    ImsegDepthwiseKernelGrad, Impl,
    ffi::Ffi::Bind()
        .Arg<ffi::Buffer<ffi::F32>>()
        .Arg<ffi::Buffer<ffi::F32>>()
        .Ret<ffi::Buffer<ffi::F32>>()
        .Attr<int64_t>("kernel_size")
        .Attr<int64_t>("stride"));
