#include "status_map.hpp"

namespace adit::server {

int httpStatusFor(StatusCode code) {
  switch (code) {
    case StatusCode::kOk:
      return 200;
    case StatusCode::kInvalidArgument:
      return 400;
    case StatusCode::kNotFound:
      return 404;
    case StatusCode::kAlreadyExists:
      return 409;
    case StatusCode::kFailedPrecondition:
      return 412;
    case StatusCode::kOutOfRange:
      return 400;
    case StatusCode::kResourceExhausted:
      return 429;
    case StatusCode::kDataLoss:
      return 500;
    case StatusCode::kUnavailable:
      return 503;
    case StatusCode::kInternal:
      return 500;
  }
  return 500;
}

int grpcStatusFor(StatusCode code) {
  switch (code) {
    case StatusCode::kOk:
      return 0;
    case StatusCode::kInvalidArgument:
      return 3;
    case StatusCode::kNotFound:
      return 5;
    case StatusCode::kAlreadyExists:
      return 6;
    case StatusCode::kFailedPrecondition:
      return 9;
    case StatusCode::kOutOfRange:
      return 11;
    case StatusCode::kResourceExhausted:
      return 8;
    case StatusCode::kDataLoss:
      return 15;
    case StatusCode::kUnavailable:
      return 14;
    case StatusCode::kInternal:
      return 13;
  }
  return 13;
}

// The names of StatusCode are gRPC's canonical code names already.
const char* grpcStatusName(StatusCode code) { return statusCodeName(code); }

}  // namespace adit::server
