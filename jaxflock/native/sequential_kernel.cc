// The sequential update of SPEC 7 as an XLA FFI CPU kernel, for float32 all-pairs swarms
// whose members steer by weights on their principle vectors (boids, the weights
// approaches) or by directions fixed from the step's snapshot (the movement vectors).
// jaxflock/sim/sequential.py is the definition and the test oracle;
// jaxflock/native/sequential_kernel.py builds and registers it and states the contract.
//
// Per swarm, drones one after another in index order (leader first). Drone i, if alive,
// the episode active and not removed earlier in this step:
//   its principle vectors at the current positions (the others' alive flags of the step's
//   start: removed ones are parked at (-1, -1, -1) with zero velocity and still seen);
//   its new direction: the leader's heading for i = 0; else unit(d_i + sum_k w_ik P_ik)
//   (d_i where that is below 1e-12), or the given fixed direction;
//   its contact test before it moves, against the others present (alive, not removed):
//   spheres (|p_j - p_i|^2 < (2 r_d)^2, the obstacles' spheres, z < r_d) or boxes (a
//   centre's query cube in a drone's box of Bullet's geometry, jaxflock/sim/rules.py; the
//   obstacles' cubes centre +- (r + grow), the floor bodies' boxes grown alike, a centre
//   below FLOOR_Z kind floor first); removal `both` takes the partners too, `one-sided` not
//   (for spheres with the leader protected, the leader's partner goes instead of it); a
//   protected leader is not removed; a removed drone and its partners are parked, else it
//   moves by speed * direction (its box taking the new pose at once).
// Afterwards removed drones are put back where they were removed, and every survivor's
// five principle vectors are computed at the new positions, as the synchronous step's.
// Sums run in partner and candidate order; JAX sums in its own order, so the two agree to
// float32 rounding (tested), and a chaotic flock parts after enough steps.

#include <cmath>
#include <cstdint>
#include <vector>

#include "kernel_field.h"
#include "kernel_parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using jaxflock::Field;

constexpr int8_t kNone = 0, kFloor = 1, kObstacle = 2, kDrone = 3;
constexpr float kConeLength = 0.5f, kConeRadius = 0.1f, kMargin = 0.002f, kThreshold = 0.02f;
constexpr float kQueryHalf = 1e-4f, kFloorZ = 1e-4f, kPark = -1.f;
// the floor bodies as boxes (lo, hi) and their base positions (jaxflock/sim/rules.py), in double:
// grown boxes are rounded to float32 once, as the JAX code rounds its constants
constexpr double kFloorBoxes[2][6] = {{-100.001, -100.001, -10.001, 100.001, 100.001, 0.001},
                                      {-100.0, -400.0, -0.1, 1500.0, 400.0, 0.1}};
constexpr float kFloorBases[2][3] = {{0.f, 0.f, 0.f}, {700.f, 0.f, 0.f}};

enum Avoid { kObstacles = 0, kDrones = 1, kBodies = 2 };

struct Rules {
  bool boxes, both, protect;
  int avoid;
  float grow;             // added to the static bodies' boxes: 0, or the contact threshold once stepped
  float floor_box[2][6];  // the floor boxes, grown
};

Rules make_rules(bool boxes, bool both, bool protect, int avoid, bool stepped) {
  Rules r{boxes, both, protect, avoid, stepped ? kThreshold : 0.f, {}};
  const double g = stepped ? 0.02 : 0.0;  // as the JAX code adds it, in double before rounding
  for (int b = 0; b < 2; ++b) {
    for (int v = 0; v < 3; ++v) {
      r.floor_box[b][v] = static_cast<float>(kFloorBoxes[b][v] - g);
      r.floor_box[b][3 + v] = static_cast<float>(kFloorBoxes[b][3 + v] + g);
    }
  }
  return r;
}

inline float norm2(float x, float y, float z) { return (x * x + y * y) + z * z; }
inline float root_or_zero(float d2) { return d2 > 0.f ? std::sqrt(d2) : 0.f; }

