// A multilayer perceptron with SiLU hidden layers (brax's PPO networks), forward
// and backward over many rows, as XLA FFI CPU kernels (forward with residuals for
// training, forward alone for inference, backward)
// (jaxflock/native/mlp_kernel.py builds and registers them, and states the contract).
//
// Layers l = 0 .. L-1 map width d[l] to d[l+1]; every hidden width is a multiple of 16
// (one AVX-512 register, two AVX2 ones), the input and output widths are free. Parameters are one
// flat float32 vector, layer after layer: kernel W_l [d[l], d[l+1]] (row-major, flax's
// Dense layout) then bias b_l [d[l+1]]; the gradient has the same layout.
//   forward:  a_0 = x, z_l = a_l W_l + b_l, a_{l+1} = silu(z_l) = z_l s_l with
//             s_l = 1 / (1 + exp(-z_l)) for hidden layers, y = z_{L-1};
//             the residuals [a_1 | s_1 | a_2 | s_2 | ...] per row are kept for the backward.
//   backward: delta = dy; for l = L-1 .. 0: dW_l = a_l^T delta, db_l = sum of delta;
//             delta = (delta W_l^T) * silu'(z_{l-1}), silu' = s + a - a s.
// Rows are cut into fixed chunks of kChunk: each chunk's gradient is summed tile by
// tile (32 rows in registers, then the tiles in order), then the chunks pairwise in a
// fixed tree, so the result does not depend on the number of threads (bit for bit). Leading dimensions of every
// argument (vmapped seeds) are a batch of independent networks.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "kernel_parallel.h"
#include "xla/ffi/api/ffi.h"

#if defined(__AVX512F__) || defined(__AVX__)
#include <immintrin.h>
#endif

namespace ffi = xla::ffi;

