// Direct convolution for few channels (the ResNet stem, and up to 64 channels; see
// direct_conv.py): NHWC input, HWIO kernel, float32, one stride for both axes,
// explicit zero padding.
//
// XLA:CPU runs such a convolution as a matmul whose inner dimension is the output
// channels (16 at the synthetic config's width), at a fraction of the machine's
// rate, and the stem's kernel gradient as a convolution over the batch (ten times
// the forward's time at 256x256). Here both keep a block of output vectors in
// registers: the forward N output pixels x V channel vectors per kernel tap, the
// kernel gradient N taps x V channel vectors per output pixel.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

#ifdef __AVX512F__
constexpr int kLanes = 16, kRegisters = 32;
#else
constexpr int kLanes = 8, kRegisters = 16;
#endif
constexpr int kMaxVectors = 8;  // output channels up to 8 * kLanes
typedef float vec __attribute__((vector_size(4 * kLanes)));

inline vec load(const float* p) { vec v; std::memcpy(&v, p, sizeof v); return v; }
inline void store(float* p, vec v) { std::memcpy(p, &v, sizeof v); }

// Largest block N of [N][V] accumulators; 0 where V vectors do not fit. About 12 of
// 32 registers measured fastest on AVX-512 (more than 20 ran at half the rate).
constexpr int max_block(int v) { return kRegisters * 3 / 8 / v; }
template <int V> constexpr int kMaxBlock = max_block(V);

// f(integral_constant<N>) for the runtime n in [1, kMaxBlock<V>].
template <int V, int N = kMaxBlock<V>, class F>
void with_block(int n, F&& f) {
  if constexpr (N >= 1) {
    if (n == N) return f(std::integral_constant<int, N>{});
    with_block<V, N - 1>(n, std::forward<F>(f));
  }
}

// f(integral_constant<V>) for co = V * kLanes, V in {1, 2, 4, 8}.
template <class F>
void with_vectors(int64_t co, F&& f) {
  switch (co / kLanes) {
    case 1: return f(std::integral_constant<int, 1>{});
    case 2: return f(std::integral_constant<int, 2>{});
    case 4: return f(std::integral_constant<int, 4>{});
    case 8: return f(std::integral_constant<int, 8>{});
  }
}

// Splits `total` into equal blocks of at most `max_block`: the block size.
int balanced_block(int64_t total, int max_block) {
  const int64_t blocks = (total + max_block - 1) / max_block;
  return static_cast<int>((total + blocks - 1) / blocks);
}

