// A small open-addressing hash table from 64-bit block keys to dense slot numbers
// (0, 1, 2, ... in insertion order). Integrators bin rays per leaf with it; std::unordered_map
// costs several times more per lookup on this path. Not thread-safe.
#pragma once

#include <cstdint>
#include <vector>

namespace adit::mapping {

class BlockTable {
 public:
  explicit BlockTable(std::size_t expected = 256) { rehash(capacityFor(expected)); }

  // Slot of `key`, inserting it with the next free slot number if absent.
  std::uint32_t insert(std::uint64_t key) {
    std::size_t i = hash(key) & mask_;
    while (true) {
      if (slot_[i] == kEmpty) {
        const auto s = static_cast<std::uint32_t>(keys_.size());
        slot_[i] = s;
        table_keys_[i] = key;
        keys_.push_back(key);
        if (keys_.size() * 2 > slot_.size()) rehash(slot_.size() * 2);
        return s;
      }
      if (table_keys_[i] == key) return slot_[i];
      i = (i + 1) & mask_;
    }
  }
  std::size_t size() const { return keys_.size(); }
  std::uint64_t key(std::size_t slot) const { return keys_[slot]; }

 private:
  static constexpr std::uint32_t kEmpty = ~0u;
  static std::size_t capacityFor(std::size_t n) {
    std::size_t c = 16;
    while (c < n * 2) c *= 2;
    return c;
  }
  static std::size_t hash(std::uint64_t k) {
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    return static_cast<std::size_t>(k);
  }
  void rehash(std::size_t capacity) {
    slot_.assign(capacity, kEmpty);
    table_keys_.assign(capacity, 0);
    mask_ = capacity - 1;
    for (std::size_t s = 0; s < keys_.size(); ++s) {
      std::size_t i = hash(keys_[s]) & mask_;
      while (slot_[i] != kEmpty) i = (i + 1) & mask_;
      slot_[i] = static_cast<std::uint32_t>(s);
      table_keys_[i] = keys_[s];
    }
  }

  std::vector<std::uint32_t> slot_;
  std::vector<std::uint64_t> table_keys_;
  std::vector<std::uint64_t> keys_;
  std::size_t mask_ = 0;
};

}  // namespace adit::mapping