namespace {

// A vector is one register: 16 floats with AVX-512, 8 with AVX2 (a 16-float vector
// on an AVX2 CPU is emulated by GCC through the stack, five times slower than XLA).
// Widths are padded to 16 floats either way, so the layout and every sum's order are
// the same on both.
#ifdef __AVX512F__
constexpr int kLane = 16;
#else
constexpr int kLane = 8;
#endif
constexpr int kPad = 16;
constexpr int kMaxWidth = 256;
typedef float vec __attribute__((vector_size(4 * kLane)));
typedef int32_t ivec __attribute__((vector_size(4 * kLane)));
constexpr int64_t kTile = 32;    // rows whose activations stay in L1 together
constexpr int64_t kChunk = 512;  // rows per partial gradient

// Rows (or inputs) per register block of a product whose output row takes NV vectors:
// the accumulators and one row of weights fit in the registers (32 with AVX-512, 16
// with AVX2). The block changes no sum's order.
template <int NV>
constexpr int block_rows() {
#ifdef __AVX512F__
  return NV >= 6 ? 2 : (NV >= 3 ? 6 : 8);
#else
  return NV >= 6 ? 1 : (NV >= 4 ? 2 : (NV == 3 ? 3 : (NV == 2 ? 5 : 8)));
#endif
}

inline vec load(const float* p) {
  vec v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline void store(float* p, vec v) { std::memcpy(p, &v, sizeof v); }

// A store past the caches, for the residuals (written once, read back a whole pass
// later): half the memory traffic of a store, which first reads the line. p must be
// 64-byte aligned (checked by the caller, which falls back to store).
inline void store_streaming(float* p, vec v) {
#ifdef __AVX512F__
  _mm512_stream_ps(p, reinterpret_cast<__m512>(v));
#elif defined(__AVX__)
  _mm256_stream_ps(p, reinterpret_cast<__m256>(v));
#else
  store(p, v);
#endif
}
inline void streaming_done() {
#if defined(__AVX512F__) || defined(__AVX__)
  _mm_sfence();  // the streamed stores are visible before the kernel returns
#endif
}
inline vec splat(float a) { return vec{} + a; }

// exp(x) for |x| <= 88: Cody-Waite reduction by ln 2 and Cephes' degree-6 polynomial
// (about 1 ulp); below -87.3 it is 0 enough for a sigmoid.
inline vec exp_vec(vec x) {
  x = x < splat(88.3f) ? x : splat(88.3f);
  x = x > splat(-87.3f) ? x : splat(-87.3f);
  const vec magic = splat(12582912.0f);  // 1.5 * 2^23: adding it rounds to an integer
  const vec n = (x * 1.44269504088896341f + magic) - magic;
  vec r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vec p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const ivec e = (__builtin_convertvector(n, ivec) + 127) << 23;
  vec scale;
  std::memcpy(&scale, &e, sizeof scale);
  return p * scale;
}

// out[t][:NV*kLane] = bias + sum_k in[t][k] * w[k][:] for t < rows (bias may be null).
template <int NV>
void rows_times(const float* in, int64_t in_stride, int64_t k_count, const float* w, const float* bias, float* out,
                int64_t out_stride, int64_t rows) {
  constexpr int RB = block_rows<NV>();
  int64_t t = 0;
  for (; t + RB <= rows; t += RB) {
    vec acc[RB][NV];
    for (int r = 0; r < RB; ++r)
      for (int v = 0; v < NV; ++v) acc[r][v] = bias ? load(bias + kLane * v) : vec{};
    for (int64_t k = 0; k < k_count; ++k) {
      vec wk[NV];
      for (int v = 0; v < NV; ++v) wk[v] = load(w + k * NV * kLane + kLane * v);
      for (int r = 0; r < RB; ++r) {
        const float a = in[(t + r) * in_stride + k];
        for (int v = 0; v < NV; ++v) acc[r][v] += a * wk[v];
      }
    }
    for (int r = 0; r < RB; ++r)
      for (int v = 0; v < NV; ++v) store(out + (t + r) * out_stride + kLane * v, acc[r][v]);
  }
  for (; t < rows; ++t) {
    vec acc[NV];
    for (int v = 0; v < NV; ++v) acc[v] = bias ? load(bias + kLane * v) : vec{};
    for (int64_t k = 0; k < k_count; ++k) {
      const float a = in[t * in_stride + k];
      for (int v = 0; v < NV; ++v) acc[v] += a * load(w + k * NV * kLane + kLane * v);
    }
    for (int v = 0; v < NV; ++v) store(out + t * out_stride + kLane * v, acc[v]);
  }
}

// g[k][:NV*kLane] += sum_t a[t][k] * delta[t][:] for k < k_count, summed over t in order.
template <int NV>
void outer_accumulate(const float* a, int64_t a_stride, int64_t k_count, const float* delta, int64_t rows, float* g) {
  constexpr int KB = block_rows<NV>();
  int64_t k = 0;
  for (; k + KB <= k_count; k += KB) {
    vec acc[KB][NV];
    for (int j = 0; j < KB; ++j)
      for (int v = 0; v < NV; ++v) acc[j][v] = vec{};
    for (int64_t t = 0; t < rows; ++t) {
      vec d[NV];
      for (int v = 0; v < NV; ++v) d[v] = load(delta + t * NV * kLane + kLane * v);
      for (int j = 0; j < KB; ++j) {
        const float s = a[t * a_stride + k + j];
        for (int v = 0; v < NV; ++v) acc[j][v] += s * d[v];
      }
    }
    for (int j = 0; j < KB; ++j)
      for (int v = 0; v < NV; ++v) {
        float* p = g + (k + j) * NV * kLane + kLane * v;
        store(p, load(p) + acc[j][v]);
      }
  }
  for (; k < k_count; ++k) {
    vec acc[NV];
    for (int v = 0; v < NV; ++v) acc[v] = vec{};
    for (int64_t t = 0; t < rows; ++t) {
      const float s = a[t * a_stride + k];
      for (int v = 0; v < NV; ++v) acc[v] += s * load(delta + t * NV * kLane + kLane * v);
    }
    for (int v = 0; v < NV; ++v) {
      float* p = g + k * NV * kLane + kLane * v;
      store(p, load(p) + acc[v]);
    }
  }
}

// The two products by the number of vectors a row of the output takes (1..kMaxWidth / kLane).
template <int NV = 1>
void rows_times_n(int nv, const float* in, int64_t in_stride, int64_t k_count, const float* w, const float* bias,
                  float* out, int64_t out_stride, int64_t rows) {
  if constexpr (NV <= kMaxWidth / kLane) {
    if (nv == NV) return rows_times<NV>(in, in_stride, k_count, w, bias, out, out_stride, rows);
    return rows_times_n<NV + 1>(nv, in, in_stride, k_count, w, bias, out, out_stride, rows);
  }
}
template <int NV = 1>
void outer_accumulate_n(int nv, const float* a, int64_t a_stride, int64_t k_count, const float* delta, int64_t rows,
                        float* g) {
  if constexpr (NV <= kMaxWidth / kLane) {
    if (nv == NV) return outer_accumulate<NV>(a, a_stride, k_count, delta, rows, g);
    return outer_accumulate_n<NV + 1>(nv, a, a_stride, k_count, delta, rows, g);
  }
}

int64_t padded(int64_t n) { return (n + kPad - 1) / kPad * kPad; }

// One network's shape, and its parameters rearranged for the loops: the output layer's
// kernel and bias padded to a multiple of 16 columns, and every kernel transposed
// (padded likewise) for the backward products.
struct Net {
  std::vector<int64_t> d;   // widths, L + 1
  std::vector<int64_t> dp;  // widths padded to 16
  int64_t layers = 0, residual = 0, params = 0;

  bool init(ffi::Span<const int64_t> dims) {
    d.assign(dims.begin(), dims.end());
    layers = static_cast<int64_t>(d.size()) - 1;
    if (layers < 1) return false;
    dp.resize(d.size());
    for (size_t l = 0; l < d.size(); ++l) {
      if (d[l] < 1) return false;
      dp[l] = padded(d[l]);
      const bool hidden = l > 0 && static_cast<int64_t>(l) < layers;
      if (hidden && (d[l] % kPad || d[l] > kMaxWidth)) return false;
      if (hidden) residual += 2 * d[l];
      if (l > 0) params += d[l - 1] * d[l] + d[l];
    }
    return dp[layers] <= kMaxWidth && d[0] <= kMaxWidth;
  }
  int64_t kernel_at(int64_t l) const {  // offset of W_l in the flat parameters
    int64_t off = 0;
    for (int64_t j = 0; j < l; ++j) off += d[j] * d[j + 1] + d[j + 1];
    return off;
  }
  int64_t residual_at(int64_t l) const {  // offset of a_l in a row of residuals (l >= 1)
    int64_t off = 0;
    for (int64_t j = 1; j < l; ++j) off += 2 * d[j];
    return off;
  }
};

struct Prepared {                            // one network's parameters, padded
  std::vector<std::vector<float>> w, b, wt;  // w [d_l][dp_{l+1}], b [dp_{l+1}], wt [dp_{l+1}][dp_l]
  void init(const Net& net, const float* flat, bool transposed) {
    w.resize(net.layers);
    b.resize(net.layers);
    wt.resize(net.layers);
    for (int64_t l = 0; l < net.layers; ++l) {
      const int64_t in = net.d[l], out = net.d[l + 1], outp = net.dp[l + 1], inp = net.dp[l];
      const float* src = flat + net.kernel_at(l);
      w[l].assign(in * outp, 0.f);
      b[l].assign(outp, 0.f);
      if (transposed && l > 0) wt[l].assign(outp * inp, 0.f);  // the backward's products (none into x)
      for (int64_t i = 0; i < in; ++i)
        for (int64_t o = 0; o < out; ++o) {
          w[l][i * outp + o] = src[i * out + o];
          if (!wt[l].empty()) wt[l][o * inp + i] = src[i * out + o];
        }
      for (int64_t o = 0; o < out; ++o) b[l][o] = src[in * out + o];
    }
  }
};

// Forward of rows [lo, hi) of one network: y [rows][d_L], residuals [rows][net.residual]
// (none where res is null: inference).
void forward_rows(const Net& net, const Prepared& p, const float* x, float* y, float* res, int64_t lo, int64_t hi) {
  const int64_t widest = *std::max_element(net.dp.begin(), net.dp.end());
  std::vector<float> z(kTile * widest), a(kTile * widest);
  const bool aligned = reinterpret_cast<uintptr_t>(res) % 64 == 0;  // rows are multiples of 32 floats
  const bool keep = res != nullptr;
  for (int64_t t0 = lo; t0 < hi; t0 += kTile) {
    const int64_t rows = std::min(kTile, hi - t0);
    const float* in = x + t0 * net.d[0];
    int64_t in_stride = net.d[0];
    for (int64_t l = 0; l < net.layers; ++l) {
      const int64_t width = net.dp[l + 1];
      rows_times_n(static_cast<int>(width / kLane), in, in_stride, net.d[l], p.w[l].data(), p.b[l].data(), z.data(),
                   width, rows);
      if (l == net.layers - 1) {
        for (int64_t t = 0; t < rows; ++t)
          std::memcpy(y + (t0 + t) * net.d[l + 1], z.data() + t * width, sizeof(float) * net.d[l + 1]);
        break;
      }
      const int64_t off = net.residual_at(l + 1);
      for (int64_t t = 0; t < rows; ++t) {
        float* r = keep ? res + (t0 + t) * net.residual + off : nullptr;
        for (int64_t v = 0; v < width; v += kLane) {
          const vec zv = load(z.data() + t * width + v);
          const vec s = 1.0f / (1.0f + exp_vec(-zv));
          const vec h = zv * s;
          store(a.data() + t * width + v, h);
          if (!keep) continue;
          if (aligned) {
            store_streaming(r + v, h);
            store_streaming(r + width + v, s);
          } else {
            store(r + v, h);
            store(r + width + v, s);
          }
        }
      }
      in = a.data();
      in_stride = width;
    }
  }
  streaming_done();
}

// The gradient of rows [lo, hi) into g (padded layout: per layer [d_l][dp_{l+1}] then [dp_{l+1}]),
// summed over the rows in order.
void backward_rows(const Net& net, const Prepared& p, const float* x, const float* res, const float* dy,
                   std::vector<std::vector<float>>& gw, std::vector<std::vector<float>>& gb, int64_t lo, int64_t hi) {
  const int64_t widest = *std::max_element(net.dp.begin(), net.dp.end());
  std::vector<float> delta(kTile * widest), back(kTile * widest);
  for (int64_t t0 = lo; t0 < hi; t0 += kTile) {
    const int64_t rows = std::min(kTile, hi - t0);
    {  // the next tile's residuals, fetched from memory while this one is computed
      const int64_t next = std::min(kTile, std::max<int64_t>(0, hi - t0 - kTile));
      const char* ahead = reinterpret_cast<const char*>(res + (t0 + kTile) * net.residual);
      for (int64_t byte = 0; byte < next * net.residual * 4; byte += 64) __builtin_prefetch(ahead + byte, 0, 1);
    }
    const int64_t out = net.d[net.layers], outp = net.dp[net.layers];
    std::fill(delta.begin(), delta.begin() + rows * outp, 0.f);
    for (int64_t t = 0; t < rows; ++t) std::memcpy(delta.data() + t * outp, dy + (t0 + t) * out, sizeof(float) * out);
    for (int64_t l = net.layers - 1; l >= 0; --l) {
      const int64_t width = net.dp[l + 1];
      const int nv = static_cast<int>(width / kLane);
      const float* a = l == 0 ? x + t0 * net.d[0] : res + t0 * net.residual + net.residual_at(l);
      const int64_t a_stride = l == 0 ? net.d[0] : net.residual;
      outer_accumulate_n(nv, a, a_stride, net.d[l], delta.data(), rows, gw[l].data());
      for (int64_t v = 0; v < width; v += kLane) {  // the tile's sum first: shorter chains of rounding
        vec sum = vec{};
        for (int64_t t = 0; t < rows; ++t) sum += load(delta.data() + t * width + v);
        store(gb[l].data() + v, load(gb[l].data() + v) + sum);
      }
      if (l == 0) break;
      const int64_t in_width = net.dp[l];  // a hidden width: no padding
      rows_times_n(static_cast<int>(in_width / kLane), delta.data(), width, net.d[l + 1], p.wt[l].data(), nullptr,
                   back.data(), in_width, rows);
      for (int64_t t = 0; t < rows; ++t) {
        const float* r = res + (t0 + t) * net.residual + net.residual_at(l);
        for (int64_t v = 0; v < in_width; v += kLane) {
          const vec h = load(r + v), s = load(r + in_width + v);
          store(delta.data() + t * in_width + v, load(back.data() + t * in_width + v) * (s + h - h * s));
        }
      }
    }
  }
}

// Forward of `batch` networks of `rows` rows each (arrays consecutive per network);
// res null: no residuals (inference).
void forward(ffi::ThreadPool* pool, const Net& net, int64_t batch, int64_t rows, const float* x, const float* params,
             float* y, float* res) {
  std::vector<Prepared> prep(batch);
  for (int64_t g = 0; g < batch; ++g) prep[g].init(net, params + g * net.params, false);
  const int64_t tiles = (rows + kTile - 1) / kTile;
  jaxflock::parallel(pool, batch * tiles, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) {
      const int64_t g = i / tiles, t0 = (i % tiles) * kTile;
      forward_rows(net, prep[g], x + g * rows * net.d[0], y + g * rows * net.d[net.layers],
                   res ? res + g * rows * net.residual : nullptr, t0, std::min(rows, t0 + kTile));
    }
  });
}

