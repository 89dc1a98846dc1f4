// Voxel-key packing and the open-addressing hash table shared by the CPU and CUDA kernels.
//
// A voxel (b, x, y, z) packs into one non-negative int64 key:
//   bits 48..62: batch index b           (0 .. 32767)
//   bits 32..47: x + 32768               (x in -32768 .. 32767)
//   bits 16..31: y + 32768
//   bits  0..15: z + 32768
// so that ordering keys as integers orders voxels lexicographically by (b, x, y, z). The table is a
// pair of tensors (keys int64 filled with kEmptyKey, values int64), capacity a power of two,
// linear probing. Everything here is __host__ __device__ so both backends probe identically.
#pragma once

#include <cstdint>

#if defined(__CUDACC__)
#define M3NET_HD __host__ __device__ __forceinline__
#else
#define M3NET_HD inline
#endif

namespace m3net {

constexpr int64_t kEmptyKey = -1;
constexpr int64_t kCoordMin = -32768;
constexpr int64_t kCoordMax = 32767;
constexpr int64_t kBatchMax = 32767;

M3NET_HD int64_t pack_key(int64_t b, int64_t x, int64_t y, int64_t z) {
  return (b << 48) | ((x - kCoordMin) << 32) | ((y - kCoordMin) << 16) | (z - kCoordMin);
}

M3NET_HD void unpack_key(int64_t key, int32_t* out4) {
  out4[0] = static_cast<int32_t>(key >> 48);
  out4[1] = static_cast<int32_t>(((key >> 32) & 0xFFFF) + kCoordMin);
  out4[2] = static_cast<int32_t>(((key >> 16) & 0xFFFF) + kCoordMin);
  out4[3] = static_cast<int32_t>((key & 0xFFFF) + kCoordMin);
}

M3NET_HD bool coord_in_range(int64_t c) { return c >= kCoordMin && c <= kCoordMax; }

// splitmix64 finaliser: cheap and mixes the structured key bits well enough for linear probing.
M3NET_HD uint64_t hash_key(int64_t key) {
  uint64_t h = static_cast<uint64_t>(key);
  h ^= h >> 30;
  h *= 0xbf58476d1ce4e5b9ULL;
  h ^= h >> 27;
  h *= 0x94d049bb133111ebULL;
  h ^= h >> 31;
  return h;
}

// Smallest power of two >= 2 * n (load factor <= 0.5), at least 16.
inline int64_t table_capacity(int64_t n) {
  int64_t cap = 16;
  while (cap < 2 * n) cap <<= 1;
  return cap;
}

// Probe for `key`; returns its value or -1. Stops at the first empty slot.
M3NET_HD int64_t table_lookup(const int64_t* keys, const int64_t* values, int64_t capacity,
                              int64_t key) {
  const uint64_t mask = static_cast<uint64_t>(capacity - 1);
  uint64_t slot = hash_key(key) & mask;
  for (int64_t probe = 0; probe < capacity; ++probe) {
    const int64_t k = keys[slot];
    if (k == key) return values[slot];
    if (k == kEmptyKey) return -1;
    slot = (slot + 1) & mask;
  }
  return -1;
}

}  // namespace m3net
