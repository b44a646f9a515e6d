// CPU kernels for the photometric error (hrjax/losses.py, photometric_error), through XLA's FFI.
//
// err = w * mean_c |a - b| + (1 - w) * mean_c clip((1 - SSIM(a, b)) / 2, 0, 1), SSIM with 3x3
// box statistics over the reflect-padded images. XLA materialises the box statistics, their
// padded stacks and their gradients image-sized several times over; these loops go row by row
// and keep the box sums of three rows. Derivatives follow JAX's conventions at the kinks
// (d|x|/dx = 1 at 0, half the gradient where the clip is exactly at a bound), so both paths
// agree to rounding.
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

// The five quantities a, b, aa, bb, ab summed over the elements l, m, r of a row, into the five
// planes of `out` (n apart) at position m.
template <typename T>
inline __attribute__((always_inline)) void SumThree(const T* a, const T* b, int64_t l, int64_t m,
                                                    int64_t r, int64_t n, T* out) {
  const T a0 = a[l], a1 = a[m], a2 = a[r], b0 = b[l], b1 = b[m], b2 = b[r];
  out[m] = a0 + a1 + a2;
  out[n + m] = b0 + b1 + b2;
  out[2 * n + m] = a0 * a0 + a1 * a1 + a2 * a2;
  out[3 * n + m] = b0 * b0 + b1 * b1 + b2 * b2;
  out[4 * n + m] = a0 * b0 + a1 * b1 + a2 * b2;
}

// Horizontal 3-sums along one source row, reflect-padded, of the five quantities: out (5, W*C).
// The interior is one contiguous loop over x*C + c (vectorised).
template <typename T>
void RowSums(const T* a, const T* b, int64_t W, int64_t C, T* out) {
  const int64_t n = W * C;
  for (int64_t i = C; i < n - C; ++i) SumThree(a, b, i - C, i, i + C, n, out);
  for (const int64_t x : {int64_t{0}, W - 1}) {
    const int64_t l = Reflect(x - 1, W) * C, m = x * C, r = Reflect(x + 1, W) * C;
    for (int64_t c = 0; c < C; ++c) SumThree(a, b, l + c, m + c, r + c, n, out);
  }
}

// The box means of one image row after row: Next(y) returns (5, W*C) statistics of output row
// y (called for y = 0, 1, ...), keeping the row sums of three source rows.
template <typename T>
class RowStatistics {
 public:
  RowStatistics(const T* a, const T* b, int64_t H, int64_t W, int64_t C)
      : a_(a), b_(b), H_(H), W_(W), C_(C), n_(W * C), ring_(3 * 5 * n_), stats_(5 * n_) {}

  const T* Next(int64_t y) {
    // Output row y reads source rows Reflect(y - 1), y, Reflect(y + 1): ring slots by source row.
    for (int64_t dy = -1; dy <= 1; ++dy) {
      const int64_t src = Reflect(y + dy, H_);
      T* slot = ring_.data() + (y + dy + 3) % 3 * 5 * n_;
      if (y == 0 || dy == 1) RowSums(a_ + src * n_, b_ + src * n_, W_, C_, slot);
    }
    const T ninth = T(1) / T(9);
    const T *r0 = ring_.data() + (y + 2) % 3 * 5 * n_, *r1 = ring_.data() + (y + 3) % 3 * 5 * n_,
            *r2 = ring_.data() + (y + 4) % 3 * 5 * n_;
    for (int64_t i = 0; i < 5 * n_; ++i) stats_[i] = (r0[i] + r1[i] + r2[i]) * ninth;
    return stats_.data();
  }