void backward(ffi::ThreadPool* pool, const Net& net, int64_t batch, int64_t rows, const float* x, const float* params,
              const float* res, const float* dy, float* grad) {
  std::vector<Prepared> prep(batch);
  for (int64_t g = 0; g < batch; ++g) prep[g].init(net, params + g * net.params, true);
  const int64_t chunks = std::max<int64_t>(1, (rows + kChunk - 1) / kChunk);
  // partial gradients per (network, chunk), padded
  std::vector<std::vector<std::vector<float>>> gw(batch * chunks), gb(batch * chunks);
  jaxflock::parallel(pool, batch * chunks, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) {
      const int64_t g = i / chunks, c = i % chunks;
      gw[i].resize(net.layers);
      gb[i].resize(net.layers);
      for (int64_t l = 0; l < net.layers; ++l) {
        gw[i][l].assign(net.d[l] * net.dp[l + 1], 0.f);
        gb[i][l].assign(net.dp[l + 1], 0.f);
      }
      backward_rows(net, prep[g], x + g * rows * net.d[0], res + g * rows * net.residual,
                    dy + g * rows * net.d[net.layers], gw[i], gb[i], c * kChunk, std::min(rows, (c + 1) * kChunk));
    }
  });
  // the chunks' partial gradients summed pairwise (a fixed tree: the same order every time)
  for (int64_t g = 0; g < batch; ++g) {
    for (int64_t step = 1; step < chunks; step *= 2) {
      for (int64_t c = 0; c + step < chunks; c += 2 * step) {
        auto& into = gw[g * chunks + c];
        auto& from = gw[g * chunks + c + step];
        auto& into_b = gb[g * chunks + c];
        auto& from_b = gb[g * chunks + c + step];
        for (int64_t l = 0; l < net.layers; ++l) {
          for (size_t i = 0; i < into[l].size(); ++i) into[l][i] += from[l][i];
          for (size_t i = 0; i < into_b[l].size(); ++i) into_b[l][i] += from_b[l][i];
        }
      }
    }
    float* out = grad + g * net.params;
    const auto& sum_w = gw[g * chunks];
    const auto& sum_b = gb[g * chunks];
    for (int64_t l = 0; l < net.layers; ++l) {
      const int64_t in = net.d[l], width = net.d[l + 1], widthp = net.dp[l + 1];
      float* w = out + net.kernel_at(l);
      float* b = w + in * width;
      for (int64_t i = 0; i < in; ++i)
        for (int64_t o = 0; o < width; ++o) w[i * width + o] = sum_w[l][i * widthp + o];
      for (int64_t o = 0; o < width; ++o) b[o] = sum_b[l][o];
    }
  }
}

