// Point-to-pixel projection: the per-point math and the input validation shared by the CPU and
// CUDA kernels, so both backends keep exactly the same pairs and fail with the same messages.
//
// Conventions:
// - lidar2img is [K, 3, 4] or [K, 4, 4] (only the first three rows are used), float64 inside the
//   kernels: [u*w, v*w, w]^T = M[:3] . [x, y, z, 1]^T, depth = w.
// - A pair (point i, camera k) is kept when depth > min_depth and 0 <= u < W_k and 0 <= v < H_k
//   (no rounding); pairs are ordered by (camera, point).
// - Feature sampling: image pixel centres sit at integer (u, v); a feature map [h, w] covers the
//   same field of view, so x_f = (u + 0.5) * w / W - 0.5 (torch's align_corners=False), clamped to
//   the map's border.
#pragma once

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>

#include "m3net/checks.h"
#include "m3net/hash.h"  // M3NET_HD

namespace m3net {
namespace projection {

// Project one point with a row-major 3x4 matrix m (the first 12 entries of a [3|4, 4] block).
// Returns whether the pair is kept and writes u, v, depth.
M3NET_HD bool project_one(const double* m, double x, double y, double z, double height, double width,
                          double min_depth, double& u, double& v, double& depth) {
  depth = m[8] * x + m[9] * y + m[10] * z + m[11];
  // `!(a > b)` rather than `a <= b`, so a NaN coordinate is never kept.
  if (!(depth > min_depth)) return false;
  u = (m[0] * x + m[1] * y + m[2] * z + m[3]) / depth;
  v = (m[4] * x + m[5] * y + m[6] * z + m[7]) / depth;
  return u >= 0.0 && u < width && v >= 0.0 && v < height;
}

// Bilinear taps of a pixel (u, v) of an image of size (H, W) on a feature map of size (h, w):
// corner (x0, y0), its right/bottom neighbours (x1, y1) and the fractional weights (fx, fy).
struct BilinearTaps {
  int64_t x0, x1, y0, y1;
  double fx, fy;
};

M3NET_HD double clamp_unit(double value, double hi) {
  return value < 0.0 ? 0.0 : (value > hi ? hi : value);
}

M3NET_HD BilinearTaps bilinear_taps(double u, double v, double image_h, double image_w, int64_t map_h,
                                   int64_t map_w) {
  const double xf = clamp_unit((u + 0.5) * double(map_w) / image_w - 0.5, double(map_w - 1));
  const double yf = clamp_unit((v + 0.5) * double(map_h) / image_h - 0.5, double(map_h - 1));
  BilinearTaps t;
  t.x0 = static_cast<int64_t>(floor(xf));
  t.y0 = static_cast<int64_t>(floor(yf));
  t.x1 = t.x0 + 1 < map_w ? t.x0 + 1 : t.x0;
  t.y1 = t.y0 + 1 < map_h ? t.y0 + 1 : t.y0;
  t.fx = xf - double(t.x0);
  t.fy = yf - double(t.y0);
  return t;
}

inline void check_image_hw(const at::Tensor& image_hw, int64_t num_cameras, const char* op) {
  check_dtype(image_hw, at::kLong, op, "image_hw");
  TORCH_CHECK_VALUE(image_hw.dim() == 2 && image_hw.size(1) == 2, op,
                    ": `image_hw` must be [K, 2] (height, width per camera), got shape ",
                    image_hw.sizes());
  TORCH_CHECK_VALUE(image_hw.size(0) == num_cameras, op, ": `image_hw` has ", image_hw.size(0),
                    " rows but there are ", num_cameras, " cameras");
  if (num_cameras > 0) {
    const int64_t smallest = image_hw.min().item<int64_t>();
    TORCH_CHECK_VALUE(smallest > 0, op, ": image sizes must be positive, got ", smallest);
  }
}

inline void check_project_points_inputs(const at::Tensor& points, const at::Tensor& lidar2img,
                                        const at::Tensor& image_hw, double min_depth) {
  constexpr const char* op = "m3net.project_points";
  check_floating(points, op, "points");
  check_dim(points, 2, op, "points");
  TORCH_CHECK_VALUE(points.size(1) >= 3, op, ": `points` must be [N, >=3], got shape ",
                    points.sizes());
  check_floating(lidar2img, op, "lidar2img");
  TORCH_CHECK_VALUE(lidar2img.dim() == 3 && (lidar2img.size(1) == 3 || lidar2img.size(1) == 4) &&
                        lidar2img.size(2) == 4,
                    op, ": `lidar2img` must be [K, 3, 4] or [K, 4, 4], got shape ", lidar2img.sizes());
  check_same_device(points, lidar2img, op, "points", "lidar2img");
  check_same_device(points, image_hw, op, "points", "image_hw");
  check_image_hw(image_hw, lidar2img.size(0), op);
  TORCH_CHECK_VALUE(std::isfinite(min_depth), op, ": `min_depth` must be finite, got ", min_depth);
}

inline void check_sample_inputs(const at::Tensor& camera_index, const at::Tensor& uv,
                                const at::Tensor& image_hw, int64_t num_cameras, const char* op) {
  check_floating(uv, op, "uv");
  TORCH_CHECK_VALUE(uv.dim() == 2 && uv.size(1) == 2, op, ": `uv` must be [P, 2], got shape ",
                    uv.sizes());
  check_index(camera_index, num_cameras, op, "camera_index");
  TORCH_CHECK_VALUE(camera_index.size(0) == uv.size(0), op, ": `camera_index` has ",
                    camera_index.size(0), " entries but `uv` has ", uv.size(0), " rows");
  check_same_device(uv, camera_index, op, "uv", "camera_index");
  check_same_device(uv, image_hw, op, "uv", "image_hw");
  check_image_hw(image_hw, num_cameras, op);
}

inline void check_sample_image_features_inputs(const at::Tensor& features, const at::Tensor& camera_index,
                                               const at::Tensor& uv, const at::Tensor& image_hw) {
  constexpr const char* op = "m3net.sample_image_features";
  check_floating(features, op, "features");
  check_dim(features, 4, op, "features");
  TORCH_CHECK_VALUE(features.size(2) > 0 && features.size(3) > 0, op,
                    ": feature maps must be non-empty, got shape ", features.sizes());
  check_same_device(features, uv, op, "features", "uv");
  TORCH_CHECK_VALUE(features.scalar_type() == uv.scalar_type(), op, ": `features` is ",
                    c10::toString(features.scalar_type()), " but `uv` is ",
                    c10::toString(uv.scalar_type()), "; use one dtype");
  check_sample_inputs(camera_index, uv, image_hw, features.size(0), op);
}

inline void check_sample_backward_inputs(const at::Tensor& grad_out, const at::Tensor& camera_index,
                                         const at::Tensor& uv, const at::Tensor& image_hw,
                                         at::IntArrayRef feature_shape) {
  constexpr const char* op = "m3net._sample_image_features_backward";
  TORCH_CHECK_VALUE(feature_shape.size() == 4, op, ": `feature_shape` must be [K, C, h, w]");
  check_floating(grad_out, op, "grad_out");
  TORCH_CHECK_VALUE(grad_out.dim() == 2 && grad_out.size(0) == uv.size(0) &&
                        grad_out.size(1) == feature_shape[1],
                    op, ": `grad_out` must be [P, C], got shape ", grad_out.sizes());
  check_same_device(grad_out, uv, op, "grad_out", "uv");
  check_sample_inputs(camera_index, uv, image_hw, feature_shape[0], op);
}

}  // namespace projection
}  // namespace m3net
