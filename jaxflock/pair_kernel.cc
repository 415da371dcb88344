// The pair loop of one step, for swarms of all-pairs neighbours, as an XLA FFI
// CPU kernel (jaxflock/pair_kernel.py builds and registers it).
//
// For every swarm b and drone i, with p_j - p_i and d2 = |p_j - p_i|^2 summed
// in the order x, y, z:
//   drone[b, i]  = i > 0 and some j != i with moving[i], moving[j] and d2 < collide_r2
//   alive' [b, i] = alive[i] and not (moving[i] and (drone[i] or other_hit[i]))
//   count, sum_diff, sum_vel over j != i with alive'[i], alive'[j], d2 < perceive_r2,
//   each summed over j in increasing order from 0 (a plain loop's order; XLA's
//   fused reductions take another, an ulp away).
// The loops run over i for each partner j (independent lanes, vectorised),
// and swarms are split over XLA's intra-op thread pool.

#include <algorithm>
#include <condition_variable>
#include <cstdint>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kLane = 16;

void swarm(int64_t n, const float* pos, const float* vel, const bool* alive, const bool* moving,
           const bool* other, float collide_r2, float perceive_r2, bool* drone, float* count, float* sum_diff,
           float* sum_vel, float* scratch) {
  const int64_t l = (n + kLane - 1) / kLane * kLane;
  float* x = scratch;
  float* y = x + l;
  float* z = y + l;
  float* vx = z + l;
  float* vy = vx + l;
  float* vz = vy + l;
  float* mv = vz + l;
  float* al = mv + l;
  float* hit = al + l;
  float* c = hit + l;
  float* s0 = c + l;
  float* s1 = s0 + l;
  float* s2 = s1 + l;
  float* t0 = s2 + l;
  float* t1 = t0 + l;
  float* t2 = t1 + l;
  float* idx = t2 + l;
  float* d2m = idx + l;  // [n, l]
  for (int64_t i = 0; i < l; ++i) {
    const bool in = i < n;
    x[i] = in ? pos[3 * i] : 0.f;
    y[i] = in ? pos[3 * i + 1] : 0.f;
    z[i] = in ? pos[3 * i + 2] : 0.f;
    vx[i] = in ? vel[3 * i] : 0.f;
    vy[i] = in ? vel[3 * i + 1] : 0.f;
    vz[i] = in ? vel[3 * i + 2] : 0.f;
    mv[i] = in && moving[i] ? 1.f : 0.f;
    hit[i] = 0.f;
    idx[i] = static_cast<float>(i);
    c[i] = s0[i] = s1[i] = s2[i] = t0[i] = t1[i] = t2[i] = 0.f;
  }
  for (int64_t j = 0; j < n; ++j) {
    const float xj = x[j], yj = y[j], zj = z[j], mj = mv[j], fj = static_cast<float>(j);
    float* d2j = d2m + j * l;
#pragma omp simd
    for (int64_t i = 0; i < l; ++i) {
      const float dx = xj - x[i], dy = yj - y[i], dz = zj - z[i];
      const float d2 = dx * dx + dy * dy + dz * dz;
      d2j[i] = d2;
      hit[i] = (idx[i] != fj && mv[i] * mj > 0.f && d2 < collide_r2) ? 1.f : hit[i];
    }
  }
  for (int64_t i = 0; i < l; ++i) {
    const bool in = i < n;
    const bool is_drone = in && i > 0 && hit[i] > 0.f;
    if (in) drone[i] = is_drone;
    const bool removed = in && moving[i] && (is_drone || other[i]);
    al[i] = in && alive[i] && !removed ? 1.f : 0.f;
  }
  for (int64_t j = 0; j < n; ++j) {
    const float xj = x[j], yj = y[j], zj = z[j], aj = al[j], fj = static_cast<float>(j);
    const float wx = vx[j], wy = vy[j], wz = vz[j];
    const float* d2j = d2m + j * l;
#pragma omp simd
    for (int64_t i = 0; i < l; ++i) {
      const float m = (idx[i] != fj && al[i] * aj > 0.f && d2j[i] < perceive_r2) ? 1.f : 0.f;
      c[i] += m;
      s0[i] += m * (xj - x[i]);
      s1[i] += m * (yj - y[i]);
      s2[i] += m * (zj - z[i]);
      t0[i] += m * wx;
      t1[i] += m * wy;
      t2[i] += m * wz;
    }
  }
  for (int64_t i = 0; i < n; ++i) {
    count[i] = c[i];
    sum_diff[3 * i] = s0[i];
    sum_diff[3 * i + 1] = s1[i];
    sum_diff[3 * i + 2] = s2[i];
    sum_vel[3 * i] = t0[i];
    sum_vel[3 * i + 1] = t1[i];
    sum_vel[3 * i + 2] = t2[i];
  }
}

