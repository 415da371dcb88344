// The member terms of one step (contacts, removal kinds and the five principle
// vectors) for swarms of all-pairs neighbours, as an XLA FFI CPU kernel
// (jaxflock/native/step_kernel.py builds and registers it, and states the contract).
//
// Per swarm, at the new positions p (float32, no fused multiply-adds, sums in
// the order written here; a plain loop with the same order is the test oracle):
//   obstacle candidates: the K slots of p's grid cell, cell = floor((p - origin) * inv_cell)
//     clipped into the grid; slot value M (the padding obstacle) is empty;
//   r = p - c_k and d2 = (rx*rx + ry*ry) + rz*rz (pairs alike, with p_j - p_i);
//   obstacle[i] = some valid k with d2 < (r_k + r_d)^2;  floor[i] = z_i < r_d;
//   drone[i] = i > 0 and some j != i with moving[i], moving[j] and |p_j - p_i|^2 < (2 r_d)^2;
//   kind[i] = moving[i] ? (drone 3, else obstacle 2, else floor 1, else 0) : 0;
//   alive'[i] = alive[i] and kind[i] == 0;
//   count, sum of p_j - p_i, sum of v_j over j != i with alive'[i], alive'[j] and
//     |p_j - p_i|^2 < R^2, summed over j in increasing order;
//   avoidance a = sum over valid k with 0 < |r| < R, in slot order, of r * ((R - |r|) / (R |r|)),
//     plus, when `drones` is set (SPEC 3.3 as amended), the same sum over the partners j != i
//     with alive'[i], alive'[j] and 0 < |p_j - p_i| < R, in increasing j, of (p_i - p_j) weighted
//     alike, the two sums added at the end; then a / |a| (0 where |a| < 1e-12);
//   principles[i] = [alignment, cohesion, separation, leader, avoidance] (SPEC 3.3) for
//     alive' members, 0 for the leader and removed drones.
// Loops run over 16 drones at a time (one AVX-512 register per quantity) with the
// partners or candidates as the inner loop; swarms are split over XLA's thread pool.
// Arguments may carry leading (vmapped) dimensions of size 1 for what all swarms
// share (the obstacle field of one scene), or of the batch's size.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "kernel_field.h"
#include "kernel_parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jaxflock::batch_of;
using jaxflock::bind_field;
using jaxflock::cell_of;
using jaxflock::Field;
using jaxflock::FieldArgs;
using jaxflock::make_strider;
using jaxflock::Strider;

constexpr int64_t kLane = 16;
constexpr int8_t kNone = 0, kFloor = 1, kObstacle = 2, kDrone = 3;

struct Scratch {
  std::vector<float> buf, sums;
  std::vector<int32_t> cell;
};

