#include "adit/mapping/integrators.hpp"
#include "adit/mapping/validation.hpp"

#include <algorithm>
#include <bit>
#include <cmath>
#include <deque>
#include <limits>
#include <memory>
#include <optional>

#if defined(__AVX2__) || defined(__SSE4_1__)
#include <immintrin.h>
#endif

#if !defined(ADIT_TSAN)
#include <tbb/global_control.h>
#include <tbb/task_arena.h>
#endif

#include "block_table.hpp"
#include "parallel.hpp"
#include "volume_impl.hpp"

namespace adit::mapping {

namespace {

constexpr int kLeafDim = TsdfVolume::kLeafDim;
constexpr float kInf = std::numeric_limits<float>::infinity();

// ---------------------------------------------------------------------------------------------
// Validation helpers.

// ---------------------------------------------------------------------------------------------
// Grid traversal (Amanatides & Woo) in "grid space" g = p / voxel_size + 0.5, where voxel i
// covers [i, i + 1). Visits the cells of size `cell` crossed by start + t dir, t in [0, t_end].
// visit(cell_index, t_enter, t_exit) -> void.
template <class Visit>
void traverseCells(const Eigen::Vector3f& start, const Eigen::Vector3f& dir, float t_end,
                   float cell, Visit&& visit) {
  Eigen::Vector3i idx;
  Eigen::Vector3i step;
  Eigen::Vector3f t_max, t_delta;
  for (int a = 0; a < 3; ++a) {
    idx[a] = static_cast<int>(std::floor(start[a] / cell));
    if (dir[a] > 0) {
      step[a] = 1;
      t_max[a] = (static_cast<float>(idx[a] + 1) * cell - start[a]) / dir[a];
      t_delta[a] = cell / dir[a];
    } else if (dir[a] < 0) {
      step[a] = -1;
      t_max[a] = (static_cast<float>(idx[a]) * cell - start[a]) / dir[a];
      t_delta[a] = -cell / dir[a];
    } else {
      step[a] = 0;
      t_max[a] = kInf;
      t_delta[a] = kInf;
    }
  }
  float t = 0;
  // A segment of length L crosses at most about L / cell * 3 + 3 cells; the bound only
  // protects against float pathologies.
  const int max_steps = static_cast<int>(t_end / cell * 3.0f) + 8;
  for (int n = 0; n < max_steps; ++n) {
    int a = 0;
    if (t_max[1] < t_max[a]) a = 1;
    if (t_max[2] < t_max[a]) a = 2;
    const float t_exit = std::min(t_max[a], t_end);
    visit(idx, t, t_exit);
    if (t_max[a] >= t_end) return;
    t = t_max[a];
    idx[a] += step[a];
    t_max[a] += t_delta[a];
  }
}

// floor(x / 8) for grid coordinates, as the leaf-cell walk computes it.
inline int floorToInt8(float x) { return static_cast<int>(std::floor(x / 8.0f)); }

inline std::uint32_t leafOffset(int lx, int ly, int lz) {
  return static_cast<std::uint32_t>((lx << 6) | (ly << 3) | lz);  // OpenVDB LeafNode::coordToOffset
}

// ---------------------------------------------------------------------------------------------
// Per-leaf writer: the only code that changes voxel values. One instance per task and leaf.
struct MomentSample {
  std::uint16_t offset;
  Eigen::Vector3f d_m;
  float w;
};

// Per-thread scratch of LeafWriter::addMoments.
struct MomentScratch {
  MomentScratch() { index.fill(-1); }
  std::array<std::int16_t, TsdfVolume::kLeafVoxels> index;  // offset -> moments index, or -1
  std::vector<VoxelMoments> inserts;
};
MomentScratch& momentScratch() {
  thread_local MomentScratch scratch;
  return scratch;
}

inline void accumulate(VoxelMoments& m, const Eigen::Vector3f& d, float w) {
  m.weight += w;
  for (int a = 0; a < 3; ++a) m.sum[static_cast<std::size_t>(a)] += w * d[a];
  m.sum_sq[0] += w * d.x() * d.x();
  m.sum_sq[1] += w * d.x() * d.y();
  m.sum_sq[2] += w * d.x() * d.z();
  m.sum_sq[3] += w * d.y() * d.y();
  m.sum_sq[4] += w * d.y() * d.z();
  m.sum_sq[5] += w * d.z() * d.z();
}

// Dense working copy of one leaf for the task that owns it: updates address voxels by offset
// here, and LeafWriter::commit writes the observed ones back to the leaf's compact store.
struct DenseLeaf {
  std::array<float, TsdfVolume::kLeafVoxels> distance;
  std::array<float, TsdfVolume::kLeafVoxels> weight;
  std::array<std::uint16_t, TsdfVolume::kLeafVoxels> view_mask;
};

// One per thread: a task uses it for one leaf at a time (LeafWriter's lifetime).
DenseLeaf& denseScratch() {
  thread_local DenseLeaf dense;
  return dense;
}

// Calls f(offset, k) for the active voxels of `mask` in offset order, k = 0, 1, ...
template <class F>
inline void forEachActive(const VoxelLeaf::NodeMaskType& mask, F&& f) {
  std::uint32_t k = 0;
  for (std::uint32_t w = 0; w < VoxelLeaf::NodeMaskType::WORD_COUNT; ++w) {
    std::uint64_t bits = mask.getWord<std::uint64_t>(w);
    while (bits) {
      f(w * 64 + static_cast<std::uint32_t>(std::countr_zero(bits)), k++);
      bits &= bits - 1;
    }
  }
}

class LeafWriter {
 public:
  // `dense` is the working copy this writer owns until commit (the thread's single scratch
  // by default; the ray walk keeps one per live leaf).
  LeafWriter(VoxelLeaf& leaf, LeafSide& side, ViewId view, bool deintegrate, float max_weight,
             float background, DenseLeaf& dense = denseScratch())
      : leaf_(leaf),
        side_(side),
        dense_(dense),
        view_(view),
        deint_(deintegrate),
        max_weight_(max_weight),
        background_(background) {}

  // Observations lighter than this change nothing measurable and are skipped (in both
  // directions, so de-integration stays symmetric).
  static constexpr float kMinUpdateWeight = 1e-3f;
  // A voxel whose weight falls below this after de-integration is unobserved again: float
  // round-off of the weights that were added and removed leaves at most this much.
  static constexpr float kResidualWeight = 1e-3f;

  // One weighted observation `sdf_m` of voxel `offset` (w > 0; de-integration negates it).
  [[gnu::always_inline]] void update(std::uint32_t offset, float sdf_m, float w) {
    if (w < kMinUpdateWeight) return;
    if (!loaded_) load();
    float& W = dense_.weight[offset];
    float& D = dense_.distance[offset];
    std::uint16_t& mask = dense_.view_mask[offset];
    if (!deint_) {
      const float sum = W + w;
      D = (D * W + sdf_m * w) / sum;
      W = std::min(sum, max_weight_);
      slot_delta_[slot_] += (mask & bit_) != bit_;  // (bit_ == 0: adds 0)
      mask = static_cast<std::uint16_t>(mask | bit_);
      leaf_.setValueOn(offset);
    } else {
      if (W <= 0) return;
      const float rest = W - w;
      if (rest <= std::max(kResidualWeight, W * 1e-5f)) {
        D = background_;
        W = 0;
        for (unsigned m = mask; m; m &= m - 1) --slot_delta_[std::countr_zero(m)];
        mask = 0;
        leaf_.setValueOff(offset);
      } else {
        D = (D * W - sdf_m * w) / rest;
        W = rest;
        slot_delta_[slot_] -= (mask & bit_) != 0;
        mask = static_cast<std::uint16_t>(mask & ~bit_);
      }
    }
    changed_ = true;
  }

  // Adds (or removes) surface points to their voxels' moments; d_m is point - voxel centre.
  // Samples are applied in batch (input) order, so sums are deterministic. A per-thread
  // offset -> index table finds a voxel's moments in O(1) (no sort, no binary search); new
  // voxels are collected and merged into the sorted list once.
  void addMoments(const std::vector<MomentSample>& batch) {
    if (batch.empty()) return;
    auto& ms = side_.moments;
    MomentScratch& scratch = momentScratch();
    auto& index = scratch.index;  // -1 between calls
    auto& inserts = scratch.inserts;
    inserts.clear();
    const auto n_old = static_cast<std::int32_t>(ms.size());
    for (std::int32_t i = 0; i < n_old; ++i)
      index[ms[static_cast<std::size_t>(i)].offset] = static_cast<std::int16_t>(i);
    bool removed = false;
    for (const MomentSample& sample : batch) {
      std::int32_t i = index[sample.offset];
      if (i < 0) {
        if (deint_) continue;  // nothing to remove from
        i = n_old + static_cast<std::int32_t>(inserts.size());
        index[sample.offset] = static_cast<std::int16_t>(i);
        VoxelMoments fresh;
        fresh.offset = sample.offset;
        inserts.push_back(fresh);
      }
      VoxelMoments& m = i < n_old ? ms[static_cast<std::size_t>(i)]
                                  : inserts[static_cast<std::size_t>(i - n_old)];
      accumulate(m, sample.d_m, deint_ ? -sample.w : sample.w);
      removed |= deint_ && !(m.weight > 1e-6f);
    }
    for (const VoxelMoments& m : ms) index[m.offset] = -1;
    for (const VoxelMoments& m : inserts) index[m.offset] = -1;
    if (removed) std::erase_if(ms, [](const VoxelMoments& m) { return !(m.weight > 1e-6f); });
    std::erase_if(inserts, [](const VoxelMoments& m) { return !(m.weight > 1e-6f); });
    if (!inserts.empty()) {
      std::sort(inserts.begin(), inserts.end(),
                [](const VoxelMoments& x, const VoxelMoments& y) { return x.offset < y.offset; });
      // Merge from the back, so a scan that adds none copies nothing.
      std::size_t i = ms.size(), k = inserts.size();
      ms.resize(ms.size() + inserts.size());
      for (std::size_t out = ms.size(); k > 0;) {
        if (i > 0 && ms[i - 1].offset > inserts[k - 1].offset)
          ms[--out] = ms[--i];
        else
          ms[--out] = inserts[--k];
      }
    }
    changed_ = true;
  }

  // Writes the dense copy back to the leaf's compact store (the leaf's value mask already
  // says which voxels are observed). Call once, after the last update.
  void commit() {
    if (!loaded_) return;
    for (std::size_t i = 0; i < slot_delta_.size(); ++i)
      side_.slot_refs[i] = static_cast<std::uint16_t>(side_.slot_refs[i] + slot_delta_[i]);
    slot_delta_.fill(0);
    CompactVoxels& v = side_.voxels;
    const auto& mask = leaf_.getValueMask();
    v.resizeDiscard(mask.countOn());
    float* d = v.distance();
    float* w = v.weight();
    std::uint16_t* m = v.viewMask();
    forEachActive(mask, [&](std::uint32_t off, std::uint32_t k) {
      d[k] = dense_.distance[off];
      w[k] = dense_.weight[off];
      m[k] = dense_.view_mask[off];
    });
    loaded_ = false;
  }

  bool changed() const { return changed_; }

