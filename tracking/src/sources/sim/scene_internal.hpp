// Private to the simulator's .cpp files: the Embree handles behind sim::Scene and the inline
// texture functions the renderer's inner loop uses.
#pragma once

#include <embree3/rtcore.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "adit/tracking/sources/sim/scene.hpp"

namespace adit::tracking::sim {

struct Scene::Impl {
  RTCDevice device = nullptr;
  RTCScene scene = nullptr;
  unsigned primitive_geom_id = RTC_INVALID_GEOMETRY_ID;  // the user geometry, if any
  ~Impl();
};

namespace internal {

// Fractal sum over kLanes points at once (the renderer shades a 16-ray packet per call), in
// GCC/Clang vector types, 8 lanes at a time: AVX2 with -march=x86-64-v3, SSE pairs otherwise.
// Each octave doubles the frequency, scales the amplitude by gain[l] and is rotated (37 degrees
// about (1, 1, 1)) plus offset, so lattice axes do not line up across octaves. Lane l sums
// octaves[l] octaves (0: out[l] = 0). Results in [-1, 1].
constexpr int kLanes = 16;
namespace simd {
typedef float F8 __attribute__((vector_size(32)));
typedef std::int32_t I8 __attribute__((vector_size(32)));
typedef std::uint32_t U8 __attribute__((vector_size(32)));

inline F8 load(const float* p) {
  F8 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

inline U8 hash(I8 x, I8 y, I8 z, U8 seed) {
  U8 h = seed * 0x9E3779B9u;
  h ^= reinterpret_cast<U8&>(x) * 0x85EBCA6Bu;
  h ^= reinterpret_cast<U8&>(y) * 0xC2B2AE35u;
  h ^= reinterpret_cast<U8&>(z) * 0x27D4EB2Fu;
  h ^= h >> 15;
  h *= 0x2C1B3C6Du;
  h ^= h >> 12;
  h *= 0x297A2D39u;
  h ^= h >> 15;
  return h;
}

// h / (2^32 - 1) mapped to [-1, 1]; unsigned -> float via the high and low 16 bits (both exact
// in float; AVX2 has no unsigned conversion).
inline F8 unit(U8 h) {
  constexpr float kScale = 2.f / 4294967295.f;
  const F8 hi = __builtin_convertvector(reinterpret_cast<I8>(h >> 16), F8);
  const F8 lo = __builtin_convertvector(reinterpret_cast<I8>(h & 0xFFFFu), F8);
  return (hi * 65536.f + lo) * kScale - 1.f;
}

inline void fbm8(const float* px_in, const float* py_in, const float* pz_in,
                 const std::uint32_t* seed_in, const float* gain_in, const int* octaves_in,
                 float* out) {
  F8 px = load(px_in), py = load(py_in), pz = load(pz_in), gain = load(gain_in);
  U8 seed;
  I8 octaves;
  std::memcpy(&seed, seed_in, sizeof(seed));
  std::memcpy(&octaves, octaves_in, sizeof(octaves));
  int max_octaves = 0;
  for (int l = 0; l < 8; ++l) max_octaves = std::max(max_octaves, octaves_in[l]);
  F8 sum = {}, norm = {}, amp = F8{} + 1.f;
  for (int o = 0; o < max_octaves; ++o) {
    // floor: truncate, then step down where truncation went up (negative inputs).
    I8 x0 = __builtin_convertvector(px, I8), y0 = __builtin_convertvector(py, I8),
       z0 = __builtin_convertvector(pz, I8);
    x0 += reinterpret_cast<I8>(px < __builtin_convertvector(x0, F8));
    y0 += reinterpret_cast<I8>(py < __builtin_convertvector(y0, F8));
    z0 += reinterpret_cast<I8>(pz < __builtin_convertvector(z0, F8));
    F8 fx = px - __builtin_convertvector(x0, F8), fy = py - __builtin_convertvector(y0, F8),
       fz = pz - __builtin_convertvector(z0, F8);
    fx = fx * fx * (3.f - 2.f * fx);
    fy = fy * fy * (3.f - 2.f * fy);
    fz = fz * fz * (3.f - 2.f * fz);
    const U8 sd = seed + static_cast<std::uint32_t>(o) * 7919u;
    const I8 x1 = x0 + 1, y1 = y0 + 1, z1 = z0 + 1;
    const F8 v000 = unit(hash(x0, y0, z0, sd)), v100 = unit(hash(x1, y0, z0, sd));
    const F8 v010 = unit(hash(x0, y1, z0, sd)), v110 = unit(hash(x1, y1, z0, sd));
    const F8 v001 = unit(hash(x0, y0, z1, sd)), v101 = unit(hash(x1, y0, z1, sd));
    const F8 v011 = unit(hash(x0, y1, z1, sd)), v111 = unit(hash(x1, y1, z1, sd));
    const F8 c00 = v000 + fx * (v100 - v000);
    const F8 c10 = v010 + fx * (v110 - v010);
    const F8 c01 = v001 + fx * (v101 - v001);
    const F8 c11 = v011 + fx * (v111 - v011);
    const F8 c0 = c00 + fy * (c10 - c00);
    const F8 c1 = c01 + fy * (c11 - c01);
    const I8 active = octaves > o;  // -1 where this lane still sums
    const F8 a = reinterpret_cast<F8>(reinterpret_cast<I8>(amp) & active);
    sum += a * (c0 + fz * (c1 - c0));
    norm += a;
    amp *= gain;
    const F8 qx = 0.8657f * px - 0.2804f * py + 0.4146f * pz;
    const F8 qy = 0.4146f * px + 0.8657f * py - 0.2804f * pz;
    const F8 qz = -0.2804f * px + 0.4146f * py + 0.8657f * pz;
    px = 2.f * qx + 17.3f;
    py = 2.f * qy + 5.1f;
    pz = 2.f * qz + 11.7f;
  }
  for (int l = 0; l < 8; ++l) out[l] = norm[l] > 0 ? sum[l] / norm[l] : 0.f;
}
}  // namespace simd

inline void fbmLanes(const float* px, const float* py, const float* pz, const std::uint32_t* seed,
                     const float* gain, const int* octaves, float* out) {
  simd::fbm8(px, py, pz, seed, gain, octaves, out);
  simd::fbm8(px + 8, py + 8, pz + 8, seed + 8, gain + 8, octaves + 8, out + 8);
}

// One point: lane 0 of fbmLanes, so the renderer and Scene::albedoAt agree bit for bit.
inline float fbm(float px, float py, float pz, int octaves, std::uint32_t seed, float gain) {
  float x[kLanes] = {px}, y[kLanes] = {py}, z[kLanes] = {pz}, g[kLanes] = {gain}, out[kLanes];
  std::uint32_t s[kLanes] = {seed};
  int n[kLanes] = {octaves};
  fbmLanes(x, y, z, s, g, n, out);
  return out[0];
}

}  // namespace internal
}  // namespace adit::tracking::sim
