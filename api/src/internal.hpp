// Helpers shared by the api's sources (not installed, not part of the public API).
#pragma once

#include <string>

#include "adit/api/requests.hpp"
#include "adit/mapping/integrators.hpp"
#include "adit/mapping/mesher.hpp"
#include "adit/mapping/tsdf_volume.hpp"

namespace adit::api::internal {

// The same status with `prefix` put in front of its field ("config." + "voxel_size_m").
Status withFieldPrefix(const Status& s, const std::string& prefix);

mapping::VolumeConfig toVolumeConfig(const MapConfig& config);
mapping::WeightModel toWeightModel(const WeightOptions& weights);
// The map's meshing: MapConfig::mesh_min_weight, raised by mesh_max_sigma_m when set.
mapping::MesherConfig toMesherConfig(const MapConfig& config);

// Payload bytes a measurement carries (for Limits::max_batch_bytes and metrics).
std::size_t measurementBytes(const Measurement& m);

}  // namespace adit::api::internal
