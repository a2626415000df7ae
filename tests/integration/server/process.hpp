// Child processes for the server integration tests: a real aditd on 127.0.0.1 (ports chosen
// by the kernel and read back from its stdout) and command-line clients (curl).
#pragma once

#include <sys/types.h>

#include <chrono>
#include <filesystem>
#include <optional>
#include <string>
#include <vector>

namespace adit::test {

// A unique empty directory under the system temp dir, removed by the destructor.
class TempDir {
 public:
  explicit TempDir(const std::string& prefix);
  ~TempDir();
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const std::filesystem::path& path() const { return path_; }

 private:
  std::filesystem::path path_;
};

// A running aditd. Started with --http 127.0.0.1:0 --grpc 127.0.0.1:0 --data DIR plus `extra`
// arguments; start() waits for the "aditd: http ... grpc ..." line. stderr goes to `log_path`.
class AditdProcess {
 public:
  AditdProcess() = default;
  ~AditdProcess();  // SIGKILL if still running
  AditdProcess(const AditdProcess&) = delete;
  AditdProcess& operator=(const AditdProcess&) = delete;

  // Returns an error message, or empty on success.
  std::string start(const std::filesystem::path& data_dir, const std::vector<std::string>& extra,
                    const std::filesystem::path& log_path);
  int httpPort() const { return http_port_; }
  int grpcPort() const { return grpc_port_; }
  std::string httpBase() const { return "http://127.0.0.1:" + std::to_string(http_port_); }
  pid_t pid() const { return pid_; }
  void signal(int sig) const;
  // Waits for exit; the exit status (WEXITSTATUS) or 128+signal, nullopt on timeout.
  std::optional<int> wait(std::chrono::milliseconds timeout);
  bool running() const { return pid_ > 0; }

 private:
  pid_t pid_ = -1;
  int http_port_ = 0;
  int grpc_port_ = 0;
};

// Runs `argv` (argv[0] searched in PATH), captures stdout; returns the exit status (or -1 when
// it could not be started). stdin is /dev/null.
int runCapture(const std::vector<std::string>& argv, std::string* stdout_text,
               const std::string& stdin_file = {});

// The aditd binary under test (compile definition ADITD_PATH).
std::string aditdPath();

}  // namespace adit::test
