// The pinhole reprojection of a depth map, shared by the kernel sources: the arithmetic of
// hrjax/geometry/camera.py (backproject_xyz, transform_xyz, project_xyz) in its order.
#ifndef HRJAX_KERNELS_CAMERA_H_
#define HRJAX_KERNELS_CAMERA_H_

#include <cstdint>

namespace hrjax {

// Must equal hrjax.geometry.camera.MIN_DEPTH.
constexpr double kMinDepth = 1e-3;

// The intrinsics that the pinhole model reads: fx, fy, the principal point and the skew.
template <typename T>
struct Intrinsics {
  T fx, fy, cx, cy, s;
  explicit Intrinsics(const T* K) : fx(K[0]), fy(K[4]), cx(K[2]), cy(K[5]), s(K[1]) {}
};

// The top three rows of T by value, so that the pixel loops keep them in registers.
template <typename T>
struct Rigid {
  T r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2;
  explicit Rigid(const T* P)
      : r00(P[0]), r01(P[1]), r02(P[2]), t0(P[3]), r10(P[4]), r11(P[5]), r12(P[6]), t1(P[7]),
        r20(P[8]), r21(P[9]), r22(P[10]), t2(P[11]) {}
};

// One pixel (column c of a row whose normalised y is yn0) carried through the pinhole model.
template <typename T>
struct PixelRay {
  T xn0, X, Y, Z;  // back-projection: (X, Y, Z) = d (xn0, yn0, 1)
  T x, y, z;       // in camera b
  T inv_z, xn, yn;  // projection: 1 / max(z, MIN_DEPTH), x inv_z, y inv_z
};

template <typename T>
inline __attribute__((always_inline)) PixelRay<T> TracePixel(T d, int32_t c, T yn0,
                                                             const Rigid<T>& P,
                                                             const Intrinsics<T>& k) {
  PixelRay<T> p;
  p.xn0 = ((T(c) - k.cx) - k.s * yn0) / k.fx;
  p.X = p.xn0 * d;
  p.Y = yn0 * d;
  p.Z = d;
  p.x = P.r00 * p.X + P.r01 * p.Y + P.r02 * p.Z + P.t0;
  p.y = P.r10 * p.X + P.r11 * p.Y + P.r12 * p.Z + P.t1;
  p.z = P.r20 * p.X + P.r21 * p.Y + P.r22 * p.Z + P.t2;
  const T min_depth = T(kMinDepth);
  p.inv_z = T(1) / (p.z < min_depth ? min_depth : p.z);  // NaN passes, as in jnp.maximum
  p.xn = p.x * p.inv_z;
  p.yn = p.y * p.inv_z;
  return p;
}

// The normalised y of row r.
template <typename T>
T RowYn0(int64_t r, const Intrinsics<T>& k) { return (T(r) - k.cy) / k.fy; }

// u, v, z of the W pixels of row r, whose depths are depth_row[0, W).
template <typename T>
inline void ReprojectRow(const T* depth_row, const Rigid<T> P, const Intrinsics<T> k, int64_t W,
                         int64_t r, T* u, T* v, T* z) {
  const T yn0 = RowYn0(r, k);
#pragma omp simd
  for (int32_t c = 0; c < W; ++c) {
    const PixelRay<T> p = TracePixel(depth_row[c], c, yn0, P, k);
    u[c] = k.fx * p.xn + k.s * p.yn + k.cx;
    v[c] = k.fy * p.yn + k.cy;
    z[c] = p.z;
  }
}

}  // namespace hrjax

#endif  // HRJAX_KERNELS_CAMERA_H_
