// Fused multi-head attention for XLA:CPU (str2_jax.model.cpu_attention): forward and backward as
// XLA FFI custom calls, parallel over (batch, kv head) on XLA's intra-op thread pool.
//
// Shapes (row-major, float32): q, o, do [B, T, H, D]; k, v [B, S, KH, D] with H = KH x G (grouped
// query heads: head h reads kv head h / G, as jax.nn.dot_product_attention); lse [B, H, T].
// Causal means key j is seen by query i when j <= i (contiguous positions from 0, T == S).
//
// Why: XLA:CPU's attention materialises the [B, H, T, S] logits, then reads and writes them in
// several passes (max, exp, sum, the weighted sum and, backward, four more); at 873 tokens and head
// dims of 16-32 that memory traffic, not the matmul FLOPs, sets its speed. Here a block of R query
// rows keeps its logits in a [R, S] buffer that stays in L1/L2, and the backward recomputes them
// from the saved log-sum-exp (FlashAttention-2's recomputation), so nothing of size T x S leaves
// the cache.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t R = 8;  // query rows per block: each loaded key row serves R of them

// exp(x) for x <= 0 to about 2 ulp (Cody-Waite reduction, degree-6 polynomial): branch-free so
// the compiler vectorises the loops that call it; libm's expf does not vectorise without
// -ffast-math, whose finite-math assumption this file avoids.
inline float exp_nonpositive(float x) {
  x = std::max(x, -87.0f);  // below, exp underflows to denormals; the weight is ~0 either way
  const float n = std::nearbyint(x * 1.44269504088896341f);
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits;
  const int32_t e = static_cast<int32_t>(n) + 127;
  bits = e << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

struct Dims {
  int64_t B, T, S, H, KH, D, G;
};

// Runs fn(task) for task in [0, n) on the caller and the pool. The caller waits for the tasks, not
// for the helpers: a helper that starts after the work is gone returns without touching it, so a
// busy pool delays nothing and cannot deadlock.
template <typename Fn>
void parallel_for(ffi::ThreadPool& pool, int64_t n, const Fn& fn) {
  struct State {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto state = std::make_shared<State>();
  auto work = [state, n, &fn] {
    for (int64_t t; (t = state->next.fetch_add(1)) < n;) {
      fn(t);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), n) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work(); });  // a copy each
  work();
  while (state->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

// head h's rows of x [B, T, H, D] at batch b -> out [T, D]
void gather(const float* x, int64_t b, int64_t h, int64_t T, int64_t H, int64_t D, float* out) {
  for (int64_t t = 0; t < T; ++t) std::memcpy(out + t * D, x + ((b * T + t) * H + h) * D, D * 4);
}

void scatter(const float* in, int64_t b, int64_t h, int64_t T, int64_t H, int64_t D, float* x) {
  for (int64_t t = 0; t < T; ++t) std::memcpy(x + ((b * T + t) * H + h) * D, in + t * D, D * 4);
}

void transpose(const float* x, int64_t T, int64_t D, float* xt) {  // [T, D] -> [D, T]
  for (int64_t t = 0; t < T; ++t)
    for (int64_t d = 0; d < D; ++d) xt[d * T + t] = x[t * D + d];
}

// 8 floats in one vector register (GCC / Clang vector extension; AVX2 here, SSE pairs without it);
// aligned(4): loads and stores at any float offset
typedef float v8 __attribute__((vector_size(32), aligned(4)));

// s[r, j] = scale q[i0 + r] . k[j] for r < rows, j < limit (kt: [D, S]). A tile of R rows x 8 keys
// accumulates in R registers over d, so each loaded key vector serves all R rows
void logits(const float* q, const float* kt, int64_t i0, int64_t rows, int64_t limit, int64_t S,
            int64_t D, float scale, float* s) {
  std::vector<float> qs(R * D, 0.0f);  // the block's rows, scaled; zero past the last row
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t d = 0; d < D; ++d) qs[r * D + d] = q[(i0 + r) * D + d] * scale;
  int64_t j0 = 0;
  for (; j0 + 8 <= limit; j0 += 8) {
    v8 acc[R] = {};
    for (int64_t d = 0; d < D; ++d) {
      const v8 kv = *reinterpret_cast<const v8*>(kt + d * S + j0);
      for (int64_t r = 0; r < R; ++r) acc[r] += qs[r * D + d] * kv;
    }
    for (int64_t r = 0; r < rows; ++r) *reinterpret_cast<v8*>(s + r * S + j0) = acc[r];
  }
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t j = j0; j < limit; ++j) {
      float acc = 0.0f;
      for (int64_t d = 0; d < D; ++d) acc += qs[r * D + d] * kt[d * S + j];
      s[r * S + j] = acc;
    }
}

