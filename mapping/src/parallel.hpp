// parallelFor: the integrators' only way to run work in parallel.
//
// Normally TBB. Under ThreadSanitizer (ADIT_TSAN) it runs the same chunks on plain
// std::threads: Debian's libtbb is not instrumented, so the sanitizer cannot see the
// happens-before edges of TBB's task hand-off and reports every hand-over as a race. Thread
// creation and join (and the atomic chunk counter) are visible to it, so what it checks is
// exactly the integrators' own rule: no two tasks touch the same leaf.
#pragma once

#include <cstddef>

#if defined(ADIT_TSAN)
#include <algorithm>
#include <atomic>
#include <thread>
#include <vector>
#else
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#endif

namespace adit::mapping {

// Calls body(begin, end) for consecutive sub-ranges of [0, n) of about `grain` items, in
// parallel and in no particular order.
template <class Body>
void parallelFor(std::size_t n, std::size_t grain, const Body& body) {
  if (n == 0) return;
  grain = std::max<std::size_t>(grain, 1);
#if defined(ADIT_TSAN)
  const std::size_t chunks = (n + grain - 1) / grain;
  std::atomic<std::size_t> next{0};
  auto worker = [&] {
    for (std::size_t c = next++; c < chunks; c = next++)
      body(c * grain, std::min(n, (c + 1) * grain));
  };
  const unsigned extra = std::max(2u, std::thread::hardware_concurrency()) - 1;
  std::vector<std::thread> threads;
  for (unsigned t = 0; t < extra; ++t) threads.emplace_back(worker);
  worker();
  for (auto& t : threads) t.join();
#else
  tbb::parallel_for(tbb::blocked_range<std::size_t>(0, n, grain),
                    [&](const tbb::blocked_range<std::size_t>& r) { body(r.begin(), r.end()); });
#endif
}

}  // namespace adit::mapping

namespace adit::mapping {

// Calls body(i) for every i in [0, n), in parallel.
template <class Body>
void parallelForEach(std::size_t n, const Body& body) {
  parallelFor(n, 1, [&](std::size_t begin, std::size_t end) {
    for (std::size_t i = begin; i < end; ++i) body(i);
  });
}

}  // namespace adit::mapping
