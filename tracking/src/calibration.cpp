#include "adit/tracking/calibration.hpp"

#include <cmath>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace adit::tracking {

namespace {

cv::Mat cameraMatrix(const CameraModel& m) {
  return (cv::Mat_<double>(3, 3) << m.fx_px, 0, m.cx_px, 0, m.fy_px, m.cy_px, 0, 0, 1);
}

cv::Mat distortionVector(const CameraModel& m) {
  const Distortion& d = m.distortion;
  return (cv::Mat_<double>(5, 1) << d.k1, d.k2, d.p1, d.p2, d.k3);
}

CameraModel toModel(const std::string& name, cv::Size size, const cv::Mat& K, const cv::Mat& D) {
  CameraModel m;
  m.name = name;
  m.width_px = size.width;
  m.height_px = size.height;
  m.fx_px = K.at<double>(0, 0);
  m.fy_px = K.at<double>(1, 1);
  m.cx_px = K.at<double>(0, 2);
  m.cy_px = K.at<double>(1, 2);
  cv::Mat d;
  D.reshape(1, 1).convertTo(d, CV_64F);
  auto at = [&](int i) { return i < d.cols ? d.at<double>(0, i) : 0.0; };
  m.distortion = {at(0), at(1), at(2), at(3), at(4)};
  return m;
}

template <int R, int C>
Eigen::Matrix<double, R, C> toEigen(const cv::Mat& m) {
  cv::Mat d;
  m.convertTo(d, CV_64F);
  Eigen::Matrix<double, R, C> out;
  for (int r = 0; r < R; ++r)
    for (int c = 0; c < C; ++c) out(r, c) = d.at<double>(r, c);
  return out;
}

Eigen::Isometry3d fromRt(const cv::Mat& R_or_rvec, const cv::Mat& t) {
  cv::Mat R = R_or_rvec;
  if (R.total() == 3) cv::Rodrigues(R_or_rvec, R);
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = toEigen<3, 3>(R);
  T.translation() = toEigen<3, 1>(t.reshape(1, 3));
  return T;
}

int constraintFlags(const IntrinsicsConstraints& c) {
  int flags = 0;
  if (c.fix_aspect_ratio) flags |= cv::CALIB_FIX_ASPECT_RATIO;
  if (c.zero_tangential) flags |= cv::CALIB_ZERO_TANGENT_DIST;
  if (c.fix_k3) flags |= cv::CALIB_FIX_K3;
  if (c.fix_principal_point) flags |= cv::CALIB_FIX_PRINCIPAL_POINT;
  return flags;
}

cv::TermCriteria criteria(const CalibrationOptions& o) {
  return {cv::TermCriteria::COUNT + cv::TermCriteria::EPS, o.max_iterations, o.epsilon};
}

Status checkViews(const std::vector<BoardView>& views, const ChessboardPattern& pattern,
                  const std::string& field) {
  if (views.size() < 3)
    return Status::invalidArgument(field,
                                   "need at least 3 views, got " + std::to_string(views.size()));
  const std::size_t n = static_cast<std::size_t>(pattern.cols * pattern.rows);
  for (std::size_t i = 0; i < views.size(); ++i)
    if (views[i].size() != n)
      return Status::invalidArgument(
          field + "[" + std::to_string(i) + "]",
          "has " + std::to_string(views[i].size()) + " corners, the pattern " + std::to_string(n));
  return Status::ok();
}

Status checkOptions(const CalibrationOptions& o) {
  if (o.max_iterations <= 0) return Status::invalidArgument("max_iterations", "must be positive");
  if (!(o.epsilon >= 0)) return Status::invalidArgument("epsilon", "must be >= 0");
  return Status::ok();
}

}  // namespace

Status ChessboardPattern::validate() const {
  if (cols < 2) return Status::invalidArgument("pattern.cols", "must be >= 2 inner corners");
  if (rows < 2) return Status::invalidArgument("pattern.rows", "must be >= 2 inner corners");
  if (!std::isfinite(square_m) || !(square_m > 0))
    return Status::invalidArgument("pattern.square_m", "must be positive");
  return Status::ok();
}