inline int64_t row_limit(bool causal, int64_t i, int64_t S) { return causal ? i + 1 : S; }

ffi::Error Forward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                   ffi::Buffer<ffi::F32> v, ffi::ResultBuffer<ffi::F32> o,
                   ffi::ResultBuffer<ffi::F32> lse, bool causal, float scale) {
  auto qd = q.dimensions(), kd = k.dimensions();
  Dims n{qd[0], qd[1], kd[1], qd[2], kd[2], qd[3], qd[2] / kd[2]};
  if (causal && n.T != n.S) return ffi::Error::InvalidArgument("causal attention needs T == S");
  const float *Q = q.typed_data(), *K = k.typed_data(), *V = v.typed_data();
  float *O = o->typed_data(), *L = lse->typed_data();
  parallel_for(pool, n.B * n.KH, [&](int64_t task) {
    const int64_t b = task / n.KH, g = task % n.KH;
    std::vector<float> kt(n.D * n.S), vb(n.S * n.D), k_rows(n.S * n.D), qh(n.T * n.D),
        oh(n.T * n.D), s(R * n.S);
    gather(K, b, g, n.S, n.KH, n.D, k_rows.data());
    transpose(k_rows.data(), n.S, n.D, kt.data());
    gather(V, b, g, n.S, n.KH, n.D, vb.data());
    for (int64_t h = g * n.G; h < (g + 1) * n.G; ++h) {
      gather(Q, b, h, n.T, n.H, n.D, qh.data());
      for (int64_t i0 = 0; i0 < n.T; i0 += R) {
        const int64_t rows = std::min(R, n.T - i0);
        const int64_t limit = row_limit(causal, i0 + rows - 1, n.S);
        logits(qh.data(), kt.data(), i0, rows, limit, n.S, n.D, scale, s.data());
        float inv[R];
        for (int64_t r = 0; r < rows; ++r) {
          float* sr = s.data() + r * n.S;
          const int64_t lim = row_limit(causal, i0 + r, n.S);
          float m = sr[0];
          for (int64_t j = 1; j < lim; ++j) m = std::max(m, sr[j]);
          float sum = 0.0f;
          for (int64_t j = 0; j < lim; ++j) sum += (sr[j] = exp_nonpositive(sr[j] - m));
          std::fill(sr + lim, sr + limit, 0.0f);  // the masked keys of this block's earlier rows
          inv[r] = 1.0f / sum;
          L[(b * n.H + h) * n.T + i0 + r] = m + std::log(sum);
        }
        float* ob = oh.data() + i0 * n.D;
        std::fill(ob, ob + rows * n.D, 0.0f);
        for (int64_t j = 0; j < limit; ++j) {
          const float* vj = vb.data() + j * n.D;
          for (int64_t r = 0; r < rows; ++r) {
            const float p = s[r * n.S + j];
            float* orow = ob + r * n.D;
            for (int64_t d = 0; d < n.D; ++d) orow[d] += p * vj[d];
          }
        }
        for (int64_t r = 0; r < rows; ++r)
          for (int64_t d = 0; d < n.D; ++d) ob[r * n.D + d] *= inv[r];
      }
      scatter(oh.data(), b, h, n.T, n.H, n.D, O);
    }
  });
  return ffi::Error::Success();
}

