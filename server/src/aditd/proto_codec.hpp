// adit.v1 protobuf messages <-> api facade structs, for the gRPC service and the REST binary
// ingest body (Content-Type application/x-protobuf). Conversion never throws; malformed
// messages are kInvalidArgument naming the field by its proto path
// ("measurements[1].depth.depth_f32").
#pragma once

#include "adit/api/requests.hpp"
#include "adit/v1/map_service.pb.h"
#include "adit/v1/measurements.pb.h"

namespace adit::server {

StatusOr<api::IngestRequest> ingestFromProto(const adit::v1::IngestRequest& msg);
StatusOr<api::CreateMapRequest> createMapFromProto(const adit::v1::CreateMapRequest& msg);
StatusOr<api::CreateRunRequest> createRunFromProto(const adit::v1::CreateRunRequest& msg);
StatusOr<api::MeshRequest> meshRequestFromProto(const adit::v1::GetMeshRequest& msg);
StatusOr<api::CompareRequest> compareFromProto(const adit::v1::CompareRequest& msg);

// The facade's field name as the proto spells it ("measurements[0].depth.depth_m" ->
// "measurements[0].depth.depth_f32"; most names are the same).
std::string protoFieldName(const std::string& api_field);

StatusOr<mapping::MeshFormat> meshFormatFromProto(int format);
adit::v1::MeshFormat meshFormatToProto(mapping::MeshFormat format);

void toProto(const api::MapInfo& in, adit::v1::MapInfo* out);
void toProto(const api::RunInfo& in, adit::v1::RunInfo* out);
void toProto(const api::SourceProgress& in, adit::v1::SourceProgress* out);
void toProto(const api::MeshResponse& in, adit::v1::MeshResponse* out);
void toProto(const api::TrajectoryResponse& in, adit::v1::Trajectory* out);
void toProto(const api::DriftResponse& in, adit::v1::DriftReport* out);
void toProto(const api::ViewsAtResponse& in, adit::v1::ViewsResponse* out);
void toProto(const api::SnapshotInfo& in, adit::v1::SnapshotInfo* out);
void toProto(const api::CompareResponse& in, adit::v1::CompareResponse* out);
void toProto(const api::MeshBlock& in, adit::v1::MeshBlock* out);
void toProto(const api::BlockIndex& in, adit::v1::BlockIndex* out);

}  // namespace adit::server
