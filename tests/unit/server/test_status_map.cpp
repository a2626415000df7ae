// The server's one table from StatusCode to HTTP and gRPC codes (server/src/aditd/status_map.hpp).
#include "status_map.hpp"

#include <gtest/gtest.h>

namespace adit::server {
namespace {

TEST(ServerStatusMap, HttpAndGrpcCodes) {
  EXPECT_EQ(httpStatusFor(StatusCode::kOk), 200);
  EXPECT_EQ(httpStatusFor(StatusCode::kInvalidArgument), 400);
  EXPECT_EQ(httpStatusFor(StatusCode::kNotFound), 404);
  EXPECT_EQ(httpStatusFor(StatusCode::kAlreadyExists), 409);
  EXPECT_EQ(httpStatusFor(StatusCode::kResourceExhausted), 429);
  EXPECT_EQ(httpStatusFor(StatusCode::kUnavailable), 503);
  EXPECT_EQ(grpcStatusFor(StatusCode::kOk), 0);
  EXPECT_EQ(grpcStatusFor(StatusCode::kInvalidArgument), 3);
  EXPECT_EQ(grpcStatusFor(StatusCode::kNotFound), 5);
  EXPECT_EQ(grpcStatusFor(StatusCode::kAlreadyExists), 6);
  EXPECT_EQ(grpcStatusFor(StatusCode::kResourceExhausted), 8);
  EXPECT_EQ(grpcStatusFor(StatusCode::kFailedPrecondition), 9);
  EXPECT_EQ(grpcStatusFor(StatusCode::kOutOfRange), 11);
  EXPECT_EQ(grpcStatusFor(StatusCode::kInternal), 13);
  EXPECT_EQ(grpcStatusFor(StatusCode::kUnavailable), 14);
  EXPECT_EQ(grpcStatusFor(StatusCode::kDataLoss), 15);
  EXPECT_STREQ(grpcStatusName(StatusCode::kResourceExhausted), "RESOURCE_EXHAUSTED");
}

}  // namespace
}  // namespace adit::server