std::vector<cv::Point3f> ChessboardPattern::objectPoints() const {
  std::vector<cv::Point3f> pts;
  pts.reserve(static_cast<std::size_t>(cols * rows));
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c)
      pts.emplace_back(static_cast<float>(c * square_m), static_cast<float>(r * square_m), 0.f);
  return pts;
}

StatusOr<ChessboardDetection> detectChessboard(const cv::Mat& image,
                                               const ChessboardPattern& pattern,
                                               const CornerDetectionOptions& options) {
  if (Status s = pattern.validate(); !s) return s;
  if (image.empty()) return Status::invalidArgument("image", "is empty");
  if (options.subpix_half_window_px < 1)
    return Status::invalidArgument("subpix_half_window_px", "must be >= 1");
  cv::Mat grey;
  try {
    switch (image.type()) {
      case CV_8UC1:
        grey = image;
        break;
      case CV_8UC3:
        cv::cvtColor(image, grey, cv::COLOR_BGR2GRAY);
        break;
      case CV_16UC1:
        // Stretch to 8 bits: detection thresholds assume 8-bit contrast whatever the sensor depth.
        cv::normalize(image, grey, 0, 255, cv::NORM_MINMAX, CV_8U);
        break;
      default:
        return Status::invalidArgument("image", "must be CV_8UC1, CV_8UC3 or CV_16UC1");
    }
    int flags = 0;
    if (options.adaptive_threshold) flags |= cv::CALIB_CB_ADAPTIVE_THRESH;
    if (options.normalize_image) flags |= cv::CALIB_CB_NORMALIZE_IMAGE;
    if (options.fast_check) flags |= cv::CALIB_CB_FAST_CHECK;
    ChessboardDetection det;
    det.found = cv::findChessboardCorners(grey, cv::Size(pattern.cols, pattern.rows),
                                          det.corners_px, flags);
    if (!det.found) {
      det.corners_px.clear();
      return det;
    }
    const int w = options.subpix_half_window_px;
    cv::cornerSubPix(grey, det.corners_px, cv::Size(w, w), cv::Size(-1, -1),
                     {cv::TermCriteria::COUNT + cv::TermCriteria::EPS,
                      options.subpix_max_iterations, options.subpix_epsilon_px});
    return det;
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInternal, std::string("corner detection failed: ") + e.err, "image");
  }
}

StatusOr<CameraCalibrationResult> calibrateCamera(const std::vector<BoardView>& views,
                                                  const ChessboardPattern& pattern,
                                                  cv::Size image_size, const std::string& name,
                                                  const CalibrationOptions& options) {
  if (Status s = pattern.validate(); !s) return s;
  if (Status s = checkOptions(options); !s) return s;
  if (Status s = checkViews(views, pattern, "views"); !s) return s;
  if (image_size.width <= 0 || image_size.height <= 0)
    return Status::invalidArgument("image_size", "must be positive");
  const std::vector<std::vector<cv::Point3f>> object(views.size(), pattern.objectPoints());
  // Unit aspect ratio as the starting matrix: CALIB_FIX_ASPECT_RATIO keeps the ratio it is given.
  cv::Mat K = cv::Mat::eye(3, 3, CV_64F);
  cv::Mat D = cv::Mat::zeros(5, 1, CV_64F);
  std::vector<cv::Mat> rvecs, tvecs;
  cv::Mat std_intr, std_extr, per_view;
  CameraCalibrationResult res;
  try {
    res.rms_px =
        cv::calibrateCamera(object, views, image_size, K, D, rvecs, tvecs, std_intr, std_extr,
                            per_view, constraintFlags(options.constraints), criteria(options));
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInvalidArgument, std::string("cv::calibrateCamera failed: ") + e.err,
                  "views");
  }
  res.model = toModel(name, image_size, K, D);
  if (Status s = res.model.validate(); !s)
    return Status(StatusCode::kFailedPrecondition, "calibration diverged: " + s.toString(),
                  "views");
  for (int i = 0; i < per_view.rows; ++i) res.per_view_rms_px.push_back(per_view.at<double>(i, 0));
  for (std::size_t i = 0; i < rvecs.size(); ++i) res.T_C_B.push_back(fromRt(rvecs[i], tvecs[i]));
  return res;
}