 private:
  // Expands the leaf's compact store into the dense copy and resolves the view's bit: the
  // view takes a palette slot (possibly evicting one) only once it updates a voxel.
  void load() {
    CompactVoxels& v = side_.voxels;
    // The palette slot is resolved on the compact masks (the observed voxels only).
    bit_ = deint_ ? paletteFindBit(side_.palette, view_) : paletteSlotBit(side_, view_);
    slot_ = bit_ ? std::countr_zero(bit_) : 0;
    dense_.distance.fill(background_);
    dense_.weight.fill(0.0f);
    dense_.view_mask.fill(0);
    const float* d = v.distance();
    const float* w = v.weight();
    const std::uint16_t* m = v.viewMask();
    forEachActive(leaf_.getValueMask(), [&](std::uint32_t off, std::uint32_t k) {
      dense_.distance[off] = d[k];
      dense_.weight[off] = w[k];
      dense_.view_mask[off] = m[k];
    });
    loaded_ = true;
  }

  VoxelLeaf& leaf_;
  LeafSide& side_;
  DenseLeaf& dense_;
  ViewId view_;
  std::uint16_t bit_ = 0;
  int slot_ = 0;                                          // index of bit_ (0 when bit_ is 0)
  std::array<int, TsdfVolume::kViewSlots> slot_delta_{};  // changes of side_.slot_refs
  bool loaded_ = false;
  bool deint_;
  float max_weight_;
  float background_;
  bool changed_ = false;
};

// Weight of one observation at signed distance sdf (linear drop-off behind the surface).
inline float dropOff(float base_w, float sdf_m, bool enabled, float start_m, float trunc_m) {
  if (!enabled || sdf_m >= -start_m) return base_w;
  return base_w * std::max(0.0f, (trunc_m + sdf_m) / (trunc_m - start_m));
}

// The ray's surface point as a moment sample of the leaf at lo_i, when it falls in that leaf.
inline void addMomentSample(const PointRay& ray, const Eigen::Vector3f& o_g,
                            const Eigen::Vector3i& lo_i, float vs_m,
                            std::vector<MomentSample>& batch) {
  const Eigen::Vector3f p_g = o_g + ray.u * ray.r;
  const Eigen::Vector3i vox = p_g.array().floor().cast<int>();
  const Eigen::Vector3i lv = vox - lo_i;
  if ((lv.array() >= 0).all() && (lv.array() < kLeafDim).all()) {
    const Eigen::Vector3f d_m = (p_g - vox.cast<float>() - Eigen::Vector3f::Constant(0.5f)) * vs_m;
    batch.push_back({static_cast<std::uint16_t>(leafOffset(lv.x(), lv.y(), lv.z())), d_m, ray.w});
  }
}

// ---------------------------------------------------------------------------------------------
// Band update of one ray inside one leaf without a voxel walk, for lateral kernels of at most
// half a voxel and no carving (the default point path).
//
// A voxel takes the ray's update when its centre lies within the kernel radius rho of the ray
// and its centre's projection t_c on the ray is in the band. For rho <= 0.5 these are exactly
// the voxels the walk below updates: the ray passes within 0.5 of the centre, so it is inside
// the voxel at t_c. Such a voxel, in its slice along the ray's dominant axis a, lies within
// R = rho / |u_a| <= 0.87 voxel (per axis) of the point q where the ray crosses the slice's
// centre plane: at most 2 x 2 candidates per slice, tested together in four SIMD lanes. Its
// t_c differs from q's t by at most R sqrt(1 - u_a^2) < 0.75, which bounds the slices.
// Replaces the walk's unpredictable per-voxel axis choice by a fixed amount of vector work.
struct BandParams {
  Eigen::Vector3f o;  // ray origin, grid space
  float trunc_v = 0, trunc_m = 0, vs = 0, rho = 0, inv_kernel_sq = 0, drop_start_m = 0;
  bool drop_off = false;
};

inline int floorToInt(float x) {
  // Local coordinates stay within a few leaves of 0: shift to positive, truncate, shift back
  // (std::floor is a library call on baseline x86-64).
  return static_cast<int>(x + 64.0f) - 64;
}

// The dominant axis a is a template parameter so that every axis index and stride is a
// constant (with a run-time axis they live on the stack and are reloaded per candidate).
// The slices along axis a of the ray's band (widened by 0.75) inside the leaf whose origin is
// ol: slice i (centre plane i + 0.5) when min(xa0, xa1) <= i + 0.5 <= max(xa0, xa1); empty
// when the second is below the first. Shared by both band kernels so they visit the same
// slices.
template <int a>
inline std::pair<int, int> bandSlices(const PointRay& ray, const Eigen::Vector3f& ol,
                                      const BandParams& p) {
  const float t_lo = std::max(0.0f, ray.r - p.trunc_v) - 0.75f, t_hi = ray.r + p.trunc_v + 0.75f;
  const float xa0 = ol[a] + ray.u[a] * t_lo, xa1 = ol[a] + ray.u[a] * t_hi;
  return {std::max(0, floorToInt(std::min(xa0, xa1) - 0.5f) + 1),
          std::min(kLeafDim - 1, floorToInt(std::max(xa0, xa1) - 0.5f))};
}

template <int a, class Writer>
inline void sliceBandAxis(const PointRay& ray, const Eigen::Vector3f& ol, const BandParams& p,
                          Writer& writer) {
  constexpr int b = a == 0 ? 1 : 0, c = a == 2 ? 1 : 2;
  const Eigen::Vector3f& u = ray.u;
  const float ua = std::abs(u[a]);
  const float r = ray.r;
  const auto [i0, i1] = bandSlices<a>(ray, ol, p);
  const float R = p.rho / ua;
  const float inv_ua = ray.inv_u[a];
  constexpr int kStride[3] = {kLeafDim * kLeafDim, kLeafDim, 1};
#if defined(__SSE4_1__)
  const __m128 ub = _mm_set1_ps(u[b]), uc = _mm_set1_ps(u[c]);
  const __m128 lane_b = _mm_setr_ps(0.5f, 1.5f, 0.5f, 1.5f);
  const __m128 lane_c = _mm_setr_ps(0.5f, 0.5f, 1.5f, 1.5f);
  const __m128 r_v = _mm_set1_ps(r), vs_v = _mm_set1_ps(p.vs);
  const __m128 trunc = _mm_set1_ps(p.trunc_m), neg_trunc = _mm_set1_ps(-p.trunc_m);
  const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.0f);
  const __m128 inv_k = _mm_set1_ps(p.inv_kernel_sq);
#endif
  for (int i = i0; i <= i1; ++i) {
    const float rel_a = static_cast<float>(i) + 0.5f - ol[a];
    const float ts = rel_a * inv_ua;
    const int j0 = floorToInt(ol[b] + u[b] * ts - 0.5f - R) + 1;
    const int k0 = floorToInt(ol[c] + u[c] * ts - 0.5f - R) + 1;
    // Lanes (j0, k0), (j0 + 1, k0), (j0, k0 + 1), (j0 + 1, k0 + 1); those outside the leaf off.
    unsigned inside = 0xf;
    if (j0 < 0) inside &= 0xa;
    if (j0 + 1 > kLeafDim - 1) inside &= 0x5;
    if (j0 + 1 < 0) inside &= 0x5;
    if (j0 > kLeafDim - 1) inside &= 0xa;
    if (k0 < 0) inside &= 0xc;
    if (k0 + 1 > kLeafDim - 1) inside &= 0x3;
    if (k0 + 1 < 0) inside &= 0x3;
    if (k0 > kLeafDim - 1) inside &= 0xc;
    if (!inside) continue;
    alignas(16) float sdf[4], kern[4];
#if defined(__SSE4_1__)
    const __m128 rb = _mm_add_ps(_mm_set1_ps(static_cast<float>(j0) - ol[b]), lane_b);
    const __m128 rc = _mm_add_ps(_mm_set1_ps(static_cast<float>(k0) - ol[c]), lane_c);
    const __m128 t_c = _mm_fmadd_ps(rc, uc, _mm_fmadd_ps(rb, ub, _mm_set1_ps(rel_a * u[a])));
    const __m128 n2 = _mm_fmadd_ps(rc, rc, _mm_fmadd_ps(rb, rb, _mm_set1_ps(rel_a * rel_a)));
    const __m128 lateral_sq = _mm_max_ps(zero, _mm_fnmadd_ps(t_c, t_c, n2));
    const __m128 kernel = _mm_fnmadd_ps(lateral_sq, inv_k, one);
    const __m128 s = _mm_mul_ps(_mm_sub_ps(r_v, t_c), vs_v);
    __m128 ok = _mm_cmpgt_ps(kernel, zero);
    ok = _mm_and_ps(ok, _mm_cmpge_ps(s, neg_trunc));
    ok = _mm_and_ps(ok, _mm_cmple_ps(s, trunc));
    ok = _mm_and_ps(ok, _mm_cmpge_ps(t_c, zero));
    unsigned mask = inside & static_cast<unsigned>(_mm_movemask_ps(ok));
    if (!mask) continue;
    _mm_store_ps(sdf, s);
    _mm_store_ps(kern, kernel);
#else
    unsigned mask = 0;
    for (int q = 0; q < 4; ++q) {
      const float rb = static_cast<float>(j0 + (q & 1)) + 0.5f - ol[b];
      const float rc = static_cast<float>(k0 + (q >> 1)) + 0.5f - ol[c];
      const float t_c = rel_a * u[a] + rb * u[b] + rc * u[c];
      const float lateral_sq = std::max(0.0f, rel_a * rel_a + rb * rb + rc * rc - t_c * t_c);
      kern[q] = 1.0f - lateral_sq * p.inv_kernel_sq;
      sdf[q] = (r - t_c) * p.vs;
      if (kern[q] > 0 && sdf[q] >= -p.trunc_m && sdf[q] <= p.trunc_m && t_c >= 0) mask |= 1u << q;
    }
    mask &= inside;
#endif
    while (mask) {
      const int q = std::countr_zero(mask);
      mask &= mask - 1;
      const auto qi = static_cast<std::size_t>(q);
      const float sdf_m = std::min(sdf[qi], p.trunc_m);
      const float w = kern[qi] * dropOff(ray.w, sdf_m, p.drop_off, p.drop_start_m, p.trunc_m);
      const int offset =
          i * kStride[a] + (j0 + (q & 1)) * kStride[b] + (k0 + (q >> 1)) * kStride[c];
      writer.update(static_cast<std::uint32_t>(offset), sdf_m, w);
    }
  }
}

template <class Writer>
inline void sliceBand(const PointRay& ray, const Eigen::Vector3f& lo, const BandParams& p,
                      Writer& writer) {
  const Eigen::Vector3f ol = p.o - lo;  // origin relative to the leaf's min corner
  const Eigen::Vector3f au = ray.u.cwiseAbs();
  if (au.x() >= au.y() && au.x() >= au.z())
    sliceBandAxis<0>(ray, ol, p, writer);
  else if (au.y() >= au.z())
    sliceBandAxis<1>(ray, ol, p, writer);
  else
    sliceBandAxis<2>(ray, ol, p, writer);
}

// ---------------------------------------------------------------------------------------------
// Shared phases 2 and 4: allocate the leaves of a binned table, and afterwards remove leaves
// left without observed voxels (new leaves the band missed, or leaves emptied by
// de-integration). Both serial: they are the only places that change topology.

struct LeafSlots {
  std::vector<VoxelLeaf*> leaf;
  std::vector<LeafSide*> side;
  std::vector<std::uint8_t> is_new;
  std::vector<std::uint8_t> changed;
};

LeafSlots allocateLeaves(TsdfVolume::Impl& impl, const BlockTable& table, bool create) {
  LeafSlots slots;
  const std::size_t n = table.size();
  slots.leaf.assign(n, nullptr);
  slots.side.assign(n, nullptr);
  slots.is_new.assign(n, 0);
  slots.changed.assign(n, 0);
  // Finding existing leaves only reads the tree: in parallel. Creating the missing ones
  // changes topology: serially.
  VoxelTree& tree = impl.tree();
  parallelFor(n, 256, [&](std::size_t range_begin, std::size_t range_end) {
    openvdb::tree::ValueAccessor<VoxelTree> acc(tree);
    for (std::size_t s = range_begin; s != range_end; ++s) {
      slots.leaf[s] = acc.probeLeaf(blockOriginFromKey(table.key(s)));
      if (slots.leaf[s]) slots.side[s] = &impl.side(*slots.leaf[s]);
    }
  });
  if (!create) return slots;
  openvdb::tree::ValueAccessor<VoxelTree> acc(tree);
  for (std::size_t s = 0; s < n; ++s) {
    if (slots.leaf[s]) continue;
    VoxelLeaf* leaf = acc.touchLeaf(blockOriginFromKey(table.key(s)));
    slots.side[s] = &impl.attachSide(*leaf);  // deque: earlier addresses stay valid
    slots.is_new[s] = 1;
    slots.leaf[s] = leaf;
  }
  return slots;
}

// The update phases visit leaves in slot order, each leaf's data cold (a scan touches
// thousands of leaves, megabytes apart). Prefetching the side block a few leaves ahead and
// its voxels and moments one step later hides most of the memory latency.
constexpr std::size_t kPrefetchSide = 4, kPrefetchData = 2;
inline void prefetchLeaf(const LeafSlots& slots, std::size_t s, std::size_t end) {
  if (s + kPrefetchSide < end && slots.side[s + kPrefetchSide]) {
    __builtin_prefetch(slots.side[s + kPrefetchSide]);
    __builtin_prefetch(reinterpret_cast<const std::byte*>(slots.leaf[s + kPrefetchSide]) + 64);
  }
  if (s + kPrefetchData < end && slots.side[s + kPrefetchData]) {
    const LeafSide& side = *slots.side[s + kPrefetchData];
    const std::byte* p = side.voxels.data();
    for (std::size_t b = 0; b < side.voxels.heapBytes(); b += 64) __builtin_prefetch(p + b);
    const auto* m = reinterpret_cast<const std::byte*>(side.moments.data());
    const std::size_t m_bytes = side.moments.size() * sizeof(VoxelMoments);
    for (std::size_t b = 0; b < m_bytes; b += 64) __builtin_prefetch(m + b);
  }
}

ChangedBlocks finishLeaves(TsdfVolume::Impl& impl, const LeafSlots& slots) {
  ChangedBlocks changed;
  std::vector<openvdb::Coord> remove;
  for (std::size_t s = 0; s < slots.leaf.size(); ++s) {
    VoxelLeaf* leaf = slots.leaf[s];
    if (!leaf) continue;
    const bool empty = leaf->isEmpty();
    if (empty) remove.push_back(leaf->origin());
    // A new leaf that stayed empty never existed for anyone: not a change.
    if (slots.changed[s] && !(empty && slots.is_new[s]))
      changed.push_back(toBlockIndex(leaf->origin()));
  }
  for (const auto& origin : remove) impl.removeLeaf(origin);
  std::sort(changed.begin(), changed.end());
  return changed;
}

// ---------------------------------------------------------------------------------------------
// Ray walk (PointIntegrationOptions::Kernel::kRayWalk): rays in input order, each ray's band
// once across the leaves it crosses, written straight into those leaves' dense copies.
//
// Per (ray, leaf) it updates exactly the voxels sliceBand updates, with the same values: the
// same leaf frame (ol = o - lo), the same slices of the band inside the leaf along the
// dominant axis, the same 2 x 2 window around the ray's crossing of each slice's centre plane,
// the same per-voxel operations lane for lane, the same leaves (the per-leaf kernel's binning,
// done here per ray). Only the window corners, floor(ol_b + u_b ts - 0.5 - R) + 1, are
// computed eight slices at a time and may round differently (fused or not); when one of them
// is within kWindowMargin of an integer the (ray, leaf) goes to sliceBand itself. Each voxel
// sees the rays in input order, as in the per-leaf kernel, so the volumes agree bit for bit.
//
// Why it is faster: sliceBand spends ~60 cycles per slice, most of it waiting on the branches
// per slice and per lane (the lanes' tests, then the update of the 0-4 passing lanes), which
// serialise the slices. Here the slices' tests, weights and drop-off run branch-free, two
// slices per eight-lane step, the passing lanes are left-packed into a buffer, and the
// updates follow in a tight loop.

constexpr float kWindowMargin = 1.0f / 4096;  // voxels

// Voxel candidates of one (ray, leaf): sdf (m), weight, leaf offset.
struct WalkBuffer {
  std::vector<float> sdf, w;
  std::vector<std::int32_t> offset;
  void reserve(std::size_t n) {
    if (sdf.size() >= n + 8) return;
    sdf.resize(n + 8);
    w.resize(n + 8);
    offset.resize(n + 8);
  }
};
WalkBuffer& walkBuffer() {
  thread_local WalkBuffer buffer;
  return buffer;
}

#if defined(__AVX2__)
// Left-packing permutations of eight lanes by their mask.
struct PackTable8 {
  alignas(32) std::int32_t perm[256][8];
  constexpr PackTable8() : perm{} {
    for (int m = 0; m < 256; ++m) {
      int n = 0;
      for (int q = 0; q < 8; ++q)
        if (m & (1 << q)) perm[m][n++] = q;
    }
  }
};
constexpr PackTable8 kPackTable8;

inline __m256 pairOf(const float* v, int s) {
  return _mm256_setr_m128(_mm_set1_ps(v[s]), _mm_set1_ps(v[s + 1]));
}
inline __m256i pairOf(const std::int32_t* v, int s) {
  return _mm256_setr_m128i(_mm_set1_epi32(v[s]), _mm_set1_epi32(v[s + 1]));
}

// The voxels sliceBandAxis<a> would update in the leaf with frame ol = o - lo, with the sdf and
// the weight it would pass to LeafWriter::update (those below kMinUpdateWeight dropped), into
// `out`. Returns their number, or -1 when a window corner is ambiguous.
template <int a>
int collectBandAxis(const PointRay& ray, const Eigen::Vector3f& ol, const BandParams& p,
                    WalkBuffer& out) {
  constexpr int b = a == 0 ? 1 : 0, c = a == 2 ? 1 : 2;
  constexpr int kStride[3] = {kLeafDim * kLeafDim, kLeafDim, 1};
  const Eigen::Vector3f& u = ray.u;
  const float ua = std::abs(u[a]);
  const float r = ray.r;
  const auto [i0, i1] = bandSlices<a>(ray, ol, p);
  if (i1 < i0) return 0;
  out.reserve(8 * kLeafDim);
  float* sdf_out = out.sdf.data();
  float* w_out = out.w.data();
  std::int32_t* offset_out = out.offset.data();
  const float R = p.rho / ua;
  // Per slice, the eight of the leaf at once.
  const __m256 ol_a = _mm256_set1_ps(ol[a]), ol_b = _mm256_set1_ps(ol[b]),
               ol_c = _mm256_set1_ps(ol[c]);
  const __m256 u_a = _mm256_set1_ps(u[a]), u_b = _mm256_set1_ps(u[b]), u_c = _mm256_set1_ps(u[c]);
  const __m256 half = _mm256_set1_ps(0.5f), R_v = _mm256_set1_ps(R);
  const __m256 margin = _mm256_set1_ps(kWindowMargin),
               one_minus_margin = _mm256_set1_ps(1.0f - kWindowMargin);
  const __m256i one_i = _mm256_set1_epi32(1);
  const __m256i i_v = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256 valid =
      _mm256_castsi256_ps(_mm256_and_si256(_mm256_cmpgt_epi32(i_v, _mm256_set1_epi32(i0 - 1)),
                                           _mm256_cmpgt_epi32(_mm256_set1_epi32(i1 + 1), i_v)));
  const __m256 rel_a = _mm256_sub_ps(_mm256_add_ps(_mm256_cvtepi32_ps(i_v), half), ol_a);
  const __m256 ts = _mm256_mul_ps(rel_a, _mm256_set1_ps(ray.inv_u[a]));
  const __m256 xb = _mm256_sub_ps(_mm256_sub_ps(_mm256_fmadd_ps(u_b, ts, ol_b), half), R_v);
  const __m256 xc = _mm256_sub_ps(_mm256_sub_ps(_mm256_fmadd_ps(u_c, ts, ol_c), half), R_v);
  const __m256 fb = _mm256_floor_ps(xb), fc = _mm256_floor_ps(xc);
  const __m256 frac_b = _mm256_sub_ps(xb, fb), frac_c = _mm256_sub_ps(xc, fc);
  __m256 amb = _mm256_or_ps(_mm256_cmp_ps(frac_b, margin, _CMP_LT_OQ),
                            _mm256_cmp_ps(frac_b, one_minus_margin, _CMP_GT_OQ));
  amb = _mm256_or_ps(amb, _mm256_cmp_ps(frac_c, margin, _CMP_LT_OQ));
  amb = _mm256_or_ps(amb, _mm256_cmp_ps(frac_c, one_minus_margin, _CMP_GT_OQ));
  if (_mm256_movemask_ps(_mm256_and_ps(amb, valid))) return -1;
  const __m256i j0 = _mm256_add_epi32(_mm256_cvttps_epi32(fb), one_i);
  const __m256i k0 = _mm256_add_epi32(_mm256_cvttps_epi32(fc), one_i);
  // Nine entries: the last pair of an odd count reads one past slice 7 (its lanes are off).
  alignas(32) float rb0[9], rc0[9], rel_u[9], rel_sq[9];
  alignas(32) std::int32_t j0s[9], k0s[9], base[9];
  _mm256_store_ps(rb0, _mm256_sub_ps(_mm256_cvtepi32_ps(j0), ol_b));
  _mm256_store_ps(rc0, _mm256_sub_ps(_mm256_cvtepi32_ps(k0), ol_c));
  _mm256_store_ps(rel_u, _mm256_mul_ps(rel_a, u_a));
  _mm256_store_ps(rel_sq, _mm256_mul_ps(rel_a, rel_a));
  _mm256_store_si256(reinterpret_cast<__m256i*>(j0s), j0);
  _mm256_store_si256(reinterpret_cast<__m256i*>(k0s), k0);
  _mm256_store_si256(
      reinterpret_cast<__m256i*>(base),
      _mm256_add_epi32(_mm256_mullo_epi32(i_v, _mm256_set1_epi32(kStride[a])),
                       _mm256_add_epi32(_mm256_mullo_epi32(j0, _mm256_set1_epi32(kStride[b])),
                                        _mm256_mullo_epi32(k0, _mm256_set1_epi32(kStride[c])))));
  rb0[8] = rb0[7], rc0[8] = rc0[7], rel_u[8] = rel_u[7], rel_sq[8] = rel_sq[7];
  j0s[8] = j0s[7], k0s[8] = k0s[7], base[8] = base[7];
  // Per lane: the window of slice s in lanes 0-3, of slice s + 1 in lanes 4-7.
  const __m256 lane_b = _mm256_setr_ps(0.5f, 1.5f, 0.5f, 1.5f, 0.5f, 1.5f, 0.5f, 1.5f);
  const __m256 lane_c = _mm256_setr_ps(0.5f, 0.5f, 1.5f, 1.5f, 0.5f, 0.5f, 1.5f, 1.5f);
  const __m256i lane_j = _mm256_setr_epi32(0, 1, 0, 1, 0, 1, 0, 1);
  const __m256i lane_k = _mm256_setr_epi32(0, 0, 1, 1, 0, 0, 1, 1);
  const __m256i lane_offset =
      _mm256_add_epi32(_mm256_mullo_epi32(lane_j, _mm256_set1_epi32(kStride[b])),
                       _mm256_mullo_epi32(lane_k, _mm256_set1_epi32(kStride[c])));
  const __m256i lane_slice = _mm256_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1);
  const __m256i minus_one = _mm256_set1_epi32(-1), dim = _mm256_set1_epi32(kLeafDim);
  const __m256 r_v = _mm256_set1_ps(r), vs_v = _mm256_set1_ps(p.vs);
  const __m256 trunc = _mm256_set1_ps(p.trunc_m), neg_trunc = _mm256_set1_ps(-p.trunc_m);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  const __m256 inv_k = _mm256_set1_ps(p.inv_kernel_sq);
  const __m256 base_w = _mm256_set1_ps(ray.w);
  const __m256 neg_start = _mm256_set1_ps(-p.drop_start_m);
  const __m256 denominator = _mm256_set1_ps(p.trunc_m - p.drop_start_m);  // as dropOff
  const __m256 min_w = _mm256_set1_ps(LeafWriter::kMinUpdateWeight);
  const __m256 drop = p.drop_off ? _mm256_castsi256_ps(_mm256_set1_epi32(-1)) : zero;
  int n = 0;
  for (int s = i0; s <= i1; s += 2) {
    // The lanes inside the leaf (sliceBandAxis' `inside`), of slices up to i1.
    const __m256i jl = _mm256_add_epi32(pairOf(j0s, s), lane_j);
    const __m256i kl = _mm256_add_epi32(pairOf(k0s, s), lane_k);
    __m256i in = _mm256_and_si256(_mm256_cmpgt_epi32(jl, minus_one), _mm256_cmpgt_epi32(dim, jl));
    in = _mm256_and_si256(in, _mm256_cmpgt_epi32(kl, minus_one));
    in = _mm256_and_si256(in, _mm256_cmpgt_epi32(dim, kl));
    in = _mm256_and_si256(in, _mm256_cmpgt_epi32(_mm256_set1_epi32(i1 - s + 1), lane_slice));
    const __m256 rb = _mm256_add_ps(pairOf(rb0, s), lane_b);
    const __m256 rc = _mm256_add_ps(pairOf(rc0, s), lane_c);
    const __m256 t_c = _mm256_fmadd_ps(rc, u_c, _mm256_fmadd_ps(rb, u_b, pairOf(rel_u, s)));
    const __m256 n2 = _mm256_fmadd_ps(rc, rc, _mm256_fmadd_ps(rb, rb, pairOf(rel_sq, s)));
    const __m256 lateral_sq = _mm256_max_ps(zero, _mm256_fnmadd_ps(t_c, t_c, n2));
    const __m256 kernel = _mm256_fnmadd_ps(lateral_sq, inv_k, one);
    const __m256 sv = _mm256_mul_ps(_mm256_sub_ps(r_v, t_c), vs_v);
    __m256 ok = _mm256_and_ps(_mm256_castsi256_ps(in), _mm256_cmp_ps(kernel, zero, _CMP_GT_OQ));
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(sv, neg_trunc, _CMP_GE_OQ));
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(sv, trunc, _CMP_LE_OQ));
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(t_c, zero, _CMP_GE_OQ));
    // sliceBandAxis' per-lane tail: sdf_m = min(s, trunc), w = kernel * dropOff.
    const __m256 sdf_m = _mm256_min_ps(sv, trunc);
    const __m256 fall =
        _mm256_max_ps(_mm256_div_ps(_mm256_add_ps(trunc, sdf_m), denominator), zero);
    const __m256 behind = _mm256_and_ps(drop, _mm256_cmp_ps(sdf_m, neg_start, _CMP_LT_OQ));
    const __m256 w =
        _mm256_mul_ps(kernel, _mm256_blendv_ps(base_w, _mm256_mul_ps(base_w, fall), behind));
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(w, min_w, _CMP_GE_OQ));
    const auto mask = static_cast<unsigned>(_mm256_movemask_ps(ok));
    const __m256i perm =
        _mm256_load_si256(reinterpret_cast<const __m256i*>(kPackTable8.perm[mask]));
    const __m256i offset = _mm256_add_epi32(pairOf(base, s), lane_offset);
    _mm256_storeu_ps(sdf_out + n, _mm256_permutevar8x32_ps(sdf_m, perm));
    _mm256_storeu_ps(w_out + n, _mm256_permutevar8x32_ps(w, perm));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(offset_out + n),
                        _mm256_permutevar8x32_epi32(offset, perm));
    n += std::popcount(mask);
  }
  return n;
}
#endif