void swarm(int64_t n, const float* pos, const float* vel, const bool* alive, const bool* moving, const Field& f,
           bool drones, int8_t* kind, float* principles, Scratch& scratch) {
  const int64_t l = (n + kLane - 1) / kLane * kLane;
  scratch.buf.assign(13 * l, 0.f);
  scratch.cell.assign(l, 0);
  float* x = scratch.buf.data();
  float *y = x + l, *z = y + l, *vx = z + l, *vy = vx + l, *vz = vy + l;
  float *mv = vz + l, *al = mv + l, *idx = al + l, *obst = idx + l, *ax = obst + l, *ay = ax + l, *az = ay + l;
  int32_t* cell = scratch.cell.data();
  for (int64_t i = 0; i < n; ++i) {
    x[i] = pos[3 * i];
    y[i] = pos[3 * i + 1];
    z[i] = pos[3 * i + 2];
    vx[i] = vel[3 * i];
    vy[i] = vel[3 * i + 1];
    vz[i] = vel[3 * i + 2];
    mv[i] = moving[i] ? 1.f : 0.f;
  }
#pragma omp simd
  for (int64_t i = 0; i < l; ++i) {
    idx[i] = static_cast<float>(i);
    cell[i] = cell_of(x[i], y[i], z[i], f) * static_cast<int32_t>(f.slots);  // first slot of the cell
  }

  // obstacles: slot k of every drone's cell, 16 drones at a time (gathers)
  const float rd = f.drone_radius, r = f.radius;
  for (int64_t b = 0; b < l; b += kLane) {
    for (int64_t k = 0; k < f.slots; ++k) {
      const int32_t k32 = static_cast<int32_t>(k);
      int32_t cand[kLane];
      int any = 0;
#pragma omp simd reduction(| : any)
      for (int64_t q = 0; q < kLane; ++q) {
        cand[q] = f.cells[cell[b + q] + k32];  // 32-bit indices: one gather instruction
        any |= (cand[q] < f.padding) & (b + q < n);
      }
      if (!any) continue;  // most slots are empty (the padding obstacle) for the whole block
#pragma omp simd
      for (int64_t q = 0; q < kLane; ++q) {
        const int64_t i = b + q;
        const int32_t c = cand[q];
        const float rx = x[i] - f.centres[3 * c], ry = y[i] - f.centres[3 * c + 1], rz = z[i] - f.centres[3 * c + 2];
        const float d2 = rx * rx + ry * ry + rz * rz;
        const bool valid = c < f.padding;
        const float reach = f.radii[c] + rd;
        obst[i] = (valid & (d2 < reach * reach)) ? 1.f : obst[i];
        // every branch computed and selected, so the loop vectorises
        const float dist = d2 > 0.f ? std::sqrt(d2 > 0.f ? d2 : 1.f) : 0.f;
        const bool near = valid & (dist < r) & (dist > 0.f);
        const float ratio = (r - dist) / (r * (near ? dist : 1.f));
        const float w = near ? ratio : 0.f;
        ax[i] += w * rx;
        ay[i] += w * ry;
        az[i] += w * rz;
      }
    }
  }

  // survivors of the static contacts, then one pass over the partners for the
  // drone contacts and the neighbour sums; drone contacts are rare, and where
  // one happens the sums are taken again over the true survivors
  for (int64_t i = 0; i < n; ++i) {
    const bool fl = z[i] < rd;
    al[i] = alive[i] && !(moving[i] && (obst[i] > 0.f || fl)) ? 1.f : 0.f;
  }
  const float c2 = (2 * rd) * (2 * rd), r2 = r * r;
  std::vector<float>& sums = scratch.sums;
  sums.assign(11 * l, 0.f);
  float* hitv = sums.data() + 7 * l;
  float *dax = sums.data() + 8 * l, *day = dax + l, *daz = day + l;  // the drones' part of avoidance
  // count, sums of offsets and velocities over the survivors al (and, if asked, the
  // drone contacts among the moving): partners j inner, 16 drones i in registers
  const auto neighbour_pass = [&](bool contacts) {
    for (int64_t b = 0; b < l; b += kLane) {
      float cn[kLane] = {}, s0[kLane] = {}, s1[kLane] = {}, s2[kLane] = {}, t0[kLane] = {}, t1[kLane] = {},
            t2[kLane] = {}, hit[kLane] = {}, e0[kLane] = {}, e1[kLane] = {}, e2[kLane] = {};
      for (int64_t j = 0; j < n; ++j) {
        const float xj = x[j], yj = y[j], zj = z[j], aj = al[j], mj = mv[j], fj = static_cast<float>(j);
        const float wx = vx[j], wy = vy[j], wz = vz[j];
#pragma omp simd
        for (int64_t q = 0; q < kLane; ++q) {
          const int64_t i = b + q;
          const float dx = xj - x[i], dy = yj - y[i], dz = zj - z[i];
          const float d2 = dx * dx + dy * dy + dz * dz;
          const bool other = idx[i] != fj;
          hit[q] = (other & (mv[i] * mj > 0.f) & (d2 < c2)) ? 1.f : hit[q];
          const float m = (other & (al[i] * aj > 0.f) & (d2 < r2)) ? 1.f : 0.f;
          cn[q] += m;
          s0[q] += m * dx;
          s1[q] += m * dy;
          s2[q] += m * dz;
          t0[q] += m * wx;
          t1[q] += m * wy;
          t2[q] += m * wz;
          if (drones) {  // every branch computed and selected, as for the obstacles
            const bool pair = other & (al[i] * aj > 0.f);
            const float dist = d2 > 0.f ? std::sqrt(d2 > 0.f ? d2 : 1.f) : 0.f;
            const bool near = pair & (dist < r) & (dist > 0.f);
            const float ratio = (r - dist) / (r * (near ? dist : 1.f));
            const float w = near ? ratio : 0.f;
            e0[q] += w * -dx;
            e1[q] += w * -dy;
            e2[q] += w * -dz;
          }
        }
      }
      float* out = sums.data();
      for (int64_t q = 0; q < kLane; ++q) {
        const int64_t i = b + q;
        out[i] = cn[q];
        out[l + i] = s0[q];
        out[2 * l + i] = s1[q];
        out[3 * l + i] = s2[q];
        out[4 * l + i] = t0[q];
        out[5 * l + i] = t1[q];
        out[6 * l + i] = t2[q];
        dax[i] = e0[q];
        day[i] = e1[q];
        daz[i] = e2[q];
        if (contacts) hitv[i] = hit[q];
      }
    }
  };
  neighbour_pass(true);
  // removal kinds; a drone contact changes the survivors, so the sums are taken again
  bool any_hit = false;
  for (int64_t i = 0; i < n; ++i) {
    int8_t k = kNone;
    if (moving[i]) {
      k = i > 0 && hitv[i] > 0.f ? kDrone : obst[i] > 0.f ? kObstacle : z[i] < rd ? kFloor : kNone;
    }
    kind[i] = k;
    if (k == kDrone) {
      any_hit = true;
      al[i] = 0.f;
    }
  }
  if (any_hit) neighbour_pass(false);

  // the five vectors, 16 drones at a time, then stored drone by drone
  const float lx = x[0], ly = y[0], lz = z[0];
  const float* cn = sums.data();
  const float *s0 = cn + l, *s1 = s0 + l, *s2 = s1 + l, *t0 = s2 + l, *t1 = t0 + l, *t2 = t1 + l;
  for (int64_t b = 0; b < l; b += kLane) {
    float o[15][kLane];
#pragma omp simd
    for (int64_t q = 0; q < kLane; ++q) {
      const int64_t i = b + q;
      // masks as floats (1 or 0): GCC vectorises these selects, not mixed bool logic
      const float member = idx[i] > 0.f ? al[i] : 0.f;
      const float has = cn[i] > 0.f ? 1.f : 0.f;
      const float inv_any = 1.f / (has > 0.f ? cn[i] : 1.f);
      const float inv = has > 0.f ? inv_any : 0.f;
      const float bx = ax[i] + dax[i], by = ay[i] + day[i], bz = az[i] + daz[i];  // obstacles, then drones
      const float sq = bx * bx + by * by + bz * bz;
      const float root = std::sqrt(sq > 0.f ? sq : 1.f);
      const float norm = sq > 0.f ? root : 0.f;
      const float ok = norm >= 1e-12f ? member : 0.f;
      const float un = norm >= 1e-12f ? norm : 1.f;
      const float mh = has * member;
      o[0][q] = mh > 0.f ? t0[i] * inv - vx[i] : 0.f;
      o[1][q] = mh > 0.f ? t1[i] * inv - vy[i] : 0.f;
      o[2][q] = mh > 0.f ? t2[i] * inv - vz[i] : 0.f;
      o[3][q] = member > 0.f ? s0[i] * inv : 0.f;
      o[4][q] = member > 0.f ? s1[i] * inv : 0.f;
      o[5][q] = member > 0.f ? s2[i] * inv : 0.f;
      o[6][q] = member > 0.f ? -s0[i] : 0.f;
      o[7][q] = member > 0.f ? -s1[i] : 0.f;
      o[8][q] = member > 0.f ? -s2[i] : 0.f;
      o[9][q] = member > 0.f ? lx - x[i] : 0.f;
      o[10][q] = member > 0.f ? ly - y[i] : 0.f;
      o[11][q] = member > 0.f ? lz - z[i] : 0.f;
      const float ux = bx / un, uy = by / un, uz = bz / un;
      o[12][q] = ok > 0.f ? ux : 0.f;
      o[13][q] = ok > 0.f ? uy : 0.f;
      o[14][q] = ok > 0.f ? uz : 0.f;
    }
    const int64_t lanes = std::min(kLane, n - b);
    for (int64_t q = 0; q < lanes; ++q) {
      float* out = principles + 15 * (b + q);
#pragma GCC unroll 15
      for (int v = 0; v < 15; ++v) out[v] = o[v][q];
    }
  }
}

