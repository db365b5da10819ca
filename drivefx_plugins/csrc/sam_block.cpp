// sam_msnet's attention block on CPU: the full-size passes of
//
//     pooled = [mean_c f; max_c f]                       (forward, pass 1: mean_max)
//     a      = sigmoid(conv7x7(pooled))                  (torch: oneDNN)
//     out    = maxpool2x2(f * (1 + a))                   (forward, pass 2: attend_pool)
//
// and of its backward (attention_grad, feature_grad), each one loop over the map
// instead of a dozen torch kernels: the block is memory-bound at 150x150. Loaded
// by drivefx_plugins/sam_kernels.py with torch.utils.cpp_extension; the ops are
// torch.ops.drivefx_sam.*.
//
// Maps are NCHW-contiguous (the caller copies channels_last maps once). Rows of
// the map are split across threads (at::parallel_for, OpenMP); inside a row
// every loop runs along the contiguous width with selects instead of branches,
// so the compiler vectorises it.
//
// Numerics follow the torch ops they replace: values are rounded to the map's
// dtype where torch rounds them (1 + a, f * (1 + a), each output), sums are
// accumulated in float (double for double) in a fixed order, and the channel
// maximum and the pooling keep torch's tie and NaN rules (the first maximum
// over channels, as torch.max(dim) returns it; max_pool2d's
// "val > max || isnan(val)" over the window in row-major order).

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <tuple>
#include <type_traits>
#include <vector>