// body(i, worker) for i in [0, n), on the calling thread and on the pool's threads;
// worker < pool.num_threads() + 1 numbers the thread. Returns when all are done.
void parallel_for(ffi::ThreadPool& pool, int64_t n,
                  const std::function<void(int64_t, int64_t)>& body) {
  struct State {
    std::atomic<int64_t> next{0}, done{0}, workers{0};
    int64_t n = 0;
    const std::function<void(int64_t, int64_t)>* body = nullptr;
  };
  auto state = std::make_shared<State>();
  state->n = n;
  state->body = &body;
  // A task the pool starts after the last index was taken returns at once and never
  // touches `body`, which lives on this call's stack.
  auto work = [](State& s) {
    const int64_t worker = s.workers.fetch_add(1);
    for (int64_t i; (i = s.next.fetch_add(1)) < s.n;) {
      (*s.body)(i, worker);
      s.done.fetch_add(1, std::memory_order_release);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads() - 1, n - 1);
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([state, work] { work(*state); });
  work(*state);
  while (state->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

struct Geometry {
  int64_t h, w, ci, kh, kw, co, stride, pad_top, pad_left, ho, wo, hp, wp;
};

// Image [h, w, ci] -> zero-padded [hp, wp, ci].
void pad_image(const float* x, const Geometry& g, float* xp) {
  std::fill(xp, xp + g.hp * g.wp * g.ci, 0.f);
  for (int64_t r = 0; r < g.h; ++r)
    std::memcpy(xp + ((r + g.pad_top) * g.wp + g.pad_left) * g.ci, x + r * g.w * g.ci,
                g.w * g.ci * sizeof(float));
}

// Output pixels [ox, ox + N) of row oy: out [N, co].
template <int V, int N>
inline void forward_block(const float* xp, const float* w, const Geometry& g, int64_t oy,
                          int64_t ox, float* out) {
  vec acc[N][V] = {};
  const int64_t taps = g.kw * g.ci;
  for (int64_t ky = 0; ky < g.kh; ++ky) {
    const float* xrow = xp + ((oy * g.stride + ky) * g.wp + ox * g.stride) * g.ci;
    const float* wrow = w + ky * taps * g.co;
    for (int64_t t = 0; t < taps; ++t) {
      vec wv[V];
      for (int v = 0; v < V; ++v) wv[v] = load(wrow + (t * V + v) * kLanes);
      for (int r = 0; r < N; ++r) {
        const float xv = xrow[r * g.stride * g.ci + t];  // t = kx * ci + c
        for (int v = 0; v < V; ++v) acc[r][v] += xv * wv[v];
      }
    }
  }
  for (int r = 0; r < N; ++r)
    for (int v = 0; v < V; ++v) store(out + (r * V + v) * kLanes, acc[r][v]);
}

// One padded image -> out [ho, wo, co]. A row's last block starts at wo - N and
// overlaps the one before it (writing the same values again).
template <int V, int N>
void forward_image(const float* xp, const float* w, const Geometry& g, float* out) {
  for (int64_t oy = 0; oy < g.ho; ++oy) {
    float* orow = out + oy * g.wo * g.co;
    for (int64_t ox = 0; ox < g.wo; ox += N) {
      const int64_t start = std::min<int64_t>(ox, g.wo - N);
      forward_block<V, N>(xp, w, g, oy, start, orow + start * g.co);
    }
  }
}

// One padded image's kernel gradient -> dw [kh, kw * ci, co] (overwritten). Taps
// go in blocks of N; the last block of a kernel row starts at kw * ci - N and adds
// only the taps the blocks before it did not.
template <int V, int N>
void kernel_grad_image(const float* xp, const float* dy, const Geometry& g, float* dw) {
  const int64_t taps = g.kw * g.ci;
  std::fill(dw, dw + g.kh * taps * g.co, 0.f);
  for (int64_t oy = 0; oy < g.ho; ++oy) {
    const float* dyrow = dy + oy * g.wo * g.co;
    for (int64_t ky = 0; ky < g.kh; ++ky) {
      const float* xrow = xp + (oy * g.stride + ky) * g.wp * g.ci;
      float* dwrow = dw + ky * taps * g.co;
      for (int64_t t0 = 0; t0 < taps; t0 += N) {
        const int64_t start = std::min<int64_t>(t0, taps - N);
        vec acc[N][V] = {};
        for (int64_t ox = 0; ox < g.wo; ++ox) {
          vec gv[V];
          for (int v = 0; v < V; ++v) gv[v] = load(dyrow + (ox * V + v) * kLanes);
          const float* x = xrow + ox * g.stride * g.ci + start;
          for (int t = 0; t < N; ++t)
            for (int v = 0; v < V; ++v) acc[t][v] += x[t] * gv[v];
        }
        for (int t = static_cast<int>(t0 - start); t < N; ++t)
          for (int v = 0; v < V; ++v) {
            float* p = dwrow + ((start + t) * V + v) * kLanes;
            store(p, load(p) + acc[t][v]);
          }
      }
    }
  }
}

// Checks what the kernels need and fills g from x [B, h, w, ci] and the kernel's
// [kh, kw, ci, co].
ffi::Error make_geometry(ffi::Span<const int64_t> x, ffi::Span<const int64_t> kernel,
                         int64_t stride, int64_t pad_top, int64_t pad_bottom, int64_t pad_left,
                         int64_t pad_right, Geometry& g) {
  if (x.size() != 4 || kernel.size() != 4 || x[3] != kernel[2])
    return ffi::Error::InvalidArgument("direct_conv: expects NHWC input and HWIO kernel");
  g = {x[1], x[2], x[3], kernel[0], kernel[1], kernel[3], stride, pad_top, pad_left};
  g.hp = g.h + pad_top + pad_bottom;
  g.wp = g.w + pad_left + pad_right;
  if (stride < 1 || pad_top < 0 || pad_bottom < 0 || pad_left < 0 || pad_right < 0 ||
      g.hp < g.kh || g.wp < g.kw)
    return ffi::Error::InvalidArgument("direct_conv: bad stride or padding");
  g.ho = (g.hp - g.kh) / stride + 1;
  g.wo = (g.wp - g.kw) / stride + 1;
  const int64_t v = g.co / kLanes;
  if (g.co % kLanes || (v != 1 && v != 2 && v != 4 && v != 8) || max_block(v) < 1)
    return ffi::Error::InvalidArgument("direct_conv: unsupported number of output channels");
  return ffi::Error::Success();
}

// For each image b of x [batch, h, w, ci], split over the pool: pads it and calls
// image(V, N, padded, b) with V = co / kLanes and N the balanced block of
// `block_items` (output pixels of a row, or taps of a kernel row), both
// integral_constants.
template <class F>
void for_each_padded_image(ffi::ThreadPool& pool, const float* x, int64_t batch,
                           const Geometry& g, int64_t block_items, F&& image) {
  std::vector<std::vector<float>> padded(pool.num_threads() + 1);
  with_vectors(g.co, [&](auto v) {
    constexpr int V = decltype(v)::value;
    const int max_block = static_cast<int>(std::min<int64_t>(kMaxBlock<V>, block_items));
    with_block<V>(balanced_block(block_items, max_block), [&](auto n) {
      parallel_for(pool, batch, [&](int64_t b, int64_t worker) {
        auto& xp = padded[worker];
        xp.resize(g.hp * g.wp * g.ci);
        pad_image(x + b * g.h * g.w * g.ci, g, xp.data());
        image(v, n, xp.data(), b);
      });
    });
  });
}

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w,
                   ffi::ResultBuffer<ffi::F32> y, int64_t stride, int64_t pad_top,
                   int64_t pad_bottom, int64_t pad_left, int64_t pad_right) {
  Geometry g;
  if (auto e = make_geometry(x.dimensions(), w.dimensions(), stride, pad_top, pad_bottom,
                             pad_left, pad_right, g);
      e.failure())
    return e;
  const float* ws = w.typed_data();
  float* ys = y->typed_data();
  for_each_padded_image(pool, x.typed_data(), x.dimensions()[0], g, g.wo,
                        [&](auto v, auto n, const float* xp, int64_t b) {
    forward_image<decltype(v)::value, decltype(n)::value>(xp, ws, g,
                                                          ys + b * g.ho * g.wo * g.co);
  });
  return ffi::Error::Success();
}

// dw [B, kh, kw, ci, co]: each image's kernel gradient (XLA sums them, so that the
// batch can be split over devices like any other elementwise dimension).
ffi::Error KernelGrad(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> dy,
                      ffi::ResultBuffer<ffi::F32> dw, int64_t stride, int64_t pad_top,
                      int64_t pad_bottom, int64_t pad_left, int64_t pad_right) {
  Geometry g;
  auto dw_dims = dw->dimensions();
  if (dw_dims.size() != 5)
    return ffi::Error::InvalidArgument("direct_conv: kernel gradient must be [B, kh, kw, ci, co]");
  if (auto e = make_geometry(x.dimensions(), dw_dims.last(4), stride, pad_top, pad_bottom,
                             pad_left, pad_right, g);
      e.failure())
    return e;
  const int64_t kernel_size = g.kh * g.kw * g.ci * g.co;
  const float* dys = dy.typed_data();
  float* dws = dw->typed_data();
  for_each_padded_image(pool, x.typed_data(), x.dimensions()[0], g, g.kw * g.ci,
                        [&](auto v, auto n, const float* xp, int64_t b) {
    kernel_grad_image<decltype(v)::value, decltype(n)::value>(
        xp, dys + b * g.ho * g.wo * g.co, g, dws + b * kernel_size);
  });
  return ffi::Error::Success();
}

}  // namespace

extern "C" int EarnetDirectConvLanes() { return kLanes; }
extern "C" int EarnetDirectConvMaxVectors() {
  int v = kMaxVectors;
  while (max_block(v) < 1) v /= 2;
  return v;
}

#define EARNET_DIRECT_CONV_BINDING                                               \
  ffi::Ffi::Bind()                                                                   \
      .Ctx<ffi::ThreadPool>()                                                        \
      .Arg<ffi::Buffer<ffi::F32>>()                                                  \
      .Arg<ffi::Buffer<ffi::F32>>()                                                  \
      .Ret<ffi::Buffer<ffi::F32>>()                                                  \
      .Attr<int64_t>("stride")                                                       \
      .Attr<int64_t>("pad_top")                                                      \
      .Attr<int64_t>("pad_bottom")                                                   \
      .Attr<int64_t>("pad_left")                                                     \
      .Attr<int64_t>("pad_right")

XLA_FFI_DEFINE_HANDLER_SYMBOL(EarnetDirectConvForward, Forward, EARNET_DIRECT_CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(EarnetDirectConvKernelGrad, KernelGrad,
                              EARNET_DIRECT_CONV_BINDING);
