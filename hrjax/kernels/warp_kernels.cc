// CPU kernels for the warps, called from JAX through XLA's FFI (hrjax/kernels/loader.py).
//
// XLA's CPU backend runs gathers and scatters one element at a time (about 1 ns each here) and
// recomputes fused producers per element. These loops compute each pixel's bilinear footprint
// once for all the images sampled at it and read each neighbour once. Semantics are those of
// the pure-JAX paths in hrjax/geometry/warp.py and splat.py, which remain the implementation
// on every other platform and the reference in the tests.
//
// Layouts: images (B, H, W, C), coordinates (B, P), samples and cotangents (B, P, C),
// row-major; B = the product of the leading (vmapped) dimensions.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "camera.h"
#include "parallel_for.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// The per-pixel helpers must inline into the loops (GCC declined for some: 2x slower).
#define HRJAX_INLINE inline __attribute__((always_inline))

namespace {

using hrjax::ParallelFor;

// Pixels per chunk of work: the chunk's footprints stay in L1/L2 while each image is sampled.
constexpr int64_t kChunk = 4096;

// Leading (batch) size of a buffer whose trailing dimensions hold `inner` elements.
template <typename Buf>
int64_t BatchOf(const Buf& buffer, int64_t inner) {
  return inner == 0 ? 0 : static_cast<int64_t>(buffer.element_count()) / inner;
}

// ------------------------------------------------------------------- footprints

// The bilinear footprint of a coordinate: top-left neighbour (row, col), fractional parts a
// (of u) and b (of v). Neighbours outside the image contribute zero.
template <typename T>
struct Footprint {
  bool in_support;  // the JAX sampler's test: -1 <= u < W, -1 <= v < H (NaN fails)
  int64_t row, col;
  T a, b;
};

// floor(x) for -1 <= x < 2^31 without a libm call (x86-64's baseline has no SSE4.1 round).
template <typename T>
HRJAX_INLINE void FloorInSupport(T x, int64_t& floor_int, T& floor_t) {
  const int32_t truncated = static_cast<int32_t>(x);  // towards zero
  const T t = static_cast<T>(truncated);
  const bool above = t > x;  // only for -1 <= x < 0
  floor_int = truncated - above;
  floor_t = above ? t - T(1) : t;
}

template <typename T>
Footprint<T> GeneralFootprint(T u, T v, int64_t H, int64_t W) {
  Footprint<T> f;
  f.in_support = (u >= T(-1)) && (u < T(W)) && (v >= T(-1)) && (v < T(H));
  if (!f.in_support) return f;
  T u0, v0;
  FloorInSupport(u, f.col, u0);
  FloorInSupport(v, f.row, v0);
  f.a = u - u0;
  f.b = v - v0;
  return f;
}

// Footprints of one chunk. offset[k] = row * W + col for the (common) footprints with all four
// neighbours inside the image, -1 for the others, which take the general per-pixel path.
template <typename T>
struct ChunkFootprints {
  int64_t begin = 0, size = 0;
  int32_t offset[kChunk];
  T a[kChunk], b[kChunk];

