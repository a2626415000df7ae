// JSON <-> api facade structs for the REST routes (docs/api.md has the wire shapes).
//
// Parsing never throws: a missing key, a wrong type or an out-of-range number is
// kInvalidArgument naming the field as the client wrote it ("measurements[2].T_W_S").
// Numbers may also be written as the strings "NaN", "Infinity" and "-Infinity" (as in the
// proto3 JSON mapping), so that non-finite values reach the facade's validation and are
// rejected there with the field's name rather than as a JSON syntax error.
//
// 64-bit values (seqs, mesh versions) are JSON numbers; the facade keeps mesh versions below
// 2^53, so JavaScript numbers hold them exactly.
//
// The facade names nested fields by its own struct layout ("config.voxel_size_m",
// "measurements[0].points.points_S"); restFieldName() rewrites them to the flat REST names.
#pragma once

#include <nlohmann/json.hpp>
#include <string>

#include "adit/api/requests.hpp"

namespace adit::server {

using Json = nlohmann::json;

// Parses a body as JSON; kInvalidArgument naming field "body" on a syntax error.
StatusOr<Json> parseJsonBody(const std::string& body);

StatusOr<api::CreateMapRequest> createMapFromJson(const Json& body);
StatusOr<api::CreateRunRequest> createRunFromJson(const std::string& map, const Json& body);
StatusOr<api::IngestRequest> ingestFromJson(const std::string& map, const std::string& run,
                                            const Json& body);

Json toJson(const api::MapConfig& config);
Json toJson(const api::MapInfo& info);
Json toJson(const api::SourceProgress& progress);
Json toJson(const api::RunInfo& info);
Json toJson(const api::TrajectoryResponse& trajectory);
Json toJson(const api::DriftResponse& drift);
Json toJson(const api::ViewsAtResponse& views);
Json toJson(const api::SnapshotInfo& snapshot);
Json toJson(const api::CompareResponse& compare);
// The delta form of a mesh response (since=...): block list with base64 bodies.
// The mesh delta as a JSON document (docs/api.md), serialised directly.
std::string meshDeltaJsonText(const api::MeshResponse& mesh);

// {"error": {"code": "INVALID_ARGUMENT", "message": ..., "field": ...}} with REST field names.
Json errorJson(const Status& status);
std::string restFieldName(const std::string& api_field);

std::string base64Encode(std::string_view bytes);
void base64Append(std::string& out, std::string_view bytes);
// kInvalidArgument naming `field` when the text is not base64.
StatusOr<std::string> base64Decode(std::string_view text, const std::string& field);

}  // namespace adit::server
