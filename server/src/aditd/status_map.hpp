// The one mapping from adit::StatusCode to HTTP and gRPC status codes, so REST and gRPC answer
// the same failure the same way (the facade returns Status and knows no transport; this table
// is the server's). Plain ints: no gRPC or HTTP headers here.
//
//   StatusCode            HTTP  gRPC
//   kOk                   200   0  OK
//   kInvalidArgument      400   3  INVALID_ARGUMENT
//   kNotFound             404   5  NOT_FOUND
//   kAlreadyExists        409   6  ALREADY_EXISTS
//   kFailedPrecondition   412   9  FAILED_PRECONDITION  (e.g. a source "not available yet")
//   kOutOfRange           400  11  OUT_OF_RANGE
//   kResourceExhausted    429   8  RESOURCE_EXHAUSTED   (full queue, oversized batch: retry later
//                                                        or split)
//   kDataLoss             500  15  DATA_LOSS
//   kUnavailable          503  14  UNAVAILABLE          (also "timed out" waits)
//   kInternal             500  13  INTERNAL
#pragma once

#include "adit/mapping/status.hpp"

namespace adit::server {

int httpStatusFor(StatusCode code);
int grpcStatusFor(StatusCode code);
// "OK", "INVALID_ARGUMENT", ... (gRPC's canonical names).
const char* grpcStatusName(StatusCode code);

}  // namespace adit::server
