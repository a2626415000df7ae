// The figures an evaluation program prints last, as `name: value` lines, each target judged
// "met" or "MISSED" in the same line, and progress lines before them (bench/README.md).
#pragma once

#include <cstdarg>
#include <cstdio>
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

}  // namespace adit::bench