// One ray in one leaf: collectBandAxis and the updates, or sliceBand itself (ambiguous
// window corners, or no AVX2).
inline void walkLeaf(const PointRay& ray, const Eigen::Vector3f& lo, const BandParams& p,
                     LeafWriter& writer, WalkBuffer& buffer) {
#if defined(__AVX2__)
  const Eigen::Vector3f ol = p.o - lo;  // as sliceBand
  const Eigen::Vector3f au = ray.u.cwiseAbs();
  const int count = au.x() >= au.y() && au.x() >= au.z() ? collectBandAxis<0>(ray, ol, p, buffer)
                    : au.y() >= au.z()                   ? collectBandAxis<1>(ray, ol, p, buffer)
                                                         : collectBandAxis<2>(ray, ol, p, buffer);
  if (count >= 0) {
    for (int q = 0; q < count; ++q) {
      const auto k = static_cast<std::size_t>(q);
      writer.update(static_cast<std::uint32_t>(buffer.offset[k]), buffer.sdf[k], buffer.w[k]);
    }
    return;
  }
#else
  (void)buffer;
#endif
  sliceBand(ray, lo, p, writer);
}

// The leaves one ray-walk call writes: a slot per leaf touched (its tree leaf, created on
// first touch unless de-integrating, the LeafSlots entries finishLeaves needs, and the leaf's
// moment samples in ray order), and at most kLive live LeafWriters, each with its own dense
// copy. When a ray needs another leaf and all are live, the next one in round-robin order
// (the oldest, skipping those the current ray opened) is committed (its voxels written back)
// and its dense copy reused: a laser line sweeps across its leaves, so the few under the
// current rays stay live, and the dense copies stay few and warm whatever the number of
// points. A committed leaf that a later ray touches is loaded again; commit and load
// are exact and every voxel still sees the rays in input order, so the order in which leaves
// are committed changes nothing. The moment samples are applied per leaf at the end (as the
// per-leaf kernel applies them after its voxel updates). A direct-mapped cache of leaf
// coordinates -> live writer sits in front of the slot table. Serial (the only writer of the
// tree); finish() applies the moments in parallel, each task owning its leaves.
class RayWalkLeaves {
 public:
  struct Live {
    std::optional<LeafWriter> writer;
    std::uint32_t slot = 0;
    int lx = 0, ly = 0, lz = 0;
    std::size_t ray = 0;  // the last ray that opened it
  };
  static constexpr std::size_t kLive = 32;  // 160 KiB of dense copies

