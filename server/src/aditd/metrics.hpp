// Process-wide counters and a request-latency histogram, rendered as Prometheus text
// (exposition format 0.0.4). Thread safety: every member function may be called concurrently.
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <map>
#include <mutex>
#include <string>

namespace adit::server {

class Metrics {
 public:
  // Histogram bucket upper bounds in seconds (Prometheus' defaults, extended to 30 s because
  // whole-map mesh requests on large maps take seconds).
  static constexpr std::array<double, 14> kLatencyBucketsS = {
      0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10, 30};

  // One finished request: `route` is the route pattern (not the raw path, to bound cardinality),
  // `transport` is "http" or "grpc".
  void observeRequest(const std::string& transport, const std::string& route, int status,
                      double seconds);
  // Accepted (acknowledged) measurements and batches.
  void addIngested(std::uint64_t measurements, std::uint64_t batches);

  // Values sampled from the facade when /metrics is scraped.
  struct Gauges {
    std::uint64_t queue_depth = 0;  // measurements acknowledged but not yet fused
    std::uint64_t wal_bytes = 0;    // bytes in write-ahead logs on disk
    std::uint64_t voxels = 0;       // allocated voxels over all maps
    std::uint64_t maps = 0;
    std::uint64_t memory_bytes = 0;  // the facade's estimate (volumes, meshes, trajectories)
    std::uint64_t measurements_fused_total = 0;  // by this process, WAL replay included
    std::uint64_t batches_fused_total = 0;
    std::uint64_t batches_rejected_total = 0;  // validation, not found, backpressure
  };
  std::string render(const Gauges& gauges) const;

 private:
  struct Histogram {
    std::array<std::uint64_t, kLatencyBucketsS.size()> buckets{};
    std::uint64_t count = 0;
    double sum = 0;
  };
  mutable std::mutex mu_;
  std::map<std::pair<std::string, std::string>, Histogram> latency_;  // (transport, route)
  std::map<std::tuple<std::string, std::string, int>, std::uint64_t> requests_;
  std::atomic<std::uint64_t> ingested_measurements_{0};
  std::atomic<std::uint64_t> ingested_batches_{0};
  // For the ingest-rate gauge: measurements per second over the last window.
  mutable std::chrono::steady_clock::time_point rate_t0_ = std::chrono::steady_clock::now();
  mutable std::uint64_t rate_n0_ = 0;
  mutable double rate_ = 0;
};

// Resident set size of this process in bytes (from /proc/self/statm; 0 where unavailable).
std::uint64_t residentBytes();

}  // namespace adit::server