StatusOr<StereoCalibrationResult> calibrateStereo(const std::vector<BoardView>& left_views,
                                                  const std::vector<BoardView>& right_views,
                                                  const ChessboardPattern& pattern,
                                                  cv::Size image_size, const std::string& rig_name,
                                                  const std::string& left_name,
                                                  const std::string& right_name,
                                                  const StereoCalibrationOptions& options) {
  if (left_views.size() != right_views.size())
    return Status::invalidArgument("right_views", "must have as many views as left_views");
  if (Status s = checkViews(right_views, pattern, "right_views"); !s) return s;
  // Each camera alone first: the joint problem needs a good starting point, and with
  // fix_intrinsics these are the final intrinsics.
  auto left = calibrateCamera(left_views, pattern, image_size, left_name, options.intrinsics);
  if (!left) return Status(left.status().code(), left.status().message(), "left_views");
  auto right = calibrateCamera(right_views, pattern, image_size, right_name, options.intrinsics);
  if (!right) return Status(right.status().code(), right.status().message(), "right_views");

  CameraModel l0 = left->model, r0 = right->model;
  if (options.same_focal_length && !options.fix_intrinsics) {
    // CALIB_SAME_FOCAL_LENGTH shares the parameters; start both from the mean.
    const double fx = 0.5 * (l0.fx_px + r0.fx_px), fy = 0.5 * (l0.fy_px + r0.fy_px);
    l0.fx_px = r0.fx_px = fx;
    l0.fy_px = r0.fy_px = fy;
  }
  cv::Mat K1 = cameraMatrix(l0), D1 = distortionVector(l0);
  cv::Mat K2 = cameraMatrix(r0), D2 = distortionVector(r0);
  int flags = 0;
  if (options.fix_intrinsics) {
    flags = cv::CALIB_FIX_INTRINSIC;
  } else {
    flags = cv::CALIB_USE_INTRINSIC_GUESS | constraintFlags(options.intrinsics.constraints);
    if (options.same_focal_length) flags |= cv::CALIB_SAME_FOCAL_LENGTH;
  }
  const std::vector<std::vector<cv::Point3f>> object(left_views.size(), pattern.objectPoints());
  cv::Mat R, T, E, F;
  StereoCalibrationResult res;
  try {
    res.rms_px = cv::stereoCalibrate(object, left_views, right_views, K1, D1, K2, D2, image_size, R,
                                     T, E, F, flags, criteria(options.intrinsics));
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInvalidArgument, std::string("cv::stereoCalibrate failed: ") + e.err,
                  "views");
  }
  res.rig.name = rig_name;
  res.rig.left = toModel(left_name, image_size, K1, D1);
  res.rig.right = toModel(right_name, image_size, K2, D2);
  // OpenCV's (R, T) map left-camera points into the right camera: x_R = R x_L + T, i.e. T_R_L.
  res.rig.T_L_R = fromRt(R, T).inverse();
  res.left_rms_px = left->rms_px;
  res.right_rms_px = right->rms_px;
  res.E = toEigen<3, 3>(E);
  res.F = toEigen<3, 3>(F);
  res.views_used = left_views.size();
  if (Status s = res.rig.validate(); !s)
    return Status(StatusCode::kFailedPrecondition, "stereo calibration diverged: " + s.toString(),
                  "views");
  return res;
}

