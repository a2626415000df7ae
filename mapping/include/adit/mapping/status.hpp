// Status results for expected failures (bad input, missing files, unknown ids).
// Broken invariants throw instead; see DESIGN.md, "Errors".
#pragma once

#include <optional>
#include <string>
#include <utility>

namespace adit {

enum class StatusCode {
  kOk = 0,
  kInvalidArgument,     // a field of the request is malformed; `field` names it
  kNotFound,            // an id, a file or a map that does not exist
  kAlreadyExists,       // creating something that is already there
  kFailedPrecondition,  // valid request, wrong state (e.g. incompatible volumes)
  kOutOfRange,          // a value outside what the object supports
  kResourceExhausted,   // a limit was hit (size, memory, queue)
  kDataLoss,            // a file is truncated or corrupt
  kUnavailable,         // a device or peer is gone; retrying may help
  kInternal,            // should not happen; logged with its cause
};

const char* statusCodeName(StatusCode code);

class [[nodiscard]] Status {
 public:
  Status() = default;
  Status(StatusCode code, std::string message, std::string field = {})
      : code_(code), message_(std::move(message)), field_(std::move(field)) {}

  static Status ok() { return {}; }
  static Status invalidArgument(std::string field, std::string message) {
    return {StatusCode::kInvalidArgument, std::move(message), std::move(field)};
  }

  bool isOk() const { return code_ == StatusCode::kOk; }
  explicit operator bool() const { return isOk(); }
  StatusCode code() const { return code_; }
  const std::string& message() const { return message_; }
  // The request field (or file) the error is about; empty when it is not about one.
  const std::string& field() const { return field_; }
  // "INVALID_ARGUMENT: truncation_m: must be positive" -- for logs and tests.
  std::string toString() const;

 private:
  StatusCode code_ = StatusCode::kOk;
  std::string message_;
  std::string field_;
};

// A value or the reason there is none.
template <class T>
class [[nodiscard]] StatusOr {
 public:
  StatusOr(T value) : value_(std::move(value)) {}          // NOLINT: implicit by design
  StatusOr(Status status) : status_(std::move(status)) {}  // NOLINT
  bool isOk() const { return value_.has_value(); }
  explicit operator bool() const { return isOk(); }
  const Status& status() const { return status_; }
  T& value() & { return *value_; }
  const T& value() const& { return *value_; }
  T&& value() && { return std::move(*value_); }
  T* operator->() { return &*value_; }
  const T* operator->() const { return &*value_; }
  T& operator*() & { return *value_; }
  const T& operator*() const& { return *value_; }

 private:
  Status status_;
  std::optional<T> value_;
};

}  // namespace adit
