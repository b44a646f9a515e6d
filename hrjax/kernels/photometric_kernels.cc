// CPU kernels for the photometric error (hrjax/losses.py, photometric_error), through XLA's FFI.
//
// err = w * mean_c |a - b| + (1 - w) * mean_c clip((1 - SSIM(a, b)) / 2, 0, 1), SSIM with 3x3
// box statistics over the reflect-padded images. XLA materialises the box statistics, their
// padded stacks and their gradients image-sized several times over; these loops keep one image's
// statistics in a scratch buffer. Derivatives follow JAX's conventions at the kinks (d|x|/dx = 1
// at 0, half the gradient where the clip is exactly at a bound), so both paths agree to rounding.
//
// Layouts: a, b (B, H, W, C) and the gradient (B, H, W, C); err and its cotangent (B, H, W).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "parallel_for.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

using hrjax::ParallelFor;

constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;

int64_t Reflect(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i); }

// The five box means (mu_a, mu_b, E[aa], E[bb], E[ab]) of one image at every pixel and channel,
// laid out (5, H, W, C); separable: row sums of the padded rows, then sums of three rows.
template <typename T>
void BoxStatistics(const T* a, const T* b, int64_t H, int64_t W, int64_t C, std::vector<T>& rows,
                   std::vector<T>& stats) {
  const int64_t plane = H * W * C, row = W * C;
  rows.assign(5 * (H + 2) * row, T(0));
  for (int64_t py = 0; py < H + 2; ++py) {
    const int64_t y = Reflect(py - 1, H);
    for (int64_t x = 0; x < W; ++x) {
      for (int64_t dx = -1; dx <= 1; ++dx) {
        const int64_t src = (y * W + Reflect(x + dx, W)) * C;
        for (int64_t c = 0; c < C; ++c) {
          const T va = a[src + c], vb = b[src + c];
          const int64_t dst = py * row + x * C + c;
          const int64_t s = (H + 2) * row;
          rows[dst] += va;
          rows[s + dst] += vb;
          rows[2 * s + dst] += va * va;
          rows[3 * s + dst] += vb * vb;
          rows[4 * s + dst] += va * vb;
        }
      }
    }
  }
  stats.resize(5 * plane);
  const T ninth = T(1) / T(9);
  for (int64_t q = 0; q < 5; ++q) {
    const T* r = rows.data() + q * (H + 2) * row;
    T* out = stats.data() + q * plane;
    for (int64_t y = 0; y < H; ++y)
      for (int64_t i = 0; i < row; ++i)
        out[y * row + i] = (r[y * row + i] + r[(y + 1) * row + i] + r[(y + 2) * row + i]) * ninth;
  }
}

// SSIM's numerator and denominator factors at one pixel and channel.
template <typename T>
struct Ssim {
  T a1, a2, b1, b2, s;
  Ssim(T mu_a, T mu_b, T e_aa, T e_bb, T e_ab) {
    a1 = T(2) * mu_a * mu_b + T(kC1);
    a2 = T(2) * (e_ab - mu_a * mu_b) + T(kC2);
    b1 = mu_a * mu_a + mu_b * mu_b + T(kC1);
    b2 = (e_aa - mu_a * mu_a) + (e_bb - mu_b * mu_b) + T(kC2);
    s = (a1 * a2) / (b1 * b2);
  }
};

template <typename T>
T Dissimilarity(T s) { return std::min(std::max(T(0.5) * (T(1) - s), T(0)), T(1)); }

// d clip(x, 0, 1) / dx as JAX differentiates max then min: 1/2 where x is exactly at a bound.
template <typename T>
T ClipSlope(T x) { return (x > T(0) && x < T(1)) ? T(1) : ((x == T(0) || x == T(1)) ? T(0.5) : T(0)); }

struct Shape {
  int64_t B, H, W, C;
};