// The batch (product of leading dimensions) and rows of x [..., R, d_0].
bool shape_of(ffi::Span<const int64_t> x_dims, int64_t* batch, int64_t* rows) {
  if (x_dims.size() < 2) return false;
  *batch = 1;
  for (size_t i = 0; i + 2 < x_dims.size(); ++i) *batch *= x_dims[i];
  *rows = x_dims[x_dims.size() - 2];
  return true;
}

ffi::Error ForwardImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> params,
                       ffi::Span<const int64_t> dims, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> res) {
  Net net;
  int64_t batch, rows;
  if (!net.init(dims) || !shape_of(x.dimensions(), &batch, &rows) || x.dimensions().back() != net.d[0] ||
      static_cast<int64_t>(params.element_count()) != batch * net.params ||
      static_cast<int64_t>(y->element_count()) != batch * rows * net.d[net.layers] ||
      static_cast<int64_t>(res->element_count()) != batch * rows * net.residual) {
    return ffi::Error::InvalidArgument("mlp_forward: the arrays do not fit the layer widths");
  }
  forward(&pool, net, batch, rows, x.typed_data(), params.typed_data(), y->typed_data(), res->typed_data());
  return ffi::Error::Success();
}

// Inference under vmap with size-1 dimensions for what is not batched (expand_dims):
// the output's leading dimensions are those of x's and the parameters' broadcast. One
// network for every row (a policy stepping many environments) is one call over all the
// rows; otherwise each batch of rows meets its own network (vmapped seeds).
ffi::Error InferImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> params,
                     ffi::Span<const int64_t> dims, ffi::ResultBuffer<ffi::F32> y) {
  Net net;
  const auto xd = x.dimensions(), pd = params.dimensions(), yd = y->dimensions();
  if (!net.init(dims) || xd.size() < 2 || yd.size() != xd.size() || pd.size() + 1 != xd.size() ||
      xd.back() != net.d[0] || pd.back() != net.params || yd.back() != net.d[net.layers] ||
      yd[yd.size() - 2] != xd[xd.size() - 2]) {
    return ffi::Error::InvalidArgument("mlp_infer: the arrays do not fit the layer widths");
  }
  const size_t lead = xd.size() - 2;
  const int64_t rows = xd[lead];
  int64_t batch = 1, networks = 1;
  for (size_t i = 0; i < lead; ++i) {
    if ((xd[i] != 1 && xd[i] != yd[i]) || (pd[i] != 1 && pd[i] != yd[i]))
      return ffi::Error::InvalidArgument("mlp_infer: batch dimensions that do not broadcast");
    batch *= yd[i];
    networks *= pd[i];
  }
  if (networks == 1) {  // x's rows and the output's line up: x is not broadcast where params are not
    forward(&pool, net, 1, batch * rows, x.typed_data(), params.typed_data(), y->typed_data(), nullptr);
    return ffi::Error::Success();
  }
  for (int64_t b = 0; b < batch; ++b) {  // row-major multi-index of b, read into x's and the parameters' offsets
    int64_t rest = b, xo = 0, po = 0, xs = 1, ps = 1;
    for (size_t i = lead; i-- > 0;) {
      const int64_t at = rest % yd[i];
      rest /= yd[i];
      if (xd[i] != 1) xo += at * xs;
      if (pd[i] != 1) po += at * ps;
      xs *= xd[i];
      ps *= pd[i];
    }
    forward(&pool, net, 1, rows, x.typed_data() + xo * rows * net.d[0], params.typed_data() + po * net.params,
            y->typed_data() + b * rows * net.d[net.layers], nullptr);
  }
  return ffi::Error::Success();
}