  RayWalkLeaves(TsdfVolume::Impl& impl, const PointIntegrationOptions& options, float max_weight,
                bool track_moments)
      : impl_(impl),
        acc_(impl.tree()),
        options_(options),
        max_weight_(max_weight),
        background_(impl.background()),
        track_moments_(track_moments),
        pool_(pool()) {
    for (Entry& e : cache_) e = {std::numeric_limits<int>::min(), 0, 0, nullptr, 0, -1};
    for (std::vector<MomentSample>& m : pool_.moments) m.clear();
  }

  struct Opened {
    LeafWriter* writer;  // nullptr when the leaf does not exist and is not to be created
    std::uint32_t slot;
  };
  // Starts the next ray: the leaves it opens stay live until the next beginRay (as long as it
  // opens fewer than kLive).
  void beginRay() { ++ray_; }

  // The live writer and the slot of leaf (lx, ly, lz) (leaf coordinates = voxel index >> 3).
  [[gnu::always_inline]] Opened open(int lx, int ly, int lz) {
    Entry& e = cache_[cacheIndex(lx, ly, lz)];
    if (e.lx == lx && e.ly == ly && e.lz == lz) {
      if (e.live >= 0) live_[static_cast<std::size_t>(e.live)].ray = ray_;
      return {e.writer, e.slot};
    }
    return miss(e, lx, ly, lz);
  }

  // Records the moment sample of a ray's surface point in the leaf of slot s.
  void addMoment(std::uint32_t s, const MomentSample& sample) {
    if (!slots_.leaf[s]) return;
    if (moments_of_slot_[s] < 0) {
      moments_of_slot_[s] = static_cast<std::int32_t>(used_moments_++);
      if (pool_.moments.size() < used_moments_) pool_.moments.emplace_back();
    }
    pool_.moments[static_cast<std::size_t>(moments_of_slot_[s])].push_back(sample);
  }

  // Commits the live leaves, applies the moments, removes the leaves left without observed
  // voxels; the changed blocks.
  ChangedBlocks finish() {
    for (std::size_t q = 0; q < kLive; ++q) close(q);
    if (track_moments_) {
      parallelFor(slots_.leaf.size(), 16, [&](std::size_t range_begin, std::size_t range_end) {
        for (std::size_t s = range_begin; s != range_end; ++s) {
          const std::int32_t m = moments_of_slot_[s];
          if (m < 0) continue;
          LeafWriter writer(*slots_.leaf[s], *slots_.side[s], options_.view_id,
                            options_.deintegrate, max_weight_, background_);
          writer.addMoments(pool_.moments[static_cast<std::size_t>(m)]);
          if (writer.changed()) slots_.changed[s] = 1;
        }
      });
    }
    return finishLeaves(impl_, slots_);
  }

 private:
  struct Entry {
    int lx, ly, lz;
    LeafWriter* writer;
    std::uint32_t slot;
    std::int32_t live;  // index into live_, or -1
  };
  struct Pool {
    std::array<DenseLeaf, kLive> dense;
    std::deque<std::vector<MomentSample>> moments;
  };
  // Dense copies and moment batches, kept per thread across calls (no first-touch faults).
  static Pool& pool() {
    thread_local std::unique_ptr<Pool> p = std::make_unique<Pool>();
    return *p;
  }
  static std::size_t cacheIndex(int lx, int ly, int lz) {
    return static_cast<std::size_t>((lx & 3) | (ly & 3) << 2 | (lz & 3) << 4);
  }

