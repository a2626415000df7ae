// The figures an evaluation program prints last, as `name: value` lines, each target judged
// "met" or "MISSED" in the same line, and progress lines before them (bench/README.md).
#pragma once

#include <chrono>
#include <cstdarg>
#include <cstdio>
#include <ctime>
#include <string>
#include <vector>

namespace adit::bench {

struct Figure {
  std::string name;
  double value = 0;
  int precision = 3;
  std::string target;  // e.g. ">= 2"; empty = information only
  bool met = true;
};

class Report {
 public:
  void info(const std::string& name, double value, int precision = 3) {
    figures_.push_back({name, value, precision, {}, true});
  }
  void atLeast(const std::string& name, double value, double bound, int precision = 3) {
    figures_.push_back({name, value, precision, ">= " + format(bound), value >= bound});
  }
  void atMost(const std::string& name, double value, double bound, int precision = 3) {
    figures_.push_back({name, value, precision, "<= " + format(bound), value <= bound});
  }
  void print() const {
    std::printf("\n");
    for (const Figure& f : figures_) {
      std::printf("%s: %.*f", f.name.c_str(), f.precision, f.value);
      if (!f.target.empty())
        std::printf("  (target %s: %s)", f.target.c_str(), f.met ? "met" : "MISSED");
      std::printf("\n");
    }
    std::fflush(stdout);
  }

 private:
  static std::string format(double v) {
    char buf[64];
    std::snprintf(buf, sizeof buf, "%g", v);
    return buf;
  }
  std::vector<Figure> figures_;
};

// A progress line (before the figures).
__attribute__((format(printf, 1, 2))) inline void note(const char* fmt, ...) {
  va_list args;
  va_start(args, fmt);
  std::vprintf(fmt, args);
  va_end(args);
  std::printf("\n");
  std::fflush(stdout);
}

// Wall seconds between two steady-clock times; CPU seconds of the process so far.
inline double seconds(std::chrono::steady_clock::time_point a,
                      std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}
inline double cpuSeconds() { return static_cast<double>(std::clock()) / CLOCKS_PER_SEC; }

// The 1-minute load average: how busy the shared machine was (above the core count, wall
// times are inflated). -1 when /proc/loadavg cannot be read.
inline double loadAverage() {
  double load = -1;
  if (std::FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &load) != 1) load = -1;
    std::fclose(f);
  }
  return load;
}

}  // namespace adit::bench