ffi::Error MemberTermsImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> pos, ffi::Buffer<ffi::F32> vel,
                           ffi::Buffer<ffi::PRED> alive, ffi::Buffer<ffi::PRED> moving, ffi::Buffer<ffi::S32> cells,
                           ffi::Buffer<ffi::F32> centres, ffi::Buffer<ffi::F32> radii, ffi::Buffer<ffi::F32> origin,
                           ffi::Buffer<ffi::F32> inv_cell, ffi::Buffer<ffi::F32> drone_radius,
                           ffi::Buffer<ffi::F32> radius, int64_t nx, int64_t ny, int64_t nz, int64_t drones,
                           ffi::ResultBuffer<ffi::S8> kind, ffi::ResultBuffer<ffi::F32> principles) {
  const auto out_dims = principles->dimensions();
  const int64_t out_rank = static_cast<int64_t>(out_dims.size());
  if (out_rank < 3 || out_dims[out_rank - 1] != 3 || out_dims[out_rank - 2] != 5) {
    return ffi::Error::InvalidArgument("member_terms: principles must be [..., N, 5, 3]");
  }
  const int64_t n = out_dims[out_rank - 3];
  std::vector<int64_t> batch;
  const int64_t count = batch_of(out_dims, 3, &batch);
  FieldArgs field;
  if (!bind_field(batch, cells, centres, radii, origin, inv_cell, drone_radius, radius, nx, ny, nz, &field)) {
    return ffi::Error::InvalidArgument("member_terms: the obstacle field does not fit the grid or the batch");
  }
  Strider s_pos, s_vel, s_alive, s_moving;
  const bool ok =
      make_strider(pos.dimensions(), 2, batch, &s_pos) && make_strider(vel.dimensions(), 2, batch, &s_vel) &&
      make_strider(alive.dimensions(), 1, batch, &s_alive) && make_strider(moving.dimensions(), 1, batch, &s_moving);
  if (!ok || pos.dimensions()[pos.dimensions().size() - 2] != n) {
    return ffi::Error::InvalidArgument("member_terms: the arguments do not form one batch of swarms");
  }
  jaxflock::parallel(&pool, count, 8, [&](int64_t lo, int64_t hi) {
    Scratch scratch;
    for (int64_t b = lo; b < hi; ++b) {
      swarm(n, pos.typed_data() + s_pos.offset(b), vel.typed_data() + s_vel.offset(b),
            alive.typed_data() + s_alive.offset(b), moving.typed_data() + s_moving.offset(b), field.at(b), drones != 0,
            kind->typed_data() + b * n, principles->typed_data() + b * n * 15, scratch);
    }
  });
  return ffi::Error::Success();
}