  std::uint32_t slotOf(int lx, int ly, int lz) {
    const std::uint32_t s = table_.insert(blockKey(lx, ly, lz));
    if (s < slots_.leaf.size()) return s;
    const openvdb::Coord origin(lx * kLeafDim, ly * kLeafDim, lz * kLeafDim);
    VoxelLeaf* leaf = acc_.probeLeaf(origin);
    LeafSide* side = leaf ? &impl_.side(*leaf) : nullptr;
    std::uint8_t is_new = 0;
    if (!leaf && !options_.deintegrate) {
      leaf = acc_.touchLeaf(origin);
      side = &impl_.attachSide(*leaf);  // deque: earlier addresses stay valid
      is_new = 1;
    }
    slots_.leaf.push_back(leaf);
    slots_.side.push_back(side);
    slots_.is_new.push_back(is_new);
    slots_.changed.push_back(0);
    live_of_slot_.push_back(-1);
    moments_of_slot_.push_back(-1);
    return s;
  }

  // Commits live writer q and forgets it.
  void close(std::size_t q) {
    Live& l = live_[q];
    if (!l.writer) return;
    l.writer->commit();
    if (l.writer->changed()) slots_.changed[l.slot] = 1;
    l.writer.reset();
    live_of_slot_[l.slot] = -1;
    Entry& e = cache_[cacheIndex(l.lx, l.ly, l.lz)];
    if (e.lx == l.lx && e.ly == l.ly && e.lz == l.lz) e.lx = std::numeric_limits<int>::min();
  }

  [[gnu::noinline]] Opened miss(Entry& e, int lx, int ly, int lz) {
    const std::uint32_t s = slotOf(lx, ly, lz);
    LeafWriter* writer = nullptr;
    std::int32_t live = live_of_slot_[s];
    if (live >= 0) {
      Live& l = live_[static_cast<std::size_t>(live)];
      l.ray = ray_;
      writer = &*l.writer;
    } else if (slots_.leaf[s]) {
      // Round robin over the live writers, skipping those the current ray opened (their
      // writers are in use); a ray opening more than kLive leaves uses each at once.
      std::size_t q = next_live_;
      for (std::size_t tries = 0; tries < kLive && live_[q].writer && live_[q].ray == ray_; ++tries)
        q = (q + 1) % kLive;
      next_live_ = (q + 1) % kLive;
      close(q);
      Live& l = live_[q];
      l.writer.emplace(*slots_.leaf[s], *slots_.side[s], options_.view_id, options_.deintegrate,
                       max_weight_, background_, pool_.dense[q]);
      l.slot = s;
      l.lx = lx;
      l.ly = ly;
      l.lz = lz;
      l.ray = ray_;
      live = static_cast<std::int32_t>(q);
      live_of_slot_[s] = live;
      writer = &*l.writer;
    }
    e = {lx, ly, lz, writer, s, live};
    return {writer, s};
  }

  TsdfVolume::Impl& impl_;
  openvdb::tree::ValueAccessor<VoxelTree> acc_;
  const PointIntegrationOptions& options_;
  float max_weight_;
  float background_;
  bool track_moments_;
  Pool& pool_;
  BlockTable table_;
  LeafSlots slots_;
  std::vector<std::int32_t> live_of_slot_;     // index into live_, or -1
  std::vector<std::int32_t> moments_of_slot_;  // index into pool_.moments, or -1
  std::size_t used_moments_ = 0;
  std::array<Live, kLive> live_;
  std::size_t next_live_ = 0;
  std::size_t ray_ = 0;
  std::array<Entry, 64> cache_;
};

// Deterministic chunking: work is cut into fixed-size chunks whatever the thread count, and
// chunk outputs are merged in chunk order.
constexpr std::size_t kChunk = 2048;

// Binning of work items (rays, pixels) into the leaves they touch, done per fixed-size chunk
// of the input so that it runs in parallel and the result does not depend on the thread
// count: each chunk keeps its own leaf table and a counting-sorted item list, and the merge
// into the global table only visits each (chunk, leaf) pair once.
class ChunkBins {
 public:
  // Records that `item` touches the leaf `key`.
  void add(std::uint64_t key, std::uint32_t item) { entries_.push_back({slotOf(key), item}); }
  // Records the leaf without an item (a candidate leaf).
  void touch(std::uint64_t key) { (void)slotOf(key); }

  // Counting sort of the entries by local slot (stable: items keep their input order).
  void finish() {
    begin_.assign(table_.size() + 1, 0);
    for (const auto& e : entries_) ++begin_[e.slot + 1];
    for (std::size_t j = 0; j < table_.size(); ++j) begin_[j + 1] += begin_[j];
    items_.resize(entries_.size());
    std::vector<std::uint32_t> fill(begin_.begin(), begin_.end() - 1);
    for (const auto& e : entries_) items_[fill[e.slot]++] = e.item;
    entries_.clear();
    entries_.shrink_to_fit();
  }

  const BlockTable& table() const { return table_; }
  std::uint32_t count(std::size_t j) const { return begin_[j + 1] - begin_[j]; }
  const std::uint32_t* items(std::size_t j) const { return items_.data() + begin_[j]; }

 private:
  struct Entry {
    std::uint32_t slot;
    std::uint32_t item;
  };
  std::uint32_t slotOf(std::uint64_t key) {
    if (key != last_key_) {
      last_slot_ = table_.insert(key);
      last_key_ = key;
    }
    return last_slot_;
  }

  BlockTable table_;
  std::vector<Entry> entries_;
  std::vector<std::uint32_t> begin_;
  std::vector<std::uint32_t> items_;
  std::uint64_t last_key_ = ~0ULL;
  std::uint32_t last_slot_ = 0;
};

// Merges the chunks (in chunk order) into one leaf table with CSR item lists.
void mergeBins(std::vector<ChunkBins>& chunks, BlockTable& table, std::vector<std::uint32_t>& begin,
               std::vector<std::uint32_t>& items) {
  parallelForEach(chunks.size(), [&](std::size_t c) { chunks[c].finish(); });
  std::vector<std::vector<std::uint32_t>> global_of(chunks.size());
  std::vector<std::uint32_t> counts;
  for (std::size_t c = 0; c < chunks.size(); ++c) {
    const BlockTable& local = chunks[c].table();
    global_of[c].resize(local.size());
    for (std::size_t j = 0; j < local.size(); ++j) {
      const std::uint32_t g = table.insert(local.key(j));
      if (g >= counts.size()) counts.resize(g + 1, 0);
      counts[g] += chunks[c].count(j);
      global_of[c][j] = g;
    }
  }
  begin.assign(counts.size() + 1, 0);
  for (std::size_t g = 0; g < counts.size(); ++g) begin[g + 1] = begin[g] + counts[g];
  // Where each (chunk, local slot) list goes: chunks fill a leaf's list in chunk order.
  std::vector<std::vector<std::uint32_t>> pos(chunks.size());
  std::vector<std::uint32_t> cursor(begin.begin(), begin.end() - 1);
  for (std::size_t c = 0; c < chunks.size(); ++c) {
    pos[c].resize(global_of[c].size());
    for (std::size_t j = 0; j < global_of[c].size(); ++j) {
      pos[c][j] = cursor[global_of[c][j]];
      cursor[global_of[c][j]] += chunks[c].count(j);
    }
  }
  items.resize(begin.back());
  parallelForEach(chunks.size(), [&](std::size_t c) {
    for (std::size_t j = 0; j < pos[c].size(); ++j)
      std::copy_n(chunks[c].items(j), chunks[c].count(j), items.begin() + pos[c][j]);
  });
}

}  // namespace

Status WeightModel::validate() const {
  if (!(constant_weight > 0) || !std::isfinite(constant_weight))
    return Status::invalidArgument("weights.constant_weight", "must be positive and finite");
  if (kind == Kind::kStereoNoise) {
    if (!(focal_px > 0) || !std::isfinite(focal_px))
      return Status::invalidArgument("weights.focal_px", "must be positive");
    if (!(baseline_m > 0) || !std::isfinite(baseline_m))
      return Status::invalidArgument("weights.baseline_m", "must be positive");
    if (!(sigma_disparity_px > 0) || !std::isfinite(sigma_disparity_px))
      return Status::invalidArgument("weights.sigma_disparity_px", "must be positive");
    if (!(sigma_ref_m > 0) || !std::isfinite(sigma_ref_m))
      return Status::invalidArgument("weights.sigma_ref_m", "must be positive");
  }
  if (!std::isfinite(drop_off_start_m))
    return Status::invalidArgument("weights.drop_off_start_m", "must be finite");
  return Status::ok();
}

namespace {

// PointIntegrationOptions::Kernel::kAuto's choice (and the explicit ones).
bool useRayWalk(PointIntegrationOptions::Kernel kernel, std::size_t n_points) {
  using Kernel = PointIntegrationOptions::Kernel;
  if (kernel != Kernel::kAuto) return kernel == Kernel::kRayWalk;
  if (n_points > PointIntegrationOptions::kRayWalkMaxAutoPoints) return false;
#if defined(ADIT_TSAN)
  return false;  // parallelFor runs on plain threads
#else
  return std::min<std::size_t>(
             tbb::global_control::active_value(tbb::global_control::max_allowed_parallelism),
             static_cast<std::size_t>(std::max(1, tbb::this_task_arena::max_concurrency()))) <= 1;
#endif
}

// Weight of a measurement at depth z (m) before drop-off.
inline float modelWeight(const WeightModel& m, float z_m) {
  if (m.kind == WeightModel::Kind::kConstant) return m.constant_weight;
  // sigma_z = z^2 sigma_d / (f b)  (stereo depth noise; 002 Sect. III, 001 Z = f b / d)
  const double sigma_z =
      static_cast<double>(z_m) * z_m * m.sigma_disparity_px / (m.focal_px * m.baseline_m);
  const double r = m.sigma_ref_m / std::max(sigma_z, 1e-9);
  return static_cast<float>(m.constant_weight * r * r);
}

}  // namespace

// =============================================================================================
// Points / laser lines: ray-cast over the truncation band.

