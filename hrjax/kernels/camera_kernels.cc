// CPU kernels for the reprojection of a depth map into another camera and its vector-Jacobian
// product (hrjax/geometry/camera.py, reproject), through XLA's FFI.
//
// The arithmetic is that of backproject_xyz, transform_xyz and project_xyz, in their order.
// XLA's CPU backend fuses the pose's construction (the sine and cosine of the rotation vector)
// into every per-pixel loop that reads the pose, and reduces the pose's and the intrinsics'
// gradients in separate passes over the image; here the pose and intrinsics are read once and
// the backward pass makes one pass that accumulates all 22 sums. The sums go row by row into
// double per block of rows, and blocks are added in a fixed order: the result does not depend
// on the number of threads.
//
// Layouts: depth, u, v, z and their cotangents (B, H, W); T (B, 4, 4) and K (B, 3, 3) row-major.

#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

#include "camera.h"
#include "parallel_for.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using hrjax::Intrinsics;
using hrjax::kMinDepth;
using hrjax::ParallelFor;
using hrjax::PixelRay;
using hrjax::ReprojectRow;
using hrjax::Rigid;
using hrjax::RowYn0;
using hrjax::TracePixel;

// Rows per work item: big enough to amortise scheduling, small enough to balance two threads.
constexpr int64_t kRowsPerBlock = 8;

struct Shape {
  int64_t B, H, W;
};

template <ffi::DataType D>
ffi::Error CheckShapes(const char* op, const ffi::Buffer<D>& depth, const ffi::Buffer<D>& pose,
                       const ffi::Buffer<D>& K, Shape& s) {
  const auto dims = depth.dimensions();
  if (dims.size() < 2)
    return ffi::Error::InvalidArgument(std::string(op) + ": depth must be (..., H, W)");
  s.H = dims[dims.size() - 2];
  s.W = dims[dims.size() - 1];
  s.B = s.H * s.W == 0 ? 0 : static_cast<int64_t>(depth.element_count()) / (s.H * s.W);
  if (s.W >= (int64_t{1} << 31))  // the row loops count columns in int32 (it vectorises)
    return ffi::Error::InvalidArgument(std::string(op) + ": more than 2^31 columns");
  if (static_cast<int64_t>(pose.element_count()) != 16 * s.B ||
      static_cast<int64_t>(K.element_count()) != 9 * s.B)
    return ffi::Error::InvalidArgument(std::string(op) +
                                       ": T must be (..., 4, 4) and K (..., 3, 3) like depth");
  return ffi::Error::Success();
}

template <typename Buf>
bool SameSize(const Buf& buffer, const Shape& s) {
  return static_cast<int64_t>(buffer.element_count()) == s.B * s.H * s.W;
}

template <ffi::DataType D>
ffi::Error Reproject(ffi::ThreadPool pool, ffi::Buffer<D> depth, ffi::Buffer<D> pose,
                     ffi::Buffer<D> K, ffi::ResultBuffer<D> u, ffi::ResultBuffer<D> v,
                     ffi::ResultBuffer<D> z) {
  using T = ffi::NativeType<D>;
  Shape s;
  if (auto e = CheckShapes("reproject", depth, pose, K, s); e.failure()) return e;
  if (!SameSize(*u, s) || !SameSize(*v, s) || !SameSize(*z, s))
    return ffi::Error::InvalidArgument("reproject: u, v, z must be shaped like depth");
  const int64_t blocks = (s.H + kRowsPerBlock - 1) / kRowsPerBlock, plane = s.H * s.W;
  ParallelFor(pool, s.B * blocks, [&](int64_t item) {
    const int64_t b = item / blocks, row0 = (item % blocks) * kRowsPerBlock;
    const Rigid<T> P(pose.typed_data() + 16 * b);
    const Intrinsics<T> k(K.typed_data() + 9 * b);
    for (int64_t r = row0; r < std::min(s.H, row0 + kRowsPerBlock); ++r) {
      const int64_t o = b * plane + r * s.W;
      ReprojectRow(depth.typed_data() + o, P, k, s.W, r, u->typed_data() + o,
                   v->typed_data() + o, z->typed_data() + o);
    }
  });
  return ffi::Error::Success();
}

