#include "config.hpp"

#include <charconv>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

namespace adit::server {

StatusOr<Endpoint> parseEndpoint(const std::string& text, const std::string& field) {
  Endpoint ep;
  std::string port_text = text;
  const auto colon = text.rfind(':');
  if (colon != std::string::npos) {
    if (colon > 0) ep.host = text.substr(0, colon);
    port_text = text.substr(colon + 1);
  }
  int port = -1;
  const auto* end = port_text.data() + port_text.size();
  const auto [ptr, ec] = std::from_chars(port_text.data(), end, port);
  if (port_text.empty() || ec != std::errc() || ptr != end || port < 0 || port > 65535) {
    return Status::invalidArgument(
        field, "expected HOST:PORT with a port in [0, 65535], got '" + text + "'");
  }
  ep.port = port;
  return ep;
}

Status parseConfigJson(const std::string& text, ServerConfig& config) {
  using nlohmann::json;
  json doc;
  try {
    doc = json::parse(text);
  } catch (const json::exception& e) {
    return Status::invalidArgument("config", std::string("not valid JSON: ") + e.what());
  }
  if (!doc.is_object()) return Status::invalidArgument("config", "must be a JSON object");
  for (const auto& [key, value] : doc.items()) {
    auto want_string = [&]() -> StatusOr<std::string> {
      if (!value.is_string()) return Status::invalidArgument(key, "must be a string");
      return value.get<std::string>();
    };
    if (key == "http" || key == "grpc") {
      Endpoint& ep = key == "http" ? config.http : config.grpc;
      bool& enabled = key == "http" ? config.http_enabled : config.grpc_enabled;
      if (value.is_null() || (value.is_boolean() && !value.get<bool>())) {
        enabled = false;
        continue;
      }
      auto s = want_string();
      if (!s) return s.status();
      auto parsed = parseEndpoint(*s, key);
      if (!parsed) return parsed.status();
      ep = *parsed;
      enabled = true;
    } else if (key == "data") {
      auto s = want_string();
      if (!s) return s.status();
      config.data_dir = *s;
    } else if (key == "web_dir") {
      auto s = want_string();
      if (!s) return s.status();
      config.web_dir = *s;
    } else if (key == "scenes_dir") {
      auto s = want_string();
      if (!s) return s.status();
      config.scenes_dir = *s;
    } else if (key == "log_level") {
      auto s = want_string();
      if (!s) return s.status();
      config.log_level = *s;
    } else if (key == "max_request_bytes") {
      if (!value.is_number_unsigned() || value.get<std::uint64_t>() == 0) {
        return Status::invalidArgument(key, "must be a positive integer");
      }
      config.max_request_bytes = value.get<std::size_t>();
    } else if (key == "http_threads") {
      if (!value.is_number_unsigned() || value.get<std::uint64_t>() == 0 ||
          value.get<std::uint64_t>() > 1024) {
        return Status::invalidArgument(key, "must be an integer in [1, 1024]");
      }
      config.http_threads = value.get<int>();
    } else if (key == "shutdown_grace_s") {
      if (!value.is_number() || !(value.get<double>() >= 0)) {
        return Status::invalidArgument(key, "must be a non-negative number");
      }
      config.shutdown_grace_s = value.get<double>();
    } else if (key == "mesh_delta_tolerance_voxels") {
      if (!value.is_number() || !(value.get<double>() >= 0) || !(value.get<double>() <= 1)) {
        return Status::invalidArgument(key, "must be a number in [0, 1]");
      }
      config.service.mesh_delta_tolerance_voxels = value.get<double>();
    } else if (key == "max_queue_batches" || key == "snapshot_every_batches" ||
               key == "snapshot_every_wal_bytes" || key == "keep_snapshots" ||
               key == "wal_segment_bytes" || key == "max_measurements_per_batch" ||
               key == "max_points_per_measurement" || key == "max_batch_bytes" ||
               key == "mesh_interval_ms") {
      if (!value.is_number_unsigned()) {
        return Status::invalidArgument(key, "must be a non-negative integer");
      }
      const auto v = value.get<std::uint64_t>();
      auto& sc = config.service;
      if (key == "max_queue_batches") sc.max_queue_batches = v;
      if (key == "snapshot_every_batches") sc.snapshot_every_batches = v;
      if (key == "snapshot_every_wal_bytes") sc.snapshot_every_wal_bytes = v;
      if (key == "keep_snapshots") sc.keep_snapshots = v;
      if (key == "wal_segment_bytes") sc.wal_segment_bytes = v;
      if (key == "max_measurements_per_batch") sc.limits.max_measurements_per_batch = v;
      if (key == "max_points_per_measurement") sc.limits.max_points_per_measurement = v;
      if (key == "max_batch_bytes") sc.limits.max_batch_bytes = v;
      if (key == "mesh_interval_ms") {
        if (v > 60'000) return Status::invalidArgument(key, "must be at most 60000");
        sc.mesh_interval_ms = static_cast<std::uint32_t>(v);
      }
    } else if (key == "tokens") {
      if (!value.is_array()) return Status::invalidArgument(key, "must be an array");
      config.tokens.clear();
      for (std::size_t i = 0; i < value.size(); ++i) {
        const std::string f = "tokens[" + std::to_string(i) + "]";
        const auto& t = value[i];
        if (!t.is_object()) return Status::invalidArgument(f, "must be an object");
        if (!t.contains("token") || !t["token"].is_string() ||
            t["token"].get<std::string>().empty()) {
          return Status::invalidArgument(f + ".token", "must be a non-empty string");
        }
        TokenConfig tc;
        tc.token = t["token"].get<std::string>();
        tc.read = false;
        if (!t.contains("scopes") || !t["scopes"].is_array() || t["scopes"].empty()) {
          return Status::invalidArgument(f + ".scopes",
                                         "must be a non-empty array of \"read\" / \"write\"");
        }
        for (std::size_t k = 0; k < t["scopes"].size(); ++k) {
          const auto& s = t["scopes"][k];
          const std::string sf = f + ".scopes[" + std::to_string(k) + "]";
          if (!s.is_string()) return Status::invalidArgument(sf, "must be a string");
          if (s == "read") {
            tc.read = true;
          } else if (s == "write") {
            tc.write = true;
            tc.read = true;  // writing without reading back is never useful
          } else {
            return Status::invalidArgument(sf, "must be \"read\" or \"write\"");
          }
        }
        config.tokens.push_back(std::move(tc));
      }
    } else {
      return Status::invalidArgument(key, "unknown configuration key");
    }
  }
  return Status::ok();
}

Status loadConfigFile(const std::string& path, ServerConfig& config) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return {StatusCode::kNotFound, "cannot open config file", path};
  std::stringstream ss;
  ss << in.rdbuf();
  Status s = parseConfigJson(ss.str(), config);
  if (!s.isOk()) {
    return {s.code(), path + ": " + s.field() + ": " + s.message(), s.field()};
  }
  return s;
}

}  // namespace adit::server