namespace {

StatusOr<cv::Mat> loadGrey(const std::filesystem::path& path) {
  cv::Mat img;
  try {
    img = cv::imread(path.string(), cv::IMREAD_GRAYSCALE);
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kDataLoss, std::string("cannot decode: ") + e.err, path.string());
  }
  if (img.empty()) return Status(StatusCode::kNotFound, "cannot read image", path.string());
  return img;
}

}  // namespace

StatusOr<StereoImageCalibration> calibrateStereoFromImages(
    const std::vector<std::filesystem::path>& left_images,
    const std::vector<std::filesystem::path>& right_images, const ChessboardPattern& pattern,
    const std::string& rig_name, const std::string& left_name, const std::string& right_name,
    const StereoCalibrationOptions& options, const CornerDetectionOptions& corners) {
  if (left_images.size() != right_images.size())
    return Status::invalidArgument("right_images", "must have as many images as left_images");
  std::vector<BoardView> lv, rv;
  StereoImageCalibration out;
  cv::Size size;
  for (std::size_t i = 0; i < left_images.size(); ++i) {
    auto l = loadGrey(left_images[i]);
    if (!l) return l.status();
    auto r = loadGrey(right_images[i]);
    if (!r) return r.status();
    if (size.empty()) size = l->size();
    if (l->size() != size)
      return Status::invalidArgument(left_images[i].string(),
                                     "image size differs from the first image");
    if (r->size() != size)
      return Status::invalidArgument(right_images[i].string(),
                                     "image size differs from the first image");
    auto dl = detectChessboard(*l, pattern, corners);
    if (!dl) return Status(dl.status().code(), dl.status().message(), left_images[i].string());
    auto dr = detectChessboard(*r, pattern, corners);
    if (!dr) return Status(dr.status().code(), dr.status().message(), right_images[i].string());
    if (!dl->found || !dr->found) continue;
    lv.push_back(std::move(dl->corners_px));
    rv.push_back(std::move(dr->corners_px));
    out.used_pairs.push_back(i);
  }
  if (lv.size() < 3)
    return Status(StatusCode::kFailedPrecondition,
                  "the board was found in both images of only " + std::to_string(lv.size()) +
                      " pairs (need 3)",
                  "images");
  auto res = calibrateStereo(lv, rv, pattern, size, rig_name, left_name, right_name, options);
  if (!res) return res.status();
  out.result = std::move(*res);
  return out;
}

StatusOr<CameraImageCalibration> calibrateCameraFromImages(
    const std::vector<std::filesystem::path>& images, const ChessboardPattern& pattern,
    const std::string& name, const CalibrationOptions& options,
    const CornerDetectionOptions& corners) {
  std::vector<BoardView> views;
  CameraImageCalibration out;
  cv::Size size;
  for (std::size_t i = 0; i < images.size(); ++i) {
    auto img = loadGrey(images[i]);
    if (!img) return img.status();
    if (size.empty()) size = img->size();
    if (img->size() != size)
      return Status::invalidArgument(images[i].string(), "image size differs from the first image");
    auto det = detectChessboard(*img, pattern, corners);
    if (!det) return Status(det.status().code(), det.status().message(), images[i].string());
    if (!det->found) continue;
    views.push_back(std::move(det->corners_px));
    out.used_images.push_back(i);
  }
  if (views.size() < 3)
    return Status(
        StatusCode::kFailedPrecondition,
        "the board was found in only " + std::to_string(views.size()) + " images (need 3)",
        "images");
  auto res = calibrateCamera(views, pattern, size, name, options);
  if (!res) return res.status();
  out.result = std::move(*res);
  return out;
}