// The sums over pixels that the gradients of T and K are made of (see ReprojectGrad).
enum Sum {
  kTx0, kTx1, kTx2, kTx3,  // g_x * (X, Y, Z, 1)
  kTy0, kTy1, kTy2, kTy3,  // g_y * (X, Y, Z, 1)
  kTz0, kTz1, kTz2, kTz3,  // g_z * (X, Y, Z, 1)
  kGu, kGuXn, kGuYn,       // g_u * (1, x_n, y_n): projection
  kGv, kGvYn,              // g_v * (1, y_n)
  kGx0, kGx0Xn0, kGx0Yn0,  // g_xn0 * (1, xn0, yn0): back-projection
  kGy0, kGy0Yn0,           // g_yn0 * (1, yn0)
  kSums
};

// Gradient of the depth of row r; adds the row's 22 sums to `sums`.
template <typename T>
void ReprojectGradRow(const T* depth_row, const Rigid<T> P, const Intrinsics<T> k, int64_t W,
                      int64_t r, const T* gu, const T* gv, const T* gz, T* g_depth,
                      double* sums) {
  const T min_depth = T(kMinDepth);
  const T yn0 = RowYn0(r, k);
  // Scalar accumulators so that the loop vectorises (omp simd reassociates within the row).
  // The two sums that carry yn0, constant along a row, are formed after the loop.
  T tx0 = 0, tx1 = 0, tx2 = 0, tx3 = 0, ty0 = 0, ty1 = 0, ty2 = 0, ty3 = 0, tz0 = 0, tz1 = 0,
    tz2 = 0, tz3 = 0, su = 0, su_xn = 0, su_yn = 0, sv = 0, sv_yn = 0, sx0 = 0, sx0_xn0 = 0,
    sy0 = 0;
#pragma omp simd reduction(+ : tx0, tx1, tx2, tx3, ty0, ty1, ty2, ty3, tz0, tz1, tz2, tz3, su, \
                             su_xn, su_yn, sv, sv_yn, sx0, sx0_xn0, sy0)
  for (int32_t c = 0; c < W; ++c) {
    const T d = depth_row[c];
    const PixelRay<T> p = TracePixel(d, c, yn0, P, k);
    // d max(z, MIN_DEPTH) / dz as JAX has it: 1/2 where z is exactly MIN_DEPTH.
    const T slope = p.z > min_depth ? T(1) : (p.z == min_depth ? T(0.5) : T(0));
    const T g_u = gu[c], g_v = gv[c];
    const T g_xn = k.fx * g_u, g_yn = k.s * g_u + k.fy * g_v;
    const T g_x = g_xn * p.inv_z, g_y = g_yn * p.inv_z;
    const T g_z = gz[c] - slope * ((g_xn * p.x + g_yn * p.y) * p.inv_z * p.inv_z);
    const T g_X = P.r00 * g_x + P.r10 * g_y + P.r20 * g_z;
    const T g_Y = P.r01 * g_x + P.r11 * g_y + P.r21 * g_z;
    const T g_Z = P.r02 * g_x + P.r12 * g_y + P.r22 * g_z;
    g_depth[c] = g_X * p.xn0 + g_Y * yn0 + g_Z;
    const T g_xn0 = g_X * d;
    const T g_yn0 = g_Y * d - g_xn0 * k.s / k.fx;  // yn0 also enters xn0 through the skew
    tx0 += g_x * p.X; tx1 += g_x * p.Y; tx2 += g_x * p.Z; tx3 += g_x;
    ty0 += g_y * p.X; ty1 += g_y * p.Y; ty2 += g_y * p.Z; ty3 += g_y;
    tz0 += g_z * p.X; tz1 += g_z * p.Y; tz2 += g_z * p.Z; tz3 += g_z;
    su += g_u; su_xn += g_u * p.xn; su_yn += g_u * p.yn;
    sv += g_v; sv_yn += g_v * p.yn;
    sx0 += g_xn0; sx0_xn0 += g_xn0 * p.xn0;
    sy0 += g_yn0;
  }
  const T row_sums[kSums] = {tx0, tx1, tx2, tx3, ty0, ty1, ty2, ty3, tz0, tz1, tz2, tz3, su,
                             su_xn, su_yn, sv, sv_yn, sx0, sx0_xn0, sx0 * yn0, sy0, sy0 * yn0};
  for (int j = 0; j < kSums; ++j) sums[j] += static_cast<double>(row_sums[j]);
}