namespace {

// Element access: raw storage type, accumulation type, load and (rounding) store.
template <typename T>
struct Plain {
  using raw = T;
  using acc = at::opmath_type<T>;
  static inline acc load(raw v) { return static_cast<acc>(v); }
  static inline raw store(acc v) { return static_cast<raw>(v); }
};

// bfloat16 as its bits, converted with integer ops the compiler vectorises;
// rounding to nearest even and NaN -> 0x7FC0, as c10::BFloat16.
struct BF16 {
  using raw = uint16_t;
  using acc = float;
  static inline float load(uint16_t v) {
    const uint32_t u = static_cast<uint32_t>(v) << 16;
    float f;
    std::memcpy(&f, &u, sizeof f);
    return f;
  }
  static inline uint16_t store(float f) {
    uint32_t u;
    std::memcpy(&u, &f, sizeof u);
    const uint16_t rounded = static_cast<uint16_t>((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
    return f != f ? static_cast<uint16_t>(0x7FC0) : rounded;
  }
};

template <typename scalar_t>
using Num = std::conditional_t<std::is_same_v<scalar_t, c10::BFloat16>, BF16, Plain<scalar_t>>;

template <typename N>
inline const typename N::raw* in(const at::Tensor& t) {
  return reinterpret_cast<const typename N::raw*>(t.data_ptr());
}

template <typename N>
inline typename N::raw* out(at::Tensor& t) {
  return reinterpret_cast<typename N::raw*>(t.data_ptr());
}

// Round-trip through the storage type: the value torch would have stored.
template <typename N>
inline typename N::acc rounded(typename N::acc v) {
  return N::load(N::store(v));
}

// max_pool2d's choice in a 2x2 window (values in row-major order): "v > max || isnan(v)"
// from -inf, so the first value is taken as is (it beats -inf or ties it).
template <typename T>
inline void max4(T v0, T v1, T v2, T v3, T& m, int32_t& taken) {
  m = v0;
  taken = 0;
  const bool t1 = (v1 > m) | (v1 != v1);
  m = t1 ? v1 : m;
  taken = t1 ? 1 : taken;
  const bool t2 = (v2 > m) | (v2 != v2);
  m = t2 ? v2 : m;
  taken = t2 ? 2 : taken;
  const bool t3 = (v3 > m) | (v3 != v3);
  m = t3 ? v3 : m;
  taken = t3 ? 3 : taken;
}

// A pooled row of values and window positions, each entry twice: the full-size row's view.
template <typename N>
inline void upsample(const typename N::raw* g, const uint8_t* pos, int64_t n, typename N::acc* gup,
                     int32_t* kup) {
  for (int64_t j = 0; j < n; ++j) {
    const typename N::acc v = N::load(g[j]);
    gup[2 * j] = v;
    gup[2 * j + 1] = v;
    kup[2 * j] = pos[j];
    kup[2 * j + 1] = pos[j];
  }
}

void check_map(const at::Tensor& t, const char* name, at::IntArrayRef sizes, at::ScalarType dtype) {
  TORCH_CHECK(t.device().is_cpu(), "drivefx_sam: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.sizes() == sizes, "drivefx_sam: ", name, " must have shape ", sizes, ", got ",
              t.sizes());
  TORCH_CHECK(t.is_contiguous(), "drivefx_sam: ", name, " must be contiguous (NCHW)");
  TORCH_CHECK(t.scalar_type() == dtype, "drivefx_sam: ", name, " has dtype ", t.scalar_type(),
              ", expected ", dtype);
}

void check_features(const at::Tensor& f) {
  TORCH_CHECK(f.dim() == 4, "drivefx_sam: f must be (B, C, H, W), got ", f.dim(), " dimensions");
  TORCH_CHECK(f.size(1) >= 1 && f.size(1) <= std::numeric_limits<int16_t>::max(),
              "drivefx_sam: f must have 1 to 32767 channels");
  check_map(f, "f", f.sizes(), f.scalar_type());
}

// ---- forward pass 1 ------------------------------------------------------------------------
// pooled (B, 2, H, W) channels_last = [mean_c f; max_c f], and the first channel holding
// the maximum (int16, B x H x W), which routes the max's gradient in feature_grad.

template <typename N>
void mean_max_kernel(const at::Tensor& f, at::Tensor& pooled, at::Tensor& arg) {
  using acc_t = typename N::acc;
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  const auto* fp = in<N>(f);
  auto* pp = out<N>(pooled);
  auto* ap = arg.data_ptr<int16_t>();
  const acc_t inv_c = acc_t(1) / static_cast<acc_t>(C);
  at::parallel_for(0, B * H, 1, [=](int64_t begin, int64_t end) {
    std::vector<acc_t> sum(W), mx(W);
    std::vector<int16_t> best(W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, h = r % H;
      const auto* plane = fp + b * C * H * W + h * W;  // channel 0 of row h
      for (int64_t w = 0; w < W; ++w) sum[w] = mx[w] = N::load(plane[w]);
      for (int64_t c = 1; c < C; ++c) {
        const auto* row = plane + c * H * W;
        for (int64_t w = 0; w < W; ++w) {
          const acc_t v = N::load(row[w]);
          sum[w] += v;
          mx[w] = v > mx[w] ? v : mx[w];
        }
      }
      // the first channel equal to the maximum: channels from last to first
      for (int64_t w = 0; w < W; ++w) best[w] = static_cast<int16_t>(C - 1);
      for (int64_t c = C - 2; c >= 0; --c) {
        const auto* row = plane + c * H * W;
        const int16_t cc = static_cast<int16_t>(c);
        for (int64_t w = 0; w < W; ++w) best[w] = N::load(row[w]) == mx[w] ? cc : best[w];
      }
      // pixels with a NaN (their sum is NaN) take torch.max(dim)'s rule: the first NaN
      for (int64_t w = 0; w < W; ++w) {
        if (!std::isnan(sum[w])) continue;
        acc_t m = N::load(plane[w]);
        int16_t c = 0;
        for (int64_t k = 1; k < C; ++k) {
          const acc_t v = N::load(plane[k * H * W + w]);
          if (!(v <= m) && !std::isnan(m)) {
            m = v;
            c = static_cast<int16_t>(k);
          }
        }
        mx[w] = m;
        best[w] = c;
      }
      auto* o = pp + r * W * 2;  // channels_last (B, 2, H, W): (mean, max) pairs
      for (int64_t w = 0; w < W; ++w) {
        o[2 * w] = N::store(sum[w] * inv_c);
        o[2 * w + 1] = N::store(mx[w]);
      }
      std::copy(best.begin(), best.end(), ap + r * W);
    }
  });
}

std::tuple<at::Tensor, at::Tensor> mean_max(const at::Tensor& f) {
  check_features(f);
  const int64_t B = f.size(0), H = f.size(2), W = f.size(3);
  auto pooled = at::empty({B, 2, H, W}, f.options().memory_format(at::MemoryFormat::ChannelsLast));
  auto arg = at::empty({B, H, W}, f.options().dtype(at::kShort));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, f.scalar_type(), "drivefx_sam_mean_max",
                                  [&] { mean_max_kernel<Num<scalar_t>>(f, pooled, arg); });
  return {pooled, arg};
}

// ---- forward pass 2 ------------------------------------------------------------------------
// out = maxpool2x2(f * (1 + a)) (floor mode), and the position each output took inside its
// window (uint8, 2 * dh + dw).

template <typename N>
void attend_pool_kernel(const at::Tensor& f, const at::Tensor& a, at::Tensor& o, at::Tensor& pos) {
  using acc_t = typename N::acc;
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  const int64_t Ho = H / 2, Wo = W / 2;
  const auto* fp = in<N>(f);
  const auto* ap = in<N>(a);
  auto* op = out<N>(o);
  auto* pp = pos.data_ptr<uint8_t>();
  at::parallel_for(0, B * Ho, 1, [=](int64_t begin, int64_t end) {
    // loop bounds in locals: the uint8 stores below may alias anything, the closure
    // included, and re-reading a bound from memory stops the loops from vectorising
    const int64_t nc = C, nwo = Wo;
    std::vector<acc_t> s0(W), s1(W);  // 1 + a on the window's two rows, rounded like torch's
    std::vector<acc_t> y0(W), y1(W);  // f * (1 + a) on them, rounded like torch's
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / Ho, i = r % Ho;
      const auto* a0 = ap + (b * H + 2 * i) * W;
      for (int64_t w = 0; w < W; ++w) {
        s0[w] = rounded<N>(acc_t(1) + N::load(a0[w]));
        s1[w] = rounded<N>(acc_t(1) + N::load(a0[W + w]));
      }
      for (int64_t c = 0; c < nc; ++c) {
        const auto* r0 = fp + ((b * C + c) * H + 2 * i) * W;
        const auto* r1 = r0 + W;
        auto* dst = op + ((b * C + c) * Ho + i) * Wo;
        auto* dpos = pp + ((b * C + c) * Ho + i) * Wo;
        for (int64_t w = 0; w < W; ++w) {
          y0[w] = rounded<N>(N::load(r0[w]) * s0[w]);
          y1[w] = rounded<N>(N::load(r1[w]) * s1[w]);
        }
        for (int64_t j = 0; j < nwo; ++j) {
          acc_t m;
          int32_t taken;
          max4(y0[2 * j], y0[2 * j + 1], y1[2 * j], y1[2 * j + 1], m, taken);
          dst[j] = N::store(m);
          dpos[j] = static_cast<uint8_t>(taken);
        }
      }
    }
  });
}

std::tuple<at::Tensor, at::Tensor> attend_pool(const at::Tensor& f, const at::Tensor& a) {
  check_features(f);
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  check_map(a, "a", {B, 1, H, W}, f.scalar_type());
  auto o = at::empty({B, C, H / 2, W / 2}, f.options());
  auto pos = at::empty({B, C, H / 2, W / 2}, f.options().dtype(at::kByte));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, f.scalar_type(), "drivefx_sam_attend_pool",
                                  [&] { attend_pool_kernel<Num<scalar_t>>(f, a, o, pos); });
  return {o, pos};
}