Status StereoRectification::validate() const {
  if (width_px <= 0) return Status::invalidArgument("width_px", "must be positive");
  if (height_px <= 0) return Status::invalidArgument("height_px", "must be positive");
  if (!std::isfinite(alpha)) return Status::invalidArgument("alpha", "must be finite");
  for (const auto& [name, R] : {std::pair{"R1", &R1}, std::pair{"R2", &R2}}) {
    if (!R->allFinite() || ((*R).transpose() * (*R) - Eigen::Matrix3d::Identity()).norm() > 1e-6)
      return Status::invalidArgument(name, "must be a finite rotation");
  }
  if (!P1.allFinite()) return Status::invalidArgument("P1", "must be finite");
  if (!P2.allFinite()) return Status::invalidArgument("P2", "must be finite");
  if (!Q.allFinite()) return Status::invalidArgument("Q", "must be finite");
  return Status::ok();
}

StatusOr<StereoRectification> computeRectification(const StereoRig& rig,
                                                   const RectificationOptions& options) {
  if (Status s = rig.validate(); !s) return s;
  if (rig.left.width_px != rig.right.width_px || rig.left.height_px != rig.right.height_px)
    return Status::invalidArgument("right.width_px", "both cameras must have one image size");
  if (!std::isfinite(options.alpha) || options.alpha < -1 || options.alpha > 1)
    return Status::invalidArgument("alpha", "must be -1 or in [0, 1]");
  const cv::Size size(rig.left.width_px, rig.left.height_px);
  // cv::stereoRectify takes the transform from the first camera to the second: T_R_L.
  const Eigen::Isometry3d T_R_L = rig.T_L_R.inverse();
  cv::Mat R(3, 3, CV_64F), T(3, 1, CV_64F);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) R.at<double>(r, c) = T_R_L.linear()(r, c);
    T.at<double>(r, 0) = T_R_L.translation()(r);
  }
  cv::Mat R1, R2, P1, P2, Q;
  try {
    cv::stereoRectify(cameraMatrix(rig.left), distortionVector(rig.left), cameraMatrix(rig.right),
                      distortionVector(rig.right), size, R, T, R1, R2, P1, P2, Q,
                      options.zero_disparity ? cv::CALIB_ZERO_DISPARITY : 0, options.alpha, size);
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInvalidArgument, std::string("cv::stereoRectify failed: ") + e.err,
                  rig.name.empty() ? "rig" : rig.name);
  }
  StereoRectification out;
  out.width_px = size.width;
  out.height_px = size.height;
  out.alpha = options.alpha;
  out.R1 = toEigen<3, 3>(R1);
  out.R2 = toEigen<3, 3>(R2);
  out.P1 = toEigen<3, 4>(P1);
  out.P2 = toEigen<3, 4>(P2);
  out.Q = toEigen<4, 4>(Q);
  if (Status s = out.validate(); !s) return s;
  return out;
}

StatusOr<RectificationMaps> computeRectificationMaps(const StereoRig& rig,
                                                     const StereoRectification& rect) {
  if (Status s = rig.validate(); !s) return s;
  if (Status s = rect.validate(); !s) return s;
  auto toMat = [](const auto& m) {
    cv::Mat out(static_cast<int>(m.rows()), static_cast<int>(m.cols()), CV_64F);
    for (int r = 0; r < out.rows; ++r)
      for (int c = 0; c < out.cols; ++c) out.at<double>(r, c) = m(r, c);
    return out;
  };
  const cv::Size size(rect.width_px, rect.height_px);
  RectificationMaps maps;
  try {
    cv::initUndistortRectifyMap(cameraMatrix(rig.left), distortionVector(rig.left), toMat(rect.R1),
                                toMat(rect.P1), size, CV_32FC1, maps.left_x, maps.left_y);
    cv::initUndistortRectifyMap(cameraMatrix(rig.right), distortionVector(rig.right),
                                toMat(rect.R2), toMat(rect.P2), size, CV_32FC1, maps.right_x,
                                maps.right_y);
  } catch (const cv::Exception& e) {
    return Status(StatusCode::kInvalidArgument,
                  std::string("cv::initUndistortRectifyMap failed: ") + e.err, "rectification");
  }
  return maps;
}

}  // namespace adit::tracking
