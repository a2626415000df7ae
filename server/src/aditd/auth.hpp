// Bearer-token authorisation with read and write scopes (ServerConfig::tokens).
// Thread safety: immutable after construction; check() may be called concurrently.
#pragma once

#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "config.hpp"

namespace adit::server {

enum class AuthResult {
  kAllowed,
  kUnauthenticated,  // no token or an unknown token: HTTP 401 / gRPC UNAUTHENTICATED
  kForbidden,        // a known token without the scope: HTTP 403 / gRPC PERMISSION_DENIED
};

class Authorizer {
 public:
  explicit Authorizer(const std::vector<TokenConfig>& tokens);
  bool enabled() const { return !tokens_.empty(); }
  // `authorization` is the header's value ("Bearer TOKEN"); empty when absent.
  AuthResult check(std::string_view authorization, Scope needed) const;

 private:
  std::unordered_map<std::string, TokenConfig> tokens_;
};

}  // namespace adit::server