// ---- backward pass 1 -----------------------------------------------------------------------
// The gradient at the attention conv's output, (B, 1, H, W):
// g_z = (sum over channels of g * f where the pool took the pixel) * a * (1 - a);
// zero where no window reaches (the last row/column of odd sizes).

template <typename N>
void attention_grad_kernel(const at::Tensor& g, const at::Tensor& f, const at::Tensor& a,
                           const at::Tensor& pos, at::Tensor& gz) {
  using acc_t = typename N::acc;
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  const int64_t Ho = H / 2, Wo = W / 2;
  const auto* fp = in<N>(f);
  const auto* gp = in<N>(g);
  const auto* ap = in<N>(a);
  const auto* pp = pos.data_ptr<uint8_t>();
  auto* zp = out<N>(gz);
  at::parallel_for(0, B * Ho, 1, [=](int64_t begin, int64_t end) {
    std::vector<acc_t> acc0(W), acc1(W);  // the window's two rows
    std::vector<acc_t> gup(2 * Wo);       // g and pos of the pooled row, each value twice
    std::vector<int32_t> kup(2 * Wo);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / Ho, i = r % Ho;
      std::fill(acc0.begin(), acc0.end(), acc_t(0));
      std::fill(acc1.begin(), acc1.end(), acc_t(0));
      for (int64_t c = 0; c < C; ++c) {
        const auto* r0 = fp + ((b * C + c) * H + 2 * i) * W;
        const auto* r1 = r0 + W;
        upsample<N>(gp + ((b * C + c) * Ho + i) * Wo, pp + ((b * C + c) * Ho + i) * Wo, Wo,
                    gup.data(), kup.data());
        for (int64_t w = 0; w < 2 * Wo; ++w) {
          const acc_t gc = gup[w];
          const int32_t k = kup[w] - static_cast<int32_t>(w & 1);  // 0: top row, 2: bottom row
          acc0[w] += k == 0 ? gc * N::load(r0[w]) : acc_t(0);
          acc1[w] += k == 2 ? gc * N::load(r1[w]) : acc_t(0);
        }
      }
      const auto* a0 = ap + (b * H + 2 * i) * W;
      auto* z0 = zp + (b * H + 2 * i) * W;
      for (int64_t w = 0; w < 2 * Wo; ++w) {
        const acc_t v0 = N::load(a0[w]), v1 = N::load(a0[W + w]);
        z0[w] = N::store(acc0[w] * v0 * (acc_t(1) - v0));
        z0[W + w] = N::store(acc1[w] * v1 * (acc_t(1) - v1));
      }
    }
  });
}

