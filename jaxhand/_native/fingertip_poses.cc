// Fingertip poses of the 24-DoF hand, float32, as an XLA FFI custom call on CPU.
//
// The same closed form as jaxhand/_fk.py (_chain_closed_form and _in_wrist_frame), with
// the sine/cosine of jaxhand/_trig.py, written on GCC/Clang vector types so that the
// compiler keeps one hand per lane of a SIMD register (16 with AVX-512, 8 below). XLA's CPU code generator emits the
// (N, 5, 4, 4) output as a scalar interleaving loop and stops at 5-9 million poses/s
// here; this kernel writes each hand's 80 floats contiguously and splits the batch over
// XLA's intra-op thread pool (docs/benchmarks.md).
//
// Built when jaxhand is installed (setup.py runs jaxhand/_native/build.py; checked with
// GCC 12 and Clang 14). The file compiles in two roles:
// - with JAXHAND_VARIANT=<name>, the block kernel alone, once per instruction set
//   (on x86-64: generic SSE2, avx2 with FMA, avx512f), exported as
//   jaxhand_poses_range_<name>;
// - without it, the XLA FFI handler, which picks the widest variant this CPU runs
//   (__builtin_cpu_supports, once) instead of a -march=native build for the build machine.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>

#if defined(__SSE__)
#include <immintrin.h>
#endif

namespace {

constexpr int kB = 16;          // hands per block of the dispatcher (a multiple of every variant's kL)
constexpr int kJ = 24;          // joint angles per hand
constexpr int kOut = 80;        // 5 fingers x 4 x 4 floats per hand
constexpr int64_t kChunkBlocks = 64;  // blocks per task handed to a thread
constexpr int64_t kStreamHands = 16384;  // 5 MB of output and more: non-temporal stores

}  // namespace

// Shared by every variant (the same layout in each object file).
struct JaxhandGeometry {
  float thumb[3];
  float fingers[4][4];
  float bases[5][3][4];  // top 3 rows of each wrist-to-base transform
  bool left;
};

#define JAXHAND_CAT2(a, b) a##b
#define JAXHAND_CAT(a, b) JAXHAND_CAT2(a, b)

#if defined(JAXHAND_VARIANT)