// ------------------------------------------------------ nearest features
// For movement vector I's observation, per drone i of one swarm: if alive[i], the kd
//   nearest other alive drones j with |p_j - p_i|^2 < R^2; and the ko nearest
//   valid candidates of i's cell with 0 < |p_i - c_k|^2 < R^2, nearest first, ties
//   to the lower index (lax.top_k's order); each slot (d, (q - p_i) / d) with
//   d = sqrt(d2) for the partner or centre q, zeros where no entry is left.

// |v|^2 as XLA's CPU code computes jnp.sum(v * v, axis=-1) of a 3-vector: the
// products contracted into fused multiply-adds, y first (measured against it bit for bit)
inline float xla_norm2(float x, float y, float z) { return std::fma(z, z, std::fma(x, x, y * y)); }

// Offers (d2, index) to the sorted best-k list; candidates come in increasing index.
inline void offer(float* best, int32_t* which, int64_t& count, int64_t k, float d2, int32_t index) {
  if (count == k && !(d2 < best[k - 1])) return;
  int64_t at = count < k ? count++ : k - 1;
  for (; at > 0 && d2 < best[at - 1]; --at) {
    best[at] = best[at - 1];
    which[at] = which[at - 1];
  }
  best[at] = d2;
  which[at] = index;
}