StatusOr<ChangedBlocks> integratePoints(TsdfVolume& volume, const Eigen::Isometry3d& T_W_S,
                                        const Eigen::Vector3d& origin_S,
                                        std::span<const Eigen::Vector3f> points_S,
                                        const PointIntegrationOptions& options) {
  if (Status s = validateRigidTransform(T_W_S, "T_W_S"); !s) return s;
  if (!origin_S.allFinite())
    return Status::invalidArgument("origin_S", "contains NaN or infinite values");
  if (Status s = options.weights.validate(); !s) return s;
  if (!options.sigma_m.empty() && options.sigma_m.size() != points_S.size())
    return Status::invalidArgument("sigma_m", "must be empty or have one value per point");
  if (points_S.size() >= (1ULL << 31))
    return Status::invalidArgument("points_S", "too many points in one call");
  if (!(options.lateral_kernel_voxels >= 0.1 && options.lateral_kernel_voxels <= 4.0))
    return Status::invalidArgument("lateral_kernel_voxels", "must be in [0.1, 4] voxels");

  TsdfVolume::Impl& impl = volume.impl();
  const auto& cfg = volume.config();
  const double vs = cfg.voxel_size_m;
  const float trunc_m = static_cast<float>(cfg.truncation_m);
  const float trunc_v = static_cast<float>(cfg.truncation_m / vs);
  const float drop_start_m = static_cast<float>(
      options.weights.drop_off_start_m >= 0 ? options.weights.drop_off_start_m : vs);
  const float leaf_size = static_cast<float>(kLeafDim);
  const bool carve = options.space_carving && !options.deintegrate;

  // Grid-space transform: g = (T_W_S p_S) / vs + 0.5.
  const Eigen::Matrix3f A = (T_W_S.linear() / vs).cast<float>();
  const Eigen::Vector3f b =
      (T_W_S.translation() / vs).cast<float>() + Eigen::Vector3f::Constant(0.5f);
  const Eigen::Vector3f o_g =
      ((T_W_S * origin_S) / vs).cast<float>() + Eigen::Vector3f::Constant(0.5f);
  const std::size_t n = points_S.size();
  const double sigma_ref = options.weights.sigma_ref_m;
  const bool moments = cfg.track_moments;
  const float vs_f = static_cast<float>(vs);
  const float inv_kernel_sq =
      static_cast<float>(1.0 / (options.lateral_kernel_voxels * options.lateral_kernel_voxels));
  BandParams band;
  band.o = o_g;
  band.trunc_v = trunc_v;
  band.trunc_m = trunc_m;
  band.vs = vs_f;
  band.rho = static_cast<float>(options.lateral_kernel_voxels);
  band.inv_kernel_sq = inv_kernel_sq;
  band.drop_start_m = drop_start_m;
  band.drop_off = options.weights.drop_off;

  // Ray k in grid space: its direction, range and weight; false (and r = 0) for an unusable
  // point.
  auto setupRay = [&](std::size_t k, PointRay& ray) {
    ray.r = 0;
    if (!points_S[k].allFinite()) return false;
    const Eigen::Vector3f v = A * points_S[k] + b - o_g;
    const float r = v.norm();
    if (!(r >= 1.0f)) return false;
    float w = modelWeight(options.weights, static_cast<float>(r * vs));
    if (!options.sigma_m.empty()) {
      const double sigma = options.sigma_m[k];
      if (!(sigma > 0) || !std::isfinite(sigma)) return false;
      w *= static_cast<float>((sigma_ref / sigma) * (sigma_ref / sigma));
    }
    ray.u = v / r;
    ray.inv_u = ray.u.cwiseInverse();  // +-inf for axis-parallel rays, handled below
    ray.r = r;
    ray.w = w;
    return true;
  };

  // The slice kernels (sliceBand, collectBandAxis) cover the default point path; carving and
  // wider kernels walk the voxels per leaf.
  const bool slices = !carve && options.lateral_kernel_voxels <= 0.5;
  if (slices && useRayWalk(options.kernel, n)) {
    RayWalkLeaves leaves(impl, options, cfg.max_weight, moments);
    WalkBuffer& buffer = walkBuffer();
    for (std::size_t k = 0; k < n; ++k) {
      PointRay ray;
      if (!setupRay(k, ray)) continue;
      leaves.beginRay();
      // The surface point's voxel, as addMomentSample finds it.
      const Eigen::Vector3f p_g = o_g + ray.u * ray.r;
      const Eigen::Vector3i vox = p_g.array().floor().cast<int>();
      const Eigen::Vector3i vox_leaf(vox.x() >> 3, vox.y() >> 3, vox.z() >> 3);
      std::int64_t moment_slot = -1;  // set when the ray is binned to the point's leaf
      // The leaves the per-leaf kernel bins the ray into (phase 1 below, same arithmetic).
      auto leaf = [&](int x, int y, int z) {
        const RayWalkLeaves::Opened opened = leaves.open(x, y, z);
        if (x == vox_leaf.x() && y == vox_leaf.y() && z == vox_leaf.z()) moment_slot = opened.slot;
        if (!opened.writer) return;
        walkLeaf(ray,
                 Eigen::Vector3f(static_cast<float>(x * kLeafDim), static_cast<float>(y * kLeafDim),
                                 static_cast<float>(z * kLeafDim)),
                 band, *opened.writer, buffer);
      };
      const float t_band = std::max(0.0f, ray.r - trunc_v);
      const Eigen::Vector3f start = o_g + ray.u * t_band;
      const Eigen::Vector3f end = o_g + ray.u * (ray.r + trunc_v);
      const int x0 = floorToInt8(start.x()), y0 = floorToInt8(start.y()),
                z0 = floorToInt8(start.z());
      if (x0 == floorToInt8(end.x()) && y0 == floorToInt8(end.y()) && z0 == floorToInt8(end.z()))
        leaf(x0, y0, z0);
      else
        traverseCells(
            start, ray.u, ray.r + trunc_v - t_band, leaf_size,
            [&](const Eigen::Vector3i& cell, float, float) { leaf(cell.x(), cell.y(), cell.z()); });
      if (moments && moment_slot >= 0) {
        const Eigen::Vector3f d_m =
            (p_g - vox.cast<float>() - Eigen::Vector3f::Constant(0.5f)) * vs_f;
        const Eigen::Vector3i lv = vox - vox_leaf * kLeafDim;
        leaves.addMoment(
            static_cast<std::uint32_t>(moment_slot),
            {static_cast<std::uint16_t>(leafOffset(lv.x(), lv.y(), lv.z())), d_m, ray.w});
      }
    }
    return leaves.finish();
  }

  // Phase 1: every ray once (r = 0 marks an unusable point), binned into the leaves its band
  // (and carving span) crosses.
  std::vector<PointRay>& rays = impl.ray_scratch;
  rays.resize(n);
  const std::size_t n_chunks = (n + kChunk - 1) / kChunk;
  std::vector<ChunkBins> bins(n_chunks);
  const VoxelTree& tree = impl.tree();
  parallelForEach(n_chunks, [&](std::size_t c) {
    ChunkBins& out = bins[c];
    openvdb::tree::ValueAccessor<const VoxelTree> acc(tree);
    const std::size_t end = std::min(n, (c + 1) * kChunk);
    for (std::size_t k = c * kChunk; k < end; ++k) {
      PointRay& ray = rays[k];
      if (!setupRay(k, ray)) continue;
      const float r = ray.r;
      const float t_band = std::max(0.0f, r - trunc_v);
      const float t_start = carve ? 0.0f : t_band;
      const Eigen::Vector3f start = o_g + ray.u * t_start;
      if (!carve) {
        // Most bands (6 voxels at the default truncation) lie in one leaf: then the leaf of
        // both ends is the only one, without a cell walk.
        const Eigen::Vector3f end = o_g + ray.u * (r + trunc_v);
        const int x0 = floorToInt8(start.x()), y0 = floorToInt8(start.y()),
                  z0 = floorToInt8(start.z());
        if (x0 == floorToInt8(end.x()) && y0 == floorToInt8(end.y()) &&
            z0 == floorToInt8(end.z())) {
          out.add(blockKey(x0, y0, z0), static_cast<std::uint32_t>(k));
          continue;
        }
      }
      traverseCells(start, ray.u, r + trunc_v - t_start, leaf_size,
                    [&](const Eigen::Vector3i& cell, float, float t_exit) {
                      const std::uint64_t key = blockKey(cell.x(), cell.y(), cell.z());
                      // Carving alone never allocates: leaves wholly in front of the band must
                      // exist.
                      if (carve && t_start + t_exit < t_band) {
                        const openvdb::Coord origin(cell.x() * kLeafDim, cell.y() * kLeafDim,
                                                    cell.z() * kLeafDim);
                        if (!acc.probeConstLeaf(origin)) return;
                      }
                      out.add(key, static_cast<std::uint32_t>(k));
                    });
    }
  });

  // Phase 2: leaf table, per-leaf ray lists (input order), leaf allocation.
  BlockTable table;
  std::vector<std::uint32_t> begin, items;
  mergeBins(bins, table, begin, items);
  bins.clear();
  LeafSlots slots = allocateLeaves(impl, table, /*create=*/!options.deintegrate);

  // Phase 3: each task owns one leaf and walks the voxels of its rays inside it.
  const float background = impl.background();
  // Chunks of 16 leaves: enough for the prefetch (which stays inside a task's range) to run
  // ahead, and still hundreds of chunks per scan for load balance.
  parallelFor(table.size(), 16, [&](std::size_t range_begin, std::size_t range_end) {
    std::vector<MomentSample> moment_batch;
    for (std::size_t s = range_begin; s != range_end; ++s) {
      VoxelLeaf* leaf = slots.leaf[s];
      if (!leaf) continue;
      prefetchLeaf(slots, s, range_end);
      LeafWriter writer(*leaf, *slots.side[s], options.view_id, options.deintegrate, cfg.max_weight,
                        background);
      const openvdb::Coord origin = leaf->origin();
      const Eigen::Vector3i lo_i(origin.x(), origin.y(), origin.z());
      const Eigen::Vector3f lo = lo_i.cast<float>();
      moment_batch.clear();
      for (std::uint32_t e = begin[s]; e < begin[s + 1]; ++e) {
        const std::uint32_t k = items[e];
        const PointRay& ray = rays[k];
        if (slices) {
          sliceBand(ray, lo, band, writer);
          if (moments) addMomentSample(ray, o_g, lo_i, vs_f, moment_batch);
          continue;
        }
        const Eigen::Vector3f& u = ray.u;
        const float r = ray.r;
        float t0 = carve ? 0.0f : std::max(0.0f, r - trunc_v);
        float t1 = r + trunc_v;
        // Clip to the leaf box (slabs, with the ray's precomputed reciprocals).
        bool hit = true;
        for (int a = 0; a < 3; ++a) {
          if (u[a] == 0) {
            hit &= o_g[a] >= lo[a] && o_g[a] < lo[a] + leaf_size;
            continue;
          }
          float ta = (lo[a] - o_g[a]) * ray.inv_u[a];
          float tb = (lo[a] + leaf_size - o_g[a]) * ray.inv_u[a];
          if (ta > tb) std::swap(ta, tb);
          t0 = std::max(t0, ta);
          t1 = std::min(t1, tb);
        }
        if (!hit || t0 > t1) continue;
        // Voxel walk inside the leaf with the voxel centre's offset from the origin (rel),
        // its projection on the ray (t_c) and the leaf offset kept incrementally.
        const Eigen::Vector3f start = o_g + u * t0;
        int l[3], step[3];
        float t_max[3], t_delta[3];
        Eigen::Vector3f rel;
        for (int a = 0; a < 3; ++a) {
          l[a] = std::clamp(static_cast<int>(start[a] - lo[a] + 1.0f) - 1, 0, kLeafDim - 1);
          rel[a] = static_cast<float>(lo_i[a] + l[a]) + 0.5f - o_g[a];
          if (u[a] > 0) {
            step[a] = 1;
            t_max[a] = (rel[a] + 0.5f) * ray.inv_u[a];
            t_delta[a] = ray.inv_u[a];
          } else if (u[a] < 0) {
            step[a] = -1;
            t_max[a] = (rel[a] - 0.5f) * ray.inv_u[a];
            t_delta[a] = -ray.inv_u[a];
          } else {
            step[a] = 0;
            t_max[a] = kInf;
            t_delta[a] = kInf;
          }
        }
        constexpr int kStride[3] = {kLeafDim * kLeafDim, kLeafDim, 1};
        int offset = l[0] * kStride[0] + l[1] * kStride[1] + l[2];
        float t_c = rel.dot(u);
        for (int guard = 0; guard < 3 * kLeafDim; ++guard) {
          float sdf_m = (r - t_c) * vs_f;
          if (sdf_m >= -trunc_m && (sdf_m <= trunc_m || carve)) {
            sdf_m = std::min(sdf_m, trunc_m);
            // Lateral kernel: the along-ray distance is the voxel's distance only for a voxel
            // on the ray; off the ray it errs by (lateral offset . normal) / cos(incidence).
            // Rays are weighted down with their squared distance from the voxel centre (zero
            // at the voxel's half diagonal), which cuts that error where rays are dense and
            // leaves voxels only grazed by rays (at a scan's edge) unobserved.
            const float lateral_sq = std::max(0.0f, rel.squaredNorm() - t_c * t_c);
            const float kernel = 1.0f - lateral_sq * inv_kernel_sq;
            if (kernel > 0) {
              const float w =
                  kernel * dropOff(ray.w, sdf_m, options.weights.drop_off, drop_start_m, trunc_m);
              writer.update(static_cast<std::uint32_t>(offset), sdf_m, w);
            }
          }
          int a = t_max[0] < t_max[1] ? 0 : 1;
          if (t_max[2] < t_max[a]) a = 2;
          if (t_max[a] > t1) break;
          l[a] += step[a];
          if (l[a] < 0 || l[a] >= kLeafDim) break;
          offset += step[a] * kStride[a];
          rel[a] += static_cast<float>(step[a]);
          t_c += static_cast<float>(step[a]) * u[a];
          t_max[a] += t_delta[a];
        }
        if (moments) addMomentSample(ray, o_g, lo_i, vs_f, moment_batch);
      }
      writer.addMoments(moment_batch);
      writer.commit();
      slots.changed[s] = writer.changed() ? 1 : 0;
    }
  });

  return finishLeaves(impl, slots);
}

