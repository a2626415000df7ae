// Aravis's fake GigE Vision camera (arv-fake-gv-camera-0.8) as a real process on 127.0.0.1,
// for tests of the live sources (test_live_camera.cpp, server/test_aravis_source.cpp). Only one
// can serve UDP 127.0.0.1:3956 at a time, so such tests run serially.
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

extern char** environ;

namespace adit::test {

inline constexpr int kGvcpPort = 3956;  // GigE Vision control port

// Inodes of the UDP sockets bound to 127.0.0.1:port or 0.0.0.0:port (from /proc/net/udp).
inline std::vector<std::string> udpSocketInodes(int port) {
  char want_lo[32], want_any[32];
  std::snprintf(want_lo, sizeof want_lo, "0100007F:%04X", port);
  std::snprintf(want_any, sizeof want_any, "00000000:%04X", port);
  std::vector<std::string> inodes;
  std::ifstream in("/proc/net/udp");
  std::string line;
  std::getline(in, line);  // header
  while (std::getline(in, line)) {
    std::istringstream ss(line);
    std::string sl, local, remote, st, queues, tr, retr, uid, timeout, inode;
    if (!(ss >> sl >> local >> remote >> st >> queues >> tr >> retr >> uid >> timeout >> inode))
      continue;
    if (local == want_lo || local == want_any) inodes.push_back(inode);
  }
  return inodes;
}

inline bool processOwnsSocket(pid_t pid, const std::string& inode) {
  std::error_code ec;
  const std::string want = "socket:[" + inode + "]";
  for (const auto& e :
       std::filesystem::directory_iterator("/proc/" + std::to_string(pid) + "/fd", ec)) {
    std::error_code ec2;
    if (std::filesystem::read_symlink(e.path(), ec2).string() == want) return true;
  }
  return false;
}

inline std::string fakeCameraLog(const std::filesystem::path& p) {
  std::ifstream in(p);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// One arv-fake-gv-camera-0.8 process on 127.0.0.1.
class FakeGvCamera {
 public:
  // `extra_args` go to arv-fake-gv-camera-0.8 as well (e.g. {"-r", "50"}: drop 5 % of packets).
  explicit FakeGvCamera(std::string serial, std::vector<std::string> extra_args = {})
      : serial_(std::move(serial)), extra_args_(std::move(extra_args)) {
    log_ = std::filesystem::temp_directory_path() /
           ("adit_fake_gv_" + serial_ + "_" + std::to_string(::getpid()) + ".log");
  }
  ~FakeGvCamera() {
    kill();
    std::error_code ec;
    std::filesystem::remove(log_, ec);
  }
  FakeGvCamera(const FakeGvCamera&) = delete;
  FakeGvCamera& operator=(const FakeGvCamera&) = delete;

  // Starts the camera and waits (10 s deadline) until this process holds UDP 127.0.0.1:3956.
  // Returns "" when it serves, else why not.
  std::string start() {
    if (pid_ > 0) return "already running";
    if (auto held = udpSocketInodes(kGvcpPort); !held.empty())
      return "UDP port 3956 on 127.0.0.1 is already bound by another process (socket inode " +
             held.front() +
             "): another GigE Vision camera, e.g. a stale arv-fake-gv-camera-0.8, is running; "
             "stop it";
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_addopen(&fa, 0, "/dev/null", O_RDONLY, 0);
    posix_spawn_file_actions_addopen(&fa, 1, log_.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    posix_spawn_file_actions_adddup2(&fa, 1, 2);
    std::vector<std::string> args = {"arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", serial_};
    args.insert(args.end(), extra_args_.begin(), extra_args_.end());
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    const int rc = posix_spawnp(&pid_, argv[0], &fa, nullptr, argv.data(), environ);
    posix_spawn_file_actions_destroy(&fa);
    if (rc != 0) {
      pid_ = 0;
      return "cannot start arv-fake-gv-camera-0.8 (" + std::string(std::strerror(rc)) +
             "); install aravis-tools";
    }
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(10000);
    while (std::chrono::steady_clock::now() < deadline) {
      int status = 0;
      if (::waitpid(pid_, &status, WNOHANG) == pid_) {
        pid_ = 0;
        return "arv-fake-gv-camera-0.8 -i 127.0.0.1 -s " + serial_ +
               " exited before serving (it cannot bind 127.0.0.1:3956 here?); its output: " +
               fakeCameraLog(log_);
      }
      for (const auto& inode : udpSocketInodes(kGvcpPort))
        if (processOwnsSocket(pid_, inode)) return "";
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    kill();
    return "arv-fake-gv-camera-0.8 did not bind 127.0.0.1:3956 within 10 s; its output: " +
           fakeCameraLog(log_);
  }

  void kill() {
    if (pid_ <= 0) return;
    ::kill(pid_, SIGKILL);
    int status = 0;
    ::waitpid(pid_, &status, 0);
    pid_ = 0;
  }

  const std::string& serial() const { return serial_; }

 private:
  std::string serial_;
  std::vector<std::string> extra_args_;
  std::filesystem::path log_;
  pid_t pid_ = 0;
};

}  // namespace adit::test