void pack(const float* best, const float* off, int64_t count, int64_t k, float* out) {
  for (int64_t s = 0; s < k; ++s) {
    float* slot = out + 4 * s;
    if (s >= count) {
      slot[0] = slot[1] = slot[2] = slot[3] = 0.f;
      continue;
    }
    const float dist = std::sqrt(best[s]);
    slot[0] = dist;
    slot[1] = off[3 * s] / dist;
    slot[2] = off[3 * s + 1] / dist;
    slot[3] = off[3 * s + 2] / dist;
  }
}

void nearest_swarm(int64_t n, const float* pos, const bool* alive, const Field& f, int64_t kd, int64_t ko,
                   float* drones, float* obstacles, std::vector<float>& scratch, std::vector<int32_t>& which) {
  scratch.assign(n + 3 * std::max(kd, ko) + std::max(kd, ko), 0.f);
  which.assign(std::max(kd, ko), 0);
  float* d2row = scratch.data();
  float* off = d2row + n;
  float* best = off + 3 * std::max(kd, ko);
  const float r2 = f.radius * f.radius;
  for (int64_t i = 0; i < n; ++i) {
    const float xi = pos[3 * i], yi = pos[3 * i + 1], zi = pos[3 * i + 2];
    int64_t count = 0;
    if (alive[i]) {
#pragma omp simd
      for (int64_t j = 0; j < n; ++j) {
        const float dx = pos[3 * j] - xi, dy = pos[3 * j + 1] - yi, dz = pos[3 * j + 2] - zi;
        d2row[j] = xla_norm2(dx, dy, dz);
      }
      for (int64_t j = 0; j < n; ++j) {
        if (j != i && alive[j] && d2row[j] < r2)
          offer(best, which.data(), count, kd, d2row[j], static_cast<int32_t>(j));
      }
    }
    for (int64_t s = 0; s < count; ++s) {
      const int64_t j = which[s];
      off[3 * s] = pos[3 * j] - xi;
      off[3 * s + 1] = pos[3 * j + 1] - yi;
      off[3 * s + 2] = pos[3 * j + 2] - zi;
    }
    pack(best, off, count, kd, drones + 4 * kd * i);

    count = 0;  // obstacles: whether or not drone i is alive, as the JAX code
    const int32_t* slot = f.cells + static_cast<int64_t>(cell_of(xi, yi, zi, f)) * f.slots;
    for (int64_t k = 0; k < f.slots; ++k) {
      const int32_t c = slot[k];
      const float rx = xi - f.centres[3 * c], ry = yi - f.centres[3 * c + 1], rz = zi - f.centres[3 * c + 2];
      const float d2 = xla_norm2(rx, ry, rz);
      if (c < f.padding && d2 < r2 && d2 > 0.f) offer(best, which.data(), count, ko, d2, static_cast<int32_t>(k));
    }
    for (int64_t s = 0; s < count; ++s) {
      const int32_t c = slot[which[s]];
      off[3 * s] = -(xi - f.centres[3 * c]);
      off[3 * s + 1] = -(yi - f.centres[3 * c + 1]);
      off[3 * s + 2] = -(zi - f.centres[3 * c + 2]);
    }
    pack(best, off, count, ko, obstacles + 4 * ko * i);
  }
}