ffi::Error PairTermsImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> pos, ffi::Buffer<ffi::F32> vel,
                         ffi::Buffer<ffi::PRED> alive, ffi::Buffer<ffi::PRED> moving, ffi::Buffer<ffi::PRED> other,
                         ffi::Buffer<ffi::F32> collide_r2, ffi::Buffer<ffi::F32> perceive_r2,
                         ffi::ResultBuffer<ffi::PRED> drone, ffi::ResultBuffer<ffi::F32> count,
                         ffi::ResultBuffer<ffi::F32> sum_diff, ffi::ResultBuffer<ffi::F32> sum_vel) {
  const auto dims = pos.dimensions();
  if (dims.size() < 2 || dims.back() != 3) {
    return ffi::Error::InvalidArgument("pair_terms: pos must be [..., N, 3]");
  }
  const int64_t n = dims[dims.size() - 2];
  const int64_t batch = n > 0 ? static_cast<int64_t>(pos.element_count()) / (3 * n) : 0;
  if (static_cast<int64_t>(alive.element_count()) != batch * n ||
      static_cast<int64_t>(moving.element_count()) != batch * n ||
      static_cast<int64_t>(other.element_count()) != batch * n ||
      static_cast<int64_t>(vel.element_count()) != batch * n * 3 ||
      static_cast<int64_t>(collide_r2.element_count()) != batch ||
      static_cast<int64_t>(perceive_r2.element_count()) != batch) {
    return ffi::Error::InvalidArgument("pair_terms: inputs of one batch of swarms expected");
  }
  const int64_t l = (n + kLane - 1) / kLane * kLane;
  const int64_t scratch_size = 17 * l + n * l;
  auto run = [&](int64_t lo, int64_t hi) {
    std::vector<float> scratch(scratch_size);
    for (int64_t b = lo; b < hi; ++b) {
      swarm(n, pos.typed_data() + b * n * 3, vel.typed_data() + b * n * 3, alive.typed_data() + b * n,
            moving.typed_data() + b * n, other.typed_data() + b * n, collide_r2.typed_data()[b],
            perceive_r2.typed_data()[b], drone->typed_data() + b * n, count->typed_data() + b * n,
            sum_diff->typed_data() + b * n * 3, sum_vel->typed_data() + b * n * 3, scratch.data());
    }
  };
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(pool.num_threads(), batch / 8));
  if (threads <= 1) {
    run(0, batch);
    return ffi::Error::Success();
  }
  // threads - 1 tasks on the pool, the last share here; wait for all
  std::mutex mu;
  std::condition_variable done;
  int64_t left = threads - 1;
  const int64_t per = (batch + threads - 1) / threads;
  for (int64_t t = 0; t < threads - 1; ++t) {
    const int64_t lo = t * per, hi = std::min(batch, lo + per);
    pool.Schedule([&, lo, hi] {
      run(lo, hi);
      std::lock_guard<std::mutex> lock(mu);
      if (--left == 0) done.notify_one();
    });
  }
  run(std::min(batch, (threads - 1) * per), batch);
  std::unique_lock<std::mutex> lock(mu);
  done.wait(lock, [&] { return left == 0; });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockPairTerms, PairTermsImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
