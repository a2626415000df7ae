#include "metrics.hpp"

#include <unistd.h>

#include <cstdio>
#include <sstream>
#include <tuple>

namespace adit::server {

void Metrics::observeRequest(const std::string& transport, const std::string& route, int status,
                             double seconds) {
  std::lock_guard lock(mu_);
  auto& h = latency_[{transport, route}];
  for (std::size_t i = 0; i < kLatencyBucketsS.size(); ++i) {
    if (seconds <= kLatencyBucketsS[i]) ++h.buckets[i];
  }
  ++h.count;
  h.sum += seconds;
  ++requests_[{transport, route, status}];
}

void Metrics::addIngested(std::uint64_t measurements, std::uint64_t batches) {
  ingested_measurements_ += measurements;
  ingested_batches_ += batches;
}

namespace {
std::string escapeLabel(const std::string& s) {
  std::string out;
  for (char c : s) {
    if (c == '\\' || c == '"') out += '\\';
    if (c == '\n') {
      out += "\\n";
      continue;
    }
    out += c;
  }
  return out;
}
}  // namespace

std::string Metrics::render(const Gauges& g) const {
  std::ostringstream o;
  o.precision(10);
  const std::uint64_t n = ingested_measurements_.load();
  {
    // Rate over the interval since the previous scrape (at least one second apart; a scrape
    // sooner reports the previous figure).
    std::lock_guard lock(mu_);
    const auto now = std::chrono::steady_clock::now();
    const double dt = std::chrono::duration<double>(now - rate_t0_).count();
    if (dt >= 1.0) {
      rate_ = static_cast<double>(n - rate_n0_) / dt;
      rate_t0_ = now;
      rate_n0_ = n;
    }
  }
  o << "# HELP adit_ingest_measurements_total Measurements acknowledged (durable in the WAL).\n"
    << "# TYPE adit_ingest_measurements_total counter\n"
    << "adit_ingest_measurements_total " << n << "\n"
    << "# HELP adit_ingest_batches_total Ingest batches acknowledged.\n"
    << "# TYPE adit_ingest_batches_total counter\n"
    << "adit_ingest_batches_total " << ingested_batches_.load() << "\n"
    << "# HELP adit_ingest_rate_measurements_per_second Ingest rate between the last scrapes.\n"
    << "# TYPE adit_ingest_rate_measurements_per_second gauge\n"
    << "adit_ingest_rate_measurements_per_second " << rate_ << "\n"
    << "# HELP adit_fused_measurements_total Measurements fused (WAL replay included).\n"
    << "# TYPE adit_fused_measurements_total counter\n"
    << "adit_fused_measurements_total " << g.measurements_fused_total << "\n"
    << "# HELP adit_fused_batches_total Batches fused (WAL replay included).\n"
    << "# TYPE adit_fused_batches_total counter\n"
    << "adit_fused_batches_total " << g.batches_fused_total << "\n"
    << "# HELP adit_ingest_rejected_batches_total Batches rejected (validation, unknown ids, "
       "backpressure).\n"
    << "# TYPE adit_ingest_rejected_batches_total counter\n"
    << "adit_ingest_rejected_batches_total " << g.batches_rejected_total << "\n"
    << "# HELP adit_ingest_queue_depth Measurements acknowledged but not yet fused.\n"
    << "# TYPE adit_ingest_queue_depth gauge\n"
    << "adit_ingest_queue_depth " << g.queue_depth << "\n"
    << "# HELP adit_wal_bytes Bytes in write-ahead logs on disk.\n"
    << "# TYPE adit_wal_bytes gauge\n"
    << "adit_wal_bytes " << g.wal_bytes << "\n"
    << "# HELP adit_voxels Allocated voxels over all maps.\n"
    << "# TYPE adit_voxels gauge\n"
    << "adit_voxels " << g.voxels << "\n"
    << "# HELP adit_maps Open maps.\n"
    << "# TYPE adit_maps gauge\n"
    << "adit_maps " << g.maps << "\n"
    << "# HELP adit_map_memory_bytes Memory held by maps (volumes, meshes, trajectories), "
       "estimate.\n"
    << "# TYPE adit_map_memory_bytes gauge\n"
    << "adit_map_memory_bytes " << g.memory_bytes << "\n"
    << "# HELP adit_process_resident_memory_bytes Resident set size.\n"
    << "# TYPE adit_process_resident_memory_bytes gauge\n"
    << "adit_process_resident_memory_bytes " << residentBytes() << "\n";
  std::lock_guard lock(mu_);
  o << "# HELP adit_requests_total Requests by transport, route and status.\n"
    << "# TYPE adit_requests_total counter\n";
  for (const auto& [key, count] : requests_) {
    o << "adit_requests_total{transport=\"" << std::get<0>(key) << "\",route=\""
      << escapeLabel(std::get<1>(key)) << "\",code=\"" << std::get<2>(key) << "\"} " << count
      << "\n";
  }
  o << "# HELP adit_request_duration_seconds Request latency.\n"
    << "# TYPE adit_request_duration_seconds histogram\n";
  for (const auto& [key, h] : latency_) {
    const std::string labels =
        "transport=\"" + key.first + "\",route=\"" + escapeLabel(key.second) + "\"";
    for (std::size_t i = 0; i < kLatencyBucketsS.size(); ++i) {
      o << "adit_request_duration_seconds_bucket{" << labels << ",le=\"" << kLatencyBucketsS[i]
        << "\"} " << h.buckets[i] << "\n";
    }
    o << "adit_request_duration_seconds_bucket{" << labels << ",le=\"+Inf\"} " << h.count << "\n"
      << "adit_request_duration_seconds_sum{" << labels << "} " << h.sum << "\n"
      << "adit_request_duration_seconds_count{" << labels << "} " << h.count << "\n";
  }
  return o.str();
}

std::uint64_t residentBytes() {
  std::FILE* f = std::fopen("/proc/self/statm", "r");
  if (f == nullptr) return 0;
  unsigned long long size = 0, resident = 0;
  const int n = std::fscanf(f, "%llu %llu", &size, &resident);
  std::fclose(f);
  if (n != 2) return 0;
  return static_cast<std::uint64_t>(resident) * static_cast<std::uint64_t>(sysconf(_SC_PAGESIZE));
}

}  // namespace adit::server