// Cotangents (g_u, g_v, g_z) of reproject's outputs -> those of depth, T and K. With
// p = (x, y, z) = T [X, Y, Z, 1] and (X, Y, Z) = d (xn0, yn0, 1):
//   g_T[i, j] = sum g_p_i * (X, Y, Z, 1)_j;
//   g_fx = sum g_u x_n - sum g_xn0 xn0 / fx, g_s = sum g_u y_n - sum g_xn0 yn0 / fx,
//   g_cx = sum g_u - sum g_xn0 / fx, g_fy = sum g_v y_n - sum g_yn0 yn0 / fy,
//   g_cy = sum g_v - sum g_yn0 / fy, where g_yn0 includes the skew's path through xn0.
template <ffi::DataType D>
ffi::Error ReprojectGrad(ffi::ThreadPool pool, ffi::Buffer<D> depth, ffi::Buffer<D> pose,
                         ffi::Buffer<D> K, ffi::Buffer<D> gu, ffi::Buffer<D> gv,
                         ffi::Buffer<D> gz, ffi::ResultBuffer<D> g_depth,
                         ffi::ResultBuffer<D> g_pose, ffi::ResultBuffer<D> g_K) {
  using T = ffi::NativeType<D>;
  Shape s;
  if (auto e = CheckShapes("reproject_grad", depth, pose, K, s); e.failure()) return e;
  if (!SameSize(gu, s) || !SameSize(gv, s) || !SameSize(gz, s) ||
      !SameSize(*g_depth, s))
    return ffi::Error::InvalidArgument("reproject_grad: cotangents must be shaped like depth");
  if (static_cast<int64_t>(g_pose->element_count()) != 16 * s.B ||
      static_cast<int64_t>(g_K->element_count()) != 9 * s.B)
    return ffi::Error::InvalidArgument("reproject_grad: bad T or K cotangent shape");
  const int64_t blocks = (s.H + kRowsPerBlock - 1) / kRowsPerBlock, plane = s.H * s.W;
  std::vector<double> partial(s.B * blocks * kSums, 0.0);
  ParallelFor(pool, s.B * blocks, [&](int64_t item) {
    const int64_t b = item / blocks, row0 = (item % blocks) * kRowsPerBlock;
    const Intrinsics<T> k(K.typed_data() + 9 * b);
    const Rigid<T> P(pose.typed_data() + 16 * b);
    for (int64_t r = row0; r < std::min(s.H, row0 + kRowsPerBlock); ++r) {
      const int64_t o = b * plane + r * s.W;
      ReprojectGradRow(depth.typed_data() + o, P, k, s.W, r, gu.typed_data() + o,
                       gv.typed_data() + o, gz.typed_data() + o, g_depth->typed_data() + o,
                       partial.data() + item * kSums);
    }
  });
  for (int64_t b = 0; b < s.B; ++b) {
    double S[kSums] = {};
    for (int64_t i = 0; i < blocks; ++i)
      for (int j = 0; j < kSums; ++j) S[j] += partial[(b * blocks + i) * kSums + j];
    T* gp = g_pose->typed_data() + 16 * b;
    for (int j = 0; j < 12; ++j) gp[j] = T(S[j]);
    for (int j = 12; j < 16; ++j) gp[j] = T(0);
    const Intrinsics<T> k(K.typed_data() + 9 * b);
    const double fx = k.fx, fy = k.fy;
    T* gk = g_K->typed_data() + 9 * b;
    std::fill(gk, gk + 9, T(0));
    gk[0] = T(S[kGuXn] - S[kGx0Xn0] / fx);
    gk[1] = T(S[kGuYn] - S[kGx0Yn0] / fx);
    gk[2] = T(S[kGu] - S[kGx0] / fx);
    gk[4] = T(S[kGvYn] - S[kGy0Yn0] / fy);
    gk[5] = T(S[kGv] - S[kGy0] / fy);
  }
  return ffi::Error::Success();
}

}  // namespace

#define HRJAX_CAMERA_HANDLERS(SUFFIX, DTYPE)                                              \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_reproject_##SUFFIX, Reproject<DTYPE>,               \
                                ffi::Ffi::Bind()                                          \
                                    .Ctx<ffi::ThreadPool>()                               \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>());                          \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_reproject_grad_##SUFFIX, ReprojectGrad<DTYPE>,      \
                                ffi::Ffi::Bind()                                          \
                                    .Ctx<ffi::ThreadPool>()                               \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Arg<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>()                            \
                                    .Ret<ffi::Buffer<DTYPE>>());

HRJAX_CAMERA_HANDLERS(f32, ffi::F32)
HRJAX_CAMERA_HANDLERS(f64, ffi::F64)