// One swarm's working arrays, structure of arrays padded to whole vectors: positions,
// velocities, the alive flags of the step's start (al), the drones present to be touched
// (pr: alive, not removed) as 1 / 0, and the drones' boxes.
struct Scratch {
  std::vector<float> buf, rp, nd;
  std::vector<char> removed, partner;
  int64_t l = 0;
  float *x, *y, *z, *vx, *vy, *vz, *al, *pr, *idx, *cx, *cy, *cz, *hx, *hy, *hz, *row, *col;
  void reset(int64_t n) {
    l = (n + 15) / 16 * 16;
    buf.assign(17 * l, 0.f);
    float* b = buf.data();
    for (float** a : {&x, &y, &z, &vx, &vy, &vz, &al, &pr, &idx, &cx, &cy, &cz, &hx, &hy, &hz, &row, &col}) {
      *a = b;
      b += l;
    }
    for (int64_t j = 0; j < l; ++j) {
      idx[j] = static_cast<float>(j);
      x[j] = y[j] = z[j] = 1e30f;  // padding: far from everything, never alive
    }
    removed.assign(n, 0);
    partner.assign(n, 0);
  }
};

// Drone i's neighbour sums and the drones' part of its avoidance, over the partners j
// with al[j] (i's own row left out), 16 at a time. `within`: the avoidance takes the
// neighbours within R by their squared distance (the sequential step's row of
// principles), else every other alive drone, the distance test of avoidance deciding
// (the synchronous step's).
void neighbour_sums(const Scratch& s, int64_t i, float r, bool within, float* count, float* sd, float* sv,
                    float* away_d) {
  const float px = s.x[i], py = s.y[i], pz = s.z[i], fi = static_cast<float>(i), r2 = r * r;
  // the arrays as local pointers, so the loop below vectorises (no pointer reloaded in it)
  const float* __restrict x = s.x, * __restrict y = s.y, * __restrict z = s.z, * __restrict al = s.al;
  const float* __restrict idx = s.idx, * __restrict vx = s.vx, * __restrict vy = s.vy, * __restrict vz = s.vz;
  const int64_t l = s.l;
  float cn = 0.f, s0 = 0.f, s1 = 0.f, s2 = 0.f, t0 = 0.f, t1 = 0.f, t2 = 0.f, e0 = 0.f, e1 = 0.f, e2 = 0.f;
#pragma omp simd reduction(+ : cn, s0, s1, s2, t0, t1, t2, e0, e1, e2)
  for (int64_t j = 0; j < l; ++j) {
    const float dx = x[j] - px, dy = y[j] - py, dz = z[j] - pz;
    const float d2 = norm2(dx, dy, dz);
    const bool other = (al[j] > 0.f) & (idx[j] != fi);
    const bool m = other & (d2 < r2);
    const float mf = m ? 1.f : 0.f;
    cn += mf;
    s0 += mf * dx;
    s1 += mf * dy;
    s2 += mf * dz;
    t0 += mf * vx[j];
    t1 += mf * vy[j];
    t2 += mf * vz[j];
    const float d = d2 > 0.f ? std::sqrt(d2 > 0.f ? d2 : 1.f) : 0.f;
    const bool near = (within ? m : other) & (d < r) & (d > 0.f);
    const float w = near ? (r - d) / (r * (near ? d : 1.f)) : 0.f;
    e0 += w * -dx;
    e1 += w * -dy;
    e2 += w * -dz;
  }
  *count = cn;
  sd[0] = s0, sd[1] = s1, sd[2] = s2;
  sv[0] = t0, sv[1] = t1, sv[2] = t2;
  away_d[0] = e0, away_d[1] = e1, away_d[2] = e2;
}