// =============================================================================================
// Depth images: projective integration over the leaves the band touches.

namespace {

// Projects the eight voxels of one leaf column, p_C(z) = p0 + z * dz (camera frame, metres),
// into the depth image and returns a bit mask of the voxels inside the truncation band (or in
// front of it when carving), with their signed distance (depth minus z, clamped to
// +truncation) and the depth they were measured at. The AVX2 version does all eight lanes at
// once with gathers; the scalar one is the reference and the fallback for other CPUs.
struct ColumnProjector {
  const float* D = nullptr;  // depth in metres, 0 = none, row-major W x H
  int W = 0, H = 0;
  float fx = 0, fy = 0, cx = 0, cy = 0, zmin = 0, trunc_m = 0, step_max = 0;
  bool bilinear = true, carve = false;

  // Depth at the sub-pixel projection (uf, vf) in (-0.5, W - 0.5) x (-0.5, H - 0.5): bilinear
  // when the four neighbours are valid and agree within step_max, else the nearest pixel.
  // Floors use integer conversion of positive values (std::floor and lround are library
  // calls on baseline x86-64 and cost a sixth of the integration time).
  float lookup(float uf, float vf) const {
    if (bilinear) {
      const int u0 = static_cast<int>(uf + 1.0f) - 1, v0 = static_cast<int>(vf + 1.0f) - 1;
      if (u0 >= 0 && v0 >= 0 && u0 + 1 < W && v0 + 1 < H) {
        const float* p = D + static_cast<std::ptrdiff_t>(v0) * W + u0;
        const float d00 = p[0], d10 = p[1], d01 = p[W], d11 = p[W + 1];
        const float lo = std::min(std::min(d00, d10), std::min(d01, d11));
        const float hi = std::max(std::max(d00, d10), std::max(d01, d11));
        if (lo > 0 && hi - lo <= step_max) {
          const float a = uf - static_cast<float>(u0), c = vf - static_cast<float>(v0);
          const float top = d00 + a * (d10 - d00), bottom = d01 + a * (d11 - d01);
          return top + c * (bottom - top);
        }
      }
    }
    const int ui = static_cast<int>(uf + 0.5f), vi = static_cast<int>(vf + 0.5f);
    return D[static_cast<std::ptrdiff_t>(vi) * W + ui];
  }

  unsigned projectScalar(const Eigen::Vector3f& p0, const Eigen::Vector3f& dz, float* sdf,
                         float* depth) const {
    unsigned mask = 0;
    Eigen::Vector3f p = p0;
    for (int z = 0; z < kLeafDim; ++z, p += dz) {
      if (p.z() < zmin) continue;
      const float inv_z = 1.0f / p.z();
      const float uf = fx * p.x() * inv_z + cx;
      const float vf = fy * p.y() * inv_z + cy;
      if (!(uf > -0.5f && vf > -0.5f && uf < static_cast<float>(W) - 0.5f &&
            vf < static_cast<float>(H) - 0.5f))
        continue;
      const float d = lookup(uf, vf);
      if (d == 0) continue;
      const float s = d - p.z();
      if (s < -trunc_m || (s > trunc_m && !carve)) continue;
      sdf[z] = std::min(s, trunc_m);
      depth[z] = d;
      mask |= 1u << z;
    }
    return mask;
  }

#if defined(__AVX2__)
  unsigned project(const Eigen::Vector3f& p0, const Eigen::Vector3f& dz, float* sdf,
                   float* depth) const {
    const __m256 lane = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256 px = _mm256_fmadd_ps(lane, _mm256_set1_ps(dz.x()), _mm256_set1_ps(p0.x()));
    const __m256 py = _mm256_fmadd_ps(lane, _mm256_set1_ps(dz.y()), _mm256_set1_ps(p0.y()));
    const __m256 pz = _mm256_fmadd_ps(lane, _mm256_set1_ps(dz.z()), _mm256_set1_ps(p0.z()));
    __m256 ok = _mm256_cmp_ps(pz, _mm256_set1_ps(zmin), _CMP_GE_OQ);
    if (_mm256_movemask_ps(ok) == 0) return 0;
    const __m256 inv_z = _mm256_div_ps(_mm256_set1_ps(1.0f), pz);
    const __m256 uf =
        _mm256_fmadd_ps(_mm256_mul_ps(_mm256_set1_ps(fx), px), inv_z, _mm256_set1_ps(cx));
    const __m256 vf =
        _mm256_fmadd_ps(_mm256_mul_ps(_mm256_set1_ps(fy), py), inv_z, _mm256_set1_ps(cy));
    const __m256 half = _mm256_set1_ps(0.5f);
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(uf, _mm256_set1_ps(-0.5f), _CMP_GT_OQ));
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(vf, _mm256_set1_ps(-0.5f), _CMP_GT_OQ));
    ok = _mm256_and_ps(ok,
                       _mm256_cmp_ps(uf, _mm256_set1_ps(static_cast<float>(W) - 0.5f), _CMP_LT_OQ));
    ok = _mm256_and_ps(ok,
                       _mm256_cmp_ps(vf, _mm256_set1_ps(static_cast<float>(H) - 0.5f), _CMP_LT_OQ));
    if (_mm256_movemask_ps(ok) == 0) return 0;
    const __m256i Wv = _mm256_set1_epi32(W);
    __m256 d = _mm256_setzero_ps();
    __m256 use_bilinear = _mm256_setzero_ps();
    if (bilinear) {
      const __m256 u0f = _mm256_floor_ps(uf), v0f = _mm256_floor_ps(vf);
      const __m256i u0 = _mm256_cvttps_epi32(u0f), v0 = _mm256_cvttps_epi32(v0f);
      __m256i inner = _mm256_and_si256(_mm256_cmpgt_epi32(u0, _mm256_set1_epi32(-1)),
                                       _mm256_cmpgt_epi32(v0, _mm256_set1_epi32(-1)));
      inner = _mm256_and_si256(inner, _mm256_cmpgt_epi32(_mm256_set1_epi32(W - 1), u0));
      inner = _mm256_and_si256(inner, _mm256_cmpgt_epi32(_mm256_set1_epi32(H - 1), v0));
      const __m256 inner_ok = _mm256_and_ps(ok, _mm256_castsi256_ps(inner));
      if (_mm256_movemask_ps(inner_ok) != 0) {
        const __m256i idx = _mm256_add_epi32(_mm256_mullo_epi32(v0, Wv), u0);
        const __m256 zero = _mm256_setzero_ps();
        const __m256 d00 = _mm256_mask_i32gather_ps(zero, D, idx, inner_ok, 4);
        const __m256 d10 = _mm256_mask_i32gather_ps(zero, D + 1, idx, inner_ok, 4);
        const __m256 d01 = _mm256_mask_i32gather_ps(zero, D + W, idx, inner_ok, 4);
        const __m256 d11 = _mm256_mask_i32gather_ps(zero, D + W + 1, idx, inner_ok, 4);
        const __m256 lo = _mm256_min_ps(_mm256_min_ps(d00, d10), _mm256_min_ps(d01, d11));
        const __m256 hi = _mm256_max_ps(_mm256_max_ps(d00, d10), _mm256_max_ps(d01, d11));
        use_bilinear = _mm256_and_ps(inner_ok, _mm256_cmp_ps(lo, zero, _CMP_GT_OQ));
        use_bilinear = _mm256_and_ps(
            use_bilinear,
            _mm256_cmp_ps(_mm256_sub_ps(hi, lo), _mm256_set1_ps(step_max), _CMP_LE_OQ));
        const __m256 a = _mm256_sub_ps(uf, u0f), c = _mm256_sub_ps(vf, v0f);
        const __m256 top = _mm256_fmadd_ps(a, _mm256_sub_ps(d10, d00), d00);
        const __m256 bottom = _mm256_fmadd_ps(a, _mm256_sub_ps(d11, d01), d01);
        d = _mm256_and_ps(use_bilinear, _mm256_fmadd_ps(c, _mm256_sub_ps(bottom, top), top));
      }
    }
    const __m256 need_nearest = _mm256_andnot_ps(use_bilinear, ok);
    if (_mm256_movemask_ps(need_nearest) != 0) {
      const __m256i ui = _mm256_cvttps_epi32(_mm256_add_ps(uf, half));
      const __m256i vi = _mm256_cvttps_epi32(_mm256_add_ps(vf, half));
      const __m256i idx = _mm256_add_epi32(_mm256_mullo_epi32(vi, Wv), ui);
      const __m256 dn = _mm256_mask_i32gather_ps(_mm256_setzero_ps(), D, idx, need_nearest, 4);
      d = _mm256_blendv_ps(d, dn, need_nearest);
    }
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(d, _mm256_setzero_ps(), _CMP_GT_OQ));
    const __m256 s = _mm256_sub_ps(d, pz);
    const __m256 trunc = _mm256_set1_ps(trunc_m);
    ok = _mm256_and_ps(ok, _mm256_cmp_ps(s, _mm256_sub_ps(_mm256_setzero_ps(), trunc), _CMP_GE_OQ));
    if (!carve) ok = _mm256_and_ps(ok, _mm256_cmp_ps(s, trunc, _CMP_LE_OQ));
    const auto mask = static_cast<unsigned>(_mm256_movemask_ps(ok));
    if (mask) {
      _mm256_storeu_ps(sdf, _mm256_min_ps(s, trunc));
      _mm256_storeu_ps(depth, d);
    }
    return mask;
  }
