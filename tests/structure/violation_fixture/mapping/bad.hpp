// Fixture for the module include check: mapping must not include the server or OpenCV.
#pragma once
#include <opencv2/core.hpp>
#include "adit/server/config.hpp"