namespace {

using Geometry = JaxhandGeometry;
// hands per block in this variant: one register of float32 lanes (16 with AVX-512; 8
// below it, where a 16-lane vector is two registers and the 48 live angle vectors spill)
#if defined(__AVX512F__)
constexpr int kL = 16;
#else
constexpr int kL = 8;
#endif
static_assert(kB % kL == 0, "the dispatcher's chunks hold whole blocks");
typedef float V __attribute__((vector_size(kL * sizeof(float))));
typedef int32_t VI __attribute__((vector_size(kL * sizeof(int32_t))));
typedef uint32_t VU __attribute__((vector_size(kL * sizeof(uint32_t))));

// sin and cos of kL angles: one Cody-Waite reduction by pi/2, minimax polynomials on
// [-pi/4, pi/4]; the constants of jaxhand/_trig.py.
inline void sincos_lanes(V x, V& sn, V& cn) {
  const V t = x * 0.636619772367581343f + 0.5f;
  VI ki = __builtin_convertvector(t, VI);        // truncates towards zero ...
  ki += (t < __builtin_convertvector(ki, V));    // ... so step down where t < 0 (true is -1)
  const V k = __builtin_convertvector(ki, V);
  const V r = ((x - k * 1.5703125f) - k * 4.837512969970703125e-4f) - k * 7.54978995489188216e-8f;
  const V r2 = r * r;
  const V s = r + r * r2 * (-1.6666654611e-1f + r2 * (8.3321608736e-3f + r2 * -1.9515295891e-4f));
  const V c = 1.0f - 0.5f * r2 +
              r2 * r2 * (4.166664568298827e-2f + r2 * (-1.388731625493765e-3f + r2 * 2.443315711809948e-5f));
  // selects and sign flips as bit operations on the lanes: below AVX-512, GCC lowers a
  // 16-lane vector ``?:`` to a scalar test per lane (5x slower on an AVX2 Zen)
  const VI swap = -(ki & 1);  // all ones where the quadrant is odd
  const VI si = (VI)s, ci = (VI)c;
  const VI a = (ci & swap) | (si & ~swap);
  const VI b = (si & swap) | (ci & ~swap);
  const VU k2 = (VU)ki;  // unsigned: shifting a negative k left is well defined
  sn = (V)(a ^ (VI)((k2 << 30) & 0x80000000u));        // bit 1 of k: the sine changes sign
  cn = (V)(b ^ (VI)(((k2 + 1u) << 30) & 0x80000000u));  // bit 1 of k + 1: the cosine does
}

// Store one hand's pose for one finger (16 floats). With ``stream``, non-temporal: the
// 32 MB of a 1e5 batch would otherwise be read into the cache before being overwritten,
// doubling the memory traffic (small batches stay in the cache for the next op instead).
inline void store16(float* __restrict out, const float* __restrict src, bool stream) {
#if defined(__AVX512F__)
  if (stream) {
    _mm512_stream_ps(out, _mm512_load_ps(src));
    return;
  }
#elif defined(__AVX__)
  if (stream) {
    _mm256_stream_ps(out, _mm256_load_ps(src));
    _mm256_stream_ps(out + 8, _mm256_load_ps(src + 8));
    return;
  }
#endif
  std::memcpy(out, src, 16 * sizeof(float));
}

// In-register transpose of a 16 x 16 tile (rows: pose entries, lanes: hands -> rows:
// hands, lanes: entries). Each stage swaps one bit of the row index with the same bit of
// the lane index, pairing rows i and i + h.
#if defined(__GNUC__) && !defined(__clang__) && defined(__AVX512F__)
#define JAXHAND_REGISTER_TRANSPOSE 1
inline void transpose16(V (&r)[16]) {
  for (int h = 8; h >= 1; h /= 2) {
    VI lo, hi;
    for (int l = 0; l < 16; ++l) {
      lo[l] = (l & h) ? 16 + l - h : l;
      hi[l] = (l & h) ? 16 + l : l + h;
    }
    for (int i = 0; i < 16; ++i) {
      if (i & h) continue;
      const V a = r[i], b = r[i + h];
      r[i] = __builtin_shuffle(a, b, lo);
      r[i + h] = __builtin_shuffle(a, b, hi);
    }
  }
}
#endif  // else through memory (poses_block): clang's shuffles need constant masks, and
        // below AVX-512 GCC turns two-source shuffles into scalar code

// kL hands: q (kL x 24, row-major) -> out (kL x 80, row-major).
void poses_block(const float* __restrict q, float* __restrict out, const Geometry& g, bool stream) {
  alignas(64) float cols[kJ][kL];
  for (int i = 0; i < kL; ++i)
    for (int j = 0; j < kJ; ++j) cols[j][i] = q[i * kJ + j];
  V s[kJ], c[kJ];
  {
    V a[kJ];
    for (int j = 0; j < kJ; ++j) std::memcpy(&a[j], cols[j], sizeof(V));
    // effective angles: the planar links turn by the running sums of their flexions
    a[2] += a[1];
    a[3] += a[2];
    for (int k = 0; k < 4; ++k) {
      const int o = 4 + 5 * k;
      a[o + 3] += a[o + 2];
      a[o + 4] += a[o + 3];
    }
    for (int j = 0; j < kJ; ++j) sincos_lanes(a[j], s[j], c[j]);
  }
  const V zero = V{} + 0.0f;
  for (int f = 0; f < 5; ++f) {
    V R[3][3], p[3];
    if (f == 0) {
      // thumb: Rz(t1) Rx(pi/2) [Rz(phi), (px, py, 0)]
      const float* L = g.thumb;
      const V c1 = c[0], s1 = s[0], cp = c[3], sp = s[3];
      const V px = L[0] * c[1] + L[1] * c[2] + L[2] * cp;
      const V py = L[0] * s[1] + L[1] * s[2] + L[2] * sp;
      R[0][0] = c1 * cp; R[0][1] = -c1 * sp; R[0][2] = s1;
      R[1][0] = s1 * cp; R[1][1] = -s1 * sp; R[1][2] = -c1;
      R[2][0] = sp;      R[2][1] = cp;       R[2][2] = zero;
      p[0] = c1 * px; p[1] = s1 * px; p[2] = py;
    } else {
      // Rz(t1) Tx(L4) Ry(-t2) [Rz(phi), (px, py, 0)]
      const int o = 4 + 5 * (f - 1);
      const float* L = g.fingers[f - 1];
      const V c1 = c[o], s1 = s[o], c2 = c[o + 1], s2 = s[o + 1], c5 = c[o + 4], s5 = s[o + 4];
      const V px = L[1] * c[o + 2] + L[2] * c[o + 3] + L[3] * c5;
      const V py = L[1] * s[o + 2] + L[2] * s[o + 3] + L[3] * s5;
      const V M[3][3] = {{c2 * c5, -c2 * s5, -s2}, {s5, c5, zero}, {s2 * c5, -s2 * s5, c2}};
      const V pm0 = L[0] + c2 * px, pm1 = py, pm2 = s2 * px;
      for (int j = 0; j < 3; ++j) {
        R[0][j] = c1 * M[0][j] - s1 * M[1][j];
        R[1][j] = s1 * M[0][j] + c1 * M[1][j];
        R[2][j] = M[2][j];
      }
      p[0] = c1 * pm0 - s1 * pm1; p[1] = s1 * pm0 + c1 * pm1; p[2] = pm2;
    }
    if (g.left) {  // S R S and S p, S = diag(1, 1, -1)
      R[0][2] = -R[0][2]; R[1][2] = -R[1][2]; R[2][0] = -R[2][0]; R[2][1] = -R[2][1];
      p[2] = -p[2];
    }
    const float(*B)[4] = g.bases[f];
    V E[16];  // the 4 x 4 pose, row-major, each entry over the block's kL hands
    for (int r = 0; r < 3; ++r) {
      for (int j = 0; j < 3; ++j) E[r * 4 + j] = B[r][0] * R[0][j] + B[r][1] * R[1][j] + B[r][2] * R[2][j];
      E[r * 4 + 3] = B[r][3] + B[r][0] * p[0] + B[r][1] * p[1] + B[r][2] * p[2];
    }
    E[12] = zero; E[13] = zero; E[14] = zero; E[15] = zero + 1.0f;
#if defined(JAXHAND_REGISTER_TRANSPOSE)
    transpose16(E);  // E[i]: hand i's pose
    for (int i = 0; i < kL; ++i) store16(out + i * kOut + f * 16, reinterpret_cast<const float*>(&E[i]), stream);
#else
    alignas(64) float t[kL][16];  // t[i]: hand i's pose
    for (int e = 0; e < 16; ++e)
      for (int i = 0; i < kL; ++i) t[i][e] = E[e][i];
    for (int i = 0; i < kL; ++i) store16(out + i * kOut + f * 16, t[i], stream);
#endif
  }
}

void poses_range(const float* q, float* out, int64_t begin, int64_t end, const Geometry& g, bool stream) {
  int64_t i = begin;
  for (; i + kL <= end; i += kL) poses_block(q + i * kJ, out + i * kOut, g, stream);
  if (i < end) {
    alignas(64) float qb[kL * kJ] = {0.0f};
    alignas(64) float ob[kL * kOut];
    const int64_t m = end - i;
    std::memcpy(qb, q + i * kJ, sizeof(float) * m * kJ);
    poses_block(qb, ob, g, false);
    std::memcpy(out + i * kOut, ob, sizeof(float) * m * kOut);
  }
}

}  // namespace