// Drone i's five principle vectors [15] at the working positions (zero for the leader
// and where i is not alive): neighbour sums, then avoidance from the candidate
// obstacles, the drones and (bodies) the floor bases, each group summed apart and added
// in that order, as in JAX.
void principles_of(const Field& f, const Scratch& s, int64_t i, int avoid, bool within, float* out) {
  for (int q = 0; q < 15; ++q) out[q] = 0.f;
  if (i == 0 || !(s.al[i] > 0.f)) return;
  const float r = f.radius, px = s.x[i], py = s.y[i], pz = s.z[i];
  float count, sd[3], sv[3], ad[3];
  neighbour_sums(s, i, r, within, &count, sd, sv, ad);
  const float inv = count > 0.f ? 1.f / count : 0.f;
  const float v[3] = {s.vx[i], s.vy[i], s.vz[i]}, p[3] = {px, py, pz}, lead[3] = {s.x[0], s.y[0], s.z[0]};
  for (int q = 0; q < 3; ++q) {
    out[q] = count > 0.f ? sv[q] * inv - v[q] : 0.f;
    out[3 + q] = sd[q] * inv;
    out[6 + q] = -sd[q];
    out[9 + q] = lead[q] - p[q];
  }
  float a[3] = {0.f, 0.f, 0.f};
  const float reach2 = r * r * 1.0001f;  // bodies far beyond R skip the root; the test is d < R
  const int32_t* slot = f.cells + static_cast<int64_t>(jaxflock::cell_of(px, py, pz, f)) * f.slots;
  for (int64_t k = 0; k < f.slots; ++k) {
    const int32_t c = slot[k];
    if (c >= f.padding) continue;
    const float rx = px - f.centres[3 * c], ry = py - f.centres[3 * c + 1], rz = pz - f.centres[3 * c + 2];
    const float d2 = norm2(rx, ry, rz);
    if (!(d2 < reach2)) continue;
    const float d = root_or_zero(d2);
    if (d < r && d > 0.f) {
      const float w = (r - d) / (r * d);
      a[0] += w * rx, a[1] += w * ry, a[2] += w * rz;
    }
  }
  if (avoid != kObstacles) {
    for (int q = 0; q < 3; ++q) a[q] += ad[q];
  }
  if (avoid == kBodies) {
    float b[3] = {0.f, 0.f, 0.f};
    for (const auto& base : kFloorBases) {
      const float rx = px - base[0], ry = py - base[1], rz = pz - base[2];
      const float d = root_or_zero(norm2(rx, ry, rz));
      if (d < r && d > 0.f) {
        const float w = (r - d) / (r * d);
        b[0] += w * rx, b[1] += w * ry, b[2] += w * rz;
      }
    }
    for (int q = 0; q < 3; ++q) a[q] += b[q];
  }
  const float norm = root_or_zero(norm2(a[0], a[1], a[2]));
  for (int q = 0; q < 3; ++q) out[12 + q] = norm >= 1e-12f ? a[q] / norm : 0.f;
}

// Drone j's broadphase box from its body angles (a, b): the cone's local box with the
// convex margin, transformed as Bullet does, grown by the contact threshold.
void box_of(Scratch& s, int64_t j, float a, float b) {
  const float ca = std::cos(a), sa = std::sin(a), cb = std::cos(b), sb = std::sin(b);
  const float hxl = kConeLength / 2 + kMargin, hr = kConeRadius + kMargin;
  s.cx[j] = s.x[j] + (kConeLength / 2) * cb;
  s.cy[j] = s.y[j] + (kConeLength / 2) * sb;
  s.cz[j] = s.z[j] + (kConeLength / 2) * 0.f;
  s.hx[j] = (std::fabs(cb) * hxl + (std::fabs(sb * ca) + std::fabs(sb * sa)) * hr) + kThreshold;
  s.hy[j] = (std::fabs(sb) * hxl + (std::fabs(cb * ca) + std::fabs(cb * sa)) * hr) + kThreshold;
  s.hz[j] = ((std::fabs(sa) + std::fabs(ca)) * hr) + kThreshold;
}

// a member's body angles from its direction (the leader's are its path angles)
void member_box(Scratch& s, int64_t j, const float* d) {
  const float b = std::atan2(d[2], d[0]);
  const float a = std::atan2(d[1], std::sqrt(d[0] * d[0] + d[2] * d[2]));
  box_of(s, j, a, b);
}

// drone i's static contacts at p: kind obstacle or floor (or none), spheres or boxes
int8_t static_kind(const Field& f, const Rules& rules, const float* p) {
  bool obstacle = false;
  const int32_t* slot = f.cells + static_cast<int64_t>(jaxflock::cell_of(p[0], p[1], p[2], f)) * f.slots;
  for (int64_t k = 0; k < f.slots && !obstacle; ++k) {
    const int32_t c = slot[k];
    if (c >= f.padding) continue;
    const float rx = p[0] - f.centres[3 * c], ry = p[1] - f.centres[3 * c + 1], rz = p[2] - f.centres[3 * c + 2];
    if (rules.boxes) {
      const float reach = (f.radii[c] + rules.grow) + kQueryHalf;
      obstacle = std::fabs(rx) <= reach && std::fabs(ry) <= reach && std::fabs(rz) <= reach;
    } else {
      const float reach = f.radii[c] + f.drone_radius;
      obstacle = norm2(rx, ry, rz) < reach * reach;
    }
  }
  bool floor;
  if (rules.boxes) {
    floor = p[2] < kFloorZ;
    for (const auto& box : rules.floor_box) {
      bool in = true;
      for (int q = 0; q < 3; ++q) in = in && (p[q] + kQueryHalf >= box[q]) && (p[q] - kQueryHalf <= box[3 + q]);
      floor = floor || in;
    }
  } else {
    floor = p[2] < f.drone_radius;
  }
  return obstacle ? kObstacle : floor ? kFloor : kNone;
}