  void Compute(const T* u, const T* v, int64_t chunk_begin, int64_t chunk_end, int64_t H,
               int64_t W) {
    begin = chunk_begin;
    size = chunk_end - chunk_begin;
    const T u_max = static_cast<T>(W - 1), v_max = static_cast<T>(H - 1);
    for (int64_t k = 0; k < size; ++k) {
      const T x = u[begin + k], y = v[begin + k];
      // 0 <= x < W - 1 and 0 <= y < H - 1: all four neighbours inside, truncation is floor.
      const bool interior = x >= T(0) && x < u_max && y >= T(0) && y < v_max;
      const int32_t col = interior ? static_cast<int32_t>(x) : 0;
      const int32_t row = interior ? static_cast<int32_t>(y) : 0;
      offset[k] = interior ? row * static_cast<int32_t>(W) + col : -1;
      a[k] = x - static_cast<T>(col);
      b[k] = y - static_cast<T>(row);
    }
  }
};

// Pointers to the four neighbours (top-left, top-right, bottom-left, bottom-right) of a
// general footprint in an (H, W, C) image; nullptr outside the image.
template <typename P, typename T>
void BorderCorners(P* image, const Footprint<T>& f, int64_t H, int64_t W, int64_t C,
                   P* corner[4]) {
  for (int k = 0; k < 4; ++k) {
    const int64_t r = f.row + (k >> 1), c = f.col + (k & 1);
    const bool inside = r >= 0 && r < H && c >= 0 && c < W;
    corner[k] = inside ? image + (r * W + c) * C : nullptr;
  }
}

template <typename T>
HRJAX_INLINE T ValueAt(const T* corner, int64_t c) {
  return corner == nullptr ? T(0) : corner[c];
}

// The JAX sampler's order of operations.
template <typename T>
HRJAX_INLINE T Lerp(T a, T b, T c00, T c01, T c10, T c11) {
  const T top = c00 + a * (c01 - c00);
  const T bottom = c10 + a * (c11 - c10);
  return top + b * (bottom - top);
}

template <typename T>
HRJAX_INLINE void AddCoordGrad(T a, T b, T g, T c00, T c01, T c10, T c11, T& sum_u, T& sum_v) {
  sum_u += g * ((T(1) - b) * (c01 - c00) + b * (c11 - c10));
  sum_v += g * ((T(1) - a) * (c10 - c00) + a * (c11 - c01));
}

// ------------------------------------------------------------------- per-image chunk loops
// kC: the channel count as a compile-time constant (1, 3), or 0 for the runtime value C.

struct ImageShape {
  int64_t H, W, C;
};

template <typename T, int kC>
void SampleChunk(const T* image, ImageShape s, const ChunkFootprints<T>& fp, const T* u,
                 const T* v, T* out) {
  const int64_t nc = kC > 0 ? kC : s.C;
  for (int64_t k = 0; k < fp.size; ++k) {
    T* dst = out + (fp.begin + k) * nc;
    if (fp.offset[k] >= 0) {
      const T* p = image + fp.offset[k] * nc;
      const T* q = p + s.W * nc;
      for (int64_t c = 0; c < nc; ++c) {
        dst[c] = Lerp(fp.a[k], fp.b[k], p[c], p[nc + c], q[c], q[nc + c]);
      }
      continue;
    }
    const Footprint<T> f = GeneralFootprint(u[fp.begin + k], v[fp.begin + k], s.H, s.W);
    const T* corner[4] = {nullptr, nullptr, nullptr, nullptr};
    if (f.in_support) BorderCorners(image, f, s.H, s.W, nc, corner);
    for (int64_t c = 0; c < nc; ++c) {
      dst[c] = f.in_support ? Lerp(f.a, f.b, ValueAt(corner[0], c), ValueAt(corner[1], c),
                                   ValueAt(corner[2], c), ValueAt(corner[3], c))
                            : T(0);
    }
  }
}

// Adds this image's contribution to the coordinate cotangents of the chunk.
template <typename T, int kC>
void CoordGradChunk(const T* image, ImageShape s, const ChunkFootprints<T>& fp, const T* u,
                    const T* v, const T* ct, T* gu, T* gv) {
  const int64_t nc = kC > 0 ? kC : s.C;
  for (int64_t k = 0; k < fp.size; ++k) {
    const int64_t i = fp.begin + k;
    const T* g = ct + i * nc;
    T sum_u = T(0), sum_v = T(0);
    if (fp.offset[k] >= 0) {
      const T* p = image + fp.offset[k] * nc;
      const T* q = p + s.W * nc;
      for (int64_t c = 0; c < nc; ++c) {
        AddCoordGrad(fp.a[k], fp.b[k], g[c], p[c], p[nc + c], q[c], q[nc + c], sum_u, sum_v);
      }
    } else {
      const Footprint<T> f = GeneralFootprint(u[i], v[i], s.H, s.W);
      if (f.in_support) {
        const T* corner[4];
        BorderCorners(image, f, s.H, s.W, nc, corner);
        for (int64_t c = 0; c < nc; ++c) {
          AddCoordGrad(f.a, f.b, g[c], ValueAt(corner[0], c), ValueAt(corner[1], c),
                       ValueAt(corner[2], c), ValueAt(corner[3], c), sum_u, sum_v);
        }
      }
    }
    gu[i] += sum_u;
    gv[i] += sum_v;
  }
}

// Adds every sample's weighted cotangent to its four neighbours in the image gradient.
template <typename T, int kC>
void ImageGradChunk(ImageShape s, const ChunkFootprints<T>& fp, const T* u, const T* v,
                    const T* ct, T* grad) {
  const int64_t nc = kC > 0 ? kC : s.C;
  for (int64_t k = 0; k < fp.size; ++k) {
    const int64_t i = fp.begin + k;
    const T* g = ct + i * nc;
    if (fp.offset[k] >= 0) {
      const T a = fp.a[k], b = fp.b[k];
      const T w00 = (T(1) - a) * (T(1) - b), w01 = a * (T(1) - b);
      const T w10 = (T(1) - a) * b, w11 = a * b;
      T* p = grad + fp.offset[k] * nc;
      T* q = p + s.W * nc;
      for (int64_t c = 0; c < nc; ++c) {
        p[c] += w00 * g[c];
        p[nc + c] += w01 * g[c];
        q[c] += w10 * g[c];
        q[nc + c] += w11 * g[c];
      }
      continue;
    }
    const Footprint<T> f = GeneralFootprint(u[i], v[i], s.H, s.W);
    if (!f.in_support) continue;
    const T w[4] = {(T(1) - f.a) * (T(1) - f.b), f.a * (T(1) - f.b), (T(1) - f.a) * f.b,
                    f.a * f.b};
    T* corner[4];
    BorderCorners(grad, f, s.H, s.W, nc, corner);
    for (int j = 0; j < 4; ++j) {
      if (corner[j] == nullptr) continue;
      for (int64_t c = 0; c < nc; ++c) corner[j][c] += w[j] * g[c];
    }
  }
}

// Calls body(std::integral_constant<int, kC>) with kC = C for 1 and 3 channels, else 0.
template <typename F>
void WithChannels(int64_t C, const F& body) {
  if (C == 1) return body(std::integral_constant<int, 1>());
  if (C == 3) return body(std::integral_constant<int, 3>());
  body(std::integral_constant<int, 0>());
}

// ------------------------------------------------------------------- argument checks

struct Coords {
  int64_t B, P;
};

template <ffi::DataType D>
ffi::Error CheckCoords(const char* op, const ffi::Buffer<D>& u, const ffi::Buffer<D>& v,
                       Coords& coords) {
  if (u.dimensions().size() < 1 || u.dimensions().size() != v.dimensions().size() ||
      u.element_count() != v.element_count()) {
    return ffi::Error::InvalidArgument(std::string(op) + ": u and v must have one shape (..., P)");
  }
  coords.P = u.dimensions().back();
  coords.B = BatchOf(u, coords.P);
  if (coords.P >= (int64_t{1} << 31)) {
    return ffi::Error::InvalidArgument(std::string(op) + ": more than 2^31 coordinates per image");
  }
  return ffi::Error::Success();
}

// An (..., H, W, C) buffer of element type D whose batch matches the coordinates'.
template <ffi::DataType D>
ffi::Error CheckImage(const char* op, const ffi::AnyBuffer& image, const Coords& coords,
                      ImageShape& shape) {
  auto dims = image.dimensions();
  if (image.element_type() != D || dims.size() < 3) {
    return ffi::Error::InvalidArgument(std::string(op) +
                                       ": images must be (..., H, W, C) of the coordinates' type");
  }
  shape = {dims[dims.size() - 3], dims[dims.size() - 2], dims.back()};
  if (BatchOf(image, shape.H * shape.W * shape.C) != coords.B ||
      shape.H * shape.W >= (int64_t{1} << 31)) {
    return ffi::Error::InvalidArgument(std::string(op) + ": image batch differs from u, v");
  }
  return ffi::Error::Success();
}

// Image j of a multi-image call (CheckImage, and of the first image's H x W) and its per-sample
// buffer (an output or a cotangent), which must be (..., P, C_j) of type D.
template <ffi::DataType D>
ffi::Error CheckImageAndSamples(const char* op, const ffi::AnyBuffer& image,
                                const ffi::AnyBuffer& samples, const Coords& xy, size_t j,
                                std::vector<ImageShape>& shapes) {
  if (auto e = CheckImage<D>(op, image, xy, shapes[j]); !e.success()) return e;
  if (shapes[j].H != shapes[0].H || shapes[j].W != shapes[0].W || samples.element_type() != D ||
      samples.element_count() != static_cast<size_t>(xy.B * xy.P * shapes[j].C)) {
    return ffi::Error::InvalidArgument(
        std::string(op) + ": images differ in H x W, or a sample buffer is not (..., P, C)");
  }
  return ffi::Error::Success();
}

// ------------------------------------------------------------------- handlers

// (u, v, image_1 .. image_n) -> (sample_1 .. sample_n): every image sampled at (u, v).
template <ffi::DataType D>
ffi::Error BilinearForward(ffi::ThreadPool pool, ffi::Buffer<D> u, ffi::Buffer<D> v,
                           ffi::RemainingArgs images, ffi::RemainingRets samples) {
  using T = ffi::NativeType<D>;
  const char* op = "bilinear_forward";
  Coords xy;
  if (auto e = CheckCoords(op, u, v, xy); !e.success()) return e;
  if (images.size() != samples.size() || images.size() == 0) {
    return ffi::Error::InvalidArgument("bilinear_forward: one output per image");
  }
  const size_t n = images.size();
  std::vector<const T*> in(n);
  std::vector<T*> out(n);
  std::vector<ImageShape> shapes(n);
  for (size_t j = 0; j < n; ++j) {
    auto image = images.get<ffi::AnyBuffer>(j);
    auto sample = samples.get<ffi::AnyBuffer>(j);
    if (!image.has_value() || !sample.has_value()) {
      return ffi::Error::InvalidArgument("bilinear_forward: bad image or output buffer");
    }
    if (auto e = CheckImageAndSamples<D>(op, *image, **sample, xy, j, shapes); !e.success()) {
      return e;
    }
    in[j] = image->typed_data<T>();
    out[j] = (*sample)->template typed_data<T>();
  }
  const int64_t H = shapes[0].H, W = shapes[0].W;
  const int64_t per_batch = (xy.P + kChunk - 1) / kChunk;
  const T* us = u.typed_data();
  const T* vs = v.typed_data();
  ParallelFor(pool, xy.B * per_batch, [&](int64_t chunk) {
    const int64_t b = chunk / per_batch;
    const int64_t begin = (chunk % per_batch) * kChunk;
    auto fp = std::make_unique<ChunkFootprints<T>>();
    fp->Compute(us + b * xy.P, vs + b * xy.P, begin, std::min(xy.P, begin + kChunk), H, W);
    for (size_t j = 0; j < n; ++j) {
      const ImageShape s = shapes[j];
      WithChannels(s.C, [&](auto kC) {
        SampleChunk<T, decltype(kC)::value>(in[j] + b * H * W * s.C, s, *fp, us + b * xy.P,
                                            vs + b * xy.P, out[j] + b * xy.P * s.C);
      });
    }
  });
  return ffi::Error::Success();
}

// (u, v, image_1 .. image_n, cotangent_1 .. cotangent_n) -> (grad_u, grad_v), summed over images.
template <ffi::DataType D>
ffi::Error BilinearBackwardCoords(ffi::ThreadPool pool, ffi::Buffer<D> u, ffi::Buffer<D> v,
                                  ffi::RemainingArgs rest, ffi::ResultBuffer<D> grad_u,
                                  ffi::ResultBuffer<D> grad_v) {
  using T = ffi::NativeType<D>;
  const char* op = "bilinear_backward_coords";
  Coords xy;
  if (auto e = CheckCoords(op, u, v, xy); !e.success()) return e;
  if (rest.size() % 2 != 0 || rest.size() == 0) {
    return ffi::Error::InvalidArgument("bilinear_backward_coords: images, then one cotangent each");
  }
  const size_t n = rest.size() / 2;
  std::vector<const T*> in(n), ct(n);
  std::vector<ImageShape> shapes(n);
  for (size_t j = 0; j < n; ++j) {
    auto image = rest.get<ffi::AnyBuffer>(j);
    auto cotangent = rest.get<ffi::AnyBuffer>(n + j);
    if (!image.has_value() || !cotangent.has_value()) {
      return ffi::Error::InvalidArgument("bilinear_backward_coords: bad image or cotangent");
    }
    if (auto e = CheckImageAndSamples<D>(op, *image, *cotangent, xy, j, shapes); !e.success()) {
      return e;
    }
    in[j] = image->typed_data<T>();
    ct[j] = cotangent->typed_data<T>();
  }
  const int64_t H = shapes[0].H, W = shapes[0].W;
  const int64_t per_batch = (xy.P + kChunk - 1) / kChunk;
  const T* us = u.typed_data();
  const T* vs = v.typed_data();
  T* gu = grad_u->typed_data();
  T* gv = grad_v->typed_data();
  ParallelFor(pool, xy.B * per_batch, [&](int64_t chunk) {
    const int64_t b = chunk / per_batch;
    const int64_t begin = (chunk % per_batch) * kChunk;
    const int64_t end = std::min(xy.P, begin + kChunk);
    auto fp = std::make_unique<ChunkFootprints<T>>();
    fp->Compute(us + b * xy.P, vs + b * xy.P, begin, end, H, W);
    std::fill(gu + b * xy.P + begin, gu + b * xy.P + end, T(0));
    std::fill(gv + b * xy.P + begin, gv + b * xy.P + end, T(0));
    for (size_t j = 0; j < n; ++j) {
      const ImageShape s = shapes[j];
      WithChannels(s.C, [&](auto kC) {
        CoordGradChunk<T, decltype(kC)::value>(in[j] + b * H * W * s.C, s, *fp, us + b * xy.P,
                                               vs + b * xy.P, ct[j] + b * xy.P * s.C,
                                               gu + b * xy.P, gv + b * xy.P);
      });
    }
  });
  return ffi::Error::Success();
}

// (u, v, cotangent) -> gradient of the sampled (..., H, W, C) image. One task per batch
// element, so no two threads write one image.
template <ffi::DataType D>
ffi::Error BilinearBackwardImage(ffi::ThreadPool pool, ffi::Buffer<D> u, ffi::Buffer<D> v,
                                 ffi::Buffer<D> cotangent, ffi::ResultBuffer<D> grad_image) {
  using T = ffi::NativeType<D>;
  const char* op = "bilinear_backward_image";
  Coords xy;
  if (auto e = CheckCoords(op, u, v, xy); !e.success()) return e;
  auto dims = grad_image->dimensions();
  if (dims.size() < 3) return ffi::Error::InvalidArgument("bilinear_backward_image: bad image");
  const ImageShape s{dims[dims.size() - 3], dims[dims.size() - 2], dims.back()};
  const int64_t image_size = s.H * s.W * s.C;
  if (BatchOf(*grad_image, image_size) != xy.B ||
      static_cast<int64_t>(cotangent.element_count()) != xy.B * xy.P * s.C) {
    return ffi::Error::InvalidArgument("bilinear_backward_image: shapes do not match");
  }
  const T* us = u.typed_data();
  const T* vs = v.typed_data();
  const T* ct = cotangent.typed_data();
  T* g = grad_image->typed_data();
  ParallelFor(pool, xy.B, [&](int64_t b) {
    T* grad = g + b * image_size;
    std::fill(grad, grad + image_size, T(0));
    auto fp = std::make_unique<ChunkFootprints<T>>();
    for (int64_t begin = 0; begin < xy.P; begin += kChunk) {
      fp->Compute(us + b * xy.P, vs + b * xy.P, begin, std::min(xy.P, begin + kChunk), s.H, s.W);
      WithChannels(s.C, [&](auto kC) {
        ImageGradChunk<T, decltype(kC)::value>(s, *fp, us + b * xy.P, vs + b * xy.P,
                                               ct + b * xy.P * s.C, grad);
      });
    }
  });
  return ffi::Error::Success();
}

// round(x) half to even, as jnp.round, for |x| < 2^22 (float) or 2^51 (double): adding and
// subtracting 1.5 * 2^mantissa rounds in the FPU's default mode. Larger |x| are returned as
// they are: they are integers already (double) or far outside any image (float).
template <typename T>
HRJAX_INLINE T RoundHalfEven(T x) {
  constexpr int kMantissa = std::numeric_limits<T>::digits - 1;
  const T magic = T(1.5) * T(int64_t{1} << kMantissa);
  return std::abs(x) < T(int64_t{1} << (kMantissa - 1)) ? (x + magic) - magic : x;
}

// depth (..., H, W), T_new_from_old (..., 4, 4), K (..., 3, 3). Every pixel is reprojected
// (camera.h) and rounded to the nearest pixel; points with z <= MIN_DEPTH or outside the image
// are dropped. Outputs per target pixel (..., H * W) the winning source index (H * W at holes)
// and its depth (inf at holes): the smallest z, and among equal z the smallest source index,
// as the two scatter-mins of hrjax/geometry/splat.py.
template <ffi::DataType D>
ffi::Error SplatZBuffer(ffi::ThreadPool pool, ffi::Buffer<D> depth, ffi::Buffer<D> pose,
                        ffi::Buffer<D> K, ffi::ResultBuffer<ffi::S32> source,
                        ffi::ResultBuffer<D> zbuf) {
  using T = ffi::NativeType<D>;
  const auto dims = depth.dimensions();
  if (dims.size() < 2) {
    return ffi::Error::InvalidArgument("splat_zbuffer: depth must be (..., H, W)");
  }
  const int64_t H = dims[dims.size() - 2], W = dims.back(), n = H * W;
  const int64_t B = BatchOf(depth, n);
  if (n >= (int64_t{1} << 31) || static_cast<int64_t>(pose.element_count()) != 16 * B ||
      static_cast<int64_t>(K.element_count()) != 9 * B ||
      static_cast<int64_t>(source->element_count()) != B * n ||
      static_cast<int64_t>(zbuf->element_count()) != B * n) {
    return ffi::Error::InvalidArgument(
        "splat_zbuffer: depth (..., H, W), T (..., 4, 4), K (..., 3, 3), outputs (..., H * W)");
  }
  ParallelFor(pool, B, [&](int64_t b) {
    const hrjax::Rigid<T> P(pose.typed_data() + 16 * b);
    const hrjax::Intrinsics<T> k(K.typed_data() + 9 * b);
    int32_t* s = source->typed_data() + b * n;
    T* best = zbuf->typed_data() + b * n;
    std::fill(s, s + n, static_cast<int32_t>(n));
    std::fill(best, best + n, std::numeric_limits<T>::infinity());
    std::vector<T> u(W), v(W), z(W);
    std::vector<int32_t> target(W);
    const T min_depth = T(hrjax::kMinDepth), u_max = T(W - 1), v_max = T(H - 1);
    for (int64_t r = 0; r < H; ++r) {
      hrjax::ReprojectRow(depth.typed_data() + b * n + r * W, P, k, W, r, u.data(), v.data(),
                          z.data());
#pragma omp simd
      for (int32_t c = 0; c < W; ++c) {
        const T col = RoundHalfEven(u[c]), row = RoundHalfEven(v[c]);
        const bool keep = z[c] > min_depth && col >= T(0) && col <= u_max && row >= T(0) &&
                          row <= v_max;
        target[c] = keep ? static_cast<int32_t>(row) * static_cast<int32_t>(W) +
                               static_cast<int32_t>(col)
                         : -1;
      }
      // In increasing source index, strict: the first of equal depths stays.
      for (int64_t c = 0; c < W; ++c) {
        const int32_t t = target[c];
        if (t >= 0 && z[c] < best[t]) {
          best[t] = z[c];
          s[t] = static_cast<int32_t>(r * W + c);
        }
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

#define HRJAX_HANDLERS(SUFFIX, DTYPE)                                                       \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_bilinear_forward_##SUFFIX, BilinearForward<DTYPE>,    \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>()                                 \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .RemainingArgs()                                        \
                                    .RemainingRets());                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_bilinear_backward_coords_##SUFFIX,                    \
                                BilinearBackwardCoords<DTYPE>,                              \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>()                                 \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .RemainingArgs()                                        \
                                    .Ret<ffi::Buffer<DTYPE>>()                              \
                                    .Ret<ffi::Buffer<DTYPE>>());                            \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_bilinear_backward_image_##SUFFIX,                     \
                                BilinearBackwardImage<DTYPE>,                               \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>()                                 \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Ret<ffi::Buffer<DTYPE>>());                            \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_splat_zbuffer_##SUFFIX, SplatZBuffer<DTYPE>,           \
                                ffi::Ffi::Bind()                                            \
                                    .Ctx<ffi::ThreadPool>()                                 \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Arg<ffi::Buffer<DTYPE>>()                              \
                                    .Ret<ffi::Buffer<ffi::S32>>()                           \
                                    .Ret<ffi::Buffer<DTYPE>>());

HRJAX_HANDLERS(f32, ffi::F32)
HRJAX_HANDLERS(f64, ffi::F64)