at::Tensor attention_grad(const at::Tensor& g, const at::Tensor& f, const at::Tensor& a,
                          const at::Tensor& pos) {
  check_features(f);
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  check_map(g, "g", {B, C, H / 2, W / 2}, f.scalar_type());
  check_map(pos, "pos", {B, C, H / 2, W / 2}, at::kByte);
  check_map(a, "a", {B, 1, H, W}, f.scalar_type());
  auto gz = at::zeros({B, 1, H, W}, f.options());  // zero: rows/columns no window reaches
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, f.scalar_type(), "drivefx_sam_attention_grad",
                                  [&] { attention_grad_kernel<Num<scalar_t>>(g, f, a, pos, gz); });
  return gz;
}

// ---- backward pass 2 -----------------------------------------------------------------------
// The gradient of f, written once:
//   gq[:, 0] / C everywhere                          (the channel mean)
// + gq[:, 1] at the first maximum channel            (the channel max)
// + g * (1 + a) where the pool took the pixel        (the attended, pooled product)

template <typename N>
void feature_grad_kernel(const at::Tensor& g, const at::Tensor& a, const at::Tensor& arg,
                         const at::Tensor& pos, const at::Tensor& gq, at::Tensor& grad) {
  using acc_t = typename N::acc;
  const int64_t B = grad.size(0), C = grad.size(1), H = grad.size(2), W = grad.size(3);
  const int64_t Ho = H / 2, Wo = W / 2;
  const auto* gp = in<N>(g);
  const auto* ap = in<N>(a);
  const auto* argp = arg.data_ptr<int16_t>();
  const auto* pp = pos.data_ptr<uint8_t>();
  const auto* qp = in<N>(gq);
  auto* dp = out<N>(grad);
  const acc_t inv_c = acc_t(1) / static_cast<acc_t>(C);
  at::parallel_for(0, B * H, 1, [=](int64_t begin, int64_t end) {
    std::vector<acc_t> gmean(W), gmax(W), scale(W);
    std::vector<acc_t> gup(2 * Wo);  // g and pos of the pooled row, each value twice
    std::vector<int32_t> kup(2 * Wo), best(W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, h = r % H;
      const int64_t i = h / 2;
      const int32_t dh = static_cast<int32_t>(2 * (h % 2));
      const int64_t wp = i < Ho ? 2 * Wo : 0;  // columns some window reaches
      const auto* q0 = qp + (b * 2 * H + h) * W;
      const auto* q1 = q0 + H * W;
      const auto* a0 = ap + r * W;
      const auto* b0 = argp + r * W;
      for (int64_t w = 0; w < W; ++w) {
        gmean[w] = N::load(q0[w]) * inv_c;
        gmax[w] = N::load(q1[w]);
        scale[w] = rounded<N>(acc_t(1) + N::load(a0[w]));
        best[w] = b0[w];
      }
      for (int64_t c = 0; c < C; ++c) {
        auto* dst = dp + ((b * C + c) * H + h) * W;
        const int32_t cc = static_cast<int32_t>(c);
        if (wp > 0)
          upsample<N>(gp + ((b * C + c) * Ho + i) * Wo, pp + ((b * C + c) * Ho + i) * Wo, Wo,
                      gup.data(), kup.data());
        for (int64_t w = 0; w < wp; ++w) {
          const int32_t want = dh + static_cast<int32_t>(w & 1);
          const acc_t v = gmean[w] + (cc == best[w] ? gmax[w] : acc_t(0)) +
                          (kup[w] == want ? gup[w] * scale[w] : acc_t(0));
          dst[w] = N::store(v);
        }
        for (int64_t w = wp; w < W; ++w) dst[w] = N::store(gmean[w] + (cc == best[w] ? gmax[w] : acc_t(0)));
      }
    }
  });
}