// For every drone j present: row[j] (i's centre in j's box, or the spheres touch) and
// col[j] (j's centre in i's box), as 1 / 0, 16 drones at a time.
void touches(Scratch& s, const Rules& rules, int64_t i, float c2) {
  const float px = s.x[i], py = s.y[i], pz = s.z[i], fi = static_cast<float>(i);
  const float bx = s.cx[i], by = s.cy[i], bz = s.cz[i], ex = s.hx[i], ey = s.hy[i], ez = s.hz[i];
  const float* __restrict x = s.x, * __restrict y = s.y, * __restrict z = s.z, * __restrict pr = s.pr;
  const float* __restrict idx = s.idx, * __restrict cx = s.cx, * __restrict cy = s.cy, * __restrict cz = s.cz;
  const float* __restrict hx = s.hx, * __restrict hy = s.hy, * __restrict hz = s.hz;
  float* __restrict row = s.row, * __restrict col = s.col;
  const int64_t l = s.l;
  if (rules.boxes) {
#pragma omp simd
    for (int64_t j = 0; j < l; ++j) {
      const bool present = (pr[j] > 0.f) & (idx[j] != fi);
      const bool in_j = (std::fabs(px - cx[j]) - hx[j] <= kQueryHalf) & (std::fabs(py - cy[j]) - hy[j] <= kQueryHalf) &
                        (std::fabs(pz - cz[j]) - hz[j] <= kQueryHalf);
      const bool j_in = (std::fabs(x[j] - bx) - ex <= kQueryHalf) & (std::fabs(y[j] - by) - ey <= kQueryHalf) &
                        (std::fabs(z[j] - bz) - ez <= kQueryHalf);
      row[j] = present & in_j ? 1.f : 0.f;
      col[j] = present & j_in ? 1.f : 0.f;
    }
  } else {
#pragma omp simd
    for (int64_t j = 0; j < l; ++j) {
      const bool present = (pr[j] > 0.f) & (idx[j] != fi);
      const float dx = x[j] - px, dy = y[j] - py, dz = z[j] - pz;
      const float t = present & (norm2(dx, dy, dz) < c2) ? 1.f : 0.f;
      row[j] = t;
      col[j] = t;
    }
  }
}

struct Swarm {  // one swarm's inputs of the step
  const float *pos, *dir, *weights, *fixed, *leader, *angles;
  const bool* alive;
  bool active;
  float speed;
};