 private:
  const T *a_, *b_;
  int64_t H_, W_, C_, n_;
  std::vector<T> ring_, stats_;
};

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
    RowStatistics<T> rows(ai, bi, s.H, s.W, s.C);
    const int64_t n = s.W * s.C;
    for (int64_t y = 0; y < s.H; ++y) {
      const T* st = rows.Next(y);
      const T *ar = ai + y * n, *br = bi + y * n;
      for (int64_t x = 0; x < s.W; ++x) {
        T l1 = 0, structure = 0;
        for (int64_t c = 0; c < s.C; ++c) {
          const int64_t k = x * s.C + c;
          const Ssim<T> f(st[k], st[n + k], st[2 * n + k], st[3 * n + k], st[4 * n + k]);
          l1 += std::abs(ar[k] - br[k]);
          structure += Dissimilarity(f.s);
        }
        out[y * s.W + x] = w * (l1 * inv_c) + (T(1) - w) * (structure * inv_c);
      }
    }
  });
  return ffi::Error::Success();
}

// The cotangent of a; b's is this with a and b swapped (the error is symmetric) and
// `second` = 1, which only changes the L1 term's slope where a == b: JAX differentiates |a - b|
// as 1 there for a and as -1 for b. Per pixel and channel the cotangent of SSIM becomes
// coefficients of its three a-dependent box means (m_mu, m_aa, m_ab); da(q) sums them over the
// windows that read q (the adjoint of the box filter and of the reflect padding) into
// m_mu + 2 a(q) m_aa + b(q) m_ab, plus the L1 term's.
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
    RowStatistics<T> rows(ai, bi, H, W, C);
    const int64_t n = W * C;
    const T ninth = T(1) / T(9);
    // acc (3, H, W*C): the coefficients of mu_a, E[aa], E[ab] summed over the windows reading
    // each pixel; m and h one row of them before and after the horizontal adjoint.
    std::vector<T> acc(3 * plane, T(0)), m(3 * n), h(3 * n);
    for (int64_t y = 0; y < H; ++y) {
      const T* st = rows.Next(y);
      for (int64_t x = 0; x < W; ++x) {
        const T g = gi[y * W + x] * (T(1) - w) * inv_c;
        for (int64_t c = 0; c < C; ++c) {
          const int64_t k = x * C + c;
          const T mu_a = st[k], mu_b = st[n + k];
          const Ssim<T> f(mu_a, mu_b, st[2 * n + k], st[3 * n + k], st[4 * n + k]);
          const T gs = -T(0.5) * g * ClipSlope(T(0.5) * (T(1) - f.s)) * ninth / (f.b1 * f.b2);
          m[k] = gs * (T(2) * mu_b * (f.a2 - f.a1) - f.s * T(2) * mu_a * (f.b2 - f.b1));
          m[n + k] = gs * (-f.s * f.b1);
          m[2 * n + k] = gs * (T(2) * f.a1);
        }
      }
      // Horizontal adjoint of the reflect-padded 3-sum: neighbours within the row, plus the
      // mirrored reads of columns 1 and W - 2 by the windows at the two ends.
      for (int64_t q = 0; q < 3; ++q) {
        const T* mq = m.data() + q * n;
        T* hq = h.data() + q * n;
        for (int64_t j = 0; j < n; ++j) {
          T sum = mq[j];
          if (j >= C) sum += mq[j - C];
          if (j + C < n) sum += mq[j + C];
          hq[j] = sum;
        }
        for (int64_t c = 0; c < C; ++c) {
          hq[1 * C + c] += mq[c];
          hq[(W - 2) * C + c] += mq[(W - 1) * C + c];
        }
      }
      // Vertical adjoint: this row's windows read source rows Reflect(y - 1), y, Reflect(y + 1).
      for (int64_t dy = -1; dy <= 1; ++dy) {
        const int64_t src = Reflect(y + dy, H);
        for (int64_t q = 0; q < 3; ++q) {
          T* dst = acc.data() + q * plane + src * n;
          const T* hq = h.data() + q * n;
          for (int64_t j = 0; j < n; ++j) dst[j] += hq[j];
        }
      }
    }
    for (int64_t k = 0; k < plane; ++k) {
      const T g = gi[k / C] * w * inv_c;
      const T d = ai[k] - bi[k];
      const T l1_slope = (second ? d > T(0) : d >= T(0)) ? T(1) : T(-1);
      out[k] = g * l1_slope + acc[k] + T(2) * ai[k] * acc[plane + k] + bi[k] * acc[2 * plane + k];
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