ffi::Error BackwardImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> params,
                        ffi::Buffer<ffi::F32> res, ffi::Buffer<ffi::F32> dy, ffi::Span<const int64_t> dims,
                        ffi::ResultBuffer<ffi::F32> grad) {
  Net net;
  int64_t batch, rows;
  if (!net.init(dims) || !shape_of(x.dimensions(), &batch, &rows) || x.dimensions().back() != net.d[0] ||
      static_cast<int64_t>(params.element_count()) != batch * net.params ||
      static_cast<int64_t>(res.element_count()) != batch * rows * net.residual ||
      static_cast<int64_t>(dy.element_count()) != batch * rows * net.d[net.layers] ||
      static_cast<int64_t>(grad->element_count()) != batch * net.params) {
    return ffi::Error::InvalidArgument("mlp_backward: the arrays do not fit the layer widths");
  }
  backward(&pool, net, batch, rows, x.typed_data(), params.typed_data(), res.typed_data(), dy.typed_data(),
           grad->typed_data());
  return ffi::Error::Success();
}

}  // namespace

using F32 = ffi::Buffer<ffi::F32>;

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockMlpForward, ForwardImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<F32>()  // x, params
                                  .Attr<ffi::Span<const int64_t>>("dims")
                                  .Ret<F32>()
                                  .Ret<F32>());  // y, residuals

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockMlpInfer, InferImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<F32>()  // x, params
                                  .Attr<ffi::Span<const int64_t>>("dims")
                                  .Ret<F32>());  // y

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockMlpBackward, BackwardImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()  // x, params, residuals, dy
                                  .Attr<ffi::Span<const int64_t>>("dims")
                                  .Ret<F32>());  // gradient