void sequential_swarm(int64_t n, const Swarm& in, const Field& f, const Rules& rules, bool by_weights, float* pos_out,
                      float* dir_out, int8_t* kind, float* principles, Scratch& s) {
  s.reset(n);
  s.rp.assign(in.pos, in.pos + 3 * n);
  s.nd.assign(in.dir, in.dir + 3 * n);  // the directions as they change
  float* d = s.nd.data();
  for (int64_t i = 0; i < n; ++i) {
    s.x[i] = in.pos[3 * i], s.y[i] = in.pos[3 * i + 1], s.z[i] = in.pos[3 * i + 2];
    const float live = in.alive[i] ? 1.f : 0.f;
    s.al[i] = s.pr[i] = live;
    s.vx[i] = in.alive[i] ? in.speed * in.dir[3 * i] : 0.f;
    s.vy[i] = in.alive[i] ? in.speed * in.dir[3 * i + 1] : 0.f;
    s.vz[i] = in.alive[i] ? in.speed * in.dir[3 * i + 2] : 0.f;
    kind[i] = kNone;
  }
  float body_yaw = in.angles[0], body_pitch = in.angles[1];
  const float yaw = in.angles[2], pitch = in.angles[3];
  const auto refresh_box = [&](int64_t j) {
    if (!rules.boxes) return;
    if (j == 0) {
      box_of(s, 0, body_pitch, body_yaw);
    } else {
      member_box(s, j, d + 3 * j);
    }
  };
  for (int64_t j = 0; j < n; ++j) refresh_box(j);
  const float c2 = (2 * f.drone_radius) * (2 * f.drone_radius);
  float row15[15];
  for (int64_t i = 0; i < n; ++i) {
    if (!(in.alive[i] && in.active && !s.removed[i])) continue;
    float nd[3];
    if (i == 0) {
      for (int q = 0; q < 3; ++q) nd[q] = in.leader[q];
    } else if (by_weights) {
      principles_of(f, s, i, rules.avoid, true, row15);
      const float* w = in.weights + 5 * i;
      float xs[3];
      for (int q = 0; q < 3; ++q) {
        float u = w[0] * row15[q];
        for (int k = 1; k < 5; ++k) u += w[k] * row15[3 * k + q];
        xs[q] = d[3 * i + q] + u;
      }
      const float norm = root_or_zero(norm2(xs[0], xs[1], xs[2]));
      for (int q = 0; q < 3; ++q) nd[q] = norm >= 1e-12f ? xs[q] / norm : d[3 * i + q];
    } else {
      for (int q = 0; q < 3; ++q) nd[q] = in.fixed[3 * i + q];
    }
    // the contact test at p_i before it moves, against the drones present
    touches(s, rules, i, c2);
    bool drone = false;
    for (int64_t j = 0; j < n; ++j) {
      const bool row = s.row[j] > 0.f, col = s.col[j] > 0.f;
      bool partner = false;
      if (rules.both) {
        partner = row || col;
      } else if (!rules.boxes && rules.protect) {
        partner = row && i == 0;  // the leader, tested first, is spared: the member it touches goes
      }
      drone = drone || row || partner;
      s.partner[j] = partner && !(rules.protect && j == 0);
    }
    if (rules.protect && i == 0) drone = false;
    const float p[3] = {s.x[i], s.y[i], s.z[i]};
    int8_t k = drone ? kDrone : static_kind(f, rules, p);
    if (rules.boxes && p[2] < kFloorZ) k = kFloor;
    const bool hit = k != kNone;
    for (int64_t j = 0; j < n; ++j) {
      if (!(s.partner[j] || (j == i && hit))) continue;
      kind[j] = j == i ? k : kDrone;
      s.removed[j] = 1;
      s.pr[j] = 0.f;
      s.rp[3 * j] = s.x[j], s.rp[3 * j + 1] = s.y[j], s.rp[3 * j + 2] = s.z[j];
      s.x[j] = s.y[j] = s.z[j] = kPark;
      s.vx[j] = s.vy[j] = s.vz[j] = 0.f;
    }
    if (!hit) {
      s.x[i] = s.x[i] + in.speed * nd[0];
      s.y[i] = s.y[i] + in.speed * nd[1];
      s.z[i] = s.z[i] + in.speed * nd[2];
      s.vx[i] = in.speed * nd[0], s.vy[i] = in.speed * nd[1], s.vz[i] = in.speed * nd[2];
      for (int q = 0; q < 3; ++q) d[3 * i + q] = nd[q];
      if (i == 0) {
        body_yaw = yaw;
        body_pitch = pitch;
      }
      refresh_box(i);
    }
  }
  // removed drones where they were removed; the survivors' principle vectors there
  for (int64_t i = 0; i < n; ++i) {
    if (s.removed[i]) s.x[i] = s.rp[3 * i], s.y[i] = s.rp[3 * i + 1], s.z[i] = s.rp[3 * i + 2];
    pos_out[3 * i] = s.x[i], pos_out[3 * i + 1] = s.y[i], pos_out[3 * i + 2] = s.z[i];
    for (int q = 0; q < 3; ++q) dir_out[3 * i + q] = d[3 * i + q];
    s.al[i] = in.alive[i] && !s.removed[i] ? 1.f : 0.f;
    s.vx[i] = in.speed * d[3 * i], s.vy[i] = in.speed * d[3 * i + 1], s.vz[i] = in.speed * d[3 * i + 2];
  }
  for (int64_t i = 0; i < n; ++i) principles_of(f, s, i, rules.avoid, false, principles + 15 * i);
}

using F32 = ffi::Buffer<ffi::F32>;
using Pred = ffi::Buffer<ffi::PRED>;
using S32 = ffi::Buffer<ffi::S32>;