// FlashAttention-2's backward, R query rows at a time: P = exp(scale q k^T - lse) recomputed,
// dV += P^T dO, dP = dO V^T, dS = P (dP - rowsum(dO o)), dQ = scale dS K, dK += scale dS^T Q.
ffi::Error Backward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> k,
                    ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> o, ffi::Buffer<ffi::F32> lse,
                    ffi::Buffer<ffi::F32> dout, ffi::ResultBuffer<ffi::F32> dq,
                    ffi::ResultBuffer<ffi::F32> dk, ffi::ResultBuffer<ffi::F32> dv, bool causal,
                    float scale) {
  auto qd = q.dimensions(), kd = k.dimensions();
  Dims n{qd[0], qd[1], kd[1], qd[2], kd[2], qd[3], qd[2] / kd[2]};
  if (causal && n.T != n.S) return ffi::Error::InvalidArgument("causal attention needs T == S");
  const float *Q = q.typed_data(), *K = k.typed_data(), *V = v.typed_data(), *O = o.typed_data(),
              *L = lse.typed_data(), *dO = dout.typed_data();
  float *dQ = dq->typed_data(), *dK = dk->typed_data(), *dV = dv->typed_data();
  parallel_for(pool, n.B * n.KH, [&](int64_t task) {
    const int64_t b = task / n.KH, g = task % n.KH, T = n.T, S = n.S, D = n.D;
    std::vector<float> kb(S * D), kt(D * S), vt(D * S), vb(S * D), dkb(S * D), dvb(S * D),
        dkt(D * S, 0.0f), dvt(D * S, 0.0f), qh(T * D), oh(T * D), doh(T * D), dqh(T * D),
        p(R * S), ds(R * S);
    gather(K, b, g, S, n.KH, D, kb.data());
    transpose(kb.data(), S, D, kt.data());
    gather(V, b, g, S, n.KH, D, vb.data());
    transpose(vb.data(), S, D, vt.data());
    for (int64_t h = g * n.G; h < (g + 1) * n.G; ++h) {
      gather(Q, b, h, T, n.H, D, qh.data());
      gather(O, b, h, T, n.H, D, oh.data());
      gather(dO, b, h, T, n.H, D, doh.data());
      const float* lse_h = L + (b * n.H + h) * T;
      for (int64_t i0 = 0; i0 < T; i0 += R) {
        const int64_t rows = std::min(R, T - i0);
        const int64_t limit = row_limit(causal, i0 + rows - 1, S);
        logits(qh.data(), kt.data(), i0, rows, limit, S, D, scale, p.data());
        logits(doh.data(), vt.data(), i0, rows, limit, S, D, 1.0f, ds.data());  // dP
        for (int64_t r = 0; r < rows; ++r) {
          const float* dor = doh.data() + (i0 + r) * D;
          const float* orow = oh.data() + (i0 + r) * D;
          float delta = 0.0f;
          for (int64_t d = 0; d < D; ++d) delta += dor[d] * orow[d];
          const int64_t lim = row_limit(causal, i0 + r, S);
          const float m = lse_h[i0 + r];
          float* pr = p.data() + r * S;
          float* dsr = ds.data() + r * S;
          for (int64_t j = 0; j < lim; ++j) {
            pr[j] = exp_nonpositive(pr[j] - m);
            dsr[j] = pr[j] * (dsr[j] - delta) * scale;
          }
          std::fill(pr + lim, pr + limit, 0.0f);
          std::fill(dsr + lim, dsr + limit, 0.0f);
        }
        // dQ[r, d] = sum_j dS[r, j] K[j, d]: a dot over the keys (contiguous in kt); dK and dV
        // accumulate transposed, [D, S], so every update runs along the keys too: long unit-stride
        // loops instead of ones of D (8 to 32) floats
        for (int64_t r = 0; r < rows; ++r) {
          const float* dsr = ds.data() + r * S;
          for (int64_t d = 0; d < D; ++d) {
            const float* kd = kt.data() + d * S;
            float acc = 0.0f;
            for (int64_t j = 0; j < limit; ++j) acc += dsr[j] * kd[j];
            dqh[(i0 + r) * D + d] = acc;
          }
        }
        for (int64_t d = 0; d < D; ++d) {
          float* __restrict dkd = dkt.data() + d * S;
          float* __restrict dvd = dvt.data() + d * S;
          for (int64_t r = 0; r < rows; ++r) {
            const float a = qh[(i0 + r) * D + d], c = doh[(i0 + r) * D + d];
            const float* __restrict dsr = ds.data() + r * S;
            const float* __restrict pr = p.data() + r * S;
            for (int64_t j = 0; j < limit; ++j) {
              dkd[j] += a * dsr[j];
              dvd[j] += c * pr[j];
            }
          }
        }
      }
      scatter(dqh.data(), b, h, T, n.H, D, dQ);
    }
    transpose(dkt.data(), D, S, dkb.data());  // [D, S] -> [S, D]
    transpose(dvt.data(), D, S, dvb.data());
    scatter(dkb.data(), b, g, S, n.KH, D, dK);
    scatter(dvb.data(), b, g, S, n.KH, D, dV);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(Str2AttentionForward, Forward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("causal")
                                  .Attr<float>("scale"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(Str2AttentionBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<bool>("causal")
                                  .Attr<float>("scale"));
