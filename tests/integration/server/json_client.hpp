// JSON over REST against a test's aditd (server integration tests): each call expects a status
// (a gtest failure naming the route and the body otherwise) and returns the parsed body
// (discarded json when the body is not JSON, {} when the request failed).
#pragma once

#include <gtest/gtest.h>
#include <httplib.h>

#include <chrono>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>

namespace adit::test {

inline nlohmann::json postJson(httplib::Client& client, const std::string& path,
                               const nlohmann::json& body, int want) {
  auto r = client.Post(path, body.dump(), "application/json");
  EXPECT_TRUE(r) << "POST " << path;
  if (!r) return {};
  EXPECT_EQ(r->status, want) << "POST " << path << ": " << r->body;
  return nlohmann::json::parse(r->body, nullptr, false);
}

inline nlohmann::json getJson(httplib::Client& client, const std::string& path, int want = 200) {
  auto r = client.Get(path);
  EXPECT_TRUE(r) << "GET " << path;
  if (!r) return {};
  EXPECT_EQ(r->status, want) << "GET " << path << ": " << r->body;
  return nlohmann::json::parse(r->body, nullptr, false);
}

// Polls GET `path` (a run) until `done(run)` or the timeout; returns the last answer.
inline nlohmann::json waitForRun(httplib::Client& client, const std::string& path,
                                 const std::function<bool(const nlohmann::json&)>& done,
                                 std::chrono::seconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  nlohmann::json run;
  while (std::chrono::steady_clock::now() < end) {
    run = getJson(client, path);
    if (!run.is_object() || done(run)) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  return run;
}

}  // namespace adit::test