extern "C" void JAXHAND_CAT(jaxhand_poses_range_, JAXHAND_VARIANT)(const float* q, float* out, int64_t begin,
                                                                   int64_t end, const JaxhandGeometry* g,
                                                                   int stream) {
  poses_range(q, out, begin, end, *g, stream != 0);
}

#else  // the FFI handler and the dispatch

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

using RangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);

extern "C" {
void jaxhand_poses_range_generic(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);
#if defined(JAXHAND_X86_VARIANTS)
void jaxhand_poses_range_avx2(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);
void jaxhand_poses_range_avx512f(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);
#endif
}

namespace {

struct Variant {
  RangeFn range;
  const char* name;
};

Variant pick_variant() {
#if defined(JAXHAND_X86_VARIANTS)
  __builtin_cpu_init();
  // __builtin_cpu_supports also asks whether the OS saves the wide registers
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
    return {jaxhand_poses_range_avx512f, "avx512f"};
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return {jaxhand_poses_range_avx2, "avx2"};
#endif
  return {jaxhand_poses_range_generic, "generic"};
}

const Variant& variant() {
  static const Variant chosen = pick_variant();
  return chosen;
}

inline void store_fence() {
#if defined(__SSE__)
  _mm_sfence();  // non-temporal stores are weakly ordered: publish them before "done"
#endif
}

using Geometry = JaxhandGeometry;


// Shared by the calling thread and the pool tasks. Chunks are claimed from a counter, so
// the caller never waits for a task that has not started (the pool may be busy, or be
// the caller's own thread); a late task finds nothing left and returns. Held by
// shared_ptr because such a task may run after this call has returned.
struct Work {
  const float* q;
  float* out;
  int64_t n, chunks;
  bool stream;
  Geometry g;
  std::atomic<int64_t> next{0}, done{0};
};

void run_chunks(Work& w) {
  const int64_t per = kChunkBlocks * kB;
  for (int64_t k; (k = w.next.fetch_add(1, std::memory_order_relaxed)) < w.chunks;) {
    variant().range(w.q, w.out, k * per, std::min(w.n, (k + 1) * per), &w.g, w.stream ? 1 : 0);
    store_fence();
    w.done.fetch_add(1, std::memory_order_release);
  }
}

ffi::Error FingertipPosesF32(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> thumb, ffi::Buffer<ffi::F32> fingers,
                             ffi::Buffer<ffi::F32> bases, ffi::Buffer<ffi::F32> q, int32_t left,
                             ffi::ResultBuffer<ffi::F32> out) {
  if (thumb.element_count() != 3 || fingers.element_count() != 16 || bases.element_count() != 80)
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: geometry must be (3,), (4, 4), (5, 4, 4)");
  const auto qd = q.dimensions();
  if (qd.size() < 1 || qd.back() != kJ)
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: q must have shape (..., 24)");
  const int64_t n = q.element_count() / kJ;
  if (out->element_count() != n * kOut)
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: output must have shape (..., 5, 4, 4)");

  auto w = std::make_shared<Work>();
  w->q = q.typed_data();
  w->out = out->typed_data();
  w->n = n;
  // stream outputs too large to stay in the cache, where the stores can be aligned
  w->stream = n >= kStreamHands && reinterpret_cast<uintptr_t>(w->out) % 64 == 0;
  w->chunks = (n + kChunkBlocks * kB - 1) / (kChunkBlocks * kB);
  std::memcpy(w->g.thumb, thumb.typed_data(), sizeof(w->g.thumb));
  std::memcpy(w->g.fingers, fingers.typed_data(), sizeof(w->g.fingers));
  const float* b = bases.typed_data();
  for (int f = 0; f < 5; ++f)
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 4; ++k) w->g.bases[f][r][k] = b[f * 16 + r * 4 + k];
  w->g.left = left != 0;

