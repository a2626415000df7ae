#include "process.hpp"

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstring>
#include <random>
#include <regex>
#include <thread>

extern char** environ;

namespace adit::test {

TempDir::TempDir(const std::string& prefix) {
  std::random_device rd;
  for (int attempt = 0; attempt < 100; ++attempt) {
    auto p = std::filesystem::temp_directory_path() /
             (prefix + "-" + std::to_string(getpid()) + "-" + std::to_string(rd()));
    if (std::filesystem::create_directory(p)) {
      path_ = p;
      return;
    }
  }
  throw std::runtime_error("cannot create a temp dir");
}

TempDir::~TempDir() {
  std::error_code ec;
  std::filesystem::remove_all(path_, ec);
}

std::string aditdPath() { return ADITD_PATH; }

namespace {
std::vector<char*> cArgv(std::vector<std::string>& args) {
  std::vector<char*> out;
  for (auto& a : args) out.push_back(a.data());
  out.push_back(nullptr);
  return out;
}
}  // namespace

AditdProcess::~AditdProcess() {
  if (pid_ > 0) {
    ::kill(pid_, SIGKILL);
    int st = 0;
    ::waitpid(pid_, &st, 0);
  }
}

std::string AditdProcess::start(const std::filesystem::path& data_dir,
                                const std::vector<std::string>& extra,
                                const std::filesystem::path& log_path) {
  std::vector<std::string> args = {aditdPath(),   "--http", "127.0.0.1:0",    "--grpc",
                                   "127.0.0.1:0", "--data", data_dir.string()};
  args.insert(args.end(), extra.begin(), extra.end());
  int out_pipe[2];
  if (::pipe(out_pipe) != 0) return "pipe failed";
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 0, "/dev/null", O_RDONLY, 0);
  posix_spawn_file_actions_adddup2(&fa, out_pipe[1], 1);
  posix_spawn_file_actions_addopen(&fa, 2, log_path.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
  posix_spawn_file_actions_addclose(&fa, out_pipe[0]);
  posix_spawn_file_actions_addclose(&fa, out_pipe[1]);
  auto argv = cArgv(args);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, argv[0], &fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  ::close(out_pipe[1]);
  if (rc != 0) {
    ::close(out_pipe[0]);
    return std::string("posix_spawn failed: ") + std::strerror(rc);
  }
  pid_ = pid;
  // Read stdout until the ports line (or EOF / 30 s).
  std::string text;
  const std::regex line_re(R"(aditd: http 127\.0\.0\.1:(\d+) grpc 127\.0\.0\.1:(\d+))");
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(30);
  std::smatch m;
  while (std::chrono::steady_clock::now() < deadline) {
    pollfd p{out_pipe[0], POLLIN, 0};
    if (::poll(&p, 1, 100) > 0) {
      char buf[512];
      const ssize_t n = ::read(out_pipe[0], buf, sizeof buf);
      if (n <= 0) break;
      text.append(buf, static_cast<std::size_t>(n));
      if (std::regex_search(text, m, line_re) &&
          text.find('\n', static_cast<std::size_t>(m.position(0))) != std::string::npos) {
        http_port_ = std::stoi(m[1].str());
        grpc_port_ = std::stoi(m[2].str());
        // Keep draining stdout in the background so the child never blocks on a full pipe.
        std::thread([fd = out_pipe[0]] {
          char b[512];
          while (::read(fd, b, sizeof b) > 0) {
          }
          ::close(fd);
        }).detach();
        return {};
      }
    }
  }
  ::close(out_pipe[0]);
  return "aditd did not print its ports; stdout was: '" + text + "'";
}

void AditdProcess::signal(int sig) const {
  if (pid_ > 0) ::kill(pid_, sig);
}

std::optional<int> AditdProcess::wait(std::chrono::milliseconds timeout) {
  if (pid_ <= 0) return std::nullopt;
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (true) {
    int st = 0;
    const pid_t r = ::waitpid(pid_, &st, WNOHANG);
    if (r == pid_) {
      pid_ = -1;
      if (WIFEXITED(st)) return WEXITSTATUS(st);
      if (WIFSIGNALED(st)) return 128 + WTERMSIG(st);
      return -1;
    }
    if (std::chrono::steady_clock::now() >= deadline) return std::nullopt;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
}

int runCapture(const std::vector<std::string>& argv_in, std::string* stdout_text,
               const std::string& stdin_file) {
  std::vector<std::string> args = argv_in;
  int out_pipe[2];
  if (::pipe(out_pipe) != 0) return -1;
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 0, stdin_file.empty() ? "/dev/null" : stdin_file.c_str(),
                                   O_RDONLY, 0);
  posix_spawn_file_actions_adddup2(&fa, out_pipe[1], 1);
  posix_spawn_file_actions_addclose(&fa, out_pipe[0]);
  posix_spawn_file_actions_addclose(&fa, out_pipe[1]);
  auto argv = cArgv(args);
  pid_t pid = -1;
  const int rc = posix_spawnp(&pid, argv[0], &fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&fa);
  ::close(out_pipe[1]);
  if (rc != 0) {
    ::close(out_pipe[0]);
    return -1;
  }
  std::string text;
  char buf[4096];
  ssize_t n;
  while ((n = ::read(out_pipe[0], buf, sizeof buf)) > 0)
    text.append(buf, static_cast<std::size_t>(n));
  ::close(out_pipe[0]);
  int st = 0;
  ::waitpid(pid, &st, 0);
  if (stdout_text != nullptr) *stdout_text = std::move(text);
  return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

}  // namespace adit::test
