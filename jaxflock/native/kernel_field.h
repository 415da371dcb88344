// One swarm's obstacle field and the batch layout of a kernel's arguments, shared by
// jaxflock's hand-written CPU kernels (jaxflock/native/build.py hashes this file into
// every kernel's build).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace jaxflock {

namespace ffi = xla::ffi;

// Where batch element b of one argument starts: its leading dimensions are each
// 1 (shared by all swarms) or the batch's size along that dimension.
struct Strider {
  std::vector<int64_t> shape, stride;
  int64_t offset(int64_t b) const {
    int64_t off = 0;
    for (int64_t d = static_cast<int64_t>(shape.size()) - 1; d >= 0; --d) {
      off += (b % shape[d]) * stride[d];
      b /= shape[d];
    }
    return off;
  }
};

inline bool make_strider(ffi::Span<const int64_t> dims, int64_t core_rank, const std::vector<int64_t>& batch,
                         Strider* out) {
  const int64_t rank = static_cast<int64_t>(dims.size());
  const int64_t lead = rank - core_rank;
  const int64_t nb = static_cast<int64_t>(batch.size());
  if (lead < 0 || lead > nb) return false;
  int64_t size = 1;
  for (int64_t d = lead; d < rank; ++d) size *= dims[d];
  out->shape = batch;
  out->stride.assign(nb, 0);
  for (int64_t d = nb - 1; d >= 0; --d) {
    const int64_t a = d - (nb - lead);  // the argument's own dimension, right-aligned
    const int64_t extent = a >= 0 ? dims[a] : 1;
    if (extent == batch[d]) {
      out->stride[d] = batch[d] == 1 ? 0 : size;
    } else if (extent != 1) {
      return false;
    }
    size *= extent;
  }
  return true;
}

struct Field {  // one swarm's obstacle field and constants
  const int32_t* cells;
  const float* centres;
  const float* radii;
  const float* origin;
  float inv_cell, drone_radius, radius;
  int64_t slots, padding, nx, ny, nz;
};

inline int32_t cell_of(float x, float y, float z, const Field& f) {
  const auto axis = [&](float v, float o, int64_t n) {
    float c = std::floor((v - o) * f.inv_cell);
    c = std::min(std::max(c, 0.f), static_cast<float>(n - 1));
    return c == c ? static_cast<int32_t>(c) : 0;  // NaN: any cell, the exact tests decide
  };
  const int32_t i = axis(x, f.origin[0], f.nx), j = axis(y, f.origin[1], f.ny), k = axis(z, f.origin[2], f.nz);
  return static_cast<int32_t>((static_cast<int64_t>(i) * f.ny + j) * f.nz + k);
}

// The obstacle field's arguments (cells, centres, radii, origin, 1 / cell size, r_d, R),
// each shared by every swarm or one per swarm, bound to a batch.
struct FieldArgs {
  const int32_t* cells;
  const float *centres, *radii, *origin, *inv_cell, *drone_radius, *radius;
  Strider s_cells, s_centres, s_radii, s_origin, s_inv, s_rd, s_r;
  int64_t slots, padding, nx, ny, nz;

  Field at(int64_t b) const {
    return Field{cells + s_cells.offset(b),
                 centres + s_centres.offset(b),
                 radii + s_radii.offset(b),
                 origin + s_origin.offset(b),
                 inv_cell[s_inv.offset(b)],
                 drone_radius[s_rd.offset(b)],
                 radius[s_r.offset(b)],
                 slots,
                 padding,
                 nx,
                 ny,
                 nz};
  }
};

inline bool bind_field(const std::vector<int64_t>& batch, ffi::Buffer<ffi::S32> cells, ffi::Buffer<ffi::F32> centres,
                       ffi::Buffer<ffi::F32> radii, ffi::Buffer<ffi::F32> origin, ffi::Buffer<ffi::F32> inv_cell,
                       ffi::Buffer<ffi::F32> drone_radius, ffi::Buffer<ffi::F32> radius, int64_t nx, int64_t ny,
                       int64_t nz, FieldArgs* out) {
  const auto cdims = cells.dimensions();
  const auto mdims = centres.dimensions();
  if (cdims.size() < 2 || mdims.size() < 2 || mdims.back() != 3 || cdims[cdims.size() - 2] != nx * ny * nz ||
      mdims[mdims.size() - 2] < 1) {
    return false;
  }
  *out = FieldArgs{cells.typed_data(),
                   centres.typed_data(),
                   radii.typed_data(),
                   origin.typed_data(),
                   inv_cell.typed_data(),
                   drone_radius.typed_data(),
                   radius.typed_data(),
                   {},
                   {},
                   {},
                   {},
                   {},
                   {},
                   {},
                   cdims[cdims.size() - 1],
                   mdims[mdims.size() - 2] - 1,
                   nx,
                   ny,
                   nz};
  return make_strider(cdims, 2, batch, &out->s_cells) && make_strider(mdims, 2, batch, &out->s_centres) &&
         make_strider(radii.dimensions(), 1, batch, &out->s_radii) &&
         make_strider(origin.dimensions(), 1, batch, &out->s_origin) &&
         make_strider(inv_cell.dimensions(), 0, batch, &out->s_inv) &&
         make_strider(drone_radius.dimensions(), 0, batch, &out->s_rd) &&
         make_strider(radius.dimensions(), 0, batch, &out->s_r);
}

// The batch's leading dimensions, from a result of core rank `core`, and their product.
inline int64_t batch_of(ffi::Span<const int64_t> dims, int64_t core, std::vector<int64_t>* batch) {
  batch->assign(dims.begin(), dims.end() - core);
  int64_t count = 1;
  for (int64_t d : *batch) count *= d;
  return count;
}

}  // namespace jaxflock