ffi::Error NearestFeaturesImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> pos, ffi::Buffer<ffi::PRED> alive,
                               ffi::Buffer<ffi::S32> cells, ffi::Buffer<ffi::F32> centres, ffi::Buffer<ffi::F32> radii,
                               ffi::Buffer<ffi::F32> origin, ffi::Buffer<ffi::F32> inv_cell,
                               ffi::Buffer<ffi::F32> drone_radius, ffi::Buffer<ffi::F32> radius, int64_t nx, int64_t ny,
                               int64_t nz, ffi::ResultBuffer<ffi::F32> drones, ffi::ResultBuffer<ffi::F32> obstacles) {
  const auto dd = drones->dimensions();
  const auto od = obstacles->dimensions();
  const int64_t rank = static_cast<int64_t>(dd.size());
  if (rank < 3 || dd[rank - 1] != 4 || static_cast<int64_t>(od.size()) != rank || od[rank - 1] != 4) {
    return ffi::Error::InvalidArgument("nearest_features: outputs [..., N, k, 4] expected");
  }
  const int64_t n = dd[rank - 3], kd = dd[rank - 2], ko = od[rank - 2];
  std::vector<int64_t> batch;
  const int64_t count = batch_of(dd, 3, &batch);
  FieldArgs field;
  if (!bind_field(batch, cells, centres, radii, origin, inv_cell, drone_radius, radius, nx, ny, nz, &field)) {
    return ffi::Error::InvalidArgument("nearest_features: the obstacle field does not fit the grid or the batch");
  }
  Strider s_pos, s_alive;
  const bool ok =
      make_strider(pos.dimensions(), 2, batch, &s_pos) && make_strider(alive.dimensions(), 1, batch, &s_alive);
  if (!ok || pos.dimensions()[pos.dimensions().size() - 2] != n) {
    return ffi::Error::InvalidArgument("nearest_features: the arguments do not form one batch of swarms");
  }
  jaxflock::parallel(&pool, count, 8, [&](int64_t lo, int64_t hi) {
    std::vector<float> scratch;
    std::vector<int32_t> which;
    for (int64_t b = lo; b < hi; ++b) {
      nearest_swarm(n, pos.typed_data() + s_pos.offset(b), alive.typed_data() + s_alive.offset(b), field.at(b), kd, ko,
                    drones->typed_data() + b * n * kd * 4, obstacles->typed_data() + b * n * ko * 4, scratch, which);
    }
  });
  return ffi::Error::Success();
}

}  // namespace

// Argument lists: the swarm's own arrays first, then the field (cells, centres, ...),
// the grid's dimensions as attributes, then the results.
using F32 = ffi::Buffer<ffi::F32>;
using Pred = ffi::Buffer<ffi::PRED>;
using S32 = ffi::Buffer<ffi::S32>;

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockMemberTerms, MemberTermsImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<Pred>()
                                  .Arg<Pred>()  // pos vel alive moving
                                  .Arg<S32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()  // cells ... inv_cell
                                  .Arg<F32>()
                                  .Arg<F32>()  // r_d, R
                                  .Attr<int64_t>("nx")
                                  .Attr<int64_t>("ny")
                                  .Attr<int64_t>("nz")
                                  .Attr<int64_t>("drones")  // 1: drones enter the avoidance vector
                                  .Ret<ffi::Buffer<ffi::S8>>()
                                  .Ret<F32>());  // kind, principles

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockNearestFeatures, NearestFeaturesImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<Pred>()  // pos alive
                                  .Arg<S32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()  // cells ... inv_cell
                                  .Arg<F32>()
                                  .Arg<F32>()  // r_d, R
                                  .Attr<int64_t>("nx")
                                  .Attr<int64_t>("ny")
                                  .Attr<int64_t>("nz")
                                  .Ret<F32>()
                                  .Ret<F32>());  // drones, obstacles