ffi::Error SequentialStepImpl(ffi::ThreadPool pool, F32 pos, F32 dir, Pred alive, F32 weights, F32 fixed, F32 leader,
                              F32 angles, Pred active, F32 speed, S32 cells, F32 centres, F32 radii, F32 origin,
                              F32 inv_cell, F32 drone_radius, F32 radius, int64_t nx, int64_t ny, int64_t nz,
                              int64_t boxes, int64_t both, int64_t protect, int64_t avoid, int64_t stepped,
                              int64_t by_weights, ffi::ResultBuffer<ffi::F32> pos_out,
                              ffi::ResultBuffer<ffi::F32> dir_out, ffi::ResultBuffer<ffi::S8> kind,
                              ffi::ResultBuffer<ffi::F32> principles) {
  const auto out_dims = principles->dimensions();
  const int64_t out_rank = static_cast<int64_t>(out_dims.size());
  if (out_rank < 3 || out_dims[out_rank - 1] != 3 || out_dims[out_rank - 2] != 5) {
    return ffi::Error::InvalidArgument("sequential_step: principles must be [..., N, 5, 3]");
  }
  const int64_t n = out_dims[out_rank - 3];
  std::vector<int64_t> batch;
  const int64_t count = jaxflock::batch_of(out_dims, 3, &batch);
  jaxflock::FieldArgs field;
  if (!jaxflock::bind_field(batch, cells, centres, radii, origin, inv_cell, drone_radius, radius, nx, ny, nz, &field)) {
    return ffi::Error::InvalidArgument("sequential_step: the obstacle field does not fit the grid or the batch");
  }
  jaxflock::Strider s_pos, s_dir, s_alive, s_w, s_fixed, s_leader, s_angles, s_active, s_speed;
  const bool ok = jaxflock::make_strider(pos.dimensions(), 2, batch, &s_pos) &&
                  jaxflock::make_strider(dir.dimensions(), 2, batch, &s_dir) &&
                  jaxflock::make_strider(alive.dimensions(), 1, batch, &s_alive) &&
                  jaxflock::make_strider(weights.dimensions(), 2, batch, &s_w) &&
                  jaxflock::make_strider(fixed.dimensions(), 2, batch, &s_fixed) &&
                  jaxflock::make_strider(leader.dimensions(), 1, batch, &s_leader) &&
                  jaxflock::make_strider(angles.dimensions(), 1, batch, &s_angles) &&
                  jaxflock::make_strider(active.dimensions(), 0, batch, &s_active) &&
                  jaxflock::make_strider(speed.dimensions(), 0, batch, &s_speed);
  if (!ok || pos.dimensions()[pos.dimensions().size() - 2] != n) {
    return ffi::Error::InvalidArgument("sequential_step: the arguments do not form one batch of swarms");
  }
  const Rules rules = make_rules(boxes != 0, both != 0, protect != 0, static_cast<int>(avoid), stepped != 0);
  jaxflock::parallel(&pool, count, 4, [&](int64_t lo, int64_t hi) {
    Scratch scratch;
    for (int64_t b = lo; b < hi; ++b) {
      const Swarm in{pos.typed_data() + s_pos.offset(b),       dir.typed_data() + s_dir.offset(b),
                     weights.typed_data() + s_w.offset(b),     fixed.typed_data() + s_fixed.offset(b),
                     leader.typed_data() + s_leader.offset(b), angles.typed_data() + s_angles.offset(b),
                     alive.typed_data() + s_alive.offset(b),   active.typed_data()[s_active.offset(b)],
                     speed.typed_data()[s_speed.offset(b)]};
      sequential_swarm(n, in, field.at(b), rules, by_weights != 0, pos_out->typed_data() + b * n * 3,
                       dir_out->typed_data() + b * n * 3, kind->typed_data() + b * n,
                       principles->typed_data() + b * n * 15, scratch);
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxflockSequentialStep, SequentialStepImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<Pred>()  // pos dir alive
                                  .Arg<F32>()
                                  .Arg<F32>()  // weights [N, 5], fixed directions [N, 3]
                                  .Arg<F32>()
                                  .Arg<F32>()  // the leader's heading [3]; yaw, pitch before and after [4]
                                  .Arg<Pred>()
                                  .Arg<F32>()  // active, speed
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
                                  .Attr<int64_t>("boxes")
                                  .Attr<int64_t>("both")
                                  .Attr<int64_t>("protect")
                                  .Attr<int64_t>("avoid")
                                  .Attr<int64_t>("stepped")
                                  .Attr<int64_t>("by_weights")
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<ffi::Buffer<ffi::S8>>()
                                  .Ret<F32>());  // pos, dir, kind, principles