at::Tensor feature_grad(const at::Tensor& g, const at::Tensor& f, const at::Tensor& a,
                        const at::Tensor& arg, const at::Tensor& pos, const at::Tensor& gq) {
  check_features(f);
  const int64_t B = f.size(0), C = f.size(1), H = f.size(2), W = f.size(3);
  check_map(g, "g", {B, C, H / 2, W / 2}, f.scalar_type());
  check_map(pos, "pos", {B, C, H / 2, W / 2}, at::kByte);
  check_map(a, "a", {B, 1, H, W}, f.scalar_type());
  check_map(arg, "arg", {B, H, W}, at::kShort);
  check_map(gq, "gq", {B, 2, H, W}, f.scalar_type());
  auto grad = at::empty({B, C, H, W}, f.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, f.scalar_type(), "drivefx_sam_feature_grad",
                                  [&] { feature_grad_kernel<Num<scalar_t>>(g, a, arg, pos, gq, grad); });
  return grad;
}

}  // namespace

TORCH_LIBRARY(drivefx_sam, m) {
  m.def("mean_max(Tensor f) -> (Tensor, Tensor)", &mean_max);
  m.def("attend_pool(Tensor f, Tensor a) -> (Tensor, Tensor)", &attend_pool);
  m.def("attention_grad(Tensor g, Tensor f, Tensor a, Tensor pos) -> Tensor", &attention_grad);
  m.def("feature_grad(Tensor g, Tensor f, Tensor a, Tensor arg, Tensor pos, Tensor gq) -> Tensor",
        &feature_grad);
}