  const int64_t helpers = std::min<int64_t>(pool.num_threads(), w->chunks) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([w] { run_chunks(*w); });
  run_chunks(*w);
  while (w->done.load(std::memory_order_acquire) < w->chunks) std::this_thread::yield();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandFingertipPosesF32, FingertipPosesF32,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int32_t>("left")
                                  .Ret<ffi::Buffer<ffi::F32>>());

// Which variant this CPU runs ("avx512f", "avx2" or "generic"), for jaxhand info.
extern "C" const char* JaxhandFingertipPosesVariant() { return variant().name; }

// n hands on the calling thread, with the variant this CPU runs, for callers outside XLA
// (jaxhand.RealTimeHand: one hand per call, where a custom call's dispatch costs more
// than the hand). Every angle is checked first: the index of the first that is NaN or
// beyond `limit` (degrees passed as radians) is returned and nothing is computed; -1
// when all are fine. A negative `limit` checks nothing (jaxhand.value_checks(False)).
extern "C" int64_t JaxhandPosesChecked(const float* q, float* out, int64_t n, const JaxhandGeometry* g, float limit) {
  if (limit >= 0.0f)
    for (int64_t i = 0; i < n * kJ; ++i)
      if (!(std::fabs(q[i]) <= limit)) return i;
  variant().range(q, out, 0, n, g, 0);
  return -1;
}

#endif  // JAXHAND_VARIANT