#else
  unsigned project(const Eigen::Vector3f& p0, const Eigen::Vector3f& dz, float* sdf,
                   float* depth) const {
    return projectScalar(p0, dz, sdf, depth);
  }
#endif
};

}  // namespace

StatusOr<ChangedBlocks> integrateDepth(TsdfVolume& volume, const DepthImageView& depth,
                                       const PinholeIntrinsics& K, const Eigen::Isometry3d& T_W_C,
                                       const DepthIntegrationOptions& options) {
  if (Status s = validateRigidTransform(T_W_C, "T_W_C"); !s) return s;
  if (Status s = options.weights.validate(); !s) return s;
  if ((depth.depth_m == nullptr) == (depth.depth_raw == nullptr))
    return Status::invalidArgument("depth", "set exactly one of depth_m and depth_raw");
  if (depth.depth_raw && (!(depth.raw_per_m > 0) || !std::isfinite(depth.raw_per_m)))
    return Status::invalidArgument("depth.raw_per_m", "must be positive");
  if (K.width_px <= 0 || K.height_px <= 0)
    return Status::invalidArgument("intrinsics.width_px", "image size must be positive");
  if (depth.width_px != K.width_px || depth.height_px != K.height_px)
    return Status::invalidArgument("depth.width_px",
                                   "depth image size differs from the intrinsics' size");
  for (double v : {K.fx_px, K.fy_px})
    if (!(v > 0) || !std::isfinite(v))
      return Status::invalidArgument("intrinsics.fx_px", "focal lengths must be positive");
  if (!std::isfinite(K.cx_px) || !std::isfinite(K.cy_px))
    return Status::invalidArgument("intrinsics.cx_px", "principal point must be finite");
  if (!(options.min_depth_m >= 0) || !(options.max_depth_m > options.min_depth_m) ||
      !std::isfinite(options.max_depth_m))
    return Status::invalidArgument("max_depth_m", "need 0 <= min_depth_m < max_depth_m, finite");

  TsdfVolume::Impl& impl = volume.impl();
  const auto& cfg = volume.config();
  const double vs = cfg.voxel_size_m;
  const float trunc_m = static_cast<float>(cfg.truncation_m);
  const float drop_start_m = static_cast<float>(
      options.weights.drop_off_start_m >= 0 ? options.weights.drop_off_start_m : vs);
  const int W = K.width_px, H = K.height_px;
  const float fx = static_cast<float>(K.fx_px), fy = static_cast<float>(K.fy_px);
  const float cx = static_cast<float>(K.cx_px), cy = static_cast<float>(K.cy_px);
  const float zmin = static_cast<float>(std::max(options.min_depth_m, 1e-6));
  const float zmax = static_cast<float>(options.max_depth_m);

  // Depth in metres, invalid = 0 (one pass). The buffer belongs to the volume, whose single
  // writer we are, so it is reused across frames without first-touch page faults.
  std::vector<float>& depth_buf = impl.depth_scratch;
  depth_buf.resize(static_cast<std::size_t>(W) * static_cast<std::size_t>(H));
  float observed_max = 0;
  {
    const float inv_scale = depth.depth_raw ? static_cast<float>(1.0 / depth.raw_per_m) : 1.0f;
    for (std::size_t i = 0; i < depth_buf.size(); ++i) {
      float d =
          depth.depth_raw ? static_cast<float>(depth.depth_raw[i]) * inv_scale : depth.depth_m[i];
      if (!(d >= zmin && d <= zmax)) d = 0;  // also rejects NaN
      depth_buf[i] = d;
      observed_max = std::max(observed_max, d);
    }
  }
  if (observed_max == 0) return ChangedBlocks{};
  const float* D = depth_buf.data();

  // Phase 1: candidate leaves. Pixels are sampled with a stride such that a leaf at the
  // farthest observed depth still spans at least two samples.
  const double leaf_m = vs * kLeafDim;
  const int stride = std::clamp(
      static_cast<int>(std::min(K.fx_px, K.fy_px) * leaf_m / (2.0 * observed_max)), 1, 8);
  const Eigen::Matrix3f R_g = (T_W_C.linear() / vs).cast<float>();  // camera metres -> grid
  const Eigen::Vector3f o_g =
      (T_W_C.translation() / vs).cast<float>() + Eigen::Vector3f::Constant(0.5f);
  const int moment_stride = 2;  // surface points for moments: every second pixel and row
  const bool moments = cfg.track_moments;
  const int rows_per_chunk = std::max(stride, 8 / stride * stride);
  const int n_chunks = (H + rows_per_chunk - 1) / rows_per_chunk;
  std::vector<ChunkBins> bins(static_cast<std::size_t>(n_chunks));
  parallelForEach(static_cast<std::size_t>(n_chunks), [&](std::size_t chunk) {
    const int c = static_cast<int>(chunk);
    ChunkBins& out = bins[static_cast<std::size_t>(c)];
    const int v_end = std::min(H, (c + 1) * rows_per_chunk);
    for (int v = c * rows_per_chunk; v < v_end; ++v) {
      const bool sample_row = (v % stride) == 0;
      const bool moment_row = moments && (v % moment_stride) == 0;
      if (!sample_row && !moment_row) continue;
      for (int u = 0; u < W; ++u) {
        const float d = D[static_cast<std::size_t>(v) * static_cast<std::size_t>(W) +
                          static_cast<std::size_t>(u)];
        if (d == 0) continue;
        const Eigen::Vector3f ray_C((static_cast<float>(u) - cx) / fx,
                                    (static_cast<float>(v) - cy) / fy, 1.0f);
        const Eigen::Vector3f dir_g = R_g * ray_C;  // grid units per metre of depth
        if (sample_row && (u % stride) == 0) {
          const float z0 = std::max(zmin, d - trunc_m), z1 = d + trunc_m;
          const float len = dir_g.norm();
          const Eigen::Vector3f u_g = dir_g / len;
          traverseCells(o_g + dir_g * z0, u_g, (z1 - z0) * len, static_cast<float>(kLeafDim),
                        [&](const Eigen::Vector3i& cell, float, float) {
                          const std::uint64_t key = blockKey(cell.x(), cell.y(), cell.z());
                          out.touch(key);
                        });
        }
        if (moment_row && (u % moment_stride) == 0) {
          const Eigen::Vector3f p_g = o_g + dir_g * d;
          const Eigen::Vector3i vox = p_g.array().floor().cast<int>();
          const std::uint64_t key = blockKey(vox.x() >> 3, vox.y() >> 3, vox.z() >> 3);
          out.add(key, static_cast<std::uint32_t>(v * W + u));
        }
      }
    }
  });

  BlockTable table;
  std::vector<std::uint32_t> begin, items;
  mergeBins(bins, table, begin, items);
  bins.clear();
  LeafSlots slots = allocateLeaves(impl, table, /*create=*/!options.deintegrate);

  // Phase 3: every voxel of every candidate leaf is projected into the image.
  // Voxel i (index space) has camera coordinates p_C = M i + t with M = R_CW vs.
  const Eigen::Isometry3d T_C_W = T_W_C.inverse();
  const Eigen::Matrix3f M = (T_C_W.linear() * vs).cast<float>();
  const Eigen::Vector3f t_C = T_C_W.translation().cast<float>();
  const float step_max = static_cast<float>(options.bilinear_max_step_m);
  const bool carve = options.space_carving && !options.deintegrate;
  const float background = impl.background();

  ColumnProjector projector;
  projector.D = D;
  projector.W = W;
  projector.H = H;
  projector.fx = fx;
  projector.fy = fy;
  projector.cx = cx;
  projector.cy = cy;
  projector.zmin = zmin;
  projector.trunc_m = trunc_m;
  projector.step_max = step_max;
  projector.bilinear = options.bilinear;
  projector.carve = carve;

  parallelFor(table.size(), 2, [&](std::size_t range_begin, std::size_t range_end) {
    std::vector<MomentSample> moment_batch;
    for (std::size_t s = range_begin; s != range_end; ++s) {
      VoxelLeaf* leaf = slots.leaf[s];
      if (!leaf) continue;
      prefetchLeaf(slots, s, range_end);
      LeafWriter writer(*leaf, *slots.side[s], options.view_id, options.deintegrate, cfg.max_weight,
                        background);
      const openvdb::Coord origin = leaf->origin();
      const Eigen::Vector3f base =
          M * Eigen::Vector3f(static_cast<float>(origin.x()), static_cast<float>(origin.y()),
                              static_cast<float>(origin.z())) +
          t_C;
      std::array<float, kLeafDim> sdf, depth_m;
      for (int x = 0; x < kLeafDim; ++x) {
        for (int y = 0; y < kLeafDim; ++y) {
          const Eigen::Vector3f p0 =
              base + M.col(0) * static_cast<float>(x) + M.col(1) * static_cast<float>(y);
          unsigned in_band = projector.project(p0, M.col(2), sdf.data(), depth_m.data());
          while (in_band) {
            const int z = std::countr_zero(in_band);
            in_band &= in_band - 1;
            const float w = dropOff(
                modelWeight(options.weights, depth_m[static_cast<std::size_t>(z)]),
                sdf[static_cast<std::size_t>(z)], options.weights.drop_off, drop_start_m, trunc_m);
            if (w > 0) writer.update(leafOffset(x, y, z), sdf[static_cast<std::size_t>(z)], w);
          }
        }
      }
      if (moments) {
        const Eigen::Vector3i lo_i(origin.x(), origin.y(), origin.z());
        moment_batch.clear();
        for (std::uint32_t e = begin[s]; e < begin[s + 1]; ++e) {
          const std::uint32_t pix = items[e];
          const int u = static_cast<int>(pix % static_cast<std::uint32_t>(W));
          const int v = static_cast<int>(pix / static_cast<std::uint32_t>(W));
          const float d = D[pix];
          const Eigen::Vector3f ray_C((static_cast<float>(u) - cx) / fx,
                                      (static_cast<float>(v) - cy) / fy, 1.0f);
          const Eigen::Vector3f p_g = o_g + R_g * ray_C * d;
          const Eigen::Vector3i vox = p_g.array().floor().cast<int>();
          const Eigen::Vector3i l = vox - lo_i;
          if ((l.array() < 0).any() || (l.array() >= kLeafDim).any()) continue;
          const Eigen::Vector3f d_m =
              (p_g - vox.cast<float>() - Eigen::Vector3f::Constant(0.5f)) * static_cast<float>(vs);
          moment_batch.push_back({static_cast<std::uint16_t>(leafOffset(l.x(), l.y(), l.z())), d_m,
                                  modelWeight(options.weights, d)});
        }
        writer.addMoments(moment_batch);
      }
      writer.commit();
      slots.changed[s] = writer.changed() ? 1 : 0;
    }
  });

  return finishLeaves(impl, slots);
}

}  // namespace adit::mapping