template <ffi::DataType D>
ffi::Error CheckPair(const char* op, const ffi::Buffer<D>& a, const ffi::Buffer<D>& b, Shape& s) {
  const auto dims = a.dimensions();
  if (dims.size() < 3 || b.dimensions().size() != dims.size())
    return ffi::Error::InvalidArgument(std::string(op) + ": a and b must be (..., H, W, C) alike");
  for (size_t i = 0; i < dims.size(); ++i)
    if (b.dimensions()[i] != dims[i])
      return ffi::Error::InvalidArgument(std::string(op) + ": a and b differ in shape");
  s.C = dims[dims.size() - 1];
  s.W = dims[dims.size() - 2];
  s.H = dims[dims.size() - 3];
  if (s.H < 2 || s.W < 2 || s.C < 1)
    return ffi::Error::InvalidArgument(std::string(op) + ": reflect padding needs H, W >= 2");
  s.B = static_cast<int64_t>(a.element_count()) / (s.H * s.W * s.C);
  return ffi::Error::Success();
}

template <ffi::DataType D>
ffi::Error PhotometricError(ffi::ThreadPool pool, ffi::Buffer<D> a, ffi::Buffer<D> b,
                            ffi::ResultBuffer<D> error, double l1_weight) {
  using T = ffi::NativeType<D>;
  Shape s;
  if (auto e = CheckPair("photometric_error", a, b, s); e.failure()) return e;
  if (static_cast<int64_t>(error->element_count()) != s.B * s.H * s.W)
    return ffi::Error::InvalidArgument("photometric_error: output must be (..., H, W)");
  const int64_t pixels = s.H * s.W, plane = pixels * s.C;
  const T w = T(l1_weight), inv_c = T(1) / T(s.C);
  ParallelFor(pool, s.B, [&](int64_t i) {
    const T* ai = a.typed_data() + i * plane;
    const T* bi = b.typed_data() + i * plane;
    T* out = error->typed_data() + i * pixels;
    std::vector<T> rows, st;
    BoxStatistics(ai, bi, s.H, s.W, s.C, rows, st);
    for (int64_t p = 0; p < pixels; ++p) {
      T l1 = 0, structure = 0;
      for (int64_t c = 0; c < s.C; ++c) {
        const int64_t k = p * s.C + c;
        const Ssim<T> f(st[k], st[plane + k], st[2 * plane + k], st[3 * plane + k], st[4 * plane + k]);
        l1 += std::abs(ai[k] - bi[k]);
        structure += Dissimilarity(f.s);
      }
      out[p] = w * (l1 * inv_c) + (T(1) - w) * (structure * inv_c);
    }
  });
  return ffi::Error::Success();
}

