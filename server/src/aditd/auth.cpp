#include "auth.hpp"

namespace adit::server {

Authorizer::Authorizer(const std::vector<TokenConfig>& tokens) {
  for (const auto& t : tokens) tokens_[t.token] = t;
}

AuthResult Authorizer::check(std::string_view authorization, Scope needed) const {
  if (tokens_.empty()) return AuthResult::kAllowed;
  constexpr std::string_view kBearer = "Bearer ";
  if (authorization.size() <= kBearer.size() ||
      authorization.substr(0, kBearer.size()) != kBearer) {
    return AuthResult::kUnauthenticated;
  }
  const auto it = tokens_.find(std::string(authorization.substr(kBearer.size())));
  if (it == tokens_.end()) return AuthResult::kUnauthenticated;
  const bool ok = needed == Scope::kRead ? it->second.read : it->second.write;
  return ok ? AuthResult::kAllowed : AuthResult::kForbidden;
}

}  // namespace adit::server