// The cotangent of a; b's is this with a and b swapped (the error is symmetric) and
// `second` = 1, which only changes the L1 term's slope where a == b: JAX differentiates |a - b|
// as 1 there for a and as -1 for b. Per pixel p and channel,
// the cotangent of SSIM becomes coefficients of its three a-dependent box means (m_mu, m_aa,
// m_ab); da(q) sums them over the windows that read q (the adjoint of the box filter and the
// reflect padding): m_mu + 2 a(q) m_aa + b(q) m_ab, plus the L1 term's.
template <ffi::DataType D>
ffi::Error PhotometricErrorGrad(ffi::ThreadPool pool, ffi::Buffer<D> a, ffi::Buffer<D> b,
                                ffi::Buffer<D> cotangent, ffi::ResultBuffer<D> grad,
                                double l1_weight, int64_t second) {
  using T = ffi::NativeType<D>;
  Shape s;
  if (auto e = CheckPair("photometric_error_grad", a, b, s); e.failure()) return e;
  if (static_cast<int64_t>(cotangent.element_count()) != s.B * s.H * s.W)
    return ffi::Error::InvalidArgument("photometric_error_grad: cotangent must be (..., H, W)");
  const int64_t H = s.H, W = s.W, C = s.C, pixels = H * W, plane = pixels * C;
  const T w = T(l1_weight), inv_c = T(1) / T(C);
  ParallelFor(pool, s.B, [&](int64_t i) {
    const T* ai = a.typed_data() + i * plane;
    const T* bi = b.typed_data() + i * plane;
    const T* gi = cotangent.typed_data() + i * pixels;
    T* out = grad->typed_data() + i * plane;
    std::vector<T> rows, st;
    BoxStatistics(ai, bi, H, W, C, rows, st);
    // Coefficients (3, H, W, C), already divided by 9 (the box mean).
    std::vector<T> m(3 * plane);
    const T ninth = T(1) / T(9);
    for (int64_t p = 0; p < pixels; ++p) {
      const T g = gi[p] * (T(1) - w) * inv_c;
      for (int64_t c = 0; c < C; ++c) {
        const int64_t k = p * C + c;
        const T mu_a = st[k], mu_b = st[plane + k];
        const Ssim<T> f(mu_a, mu_b, st[2 * plane + k], st[3 * plane + k], st[4 * plane + k]);
        const T dissimilarity = T(0.5) * (T(1) - f.s);
        const T gs = -T(0.5) * g * ClipSlope(dissimilarity) * ninth;  // d err / d SSIM, / 9
        const T den = f.b1 * f.b2;
        m[k] = gs * (T(2) * mu_b * (f.a2 - f.a1) - f.s * T(2) * mu_a * (f.b2 - f.b1)) / den;
        m[plane + k] = gs * (-f.s * f.b1) / den;
        m[2 * plane + k] = gs * (T(2) * f.a1) / den;
      }
    }
    // Adjoint of "reflect-pad by 1, then 3x3 box sum": scatter each window's coefficient onto
    // the padded grid, then fold the padded border back onto the rows and columns it mirrors.
    std::vector<T> padded((H + 2) * (W + 2) * C), acc(3 * plane);
    for (int64_t q = 0; q < 3; ++q) {
      std::fill(padded.begin(), padded.end(), T(0));
      const T* mq = m.data() + q * plane;
      for (int64_t y = 0; y < H; ++y)
        for (int64_t dy = 0; dy < 3; ++dy)
          for (int64_t x = 0; x < W; ++x)
            for (int64_t dx = 0; dx < 3; ++dx) {
              T* dst = padded.data() + ((y + dy) * (W + 2) + x + dx) * C;
              const T* src = mq + (y * W + x) * C;
              for (int64_t c = 0; c < C; ++c) dst[c] += src[c];
            }
      T* aq = acc.data() + q * plane;
      for (int64_t py = 0; py < H + 2; ++py) {
        const int64_t y = Reflect(py - 1, H);
        for (int64_t px = 0; px < W + 2; ++px) {
          const int64_t x = Reflect(px - 1, W);
          const T* src = padded.data() + (py * (W + 2) + px) * C;
          T* dst = aq + (y * W + x) * C;
          for (int64_t c = 0; c < C; ++c) dst[c] += src[c];
        }
      }
    }
    for (int64_t p = 0; p < pixels; ++p) {
      const T g = gi[p] * w * inv_c;
      for (int64_t c = 0; c < C; ++c) {
        const int64_t k = p * C + c;
        const T d = ai[k] - bi[k];
        const T l1_slope = (second ? d > T(0) : d >= T(0)) ? T(1) : T(-1);
        out[k] = g * l1_slope + acc[k] + T(2) * ai[k] * acc[plane + k] + bi[k] * acc[2 * plane + k];
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

#define HRJAX_PHOTOMETRIC_HANDLERS(SUFFIX, DTYPE)                                           \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_photometric_error_##SUFFIX, PhotometricError<DTYPE>, \
                                ffi::Ffi::Bind()                                           \
                                    .Ctx<ffi::ThreadPool>()                                \
                                    .Arg<ffi::Buffer<DTYPE>>()                             \
                                    .Arg<ffi::Buffer<DTYPE>>()                             \
                                    .Ret<ffi::Buffer<DTYPE>>()                             \
                                    .Attr<double>("l1_weight"));                           \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(hrjax_photometric_error_grad_##SUFFIX,                     \
                                PhotometricErrorGrad<DTYPE>,                               \
                                ffi::Ffi::Bind()                                           \
                                    .Ctx<ffi::ThreadPool>()                                \
                                    .Arg<ffi::Buffer<DTYPE>>()                             \
                                    .Arg<ffi::Buffer<DTYPE>>()                             \
                                    .Arg<ffi::Buffer<DTYPE>>()                             \
                                    .Ret<ffi::Buffer<DTYPE>>()                             \
                                    .Attr<double>("l1_weight")                             \
                                    .Attr<int64_t>("second"));

HRJAX_PHOTOMETRIC_HANDLERS(f32, ffi::F32)
HRJAX_PHOTOMETRIC_HANDLERS(f64, ffi::F64)
