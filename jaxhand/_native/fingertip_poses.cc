// Fingertip poses of the 24-DoF hand, its closed-form IK, solve_ik's seed for positions
// and block-Jacobi LM steps, and solve_keypoints whole (solve_keypoints.inc), float32, as
// XLA FFI custom calls on CPU; solve_ik's seeds and LM also in float64 (JAXHAND_F64 below).
//
// Poses: the same closed form as jaxhand/_fk.py (_chain_closed_form and _in_wrist_frame), with
// the sine/cosine of jaxhand/_trig.py, written on GCC/Clang vector types so that the
// compiler keeps one hand per lane of a SIMD register (16 with AVX-512, 8 with AVX, 4
// below). XLA's CPU code generator emits the
// (N, 5, 4, 4) output as a scalar interleaving loop and stops at 5-9 million poses/s
// here; this kernel writes each hand's 80 floats contiguously and splits the batch over
// XLA's intra-op thread pool (docs/benchmarks.md). The IK, the seed and the LM are
// jaxhand/_ik_analytic.py, _ik_seed.py and _lm.py on _ik_problems.py, and the keypoint
// solver _ik_points.py, operation for operation on the same lanes.
//
// Built when jaxhand is installed (setup.py runs jaxhand/_native/build.py; the poses
// checked with GCC 12 and Clang 14, the IK, seed, LM and keypoints, the AVX2 register
// transposes and the AVX2 floor and blends of sincos_lanes and vsel, with GCC 12). The
// file compiles in
// two roles:
// - with JAXHAND_VARIANT=<name>, the block kernels alone, once per instruction set
//   (on x86-64: generic SSE2, avx2 with FMA, avx512f), exported as
//   jaxhand_{poses,positions,analytic,seed,lm,keypoints}_range_<name>, and with JAXHAND_F64
//   too, the analytic IK, seed and LM on double lanes (without fused multiply-adds: XLA's
//   float64 roundings, nearly), jaxhand_{analytic64,seed64,lm64}_range_<name> (float64
//   solve_ik: the XLA programs they replace took 1-2 s of a first call to compile);
// - without it, the XLA FFI handlers, which pick the widest variant this CPU runs
//   (__builtin_cpu_supports, once; JAXHAND_NATIVE_VARIANT may ask for a narrower one)
//   instead of a -march=native build for the build machine.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <type_traits>

#if defined(__SSE__)
#include <immintrin.h>
#endif
#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace {

constexpr int kB = 16;          // hands per block of the dispatcher (a multiple of every variant's kL)
constexpr int kJ = 24;          // joint angles per hand
constexpr int kFirst[5] = {0, 4, 9, 14, 19};  // each finger's first joint (JOINT_NAMES order)
constexpr int kCount[5] = {4, 5, 5, 5, 5};    // and its joints
constexpr int kOut = 80;        // 5 fingers x 4 x 4 floats per hand
constexpr int kFramesOut = 384;  // 24 joint frames x 4 x 4 floats per hand (forward_kinematics)
constexpr int64_t kChunkBlocks = 64;  // blocks per task handed to a thread
constexpr int64_t kStreamHands = 16384;  // 5 MB of output and more: non-temporal stores

}  // namespace

// Shared by every variant (the same layout in each object file), over the kernels' scalar
// (float; double for solve_ik's float64 LM and seed).
template <class T>
struct JaxhandGeometryT {
  T thumb[3];
  T fingers[4][4];
  T bases[5][3][4];  // top 3 rows of each wrist-to-base transform
  bool left;
};
using JaxhandGeometry = JaxhandGeometryT<float>;

// solve_ik's LM: what the batch shares (jaxhand/_ik_solve.py's theta), as the dispatcher
// prepares it for the variants.
constexpr int kMaxCouplingRows = 64;
template <class T>
struct JaxhandLMSettingsT {
  T lower[24], upper[24];
  T pw2, cw2;                 // the prior's and the coupling rows' weights, squared
  T rw;                       // poses: metres per radian of orientation error
  int32_t steps, rows;        // LM steps; coupling rows in use
  T C[kMaxCouplingRows][24];
  T off[kMaxCouplingRows];
  T CtC[24][24];
  uint8_t touch[kMaxCouplingRows][5];  // row k has a nonzero entry at finger f's joints
};
using JaxhandLMSettings = JaxhandLMSettingsT<float>;

// its closed-form seed's: the bounds, each finger's coupling ratio (_ik_seed._default_ratios)
// and its CMC candidates (0, 0.5, 1 of the range: _SEED_CMC) with their cosines and sines
template <class T>
struct JaxhandSeedSettingsT {
  T lower[24], upper[24];
  T ratios[5];
  T cmc[4][3], cmc_cos[4][3], cmc_sin[4][3];
};
using JaxhandSeedSettings = JaxhandSeedSettingsT<float>;

// solve_keypoints: what the batch shares (jaxhand/_ik_points.py's _solve_jit arguments)
template <class T>
struct JaxhandKeypointSettingsT {
  T lower[24], upper[24];
  T pw2;              // the prior's weight, squared
  T poor_fit_mm;      // a median residual above it: unreachable
  int32_t steps;      // LM steps at most
  int32_t warm;       // start at the given pose and angles instead of the seed
  int32_t restart_at; // the step at which the frames still going restart their damping (-1: none)
};
using JaxhandKeypointSettings = JaxhandKeypointSettingsT<float>;

// solve_markers: a marker set's layout (jaxhand/_ik_points.py's _native_marker_layout packs
// it). Points are padded to kMaxMarkers; a finger carries at most kMaxFingerMarkers.
constexpr int kMaxMarkers = 32;
constexpr int kMaxFingerMarkers = 8;
template <class T>
struct JaxhandMarkerLayoutT {
  int32_t palm[kMaxMarkers];              // 1: the point is fixed in the wrist frame
  int32_t count[5];                       // each finger's points
  int32_t index[5][kMaxFingerMarkers];    // which points
  int32_t frame[5][kMaxFingerMarkers];    // in which of the finger's DH frames
  T palm_model[kMaxMarkers][3];           // a palm point in the wrist frame (a left hand's mirrored)
  T offset[5][kMaxFingerMarkers][3];      // a finger point's offset in its frame (metres)
};
using JaxhandMarkerLayout = JaxhandMarkerLayoutT<float>;
constexpr int kMarkerLayoutInts = kMaxMarkers + 5 + 2 * 5 * kMaxFingerMarkers;
constexpr int kMarkerLayoutFloats = 3 * kMaxMarkers + 3 * 5 * kMaxFingerMarkers;

#define JAXHAND_CAT2(a, b) a##b
#define JAXHAND_CAT(a, b) JAXHAND_CAT2(a, b)

#if defined(JAXHAND_VARIANT)

namespace {

// The lanes' scalar: float, or with JAXHAND_F64 double (that build holds solve_ik's LM and
// seeds alone, for float64 callers: the same code, with the sines, cosines and arctangents
// of the C library, which XLA's float64 sin and cos are, bit for bit)
#if defined(JAXHAND_F64)
using Real = double;
using IntR = int64_t;
using UIntR = uint64_t;
#else
using Real = float;
using IntR = int32_t;
using UIntR = uint32_t;
#endif
// a literal in the lanes' scalar (1e-12_r), rounded once from its decimal
constexpr Real operator""_r(long double x) { return static_cast<Real>(x); }
// _lm._tiny: what keeps a cosine's denominator above zero
constexpr Real kTiny = sizeof(Real) == 8 ? 1e-300_r : 1e-30_r;

using Geometry = JaxhandGeometryT<Real>;
// hands per block in this variant: one register of lanes (float32: 16 with AVX-512, 8 with
// AVX, 4 with SSE2 or NEON; float64 half as many). A vector of two registers spills (the
// 48 live angle vectors) and GCC compiled this file's LM for one in 62 s instead of 12.
#if defined(__AVX512F__)
constexpr int kL = 64 / sizeof(Real);
#elif defined(__AVX__)
constexpr int kL = 32 / sizeof(Real);
#if !defined(JAXHAND_F64)
// AVX without AVX-512: 8-lane registers, where AVX's own intrinsics (floor, blends,
// shuffles for the 8 x 8 transposes) beat what GCC makes of the vector extensions
#define JAXHAND_AVX8 1
#endif
#else
constexpr int kL = 16 / sizeof(Real);
#endif
static_assert(kB % kL == 0, "the dispatcher's chunks hold whole blocks");
typedef Real V __attribute__((vector_size(kL * sizeof(Real))));
typedef IntR VI __attribute__((vector_size(kL * sizeof(IntR))));
typedef UIntR VU __attribute__((vector_size(kL * sizeof(UIntR))));

#if defined(JAXHAND_F64)
// float64: the C library's, lane by lane (jnp.sin and jnp.cos in float64, _trig.sincos)
inline void sincos_lanes(V x, V& sn, V& cn) {
  for (int i = 0; i < kL; ++i) {
    sn[i] = std::sin(x[i]);
    cn[i] = std::cos(x[i]);
  }
}
#else
// sin and cos of kL angles: one Cody-Waite reduction by pi/2, minimax polynomials on
// [-pi/4, pi/4]; the constants of jaxhand/_trig.py.
inline void sincos_lanes(V x, V& sn, V& cn) {
  const V t = x * 0.636619772367581343f + 0.5f;
#if defined(JAXHAND_AVX8)
  // AVX: floor(t) in one rounding (the integer conversion below is then exact), the
  // same k as the truncation and step below
  const V k = (V)_mm256_floor_ps((__m256)t);
  const VI ki = __builtin_convertvector(k, VI);
#else
  VI ki = __builtin_convertvector(t, VI);        // truncates towards zero ...
  ki += (t < __builtin_convertvector(ki, V));    // ... so step down where t < 0 (true is -1)
  const V k = __builtin_convertvector(ki, V);
#endif
  const V r = ((x - k * 1.5703125f) - k * 4.837512969970703125e-4f) - k * 7.54978995489188216e-8f;
  const V r2 = r * r;
  const V s = r + r * r2 * (-1.6666654611e-1f + r2 * (8.3321608736e-3f + r2 * -1.9515295891e-4f));
  const V c = 1.0f - 0.5f * r2 +
              r2 * r2 * (4.166664568298827e-2f + r2 * (-1.388731625493765e-3f + r2 * 2.443315711809948e-5f));
  // selects and sign flips as bit operations on the lanes: below AVX-512, GCC lowers a
  // 16-lane vector ``?:`` to a scalar test per lane (5x slower on an AVX2 Zen)
#if defined(JAXHAND_AVX8)
  // AVX's blend reads the mask's sign bit: bit 0 of k (an odd quadrant) shifted there
  const __m256 odd = (__m256)((VU)ki << 31);
  const VI a = (VI)_mm256_blendv_ps((__m256)s, (__m256)c, odd);
  const VI b = (VI)_mm256_blendv_ps((__m256)c, (__m256)s, odd);
#else
  const VI swap = -(ki & 1);  // all ones where the quadrant is odd
  const VI si = (VI)s, ci = (VI)c;
  const VI a = (ci & swap) | (si & ~swap);
  const VI b = (si & swap) | (ci & ~swap);
#endif
  const VU k2 = (VU)ki;  // unsigned: shifting a negative k left is well defined
  const VU k30 = k2 << 30;  // bit 1 of k at the sign bit
  sn = (V)(a ^ (VI)(k30 & 0x80000000u));  // bit 1 of k: the sine changes sign
  // bit 1 of k + 1 (bit 1 of k, flipped by a carry from bit 0): the cosine does
  cn = (V)(b ^ (VI)((k30 ^ (k2 << 31)) & 0x80000000u));
}
#endif

// Lane helpers for the inverse kinematics, each the jnp operation of jaxhand/_trig.py and
// jaxhand/_ik_analytic.py that it replaces. Selects are bit operations, or AVX blends (see sincos_lanes).
inline V splat(Real x) { return V{} + x; }
// m all ones: a; all zeros: b (every mask here is a comparison's, or their &, |, ~)
inline V vsel(VI m, V a, V b) {
#if defined(JAXHAND_AVX8)
  return (V)_mm256_blendv_ps((__m256)b, (__m256)a, (__m256)m);  // one blend (it reads m's sign bits)
#else
  return (V)(((VI)a & m) | ((VI)b & ~m));
#endif
}
inline V vabs(V x) { return (V)((VI)x & std::numeric_limits<IntR>::max()); }
inline V vneg_where(VI m, V x) { return (V)((VI)x ^ (m & (VI{} + std::numeric_limits<IntR>::min()))); }  // -x where m
// jnp.maximum / jnp.minimum: NaN in either operand gives NaN
inline V vmax(V a, V b) { return vsel(a != a, a, vsel((b > a) | (b != b), b, a)); }
inline V vmin(V a, V b) { return vsel(a != a, a, vsel((b < a) | (b != b), b, a)); }
inline V vclip(V x, Real lo, Real hi) { return vmin(vmax(x, V{} + lo), V{} + hi); }
inline V vclip(V x, V lo, V hi) { return vmin(vmax(x, lo), hi); }

inline V vsqrt(V x) {
#if defined(JAXHAND_F64) && defined(__AVX512F__)
  return (V)_mm512_sqrt_pd((__m512d)x);
#elif defined(JAXHAND_F64) && defined(__AVX__)
  return (V)_mm256_sqrt_pd((__m256d)x);
#elif defined(JAXHAND_F64) && defined(__SSE2__)
  return (V)_mm_sqrt_pd((__m128d)x);
#elif defined(JAXHAND_F64)
  for (int i = 0; i < kL; ++i) x[i] = std::sqrt(x[i]);
  return x;
#elif defined(__AVX512F__)
  return (V)_mm512_sqrt_ps((__m512)x);
#elif defined(__AVX__)
  return (V)_mm256_sqrt_ps((__m256)x);
#elif defined(__SSE2__)
  return (V)_mm_sqrt_ps((__m128)x);
#else
  for (int i = 0; i < kL; ++i) x[i] = std::sqrt(x[i]);
  return x;
#endif
}

// ceil of |x| < 2**31, through the truncating conversion (SSE2 has no rounding)
inline V vceil(V x) {
  VI k = __builtin_convertvector(x, VI);
  k -= (x > __builtin_convertvector(k, V));  // true is -1: step up where x > trunc(x)
  return __builtin_convertvector(k, V);
}

#if defined(JAXHAND_F64)
// float64: the C library's, lane by lane (jnp.arctan2, _trig.atan2; XLA's own differs from
// it by one unit in the last place in about 8 % of arguments)
inline V atan2_lanes(V y, V x) {
  V r;
  for (int i = 0; i < kL; ++i) r[i] = std::atan2(y[i], x[i]);
  return r;
}
#else
// _trig.atan2 (Cephes atanf coefficients, one octant, then the quadrant)
inline V atan2_lanes(V y, V x) {
  const V one = V{} + 1.0f;
  const V ax = vabs(x), ay = vabs(y);
  const V mx = vmax(ax, ay), mn = vmin(ax, ay);
  const V t = mn / vsel(mx > splat(0.0f), mx, one);  // atan2(0, 0) = 0
  const VI big = t > splat(0.41421356237f);
  const V z = vsel(big, (t - 1.0f) / (t + 1.0f), t);
  const V z2 = z * z;
  V r = (((8.05374449538e-2f * z2 + -1.38776856032e-1f) * z2 + 1.99777106478e-1f) * z2 + -3.33329491539e-1f) * z2 * z + z;
  r = vsel(big, r + 0.785398163397448310f, r);
  r = vsel(ay > ax, 1.57079632679489662f - r, r);
  r = vsel(x < splat(0.0f), 3.14159265358979324f - r, r);
  return vneg_where(y < splat(0.0f), r);
}
#endif

// _trig.arccos, for c in [-1, 1]
inline V arccos_lanes(V c) { return atan2_lanes(vsqrt(vmax((1.0_r - c) * (1.0_r + c), V{} + 0.0_r)), c); }

// _trig.wrap_angle: a wrapped to (-pi, pi]
inline V wrap_lanes(V a) {
  const Real pi = 3.14159265358979324_r, two_pi = 6.28318530717958648_r;
  return a - two_pi * vceil((a - pi) / two_pi);
}

#if !defined(JAXHAND_F64)  // the float32 kernels alone
// Store one hand's pose for one finger (16 floats). With ``stream``, non-temporal: the
// 32 MB of a 1e5 batch would otherwise be read into the cache before being overwritten,
// doubling the memory traffic (small batches stay in the cache for the next op instead).
// (AVX without AVX-512 stores from registers instead: store16_halves.)
inline void store16(float* __restrict out, const float* __restrict src, bool stream) {
#if defined(__AVX512F__)
  if (stream) {
    _mm512_stream_ps(out, _mm512_load_ps(src));
    return;
  }
#endif
  std::memcpy(out, src, 16 * sizeof(float));
}

#if defined(JAXHAND_AVX8)
// store16 of a pose held as two registers, its first and last 8 floats (the AVX
// transposes' output); streamed stores need ``out`` 32-byte aligned (XLA's buffers are
// 64: 320 bytes a hand, 64 a finger)
inline void store16_halves(float* __restrict out, __m256 lo, __m256 hi, bool stream) {
  if (stream) {
    _mm256_stream_ps(out, lo);
    _mm256_stream_ps(out + 8, hi);
  } else {
    _mm256_storeu_ps(out, lo);
    _mm256_storeu_ps(out + 8, hi);
  }
}
#endif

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

#if defined(JAXHAND_AVX8)
// In-register transpose of an 8 x 8 tile with AVX's own shuffles (constant masks, so
// both compilers keep them vector code): r[i]'s lane l -> r[l]'s lane i. The poses'
// stores and the angles' loads went through memory a float at a time: 24 shuffles
// instead of 64 scalar stores and loads.
inline void transpose8(__m256 (&r)[8]) {
  __m256 t[8], u[8];
  for (int i = 0; i < 8; i += 2) {  // t[i] = a0 b0 a1 b1 | a4 b4 a5 b5, t[i + 1] = a2 b2 a3 b3 | a6 b6 a7 b7
    t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 8; i += 4) {  // u[i + k] = lane k of rows i..i+3 | lane k + 4 of them
    u[i] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(1, 0, 1, 0));
    u[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], _MM_SHUFFLE(3, 2, 3, 2));
    u[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(1, 0, 1, 0));
    u[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], _MM_SHUFFLE(3, 2, 3, 2));
  }
  for (int k = 0; k < 4; ++k) {
    r[k] = _mm256_permute2f128_ps(u[k], u[k + 4], 0x20);
    r[k + 4] = _mm256_permute2f128_ps(u[k], u[k + 4], 0x31);
  }
}
#endif

#endif  // !JAXHAND_F64

// Effective angles of the planar links (running sums of their flexions), in place.
inline void effective_angles(V (&a)[kJ]) {
  a[2] += a[1];
  a[3] += a[2];
  for (int k = 0; k < 4; ++k) {
    const int o = kFirst[k + 1];
    a[o + 3] += a[o + 2];
    a[o + 4] += a[o + 3];
  }
}

// Finger f's tip pose in the wrist frame, from the sines and cosines of the effective
// angles: E (12 entries, the top three rows of the 4 x 4, row-major), each over kL hands.
__attribute__((always_inline)) inline void finger_pose(int f, const V (&s)[kJ], const V (&c)[kJ], const Geometry& g,
                                                       V (&E)[12]) {
  const V zero = V{} + 0.0_r;
  V R[3][3], p[3];
  if (f == 0) {
    // thumb: Rz(t1) Rx(pi/2) [Rz(phi), (px, py, 0)]
    const Real* L = g.thumb;
    const V c1 = c[0], s1 = s[0], cp = c[3], sp = s[3];
    const V px = L[0] * c[1] + L[1] * c[2] + L[2] * cp;
    const V py = L[0] * s[1] + L[1] * s[2] + L[2] * sp;
    R[0][0] = c1 * cp; R[0][1] = -c1 * sp; R[0][2] = s1;
    R[1][0] = s1 * cp; R[1][1] = -s1 * sp; R[1][2] = -c1;
    R[2][0] = sp;      R[2][1] = cp;       R[2][2] = zero;
    p[0] = c1 * px; p[1] = s1 * px; p[2] = py;
  } else {
    // Rz(t1) Tx(L4) Ry(-t2) [Rz(phi), (px, py, 0)]
    const int o = kFirst[f];
    const Real* L = g.fingers[f - 1];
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
  const Real(*B)[4] = g.bases[f];
  for (int r = 0; r < 3; ++r) {
    for (int j = 0; j < 3; ++j) E[r * 4 + j] = B[r][0] * R[0][j] + B[r][1] * R[1][j] + B[r][2] * R[2][j];
    E[r * 4 + 3] = B[r][3] + B[r][0] * p[0] + B[r][1] * p[1] + B[r][2] * p[2];
  }
}

// kL hands' rows of `width` floats (row-major) -> their first `count` entries as lanes
template <int width, int count = width>
__attribute__((always_inline)) inline void load_lanes(const Real* __restrict rows, V (&out)[count]) {
#if defined(JAXHAND_AVX8)
  if constexpr (count % 8 == 0) {  // whole 8 x 8 tiles: transposed in registers
    for (int j = 0; j < count; j += 8) {
      __m256 r[8];
      for (int i = 0; i < 8; ++i) r[i] = _mm256_loadu_ps(rows + i * width + j);
      transpose8(r);
      for (int k = 0; k < 8; ++k) out[j + k] = (V)r[k];
    }
    return;
  }
#endif
  alignas(64) Real cols[count][kL];
  for (int i = 0; i < kL; ++i)
    for (int j = 0; j < count; ++j) cols[j][i] = rows[i * width + j];
  for (int j = 0; j < count; ++j) std::memcpy(&out[j], cols[j], sizeof(V));
}

// the inverse: lanes -> kL rows of `count` floats
template <int count>
__attribute__((always_inline)) inline void store_lanes(const V (&in)[count], Real* __restrict rows) {
#if defined(JAXHAND_AVX8)
  if constexpr (count % 8 == 0) {  // whole 8 x 8 tiles: transposed in registers
    for (int j = 0; j < count; j += 8) {
      __m256 r[8];
      for (int k = 0; k < 8; ++k) r[k] = (__m256)in[j + k];
      transpose8(r);
      for (int i = 0; i < 8; ++i) _mm256_storeu_ps(rows + i * count + j, r[i]);
    }
    return;
  }
#endif
  alignas(64) Real cols[count][kL];
  for (int j = 0; j < count; ++j) std::memcpy(cols[j], &in[j], sizeof(V));
  for (int i = 0; i < kL; ++i)
    for (int j = 0; j < count; ++j) rows[i * count + j] = cols[j][i];
}

#if !defined(JAXHAND_F64)  // the float32 kernels alone
// kL hands' angles (kL x 24, row-major) -> the sines and cosines of their effective angles.
// `check`: the lanes of `bad` whose hand has an angle that is NaN or beyond `limit`
// (degrees passed as radians) become all ones, from the registers the angles are in.
template <bool check = false>
__attribute__((always_inline)) inline void load_sincos(const float* __restrict q, V (&s)[kJ], V (&c)[kJ],
                                                       VI* bad = nullptr, float limit = 0.0f) {
  V a[kJ];
  load_lanes<kJ>(q, a);
  if constexpr (check)
    for (int j = 0; j < kJ; ++j) *bad |= ~(vabs(a[j]) <= splat(limit));
  effective_angles(a);
  for (int j = 0; j < kJ; ++j) sincos_lanes(a[j], s[j], c[j]);
}

// kL hands: q (kL x 24) -> fingertip positions (kL x 15, row-major): the poses' last
// columns, without the rotations (the compiler drops what finger_pose computes for them).
template <bool check>
void positions_block(const float* __restrict q, float* __restrict out, const Geometry& g, VI* bad, float limit) {
  V s[kJ], c[kJ];
  load_sincos<check>(q, s, c, bad, limit);
#if defined(JAXHAND_AVX8)
  __m256 lo[8], hi[8];  // entries 0-7 and 8-14 (and a pad) of the 15; after the transposes, hand i's
  for (int f = 0; f < 5; ++f) {
    V E[12];
    finger_pose(f, s, c, g, E);
    for (int r = 0; r < 3; ++r) {
      const int e = f * 3 + r;
      (e < 8 ? lo[e] : hi[e - 8]) = (__m256)E[r * 4 + 3];
    }
  }
  hi[7] = _mm256_setzero_ps();
  transpose8(lo);
  transpose8(hi);
  const __m256i seven = _mm256_setr_epi32(-1, -1, -1, -1, -1, -1, -1, 0);  // a hand's last 7 floats
  for (int i = 0; i < 8; ++i) {
    _mm256_storeu_ps(out + i * 15, lo[i]);
    _mm256_maskstore_ps(out + i * 15 + 8, seven, hi[i]);
  }
#else
  alignas(64) float t[kL][15];
  for (int f = 0; f < 5; ++f) {
    V E[12];
    finger_pose(f, s, c, g, E);
    for (int r = 0; r < 3; ++r)
      for (int i = 0; i < kL; ++i) t[i][f * 3 + r] = E[r * 4 + 3][i];
  }
  std::memcpy(out, t, sizeof(t));
#endif
}

// block(rows, out, tail) over hands [begin, end) of `inputs` (each n x 24 angles) into out
// (n x width floats, width <= max_width): whole blocks of kL in place, the last partial one
// through zero-filled copies of its rows (zeros: angles that pass the checks; tail true: a
// buffer on the stack, not streamed) and back. The ranges of the kernels that read
// postures and write rows of floats share it.
template <int n_in, int max_width, class Block>
__attribute__((always_inline)) inline void rows_by_blocks(const float* const (&inputs)[n_in], float* out, int width,
                                                          int64_t begin, int64_t end, Block block) {
  const float* rows[n_in];
  int64_t i = begin;
  for (; i + kL <= end; i += kL) {
    for (int k = 0; k < n_in; ++k) rows[k] = inputs[k] + i * kJ;
    block(rows, out + i * width, false);
  }
  if (i < end) {
    alignas(64) float qb[n_in][kL * kJ] = {};
    alignas(64) float ob[kL * max_width];
    const int64_t m = end - i;
    for (int k = 0; k < n_in; ++k) {
      std::memcpy(qb[k], inputs[k] + i * kJ, sizeof(float) * m * kJ);
      rows[k] = qb[k];
    }
    block(rows, ob, true);
    std::memcpy(out + i * width, ob, sizeof(float) * m * width);
  }
}

// 1 in *bad where a lane of the blocks' marks is set (load_sincos)
inline void report(const VI& marks, int32_t* bad) {
  for (int i = 0; i < kL; ++i)
    if (marks[i]) *bad = 1;
}

template <bool check>
void positions_range(const float* q, float* out, int64_t begin, int64_t end, const Geometry& g, float limit,
                     int32_t* bad) {
  VI marks = VI{};
  rows_by_blocks<1, 15>({q}, out, 15, begin, end, [&](const float* const (&r)[1], float* o, bool) {
    positions_block<check>(r[0], o, g, &marks, limit);
  });
  if constexpr (check) report(marks, bad);
}

// kL hands' fingertip distances between two postures a and b (kL x 24 each), millimetres
// (kL x 5, row-major): fingertip_error's, from positions_block's positions. A NaN or
// infinite angle gives its finger NaN, as the XLA chain's sine does.
void tip_errors_block(const float* __restrict a, const float* __restrict b, float* __restrict out, const Geometry& g) {
  V pa[5][3];
  {
    V s[kJ], c[kJ];
    load_sincos(a, s, c);
    for (int f = 0; f < 5; ++f) {
      V E[12];
      finger_pose(f, s, c, g, E);
      for (int r = 0; r < 3; ++r) pa[f][r] = E[r * 4 + 3];
    }
  }
  V s[kJ], c[kJ];
  load_sincos(b, s, c);
  V mm[5];
  for (int f = 0; f < 5; ++f) {
    V E[12];
    finger_pose(f, s, c, g, E);
    const V dx = pa[f][0] - E[3], dy = pa[f][1] - E[7], dz = pa[f][2] - E[11];
    mm[f] = vsqrt(dx * dx + dy * dy + dz * dz) * 1000.0f;
  }
  store_lanes<5>(mm, out);
}

void tip_errors_range(const float* a, const float* b, float* out, int64_t begin, int64_t end, const Geometry& g) {
  rows_by_blocks<2, 5>({a, b}, out, 5, begin, end,
                       [&](const float* const (&r)[2], float* o, bool) { tip_errors_block(r[0], r[1], o, g); });
}

// One 4 x 4 frame of kL hands (E row-major, each entry over the lanes; its bottom row
// set here) -> hand i's 16 floats at out + i * stride.
__attribute__((always_inline)) inline void store_frame_lanes(V (&E)[16], float* __restrict out, int64_t stride,
                                                             bool stream) {
  const V zero = V{} + 0.0f;
  E[12] = zero; E[13] = zero; E[14] = zero; E[15] = zero + 1.0f;
#if defined(JAXHAND_REGISTER_TRANSPOSE)
  transpose16(E);  // E[i]: hand i's frame
  for (int i = 0; i < kL; ++i) store16(out + i * stride, reinterpret_cast<const float*>(&E[i]), stream);
#elif defined(JAXHAND_AVX8)
  __m256 lo[8], hi[8];  // the frame's first and last 8 entries; after the transposes, hand i's
  for (int e = 0; e < 8; ++e) {
    lo[e] = (__m256)E[e];
    hi[e] = (__m256)E[8 + e];
  }
  transpose8(lo);
  transpose8(hi);
  for (int i = 0; i < 8; ++i) store16_halves(out + i * stride, lo[i], hi[i], stream);
#else
  alignas(64) float t[kL][16];  // t[i]: hand i's frame
  for (int e = 0; e < 16; ++e)
    for (int i = 0; i < kL; ++i) t[i][e] = E[e][i];
  for (int i = 0; i < kL; ++i) store16(out + i * stride, t[i], stream);
#endif
}

// kL hands: q (kL x 24, row-major) -> out (kL x 80, row-major).
template <bool check>
void poses_block(const float* __restrict q, float* __restrict out, const Geometry& g, bool stream, VI* bad,
                 float limit) {
  V s[kJ], c[kJ];
  load_sincos<check>(q, s, c, bad, limit);
  for (int f = 0; f < 5; ++f) {
    V E[16];  // the 4 x 4 pose, row-major, each entry over the block's kL hands
    finger_pose(f, s, c, g, reinterpret_cast<V(&)[12]>(E));
    store_frame_lanes(E, out + f * 16, kOut, stream);
  }
}

template <bool check>
void poses_range(const float* q, float* out, int64_t begin, int64_t end, const Geometry& g, bool stream, float limit,
                 int32_t* bad) {
  VI marks = VI{};
  rows_by_blocks<1, kOut>({q}, out, kOut, begin, end, [&](const float* const (&r)[1], float* o, bool tail) {
    poses_block<check>(r[0], o, g, stream && !tail, &marks, limit);
  });
  if constexpr (check) report(marks, bad);
}

#endif  // !JAXHAND_F64

// --- closed-form inverse kinematics (jaxhand/_ik_analytic.py, operation for operation) ---

// _two_link: planar two-link IK with the second angle >= 0
inline void two_link_lanes(V jx, V jy, Real La, Real Lb, V& first, V& second, VI& ok) {
  const V r2 = jx * jx + jy * jy;
  V c = (r2 - La * La - Lb * Lb) / (2.0_r * La * Lb);
#if defined(JAXHAND_F64)
  ok = vabs(c) <= splat(1.0 + 1e-6);  // float64 (_two_link): within rounding of the reach
#else
  ok = c == c;  // float32 (_two_link): the forward-kinematics check alone is the test
#endif
  c = vclip(c, -1.0_r, 1.0_r);
  const V s = vsqrt(vmax((1.0_r - c) * (1.0_r + c), V{} + 0.0_r));
  second = atan2_lanes(s, c);
  first = atan2_lanes(jy, jx) - atan2_lanes(Lb * s, La + Lb * c);
}

// _finger_ik: tip pose (R, p) in the base frame -> t1..t5, with the redundancy rule
inline void finger_ik_lanes(const V (&R)[3][3], const V (&p)[3], const Real* L, V prior, V* t, VI& ok) {
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  const V ax = R[0][2], ay = R[1][2], az = R[2][2];
  const V sab = vsqrt(ax * ax + ay * ay);  // |sin t2|
  const VI redundant = sab < splat(1e-6_r);
  const V sgn = vsel(ax < splat(0.0_r), zero - 1.0_r, one);
  const VI exact_zero = sab == splat(0.0_r);
  const V t1_orient = atan2_lanes(sgn * vsel(exact_zero, zero, ay), sgn * vsel(exact_zero, one, ax));
  const Real L4 = L[0], L5 = L[1], L6 = L[2], L7 = L[3];
  V nrm = vsqrt(R[0][0] * R[0][0] + R[1][0] * R[1][0]);
  nrm = vsel(nrm > splat(0.0_r), nrm, one);
  const V jx = p[0] - L7 * R[0][0] / nrm, jy = p[1] - L7 * R[1][0] / nrm;
  const V rho = vsqrt(jx * jx + jy * jy);
  const V psi = atan2_lanes(jy, jx);
  const V denom = vmax(2.0_r * rho * L4, V{} + 1e-30_r);
  const V c_far = (rho * rho + L4 * L4 - (L5 + L6) * (L5 + L6)) / denom;
  const V c_near = (rho * rho + L4 * L4 - (L5 - L6) * (L5 - L6)) / denom;
  const V d_min = arccos_lanes(vclip(c_near, -1.0_r, 1.0_r));
  const V d_max = arccos_lanes(vclip(c_far, -1.0_r, 1.0_r));
  const V delta = wrap_lanes(prior - psi);
  const V mag = vclip(vabs(delta), d_min, d_max);
  const V t1_red = psi + vneg_where(delta < splat(0.0_r), mag);
  V wgt = vclip(sab / 1e-6_r, 0.0_r, 1.0_r);
  wgt = wgt * wgt;
  const V t1 = vsel(redundant, t1_orient + (1.0_r - wgt) * wrap_lanes(t1_red - t1_orient), t1_orient);
  V s1, c1, s2, c2, sp, cp;
  sincos_lanes(t1, s1, c1);
  const V t2 = atan2_lanes(-(c1 * ax + s1 * ay), az);
  sincos_lanes(t2, s2, c2);
  const V x0 = c1 * p[0] + s1 * p[1] - L4, y0 = -s1 * p[0] + c1 * p[1], z0 = p[2];
  const V px = c2 * x0 + s2 * z0, py = y0;
  const V n0x = c1 * R[0][0] + s1 * R[1][0];
  const V n0y = -s1 * R[0][0] + c1 * R[1][0];
  const V n0z = R[2][0];
  const V phi = atan2_lanes(n0y, c2 * n0x + s2 * n0z);
  sincos_lanes(phi, sp, cp);
  V t3, t4;
  two_link_lanes(px - L7 * cp, py - L7 * sp, L5, L6, t3, t4, ok);
  t[0] = t1; t[1] = t2; t[2] = wrap_lanes(t3); t[3] = t4; t[4] = wrap_lanes(phi - t3 - t4);
}

// _thumb_ik
inline void thumb_ik_lanes(const V (&R)[3][3], const V (&p)[3], const Real* L, V* t, VI& ok) {
  const V t1 = atan2_lanes(R[0][2], -R[1][2]);
  V s1, c1, sp, cp;
  sincos_lanes(t1, s1, c1);
  const V px = c1 * p[0] + s1 * p[1], py = p[2];
  const V nx = c1 * R[0][0] + s1 * R[1][0], ny = R[2][0];
  const V phi = atan2_lanes(ny, nx);
  sincos_lanes(phi, sp, cp);
  V t2, t3;
  two_link_lanes(px - L[2] * cp, py - L[2] * sp, L[0], L[1], t2, t3, ok);
  t[0] = t1; t[1] = wrap_lanes(t2); t[2] = t3; t[3] = wrap_lanes(phi - t2 - t3);
}

// _local_frames: the tip pose T (top three rows) in the finger's base frame, B^-1 T,
// mirrored for a left hand (S R S, S p)
inline void local_frame(const V (&T)[12], const Real (*B)[4], bool left, V (&R)[3][3], V (&p)[3]) {
  V d[3];
  for (int i = 0; i < 3; ++i) d[i] = T[i * 4 + 3] - B[i][3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R[i][j] = B[0][i] * T[j] + B[1][i] * T[4 + j] + B[2][i] * T[8 + j];
    p[i] = B[0][i] * d[0] + B[1][i] * d[1] + B[2][i] * d[2];
  }
  if (left) {
    R[0][2] = -R[0][2]; R[1][2] = -R[1][2]; R[2][0] = -R[2][0]; R[2][1] = -R[2][1];
    p[2] = -p[2];
  }
}

// the forward-kinematics check's tolerance, of the finger length and in radians (_analytic_columns)
constexpr Real kAnalyticTol = sizeof(Real) == 8 ? 1e-6_r : 2e-3_r;

// kL hands: tips (kL x 80), prior (kL x 4) -> q (kL x 24), valid (kL x 5). Each answer is
// checked by the forward kinematics of finger_pose (float64: 1e-6, float32: 2e-3 of the
// finger length and radians, as _analytic_columns); a finger whose pose holds NaN or inf
// gets NaN angles and valid false.
void analytic_block(const Real* __restrict tips, const Real* __restrict prior, Real* __restrict q,
                    bool* __restrict valid, const Geometry& g) {
  V in[5][16];  // each finger's pose entries as lanes (the whole 4 x 4: whole tiles; the bottom row unused)
  for (int f = 0; f < 5; ++f) load_lanes<kOut, 16>(tips + f * 16, in[f]);
  V pr[4];
  load_lanes<4>(prior, pr);
  V a[kJ];
  VI ok[5], bad[5];
  for (int f = 0; f < 5; ++f) {
    V T[12];
    VI b = VI{};
    for (int e = 0; e < 12; ++e) {
      T[e] = in[f][e];
      b |= (T[e] - T[e]) != splat(0.0_r);  // NaN or inf
    }
    bad[f] = b;
    V R[3][3], p[3];
    local_frame(T, g.bases[f], g.left, R, p);
    if (f == 0) {
      thumb_ik_lanes(R, p, g.thumb, a, ok[0]);
    } else {
      finger_ik_lanes(R, p, g.fingers[f - 1], pr[f - 1], a + kFirst[f], ok[f]);
    }
  }
  V s[kJ], c[kJ];
  {
    V e[kJ];
    for (int j = 0; j < kJ; ++j) e[j] = a[j];
    effective_angles(e);
    for (int j = 0; j < kJ; ++j) sincos_lanes(e[j], s[j], c[j]);
  }
  const V nan = V{} + std::numeric_limits<Real>::quiet_NaN();
  alignas(64) IntR ok_out[5][kL];
  for (int f = 0; f < 5; ++f) {
    V E[12];
    finger_pose(f, s, c, g, E);
    V pos2 = V{} + 0.0_r, rot = V{} + 0.0_r;
    for (int r = 0; r < 3; ++r) {
      const V* T = in[f] + r * 4;
      const V dp = E[r * 4 + 3] - T[3];
      pos2 = pos2 + dp * dp;
      for (int j = 0; j < 3; ++j) rot = vmax(rot, vabs(E[r * 4 + j] - T[j]));
    }
    Real scale = 0.0_r;
    const Real* L = f == 0 ? g.thumb : g.fingers[f - 1];
    for (int k = 0; k < (f == 0 ? 3 : 4); ++k) scale += L[k];
    const VI v = (vsqrt(pos2) <= splat(kAnalyticTol * scale)) & (rot <= splat(kAnalyticTol)) & ok[f] & ~bad[f];
    std::memcpy(ok_out[f], &v, sizeof(V));
    for (int j = kFirst[f]; j < kFirst[f] + kCount[f]; ++j) a[j] = vsel(bad[f], nan, a[j]);
  }
  store_lanes<kJ>(a, q);
  for (int i = 0; i < kL; ++i)
    for (int f = 0; f < 5; ++f) valid[i * 5 + f] = ok_out[f][i] != 0;
}

void analytic_range(const Real* tips, const Real* prior, Real* q, bool* valid, int64_t begin, int64_t end,
                    const Geometry& g) {
  int64_t i = begin;
  for (; i + kL <= end; i += kL) analytic_block(tips + i * kOut, prior + i * 4, q + i * kJ, valid + i * 5, g);
  if (i < end) {
    alignas(64) Real tb[kL * kOut] = {0.0_r};
    alignas(64) Real pb[kL * 4] = {0.0_r};
    alignas(64) Real qb[kL * kJ];
    bool vb[kL * 5];
    const int64_t m = end - i;
    std::memcpy(tb, tips + i * kOut, sizeof(Real) * m * kOut);
    std::memcpy(pb, prior + i * 4, sizeof(Real) * m * 4);
    analytic_block(tb, pb, qb, vb, g);
    std::memcpy(q + i * kJ, qb, sizeof(Real) * m * kJ);
    std::memcpy(valid + i * 5, vb, sizeof(bool) * m * 5);
  }
}

// --- solve_ik's LM (jaxhand/_lm.py's block-Jacobi steps on jaxhand/_ik_problems.py's
// _fingertip_problem, positions or poses, operation for operation) ---

using LMSettings = JaxhandLMSettingsT<Real>;

// Finger F's tip position p and the Jacobian columns J (3 x its joints, the wrist frame)
// from the sines and cosines of its effective angles (its slots of s and c): finger_pose's
// translation and its derivatives. A planar joint k turns every link from k on, so its
// column is the tail of the planar sums (the effective angles are running sums).
template <int F>
__attribute__((always_inline)) inline void tip_jacobian(const V (&s)[kJ], const V (&c)[kJ], const Geometry& g,
                                                        V (&p)[3], V (&J)[3][5]) {
  constexpr int o = kFirst[F], n = kCount[F];
  const V zero = V{} + 0.0_r;
  V pl[3], Jl[3][5];
  if constexpr (F == 0) {
    // thumb: p = (c1 px, s1 px, py), px = sum L_k cos(e_k), py = sum L_k sin(e_k)
    const Real* L = g.thumb;
    V tc[3], ts[3];  // tails of the planar sums: links k.. of the 3
    tc[2] = L[2] * c[3]; ts[2] = L[2] * s[3];
    tc[1] = L[1] * c[2] + tc[2]; ts[1] = L[1] * s[2] + ts[2];
    tc[0] = L[0] * c[1] + tc[1]; ts[0] = L[0] * s[1] + ts[1];
    const V c1 = c[0], s1 = s[0], px = tc[0], py = ts[0];
    pl[0] = c1 * px; pl[1] = s1 * px; pl[2] = py;
    Jl[0][0] = zero - s1 * px; Jl[1][0] = c1 * px; Jl[2][0] = zero;
    for (int k = 1; k < 4; ++k) {
      const V dpx = zero - ts[k - 1], dpy = tc[k - 1];
      Jl[0][k] = c1 * dpx; Jl[1][k] = s1 * dpx; Jl[2][k] = dpy;
    }
  } else {
    // p = Rz(t1) (L4 + c2 px, py, s2 px)
    const Real* L = g.fingers[F - 1];
    V tc[3], ts[3];
    tc[2] = L[3] * c[o + 4]; ts[2] = L[3] * s[o + 4];
    tc[1] = L[2] * c[o + 3] + tc[2]; ts[1] = L[2] * s[o + 3] + ts[2];
    tc[0] = L[1] * c[o + 2] + tc[1]; ts[0] = L[1] * s[o + 2] + ts[1];
    const V c1 = c[o], s1 = s[o], c2 = c[o + 1], s2 = s[o + 1], px = tc[0], py = ts[0];
    const V m0 = L[0] + c2 * px, m1 = py, m2 = s2 * px;
    pl[0] = c1 * m0 - s1 * m1; pl[1] = s1 * m0 + c1 * m1; pl[2] = m2;
    Jl[0][0] = zero - pl[1]; Jl[1][0] = pl[0]; Jl[2][0] = zero;
    const V d = zero - s2 * px;
    Jl[0][1] = c1 * d; Jl[1][1] = s1 * d; Jl[2][1] = c2 * px;
    for (int k = 2; k < 5; ++k) {
      const V dpx = zero - ts[k - 2], dpy = tc[k - 2];
      const V d0 = c2 * dpx, d1 = dpy;
      Jl[0][k] = c1 * d0 - s1 * d1; Jl[1][k] = s1 * d0 + c1 * d1; Jl[2][k] = s2 * dpx;
    }
  }
  if (g.left) {  // S p, S = diag(1, 1, -1)
    pl[2] = zero - pl[2];
    for (int j = 0; j < n; ++j) Jl[2][j] = zero - Jl[2][j];
  }
  const Real(*B)[4] = g.bases[F];
  for (int r = 0; r < 3; ++r) {
    p[r] = B[r][3] + B[r][0] * pl[0] + B[r][1] * pl[1] + B[r][2] * pl[2];
    for (int j = 0; j < n; ++j) J[r][j] = B[r][0] * Jl[0][j] + B[r][1] * Jl[1][j] + B[r][2] * Jl[2][j];
  }
}

// The sines and cosines of finger F's effective angles (effective_angles, its slots
// only) from its joint angles x.
template <int F>
__attribute__((always_inline)) inline void finger_sincos(const V (&x)[5], V (&s)[kJ], V (&c)[kJ]) {
  constexpr int o = kFirst[F], n = kCount[F];
  V e[5];
  for (int i = 0; i < n; ++i) e[i] = x[i];
  // thumb: the running sum from joint 1; fingers: from joint 2
  for (int i = (F == 0 ? 2 : 3); i < n; ++i) e[i] = e[i - 1] + e[i];
  for (int i = 0; i < n; ++i) sincos_lanes(e[i], s[o + i], c[o + i]);
}

// _lm.cholesky_rows: the lower Cholesky factor of an n x n SPD matrix (its lower triangle
// read; N: the arrays' size, n <= N)
template <int n, int N>
__attribute__((always_inline)) inline void cholesky_lanes(const V (&A)[N][N], V (&L)[N][N]) {
  for (int i = 0; i < n; ++i)
    for (int j = 0; j <= i; ++j) {
      V acc = A[i][j];
      for (int k = 0; k < j; ++k) acc = acc - L[i][k] * L[j][k];
      L[i][j] = i == j ? vsqrt(vmax(acc, V{} + 1e-30_r)) : acc / L[j][j];
    }
}

// _lm.cholesky_solve_rows: x with L L^T x = b
template <int n, int N>
__attribute__((always_inline)) inline void cholesky_solve_lanes(const V (&L)[N][N], const V (&b)[N], V (&x)[N]) {
  V y[N];
  for (int i = 0; i < n; ++i) {
    V acc = b[i];
    for (int k = 0; k < i; ++k) acc = acc - L[i][k] * y[k];
    y[i] = acc / L[i][i];
  }
  for (int i = n - 1; i >= 0; --i) {
    V acc = y[i];
    for (int k = i + 1; k < n; ++k) acc = acc - L[k][i] * x[k];
    x[i] = acc / L[i][i];
  }
}

// One block's state over kL hands.
struct LMLanes {
  V q[kJ];         // the current iterate
  V tgt[15];       // targets, finger-major
  V rot[45];       // poses: target rotations, finger-major, row-major
  V w[5];          // per-finger weights
  V prior[kJ];
  V mu[5];         // each finger's damping
  V cres[kMaxCouplingRows];  // coupling residuals C q - off at the current iterate
  V ctg[kJ];       // C^T cres
  V s[kJ], c[kJ];  // sines and cosines of q's effective angles
};

// Finger F's tip rotation R and its joints' angular velocities om (3 x its joints), in
// the wrist frame: dR/dq_j = [om_j]x R (_ik_problems._tip_and_jacobian_group's omega: the
// base rotation of the mirrored joint axis, side S a_j).
template <int F>
__attribute__((always_inline)) inline void tip_rotation(const V (&s)[kJ], const V (&c)[kJ], const Geometry& g,
                                                        V (&R)[3][3], V (&om)[3][5]) {
  constexpr int o = kFirst[F], n = kCount[F];
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V E[12];
  finger_pose(F, s, c, g, E);
  for (int r = 0; r < 3; ++r)
    for (int j = 0; j < 3; ++j) R[r][j] = E[r * 4 + j];
  V a[3][5];  // joint axes in the finger's base frame
  a[0][0] = zero; a[1][0] = zero; a[2][0] = one;  // t1: z
  if constexpr (F == 0) {
    for (int j = 1; j < n; ++j) { a[0][j] = s[0]; a[1][j] = zero - c[0]; a[2][j] = zero; }  // Rz(t1) Rx(pi/2) z
  } else {
    a[0][1] = s[o]; a[1][1] = zero - c[o]; a[2][1] = zero;  // Rz(t1) (-y)
    for (int j = 2; j < n; ++j) {  // Rz(t1) Ry(-t2) z
      a[0][j] = zero - c[o] * s[o + 1]; a[1][j] = zero - s[o] * s[o + 1]; a[2][j] = c[o + 1];
    }
  }
  if (g.left)  // side S a: (-a0, -a1, a2)
    for (int j = 0; j < n; ++j) { a[0][j] = zero - a[0][j]; a[1][j] = zero - a[1][j]; }
  const Real(*B)[4] = g.bases[F];
  for (int r = 0; r < 3; ++r)
    for (int j = 0; j < n; ++j) om[r][j] = B[r][0] * a[0][j] + B[r][1] * a[1][j] + B[r][2] * a[2][j];
}

// Finger F's weighted residual rows r and their Jacobian J at the effective sines and
// cosines sx, cx (_fingertip_problem's evaluate): w_f (p - t), and for poses the
// rotation rows w_f rw vee(E - E^T) / 2, E = T^T R, whose derivative under joint j is
// om_j . (R_b x T_a - R_a x T_b) w_f rw / 2. p: the fingertip.
template <int F, bool Poses>
__attribute__((always_inline)) inline void finger_rows(const LMLanes& st, const V (&sx)[kJ], const V (&cx)[kJ],
                                                       const Geometry& g, const LMSettings& S, V (&p)[3],
                                                       V (&r)[6], V (&J)[6][5]) {
  constexpr int n = kCount[F];
  V Jp[3][5];
  tip_jacobian<F>(sx, cx, g, p, Jp);
  const V w = st.w[F];
  for (int m = 0; m < 3; ++m) {
    r[m] = w * (p[m] - st.tgt[F * 3 + m]);
    for (int i = 0; i < n; ++i) J[m][i] = w * Jp[m][i];
  }
  if constexpr (Poses) {
    V R[3][3], om[3][5], Rc[3][3], Tc[3][3];
    tip_rotation<F>(sx, cx, g, R, om);
    const V half = (0.5_r * S.rw) * w;
    for (int b = 0; b < 3; ++b)
      for (int k = 0; k < 3; ++k) {
        Rc[b][k] = R[k][b];                        // columns of R
        Tc[b][k] = st.rot[F * 9 + k * 3 + b];      // columns of the target's
      }
    auto E = [&](int a, int b) { return Tc[a][0] * Rc[b][0] + Tc[a][1] * Rc[b][1] + Tc[a][2] * Rc[b][2]; };
    auto cross = [](const V (&u)[3], const V (&v)[3], V (&out)[3]) {
      out[0] = u[1] * v[2] - u[2] * v[1]; out[1] = u[2] * v[0] - u[0] * v[2]; out[2] = u[0] * v[1] - u[1] * v[0];
    };
    constexpr int pairs[3][2] = {{2, 1}, {0, 2}, {1, 0}};
    for (int k = 0; k < 3; ++k) {
      const int a = pairs[k][0], b = pairs[k][1];
      r[3 + k] = half * (E(a, b) - E(b, a));
      V u[3], v[3], d[3];
      cross(Rc[b], Tc[a], u);
      cross(Rc[a], Tc[b], v);
      for (int m = 0; m < 3; ++m) d[m] = half * (u[m] - v[m]);
      for (int j = 0; j < n; ++j) J[3 + k][j] = d[0] * om[0][j] + d[1] * om[1][j] + d[2] * om[2][j];
    }
  }
}

// Finger F's cost (half its sum of squares: tip (and rotation) rows, prior, the coupling
// rows that touch it) with its joints at x (the others and cres at the current iterate:
// block-Jacobi), where sx, cx hold x's effective sines and cosines and dx = x - the
// current angles; with its rows r, their Jacobian J and the fingertip p.
template <int F, bool Poses>
__attribute__((always_inline)) inline V finger_cost(const LMLanes& st, const V (&x)[5], const V (&sx)[kJ],
                                                    const V (&cx)[kJ], const V (&dx)[5], bool moved,
                                                    const Geometry& g, const LMSettings& S, V (&p)[3],
                                                    V (&r)[6], V (&J)[6][5]) {
  constexpr int o = kFirst[F], n = kCount[F], rows = Poses ? 6 : 3;
  finger_rows<F, Poses>(st, sx, cx, g, S, p, r, J);
  V rr = V{} + 0.0_r, pp = V{} + 0.0_r, cc = V{} + 0.0_r;
  for (int m = 0; m < rows; ++m) rr = rr + r[m] * r[m];
  for (int i = 0; i < n; ++i) {
    const V d = x[i] - st.prior[o + i];
    pp = pp + d * d;
  }
  for (int k = 0; k < S.rows; ++k) {
    if (!S.touch[k][F]) continue;
    V r = st.cres[k];
    if (moved)
      for (int i = 0; i < n; ++i)
        if (S.C[k][o + i] != 0.0_r) r = r + S.C[k][o + i] * dx[i];
    cc = cc + r * r;
  }
  return 0.5_r * (rr + S.pw2 * pp + S.cw2 * cc);
}

// Finger F's pass: its normal equations at the current iterate, its stationarity cosine
// (_lm._block_cosines), and unless `last`, its damped step (_lm._step, no shared
// parameters), accepted where it lowers the finger's cost; the new angles go to q_next.
// The `last` pass stores the fingertip at the answer in tip.
template <int F, bool Poses>
__attribute__((always_inline)) inline void finger_pass(LMLanes& st, V (&q_next)[kJ], VI& moved, V& cosine, bool last,
                                                       V (&tip)[15], const Geometry& g, const LMSettings& S) {
  constexpr int o = kFirst[F], n = kCount[F], rows = Poses ? 6 : 3;
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V x[5], none[5], p[3], r[6], Jr[6][5];
  for (int i = 0; i < n; ++i) { x[i] = st.q[o + i]; none[i] = zero; }
  const V cost = finger_cost<F, Poses>(st, x, st.s, st.c, none, false, g, S, p, r, Jr);
  V grad[5], H[5][5], free_[5];
  for (int i = 0; i < n; ++i) {
    V jr = Jr[0][i] * r[0];
    for (int m = 1; m < rows; ++m) jr = jr + Jr[m][i] * r[m];
    grad[i] = jr + S.pw2 * (x[i] - st.prior[o + i]) + S.cw2 * st.ctg[o + i];
    for (int j = 0; j <= i; ++j) {
      V jj = Jr[0][i] * Jr[0][j];
      for (int m = 1; m < rows; ++m) jj = jj + Jr[m][i] * Jr[m][j];
      H[i][j] = jj + S.cw2 * S.CtC[o + i][o + j] + (i == j ? S.pw2 : 0.0_r);
    }
  }
  // free: not at a bound with the gradient pointing outwards
  V cmax = zero;
  for (int i = 0; i < n; ++i) {
    const VI active = ((x[i] <= splat(S.lower[o + i])) & (grad[i] > zero)) |
                      ((x[i] >= splat(S.upper[o + i])) & (grad[i] < zero));
    free_[i] = vsel(active, zero, one);
    cmax = vmax(cmax, vabs(grad[i]) * free_[i] / vsqrt(H[i][i] * (2.0_r * cost) + kTiny));
  }
  cosine = cmax;
  if (last) {  // the answer's fingertip, for the caller's residuals
    for (int m = 0; m < 3; ++m) tip[F * 3 + m] = p[m];
    return;
  }
  V A[5][5], b[5], y[5], xt[5], dx[5];
  for (int i = 0; i < n; ++i) {
    for (int j = 0; j < i; ++j) A[i][j] = H[i][j] * free_[i] * free_[j];
    A[i][i] = H[i][i] * free_[i] * free_[i] + (free_[i] * st.mu[F] * (H[i][i] + 1e-12_r) + (one - free_[i]));
    b[i] = grad[i] * free_[i];
  }
  V L[5][5];
  cholesky_lanes<n>(A, L);
  cholesky_solve_lanes<n>(L, b, y);
  VI changed = VI{};
  for (int i = 0; i < n; ++i) {
    xt[i] = vclip(x[i] + (zero - y[i]) * free_[i], splat(S.lower[o + i]), splat(S.upper[o + i]));
    dx[i] = xt[i] - x[i];
    changed |= xt[i] != x[i];
  }
  V st_s[kJ], st_c[kJ];
  finger_sincos<F>(xt, st_s, st_c);
  V r_trial[6], J_trial[6][5];  // (the trial's Jacobian is not used: the compiler drops it)
  const V trial = finger_cost<F, Poses>(st, xt, st_s, st_c, dx, true, g, S, p, r_trial, J_trial);
  const VI accept = ((trial - trial) == zero) & (trial < cost);
  for (int i = 0; i < n; ++i) q_next[o + i] = vsel(accept, xt[i], x[i]);
  moved |= accept & changed;
  st.mu[F] = vsel(accept, vmax(st.mu[F] / 3.0_r, V{} + 1e-12_r), vmin(st.mu[F] * 8.0_r, V{} + 1e10_r));
}

// kL hands: targets (kL x 15), for poses their rotations (kL x 45), weights (kL x 5),
// prior and start (kL x 24) -> q (kL x 24), the steps that changed it (kL), stationary
// fingers (kL x 5), the fingertips at q (kL x 15): S.steps steps, then a pass that
// evaluates where they ended.
template <bool Poses>
void lm_block(const Real* __restrict tgt, const Real* __restrict rot, const Real* __restrict w,
              const Real* __restrict prior, const Real* __restrict q0, Real* __restrict q,
              int32_t* __restrict iters, bool* __restrict stationary, Real* __restrict tips, const Geometry& g,
              const LMSettings& S) {
  LMLanes st;
  load_lanes<15>(tgt, st.tgt);
  if constexpr (Poses) load_lanes<45>(rot, st.rot);
  load_lanes<5>(w, st.w);
  load_lanes<kJ>(prior, st.prior);
  load_lanes<kJ>(q0, st.q);
  for (int f = 0; f < 5; ++f) st.mu[f] = V{} + 1e-3_r;
  VI n_acc = VI{};
  V cosine[5], tip[15];
  for (int it = 0; it <= S.steps; ++it) {
    const bool last = it == S.steps;
    for (int k = 0; k < S.rows; ++k) {
      V acc = V{} + 0.0_r;
      for (int j = 0; j < kJ; ++j)
        if (S.C[k][j] != 0.0_r) acc = acc + S.C[k][j] * st.q[j];
      st.cres[k] = acc - S.off[k];
    }
    for (int j = 0; j < kJ; ++j) {
      V acc = V{} + 0.0_r;
      for (int k = 0; k < S.rows; ++k)
        if (S.C[k][j] != 0.0_r) acc = acc + S.C[k][j] * st.cres[k];
      st.ctg[j] = acc;
    }
    {
      V e[kJ];
      for (int j = 0; j < kJ; ++j) e[j] = st.q[j];
      effective_angles(e);
      for (int j = 0; j < kJ; ++j) sincos_lanes(e[j], st.s[j], st.c[j]);
    }
    V q_next[kJ];
    for (int j = 0; j < kJ; ++j) q_next[j] = st.q[j];
    VI moved = VI{};
    finger_pass<0, Poses>(st, q_next, moved, cosine[0], last, tip, g, S);
    finger_pass<1, Poses>(st, q_next, moved, cosine[1], last, tip, g, S);
    finger_pass<2, Poses>(st, q_next, moved, cosine[2], last, tip, g, S);
    finger_pass<3, Poses>(st, q_next, moved, cosine[3], last, tip, g, S);
    finger_pass<4, Poses>(st, q_next, moved, cosine[4], last, tip, g, S);
    for (int j = 0; j < kJ; ++j) st.q[j] = q_next[j];
    n_acc -= moved;  // true is -1
  }
  store_lanes<kJ>(st.q, q);
  store_lanes<15>(tip, tips);
  alignas(64) IntR counts[kL];  // the lanes' integers (int64 in the float64 build)
  alignas(64) IntR stat[5][kL];
  std::memcpy(counts, &n_acc, sizeof(VI));
  for (int f = 0; f < 5; ++f) {
    const VI s = cosine[f] <= splat(1e-3_r);  // _ik_problems.STATIONARY_COSINE
    std::memcpy(stat[f], &s, sizeof(VI));
  }
  for (int i = 0; i < kL; ++i) {
    iters[i] = counts[i];
    for (int f = 0; f < 5; ++f) stationary[i * 5 + f] = stat[f][i] != 0;
  }
}

// rot null: positions
void lm_range(const Real* tgt, const Real* rot, const Real* w, const Real* prior, const Real* q0, Real* q,
              int32_t* iters, bool* stationary, Real* tips, int64_t begin, int64_t end, const Geometry& g,
              const LMSettings& S) {
  auto block = rot ? lm_block<true> : lm_block<false>;
  int64_t i = begin;
  for (; i + kL <= end; i += kL)
    block(tgt + i * 15, rot ? rot + i * 45 : nullptr, w + i * 5, prior + i * kJ, q0 + i * kJ, q + i * kJ, iters + i,
          stationary + i * 5, tips + i * 15, g, S);
  if (i < end) {  // the tail, padded with zeros (finite throughout: a zero weight and target)
    alignas(64) Real tb[kL * 15] = {0.0_r}, rb[kL * 45] = {0.0_r}, wb[kL * 5] = {0.0_r}, pb[kL * kJ] = {0.0_r},
                      sb[kL * kJ] = {0.0_r};
    alignas(64) Real qb[kL * kJ], ob[kL * 15];
    int32_t ib[kL];
    bool vb[kL * 5];
    const int64_t m = end - i;
    std::memcpy(tb, tgt + i * 15, sizeof(Real) * m * 15);
    if (rot) std::memcpy(rb, rot + i * 45, sizeof(Real) * m * 45);
    std::memcpy(wb, w + i * 5, sizeof(Real) * m * 5);
    std::memcpy(pb, prior + i * kJ, sizeof(Real) * m * kJ);
    std::memcpy(sb, q0 + i * kJ, sizeof(Real) * m * kJ);
    block(tb, rb, wb, pb, sb, qb, ib, vb, ob, g, S);
    std::memcpy(q + i * kJ, qb, sizeof(Real) * m * kJ);
    std::memcpy(iters + i, ib, sizeof(int32_t) * m);
    std::memcpy(stationary + i * 5, vb, sizeof(bool) * m * 5);
    std::memcpy(tips + i * 15, ob, sizeof(Real) * m * 15);
  }
}

// --- solve_ik's closed-form seed for positions (jaxhand/_ik_seed.py, operation for
// operation): each finger a planar chain whose last joint follows the one before by a
// ratio, for several ratios and CMC values; the best-scoring candidate per finger ---

// _planar_coupled: a planar 3-link chain with its third angle k times its second, reaching
// (px, py): bisection on the (monotone) reach over [0, amax], 14 steps
inline void planar_coupled_lanes(V px, V py, Real La, Real Lb, Real Lc, Real k, Real amax, V& first,
                                 V& second, V& gap) {
  const V r2 = px * px + py * py;
  const Real k1 = 1.0_r + k;
  V lo = V{} + 0.0_r, hi = V{} + amax, s1, c1, s2, c2;
  for (int i = 0; i < 14; ++i) {
    const V mid = 0.5_r * (lo + hi);
    sincos_lanes(mid, s1, c1);
    sincos_lanes(k1 * mid, s2, c2);
    const V x = La + Lb * c1 + Lc * c2, y = Lb * s1 + Lc * s2;
    const VI far = x * x + y * y > r2;
    lo = vsel(far, mid, lo);
    hi = vsel(far, hi, mid);
  }
  second = 0.5_r * (lo + hi);
  sincos_lanes(second, s1, c1);
  sincos_lanes(k1 * second, s2, c2);
  const V x = La + Lb * c1 + Lc * c2, y = Lb * s1 + Lc * s2;
  first = atan2_lanes(py, px) - atan2_lanes(y, x);
  gap = vabs(vsqrt(x * x + y * y) - vsqrt(r2));
}

// _finger_candidates' score: radians outside the limits plus the reach mismatch (as
// radians of a 5 cm link)
inline V seed_score(const V* cand, int n, const Real* lower, const Real* upper, V gap) {
  const V zero = V{} + 0.0_r;
  V score = zero;
  for (int j = 0; j < n; ++j) score = score + (vmax(lower[j] - cand[j], zero) + vmax(cand[j] - upper[j], zero));
  return score + gap / 0.05_r;
}

// kL hands: targets (kL x 15) -> seed postures (kL x 24), inside the bounds
void seed_block(const Real* __restrict tgt, Real* __restrict q, const Geometry& g,
                const JaxhandSeedSettingsT<Real>& S) {
  V t[15];
  load_lanes<15>(tgt, t);
  const V zero = V{} + 0.0_r, one = V{} + 1.0_r;
  V out[kJ];
  for (int f = 0; f < 5; ++f) {
    // the target in the finger's base frame, R^T (t - o), mirrored for a left hand
    const Real(*B)[4] = g.bases[f];
    V d[3], p[3];
    for (int r = 0; r < 3; ++r) d[r] = t[f * 3 + r] - B[r][3];
    for (int a = 0; a < 3; ++a) p[a] = d[0] * B[0][a] + d[1] * B[1][a] + d[2] * B[2][a];
    if (g.left) p[2] = zero - p[2];
    const int o = kFirst[f], n = kCount[f];
    const Real ks[3] = {S.ratios[f], 0.2_r, 1.2_r};  // _SEED_RATIOS after the table's
    V best = zero, chosen[5] = {}, cand[5];
    auto keep_best = [&](int c, V gap) {  // the first of the lowest scores
      const V score = seed_score(cand, n, S.lower + o, S.upper + o, gap);
      const VI better = c == 0 ? (VI{} - 1) : (score < best);
      best = vsel(better, score, best);
      for (int j = 0; j < n; ++j) chosen[j] = vsel(better, cand[j], chosen[j]);
    };
    if (f == 0) {
      const Real* L = g.thumb;
      const V sg = vsel(p[0] < zero, zero - 1.0_r, one);  // a thumb curled back: negative planar reach
      const V t1 = atan2_lanes(sg * p[1], sg * p[0]);
      const V px = sg * vsqrt(p[0] * p[0] + p[1] * p[1]);
      for (int c = 0; c < 3; ++c) {
        V a, b, gap;
        planar_coupled_lanes(px, p[2], L[0], L[1], L[2], ks[c], S.upper[2], a, b, gap);
        cand[0] = t1; cand[1] = wrap_lanes(a); cand[2] = b; cand[3] = ks[c] * b;
        keep_best(c, gap);
      }
    } else {
      const Real* L = g.fingers[f - 1];
      for (int c = 0; c < 9; ++c) {  // ratios x CMC fractions (0, 0.5, 1 of its range)
        const Real k = ks[c / 3], t1 = S.cmc[f - 1][c % 3];
        const Real c1 = S.cmc_cos[f - 1][c % 3], s1 = S.cmc_sin[f - 1][c % 3];
        const V x0 = c1 * p[0] + s1 * p[1] - L[0];
        const V y0 = -s1 * p[0] + c1 * p[1];
        const V z0 = p[2];
        const V sg = vsel(x0 < zero, zero - 1.0_r, one);  // a finger curled past its MCP
        const V t2 = atan2_lanes(sg * z0, sg * x0);
        const V px = sg * vsqrt(x0 * x0 + z0 * z0);
        V a, b, gap;
        planar_coupled_lanes(px, y0, L[1], L[2], L[3], k, S.upper[o + 3], a, b, gap);
        cand[0] = V{} + t1; cand[1] = t2; cand[2] = wrap_lanes(a); cand[3] = b; cand[4] = k * b;
        keep_best(c, gap);
      }
    }
    for (int j = 0; j < n; ++j) out[o + j] = vclip(chosen[j], splat(S.lower[o + j]), splat(S.upper[o + j]));
  }
  store_lanes<kJ>(out, q);
}

void seed_range(const Real* tgt, Real* q, int64_t begin, int64_t end, const Geometry& g,
                const JaxhandSeedSettingsT<Real>& S) {
  int64_t i = begin;
  for (; i + kL <= end; i += kL) seed_block(tgt + i * 15, q + i * kJ, g, S);
  if (i < end) {
    alignas(64) Real tb[kL * 15] = {0.0_r};
    alignas(64) Real qb[kL * kJ];
    const int64_t m = end - i;
    std::memcpy(tb, tgt + i * 15, sizeof(Real) * m * 15);
    seed_block(tb, qb, g, S);
    std::memcpy(q + i * kJ, qb, sizeof(Real) * m * kJ);
  }
}

#include "solve_keypoints.inc"
#include "solve_markers.inc"

// Finger F's points' velocities (finger_markers' dP: the solvers' columns) into the rows of
// the `hands` hands of a block, out (hands x m x 3 x 24, zeroed by the caller), by point index
// and the finger's joint columns.
template <int F>
__attribute__((always_inline)) inline void layout_finger_jacobian(const V (&a)[kJ], const Geometry& g,
                                                                  const MarkerLayout& lay, Real* out, int m,
                                                                  int64_t hands) {
  V x[5], P[kMaxFingerMarkers][3], dP[kMaxFingerMarkers][5][3];
  for (int i = 0; i < kCount[F]; ++i) x[i] = a[kFirst[F] + i];
  finger_markers<F, true>(x, g, lay, P, dP);
  for (int i = 0; i < lay.count[F]; ++i) {
    Real* row = out + static_cast<int64_t>(lay.index[F][i]) * 3 * kJ + kFirst[F];
    for (int j = 0; j <= lay.frame[F][i] && j < kCount[F]; ++j)  // dP is set for the joints proximal to the point
      for (int r = 0; r < 3; ++r)
        for (int64_t h = 0; h < hands; ++h) row[h * m * 3 * kJ + r * kJ + j] = dP[i][j][r][h];
  }
}

// A layout's points' Jacobian in the angles (marker_jacobian: _markers._native_points with
// the Jacobian) over hands [begin, end): out (n x m x 3 x 24, row-major; a palm point's
// rows and the columns of joints distal to a point are zero), a block of kL hands at a time;
// in both builds (float64: marker_jacobian of float64 angles).
void layout_jacobian_range(const Real* q, Real* out, int64_t begin, int64_t end, const Geometry& g,
                           const MarkerLayout& lay, int m) {
  const int64_t width = static_cast<int64_t>(m) * 3 * kJ;
  for (int64_t i = begin; i < end; i += kL) {
    const int64_t hands = std::min<int64_t>(kL, end - i);
    alignas(64) Real qb[kL * kJ] = {};  // the last block's missing hands: zero angles
    std::memcpy(qb, q + i * kJ, sizeof(Real) * hands * kJ);
    V a[kJ];
    load_lanes<kJ>(qb, a);
    Real* o = out + i * width;
    std::memset(o, 0, sizeof(Real) * hands * width);
    layout_finger_jacobian<0>(a, g, lay, o, m, hands);
    layout_finger_jacobian<1>(a, g, lay, o, m, hands);
    layout_finger_jacobian<2>(a, g, lay, o, m, hands);
    layout_finger_jacobian<3>(a, g, lay, o, m, hands);
    layout_finger_jacobian<4>(a, g, lay, o, m, hands);
  }
}

#if !defined(JAXHAND_F64)  // the float32 kernels alone

// Every DH frame of finger F in the wrist frame (forward_kinematics: B S T S of each chain
// frame T, from finger_frames_lanes) for the kL hands of angles a, into out (kL x 384).
template <int F>
__attribute__((always_inline)) inline void finger_frames_out(const V (&a)[kJ], const Geometry& g,
                                                             float* __restrict out, bool stream) {
  constexpr int n = kCount[F];
  V x[5];
  for (int i = 0; i < n; ++i) x[i] = a[kFirst[F] + i];
  V R[5][3][3], o[5][3];
  finger_frames_lanes<F>(x, g, R, o);
  const float(*B)[4] = g.bases[F];
  for (int k = 0; k < n; ++k) {
    if (g.left) {  // S R S and S o, S = diag(1, 1, -1)
      R[k][0][2] = -R[k][0][2]; R[k][1][2] = -R[k][1][2]; R[k][2][0] = -R[k][2][0]; R[k][2][1] = -R[k][2][1];
      o[k][2] = -o[k][2];
    }
    V E[16];
    for (int r = 0; r < 3; ++r) {
      for (int j = 0; j < 3; ++j) E[r * 4 + j] = B[r][0] * R[k][0][j] + B[r][1] * R[k][1][j] + B[r][2] * R[k][2][j];
      E[r * 4 + 3] = B[r][3] + B[r][0] * o[k][0] + B[r][1] * o[k][1] + B[r][2] * o[k][2];
    }
    store_frame_lanes(E, out + (kFirst[F] + k) * 16, kFramesOut, stream);
  }
}

void frames_block(const float* __restrict q, float* __restrict out, const Geometry& g, bool stream) {
  V a[kJ];
  load_lanes<kJ>(q, a);
  finger_frames_out<0>(a, g, out, stream);
  finger_frames_out<1>(a, g, out, stream);
  finger_frames_out<2>(a, g, out, stream);
  finger_frames_out<3>(a, g, out, stream);
  finger_frames_out<4>(a, g, out, stream);
}

// Finger F's points of a layout (finger_markers, no velocities) into pts, by point index.
template <int F>
__attribute__((always_inline)) inline void layout_finger(const V (&a)[kJ], const Geometry& g, const MarkerLayout& lay,
                                                         V (&pts)[kMaxMarkers][3]) {
  V x[5], P[kMaxFingerMarkers][3], dP[kMaxFingerMarkers][5][3];
  for (int i = 0; i < kCount[F]; ++i) x[i] = a[kFirst[F] + i];
  finger_markers<F, false>(x, g, lay, P, dP);
  for (int i = 0; i < lay.count[F]; ++i)
    for (int c = 0; c < 3; ++c) pts[lay.index[F][i]][c] = P[i][c];
}

// A layout's m points (keypoints, marker_positions: _markers._layout_points) of kL hands:
// out (kL x m x 3, row-major; a point the layout does not name is zero).
void layout_points_block(const float* __restrict q, float* __restrict out, const Geometry& g,
                         const MarkerLayout& lay, int m) {
  V a[kJ];
  load_lanes<kJ>(q, a);
  const V zero = V{} + 0.0f;
  V pts[kMaxMarkers][3];
  for (int i = 0; i < kMaxMarkers; ++i)
    for (int c = 0; c < 3; ++c) pts[i][c] = lay.palm[i] ? zero + lay.palm_model[i][c] : zero;
  layout_finger<0>(a, g, lay, pts);
  layout_finger<1>(a, g, lay, pts);
  layout_finger<2>(a, g, lay, pts);
  layout_finger<3>(a, g, lay, pts);
  layout_finger<4>(a, g, lay, pts);
  alignas(64) float rows[kL * 3 * kMaxMarkers];  // every slot, then each hand's first m points
  store_lanes<3 * kMaxMarkers>(reinterpret_cast<const V(&)[3 * kMaxMarkers]>(pts), rows);
  for (int i = 0; i < kL; ++i) std::memcpy(out + i * 3 * m, rows + i * 3 * kMaxMarkers, sizeof(float) * 3 * m);
}

void layout_points_range(const float* q, float* out, int64_t begin, int64_t end, const Geometry& g,
                         const MarkerLayout& lay, int m) {
  rows_by_blocks<1, 3 * kMaxMarkers>({q}, out, 3 * m, begin, end, [&](const float* const (&r)[1], float* o, bool) {
    layout_points_block(r[0], o, g, lay, m);
  });
}

void frames_range(const float* q, float* out, int64_t begin, int64_t end, const Geometry& g, bool stream) {
  rows_by_blocks<1, kFramesOut>({q}, out, kFramesOut, begin, end,
                                [&](const float* const (&r)[1], float* o, bool tail) {
                                  frames_block(r[0], o, g, stream && !tail);
                                });
}

#endif  // !JAXHAND_F64

}  // namespace

#if !defined(JAXHAND_F64)  // the float32 kernels alone
// With `bad`, *bad = 1 where an angle of the range is NaN or beyond `limit` (load_sincos),
// else left alone
extern "C" void JAXHAND_CAT(jaxhand_poses_range_, JAXHAND_VARIANT)(const float* q, float* out, int64_t begin,
                                                                   int64_t end, const JaxhandGeometry* g,
                                                                   int stream, float limit, int32_t* bad) {
  if (bad)
    poses_range<true>(q, out, begin, end, *g, stream != 0, limit, bad);
  else
    poses_range<false>(q, out, begin, end, *g, stream != 0, limit, bad);
}

extern "C" void JAXHAND_CAT(jaxhand_positions_range_, JAXHAND_VARIANT)(const float* q, float* out, int64_t begin,
                                                                       int64_t end, const JaxhandGeometry* g,
                                                                       float limit, int32_t* bad) {
  if (bad)
    positions_range<true>(q, out, begin, end, *g, limit, bad);
  else
    positions_range<false>(q, out, begin, end, *g, limit, bad);
}

extern "C" void JAXHAND_CAT(jaxhand_frames_range_, JAXHAND_VARIANT)(const float* q, float* out, int64_t begin,
                                                                    int64_t end, const JaxhandGeometry* g, int stream) {
  frames_range(q, out, begin, end, *g, stream != 0);
}

extern "C" void JAXHAND_CAT(jaxhand_points_range_, JAXHAND_VARIANT)(const float* q, float* out, int64_t begin,
                                                                    int64_t end, const JaxhandGeometry* g,
                                                                    const JaxhandMarkerLayout* layout, int m) {
  layout_points_range(q, out, begin, end, *g, *layout, m);
}

extern "C" void JAXHAND_CAT(jaxhand_tip_errors_range_, JAXHAND_VARIANT)(const float* a, const float* b, float* out,
                                                                        int64_t begin, int64_t end,
                                                                        const JaxhandGeometry* g) {
  tip_errors_range(a, b, out, begin, end, *g);
}


#endif  // !JAXHAND_F64

#if defined(JAXHAND_F64)
#define JAXHAND_LM_NAME jaxhand_lm64_range_
#define JAXHAND_ANALYTIC_NAME jaxhand_analytic64_range_
#define JAXHAND_KEYPOINTS_NAME jaxhand_keypoints64_range_
#define JAXHAND_MARKERS_NAME jaxhand_markers64_range_
#define JAXHAND_SEED_NAME jaxhand_seed64_range_
#define JAXHAND_JACOBIAN_NAME jaxhand_jacobian64_range_
#else
#define JAXHAND_LM_NAME jaxhand_lm_range_
#define JAXHAND_ANALYTIC_NAME jaxhand_analytic_range_
#define JAXHAND_KEYPOINTS_NAME jaxhand_keypoints_range_
#define JAXHAND_MARKERS_NAME jaxhand_markers_range_
#define JAXHAND_SEED_NAME jaxhand_seed_range_
#define JAXHAND_JACOBIAN_NAME jaxhand_jacobian_range_
#endif

extern "C" void JAXHAND_CAT(JAXHAND_JACOBIAN_NAME, JAXHAND_VARIANT)(const Real* q, Real* out, int64_t begin,
                                                                     int64_t end, const Geometry* g,
                                                                     const MarkerLayout* layout, int m) {
  layout_jacobian_range(q, out, begin, end, *g, *layout, m);
}

extern "C" void JAXHAND_CAT(JAXHAND_ANALYTIC_NAME, JAXHAND_VARIANT)(const Real* tips, const Real* prior, Real* q,
                                                                      bool* valid, int64_t begin, int64_t end,
                                                                      const Geometry* g) {
  analytic_range(tips, prior, q, valid, begin, end, *g);
}

extern "C" void JAXHAND_CAT(JAXHAND_LM_NAME, JAXHAND_VARIANT)(
    const Real* targets, const Real* rotations, const Real* weights, const Real* prior, const Real* q0,
    Real* q, int32_t* iters, bool* stationary, Real* tips, int64_t begin, int64_t end, const Geometry* g,
    const JaxhandLMSettingsT<Real>* settings) {
  lm_range(targets, rotations, weights, prior, q0, q, iters, stationary, tips, begin, end, *g, *settings);
}

extern "C" void JAXHAND_CAT(JAXHAND_SEED_NAME, JAXHAND_VARIANT)(const Real* targets, Real* q, int64_t begin,
                                                                  int64_t end, const Geometry* g,
                                                                  const JaxhandSeedSettingsT<Real>* settings) {
  seed_range(targets, q, begin, end, *g, *settings);
}

extern "C" void JAXHAND_CAT(JAXHAND_KEYPOINTS_NAME, JAXHAND_VARIANT)(
    const Real* y, const Real* w, const Real* prior, const Real* q0, const Real* s0, Real* q, Real* wrist,
    Real* resid, int32_t* code, int32_t* iters, Real* cost, int64_t begin, int64_t end, const Geometry* g,
    const KeypointSettings* settings) {
  keypoints_range(y, w, prior, q0, s0, q, wrist, resid, code, iters, cost, begin, end, *g, *settings);
}

extern "C" void JAXHAND_CAT(JAXHAND_MARKERS_NAME, JAXHAND_VARIANT)(
    const Real* y, const Real* w, const Real* prior, const Real* q0, const Real* s0, Real* q, Real* wrist,
    Real* resid, int32_t* code, int32_t* iters, Real* cost, int64_t begin, int64_t end, const Geometry* g,
    const KeypointSettings* settings, const MarkerLayout* layout) {
  markers_range(y, w, prior, q0, s0, q, wrist, resid, code, iters, cost, begin, end, *g, *settings, *layout);
}


#else  // the FFI handler and the dispatch

#include <cstdlib>
#include <functional>
#include <string>
#include <utility>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

using RangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int, float, int32_t*);
using AnalyticRangeFn = void (*)(const float*, const float*, float*, bool*, int64_t, int64_t, const JaxhandGeometry*);
using PositionsRangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, float, int32_t*);
using TipErrorsRangeFn = void (*)(const float*, const float*, float*, int64_t, int64_t, const JaxhandGeometry*);
using FramesRangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);
using PointsRangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*,
                              const JaxhandMarkerLayout*, int);  // a layout's points, or their Jacobian
using Jacobian64RangeFn = void (*)(const double*, double*, int64_t, int64_t, const JaxhandGeometryT<double>*,
                                   const JaxhandMarkerLayoutT<double>*, int);
using LMRangeFn = void (*)(const float*, const float*, const float*, const float*, const float*, float*, int32_t*,
                          bool*, float*, int64_t, int64_t, const JaxhandGeometry*, const JaxhandLMSettings*);
using SeedRangeFn = void (*)(const float*, float*, int64_t, int64_t, const JaxhandGeometry*,
                            const JaxhandSeedSettings*);
using LM64RangeFn = void (*)(const double*, const double*, const double*, const double*, const double*, double*,
                             int32_t*, bool*, double*, int64_t, int64_t, const JaxhandGeometryT<double>*,
                             const JaxhandLMSettingsT<double>*);
using Seed64RangeFn = void (*)(const double*, double*, int64_t, int64_t, const JaxhandGeometryT<double>*,
                               const JaxhandSeedSettingsT<double>*);
using Analytic64RangeFn = void (*)(const double*, const double*, double*, bool*, int64_t, int64_t,
                                   const JaxhandGeometryT<double>*);
using Keypoints64RangeFn = void (*)(const double*, const double*, const double*, const double*, const double*, double*,
                                    double*, double*, int32_t*, int32_t*, double*, int64_t, int64_t,
                                    const JaxhandGeometryT<double>*, const JaxhandKeypointSettingsT<double>*);
using Markers64RangeFn = void (*)(const double*, const double*, const double*, const double*, const double*, double*,
                                  double*, double*, int32_t*, int32_t*, double*, int64_t, int64_t,
                                  const JaxhandGeometryT<double>*, const JaxhandKeypointSettingsT<double>*,
                                  const JaxhandMarkerLayoutT<double>*);
using KeypointsRangeFn = void (*)(const float*, const float*, const float*, const float*, const float*, float*, float*,
                                 float*, int32_t*, int32_t*, float*, int64_t, int64_t, const JaxhandGeometry*,
                                 const JaxhandKeypointSettings*);
using MarkersRangeFn = void (*)(const float*, const float*, const float*, const float*, const float*, float*, float*,
                               float*, int32_t*, int32_t*, float*, int64_t, int64_t, const JaxhandGeometry*,
                               const JaxhandKeypointSettings*, const JaxhandMarkerLayout*);

#define JAXHAND_DECLARE_VARIANT(name)                                                                        \
  void jaxhand_poses_range_##name(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int, float,  \
                                  int32_t*);                                                                 \
  void jaxhand_positions_range_##name(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, float, \
                                      int32_t*);                                                             \
  void jaxhand_tip_errors_range_##name(const float*, const float*, float*, int64_t, int64_t,               \
                                       const JaxhandGeometry*);                                              \
  void jaxhand_frames_range_##name(const float*, float*, int64_t, int64_t, const JaxhandGeometry*, int);  \
  void jaxhand_points_range_##name(const float*, float*, int64_t, int64_t, const JaxhandGeometry*,         \
                                   const JaxhandMarkerLayout*, int);                                         \
  std::remove_pointer_t<PointsRangeFn> jaxhand_jacobian_range_##name;                                        \
  void jaxhand_analytic_range_##name(const float*, const float*, float*, bool*, int64_t, int64_t,            \
                                     const JaxhandGeometry*);                                                \
  void jaxhand_lm_range_##name(const float*, const float*, const float*, const float*, const float*, float*,       \
                                int32_t*, bool*, float*, int64_t, int64_t, const JaxhandGeometry*,                  \
                                const JaxhandLMSettings*);                                                          \
  void jaxhand_seed_range_##name(const float*, float*, int64_t, int64_t, const JaxhandGeometry*,                 \
                                 const JaxhandSeedSettings*);                                                   \
  void jaxhand_keypoints_range_##name(const float*, const float*, const float*, const float*, const float*, float*, \
                                      float*, float*, int32_t*, int32_t*, float*, int64_t, int64_t,                \
                                      const JaxhandGeometry*, const JaxhandKeypointSettings*);     \
  void jaxhand_markers_range_##name(const float*, const float*, const float*, const float*, const float*, float*,   \
                                    float*, float*, int32_t*, int32_t*, float*, int64_t, int64_t,                  \
                                    const JaxhandGeometry*, const JaxhandKeypointSettings*,                        \
                                    const JaxhandMarkerLayout*);                                                   \
  std::remove_pointer_t<LM64RangeFn> jaxhand_lm64_range_##name; /* the float64 build's */                       \
  std::remove_pointer_t<Seed64RangeFn> jaxhand_seed64_range_##name;                                              \
  std::remove_pointer_t<Analytic64RangeFn> jaxhand_analytic64_range_##name;                                      \
  std::remove_pointer_t<Keypoints64RangeFn> jaxhand_keypoints64_range_##name;                                    \
  std::remove_pointer_t<Markers64RangeFn> jaxhand_markers64_range_##name;                                       \
  std::remove_pointer_t<Jacobian64RangeFn> jaxhand_jacobian64_range_##name;
extern "C" {
JAXHAND_DECLARE_VARIANT(generic)
#if defined(JAXHAND_X86_VARIANTS)
JAXHAND_DECLARE_VARIANT(avx2)
JAXHAND_DECLARE_VARIANT(avx512f)
#endif
}

namespace {

struct Variant {
  RangeFn range;
  PositionsRangeFn positions;
  TipErrorsRangeFn tip_errors;
  FramesRangeFn frames;
  PointsRangeFn points;
  PointsRangeFn jacobian;
  AnalyticRangeFn analytic;
  LMRangeFn lm;
  SeedRangeFn seed;
  KeypointsRangeFn keypoints;
  MarkersRangeFn markers;
  LM64RangeFn lm64;  // float64
  Seed64RangeFn seed64;
  Analytic64RangeFn analytic64;
  Keypoints64RangeFn keypoints64;
  Markers64RangeFn markers64;
  Jacobian64RangeFn jacobian64;
  const char* name;
};

#define JAXHAND_VARIANT_ENTRY(name) \
  {jaxhand_poses_range_##name, jaxhand_positions_range_##name, jaxhand_tip_errors_range_##name, \
   jaxhand_frames_range_##name, jaxhand_points_range_##name, jaxhand_jacobian_range_##name,        \
   jaxhand_analytic_range_##name, jaxhand_lm_range_##name, jaxhand_seed_range_##name,             \
   jaxhand_keypoints_range_##name, jaxhand_markers_range_##name, jaxhand_lm64_range_##name,        \
   jaxhand_seed64_range_##name, jaxhand_analytic64_range_##name, jaxhand_keypoints64_range_##name, \
   jaxhand_markers64_range_##name, jaxhand_jacobian64_range_##name, #name}

// The widest variant this CPU runs, or a narrower one that JAXHAND_NATIVE_VARIANT names
// (for tests and comparisons; a name this CPU cannot run is ignored).
Variant pick_variant() {
  const char* asked = std::getenv("JAXHAND_NATIVE_VARIANT");
  const std::string want = asked ? asked : "";
  if (want == "generic") return JAXHAND_VARIANT_ENTRY(generic);
#if defined(JAXHAND_X86_VARIANTS)
  __builtin_cpu_init();
  // __builtin_cpu_supports also asks whether the OS saves the wide registers
  const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  if (want == "avx2" && avx2) return JAXHAND_VARIANT_ENTRY(avx2);
  if (__builtin_cpu_supports("avx512f") && avx2) return JAXHAND_VARIANT_ENTRY(avx512f);
  if (avx2) return JAXHAND_VARIANT_ENTRY(avx2);
#endif
  return JAXHAND_VARIANT_ENTRY(generic);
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

// Transparent huge pages for the whole 2 MiB pages of a large output, before its first
// write. XLA maps a large answer's buffer anew for each call, and where huge pages are
// given on request (THP "madvise", the usual setting) its first touch faulted 4 KiB at a
// time: at 1e6 hands most of a default call's time (NumPy asks the same for its own
// arrays). Only advice: nothing changes where the pages are already there or THP is off.
void advise_huge_pages(void* data, int64_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t{1} << 21;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(data) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(data) + static_cast<uintptr_t>(bytes)) & ~(kHuge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);
#else
  (void)data, (void)bytes;
#endif
}

using Geometry = JaxhandGeometry;

// One call's hands in chunks of kChunkBlocks * kB, shared by the calling thread and the
// pool tasks. Chunks are claimed from a counter, so the caller never waits for a task
// that has not started (the pool may be busy, or be the caller's own thread); a late
// task finds nothing left and returns. Held by shared_ptr because such a task may run
// after this call has returned.
struct Work {
  std::function<void(int64_t, int64_t)> range;  // hands [begin, end)
  int64_t n, chunks;
  std::atomic<int64_t> next{0}, done{0};
};

void run_chunks(Work& w) {
  const int64_t per = kChunkBlocks * kB;
  for (int64_t k; (k = w.next.fetch_add(1, std::memory_order_relaxed)) < w.chunks;) {
    w.range(k * per, std::min(w.n, (k + 1) * per));
    store_fence();
    w.done.fetch_add(1, std::memory_order_release);
  }
}

// range(begin, end) over n hands, split over XLA's intra-op pool and the calling thread
void run_parallel(ffi::ThreadPool& pool, int64_t n, std::function<void(int64_t, int64_t)> range) {
  auto w = std::make_shared<Work>();
  w->range = std::move(range);
  w->n = n;
  w->chunks = (n + kChunkBlocks * kB - 1) / (kChunkBlocks * kB);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), w->chunks) - 1;
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([w] { run_chunks(*w); });
  run_chunks(*w);
  while (w->done.load(std::memory_order_acquire) < w->chunks) std::this_thread::yield();
}

// The geometry buffers ((3,), (4, 4), (5, 4, 4)) as the kernels' struct; false on other sizes.
template <ffi::DataType DT = ffi::F32>
bool read_geometry(const ffi::Buffer<DT>& thumb, const ffi::Buffer<DT>& fingers, const ffi::Buffer<DT>& bases,
                   bool left, JaxhandGeometryT<ffi::NativeType<DT>>& g) {
  if (thumb.element_count() != 3 || fingers.element_count() != 16 || bases.element_count() != 80) return false;
  std::memcpy(g.thumb, thumb.typed_data(), sizeof(g.thumb));
  std::memcpy(g.fingers, fingers.typed_data(), sizeof(g.fingers));
  const auto* b = bases.typed_data();
  for (int f = 0; f < 5; ++f)
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 4; ++k) g.bases[f][r][k] = b[f * 16 + r * 4 + k];
  g.left = left;
  return true;
}

// read_geometry with the side from its sign ((), -1 for a left hand); an error message
// naming `what`, or empty.
template <ffi::DataType DT = ffi::F32>
std::string read_sided_geometry(const ffi::Buffer<DT>& thumb, const ffi::Buffer<DT>& fingers,
                                const ffi::Buffer<DT>& bases, const ffi::Buffer<DT>& side, const char* what,
                                JaxhandGeometryT<ffi::NativeType<DT>>& g) {
  if (side.element_count() != 1) return std::string("jaxhand ") + what + ": side must be a scalar";
  if (!read_geometry(thumb, fingers, bases, side.typed_data()[0] < 0.0f, g))
    return std::string("jaxhand ") + what + ": geometry must be (3,), (4, 4), (5, 4, 4)";
  return "";
}

// Fingertip poses (..., 5, 4, 4), or with `positions` their positions (..., 5, 3), of q
// (..., 24). With `bad`, the angles are checked too, in the registers the kernel loads
// them into (load_sincos): *bad 1 where one is NaN or beyond `limit` (the answer is then
// not used), else 0; the eager public call's value checks without a pass over q of their own.
ffi::Error fingertip_poses(ffi::ThreadPool& pool, const ffi::Buffer<ffi::F32>& thumb,
                           const ffi::Buffer<ffi::F32>& fingers, const ffi::Buffer<ffi::F32>& bases,
                           const ffi::Buffer<ffi::F32>& q, int32_t left, int32_t positions,
                           ffi::ResultBuffer<ffi::F32>& out, float limit, int32_t* bad) {
  Geometry g;
  if (!read_geometry(thumb, fingers, bases, left != 0, g))
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: geometry must be (3,), (4, 4), (5, 4, 4)");
  const auto qd = q.dimensions();
  if (qd.size() < 1 || qd.back() != kJ)
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: q must have shape (..., 24)");
  const int64_t n = q.element_count() / kJ;
  if (out->element_count() != n * (positions ? 15 : kOut))
    return ffi::Error::InvalidArgument("jaxhand fingertip poses: output must have shape (..., 5, 4, 4) or (..., 5, 3)");
  const float* qp = q.typed_data();
  float* op = out->typed_data();
  advise_huge_pages(op, out->element_count() * static_cast<int64_t>(sizeof(float)));
  // stream outputs too large to stay in the cache, where the stores can be aligned
  const int stream = n >= kStreamHands && reinterpret_cast<uintptr_t>(op) % 64 == 0;
  auto flag = bad ? std::make_shared<std::atomic<int32_t>>(0) : nullptr;  // shared with pool tasks
  run_parallel(pool, n, [qp, op, g, stream, positions, flag, limit](int64_t b, int64_t e) {
    int32_t found = 0;
    int32_t* check = flag ? &found : nullptr;
    if (positions)
      variant().positions(qp, op, b, e, &g, limit, check);
    else
      variant().range(qp, op, b, e, &g, stream, limit, check);
    if (found) flag->store(1, std::memory_order_relaxed);
  });
  if (bad) *bad = flag->load(std::memory_order_relaxed);  // run_parallel's wait ordered every store before
  return ffi::Error::Success();
}

ffi::Error FingertipPosesF32(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> thumb, ffi::Buffer<ffi::F32> fingers,
                             ffi::Buffer<ffi::F32> bases, ffi::Buffer<ffi::F32> q, int32_t left, int32_t positions,
                             ffi::ResultBuffer<ffi::F32> out) {
  return fingertip_poses(pool, thumb, fingers, bases, q, left, positions, out, 0.0f, nullptr);
}

// The same with the angles checked: a second result, () int32, 1 where one is NaN or
// beyond the attribute `limit`.
ffi::Error FingertipPosesCheckedF32(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> thumb,
                                    ffi::Buffer<ffi::F32> fingers, ffi::Buffer<ffi::F32> bases,
                                    ffi::Buffer<ffi::F32> q, int32_t left, int32_t positions, float limit,
                                    ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::S32> bad) {
  if (bad->element_count() != 1) return ffi::Error::InvalidArgument("jaxhand fingertip poses: the flag is a scalar");
  return fingertip_poses(pool, thumb, fingers, bases, q, left, positions, out, limit, bad->typed_data());
}

// Every joint frame: q (..., 24) -> (..., 24, 4, 4) (forward_kinematics).
ffi::Error JointFramesF32(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> thumb, ffi::Buffer<ffi::F32> fingers,
                          ffi::Buffer<ffi::F32> bases, ffi::Buffer<ffi::F32> q, int32_t left,
                          ffi::ResultBuffer<ffi::F32> out) {
  Geometry g;
  if (!read_geometry(thumb, fingers, bases, left != 0, g))
    return ffi::Error::InvalidArgument("jaxhand joint frames: geometry must be (3,), (4, 4), (5, 4, 4)");
  const int64_t n = q.element_count() / kJ;
  if (q.element_count() != n * kJ || out->element_count() != n * kFramesOut)
    return ffi::Error::InvalidArgument("jaxhand joint frames: shapes must be (n, 24) -> (n, 24, 4, 4)");
  const float* qp = q.typed_data();
  float* op = out->typed_data();
  advise_huge_pages(op, out->element_count() * static_cast<int64_t>(sizeof(float)));
  // streamed where the answer is too large for the cache (as the poses': 5 MB and more)
  const int stream = n * kFramesOut >= kStreamHands * kOut && reinterpret_cast<uintptr_t>(op) % 64 == 0;
  run_parallel(pool, n, [qp, op, g, stream](int64_t b, int64_t e) { variant().frames(qp, op, b, e, &g, stream); });
  return ffi::Error::Success();
}

// Fingertip errors: q_ref, q_rec (..., 24) -> each finger's fingertip distance (..., 5), mm.
ffi::Error TipErrorsF32(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> thumb, ffi::Buffer<ffi::F32> fingers,
                        ffi::Buffer<ffi::F32> bases, ffi::Buffer<ffi::F32> ref, ffi::Buffer<ffi::F32> rec,
                        int32_t left, ffi::ResultBuffer<ffi::F32> mm) {
  Geometry g;
  if (!read_geometry(thumb, fingers, bases, left != 0, g))
    return ffi::Error::InvalidArgument("jaxhand fingertip errors: geometry must be (3,), (4, 4), (5, 4, 4)");
  const int64_t n = ref.element_count() / kJ;
  if (ref.element_count() != n * kJ || rec.element_count() != n * kJ || mm->element_count() != n * 5)
    return ffi::Error::InvalidArgument("jaxhand fingertip errors: shapes must be (n, 24), (n, 24) -> (n, 5)");
  const float* a = ref.typed_data();
  const float* b = rec.typed_data();
  float* op = mm->typed_data();
  run_parallel(pool, n, [a, b, op, g](int64_t begin, int64_t end) { variant().tip_errors(a, b, op, begin, end, &g); });
  return ffi::Error::Success();
}

// Closed-form IK: geometry, the side's sign ((), -1 for a left hand), tip poses
// (..., 5, 4, 4) and CMC priors (..., 4) -> q (..., 24) and valid (..., 5).
template <ffi::DataType DT>
ffi::Error AnalyticIK(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
                      ffi::Buffer<DT> side, ffi::Buffer<DT> tips, ffi::Buffer<DT> prior, ffi::ResultBuffer<DT> q,
                      ffi::ResultBuffer<ffi::PRED> valid) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (auto bad = read_sided_geometry(thumb, fingers, bases, side, "analytic IK", g); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  const int64_t n = tips.element_count() / kOut;
  if (tips.element_count() != n * kOut || prior.element_count() != n * 4 || q->element_count() != n * kJ ||
      valid->element_count() != n * 5)
    return ffi::Error::InvalidArgument("jaxhand analytic IK: shapes must be (n, 5, 4, 4), (n, 4) -> (n, 24), (n, 5)");
  const T* tp = tips.typed_data();
  const T* pp = prior.typed_data();
  T* qp = q->typed_data();
  bool* vp = valid->typed_data();
  run_parallel(pool, n, [tp, pp, qp, vp, g](int64_t b, int64_t e) {
    if constexpr (DT == ffi::F64)
      variant().analytic64(tp, pp, qp, vp, b, e, &g);
    else
      variant().analytic(tp, pp, qp, vp, b, e, &g);
  });
  return ffi::Error::Success();
}

// The settings of solve_ik's LM from its buffers; an error message, or null.
template <ffi::DataType DT>
const char* read_lm_settings(const ffi::Buffer<DT>& lower, const ffi::Buffer<DT>& upper, const ffi::Buffer<DT>& C,
                             const ffi::Buffer<DT>& off, const ffi::Buffer<DT>& term_weights,
                             const ffi::Buffer<ffi::S32>& steps, JaxhandLMSettingsT<ffi::NativeType<DT>>& S) {
  using T = ffi::NativeType<DT>;
  if (lower.element_count() != kJ || upper.element_count() != kJ) return "the bounds must be (24,)";
  const int64_t rows = off.element_count();
  if (rows > kMaxCouplingRows || C.element_count() != rows * kJ) return "the coupling rows must be (m, 24), m <= 64";
  if (term_weights.element_count() != 3 || steps.element_count() != 1) return "the weights must be (3,), steps ()";
  std::memcpy(S.lower, lower.typed_data(), sizeof(S.lower));
  std::memcpy(S.upper, upper.typed_data(), sizeof(S.upper));
  const T pw = term_weights.typed_data()[0], cw = term_weights.typed_data()[1];
  S.pw2 = pw * pw;
  S.cw2 = cw * cw;
  S.rw = term_weights.typed_data()[2];
  S.steps = std::max<int32_t>(steps.typed_data()[0], 0);
  S.rows = static_cast<int32_t>(rows);
  const T* c = C.typed_data();
  for (int64_t k = 0; k < rows; ++k) {
    for (int j = 0; j < kJ; ++j) S.C[k][j] = c[k * kJ + j];
    S.off[k] = off.typed_data()[k];
    for (int f = 0; f < 5; ++f) {
      bool t = false;
      for (int i = 0; i < kCount[f]; ++i) t = t || S.C[k][kFirst[f] + i] != 0.0f;
      S.touch[k][f] = t;
    }
  }
  for (int i = 0; i < kJ; ++i)
    for (int j = 0; j < kJ; ++j) {
      T acc = 0;
      for (int64_t k = 0; k < rows; ++k) acc += S.C[k][i] * S.C[k][j];
      S.CtC[i][j] = acc;
    }
  return nullptr;
}

// solve_ik's block-Jacobi LM: geometry, the side's sign (()), target positions (n, 5, 3),
// their rotations (n, 5, 3, 3) for poses or (n, 0) for positions, weights (n, 5), priors
// and starts (n, 24), the joint bounds (24,), coupling rows (m, 24) and offsets (m,), the
// prior's, the rows' and the rotations' weights (3,), the step count (() int32) -> q (n,
// 24), the steps that changed it (n,), stationary fingers (n, 5), the fingertips at q
// (n, 5, 3). F32 or F64 throughout (the variant's float or double build).
template <ffi::DataType DT>
ffi::Error LM(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
              ffi::Buffer<DT> side, ffi::Buffer<DT> targets, ffi::Buffer<DT> rotations, ffi::Buffer<DT> weights,
              ffi::Buffer<DT> prior, ffi::Buffer<DT> q0, ffi::Buffer<DT> lower, ffi::Buffer<DT> upper,
              ffi::Buffer<DT> C, ffi::Buffer<DT> off, ffi::Buffer<DT> term_weights, ffi::Buffer<ffi::S32> steps,
              ffi::ResultBuffer<DT> q, ffi::ResultBuffer<ffi::S32> iters, ffi::ResultBuffer<ffi::PRED> stationary,
              ffi::ResultBuffer<DT> tips) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (auto bad = read_sided_geometry(thumb, fingers, bases, side, "LM", g); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  const int64_t n = q0.element_count() / kJ;
  if (q0.element_count() != n * kJ || targets.element_count() != n * 15 || weights.element_count() != n * 5 ||
      prior.element_count() != n * kJ || q->element_count() != n * kJ || iters->element_count() != n ||
      stationary->element_count() != n * 5 || tips->element_count() != n * 15 ||
      (rotations.element_count() != 0 && rotations.element_count() != n * 45))
    return ffi::Error::InvalidArgument("jaxhand LM: shapes must be (n, 5, 3), (n, 5, 3, 3) or (n, 0), (n, 5), "
                                       "(n, 24), (n, 24) -> (n, 24), (n,), (n, 5), (n, 5, 3)");
  // shared with pool tasks that may outlive this call (run_parallel)
  auto S = std::make_shared<JaxhandLMSettingsT<T>>();
  if (const char* bad = read_lm_settings(lower, upper, C, off, term_weights, steps, *S))
    return ffi::Error::InvalidArgument(std::string("jaxhand LM: ") + bad);
  const T *tp = targets.typed_data(), *wp = weights.typed_data(), *pp = prior.typed_data(), *sp = q0.typed_data();
  const T* rp = rotations.element_count() ? rotations.typed_data() : nullptr;  // null: positions
  T* qp = q->typed_data();
  int32_t* ip = iters->typed_data();
  bool* vp = stationary->typed_data();
  T* op = tips->typed_data();
  run_parallel(pool, n, [=](int64_t b, int64_t e) {
    if constexpr (DT == ffi::F64)
      variant().lm64(tp, rp, wp, pp, sp, qp, ip, vp, op, b, e, &g, S.get());
    else
      variant().lm(tp, rp, wp, pp, sp, qp, ip, vp, op, b, e, &g, S.get());
  });
  return ffi::Error::Success();
}

// solve_ik's closed-form seed for positions: geometry, the side's sign (()), targets
// (n, 5, 3), the joint bounds (24,), each finger's coupling ratio (5,) -> q (n, 24); F32 or F64.
template <ffi::DataType DT>
ffi::Error SeedPositions(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
                         ffi::Buffer<DT> side, ffi::Buffer<DT> targets, ffi::Buffer<DT> lower, ffi::Buffer<DT> upper,
                         ffi::Buffer<DT> ratios, ffi::ResultBuffer<DT> q) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (auto bad = read_sided_geometry(thumb, fingers, bases, side, "seed", g); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  const int64_t n = q->element_count() / kJ;
  if (q->element_count() != n * kJ || targets.element_count() != n * 15 || lower.element_count() != kJ ||
      upper.element_count() != kJ || ratios.element_count() != 5)
    return ffi::Error::InvalidArgument("jaxhand seed: shapes must be (n, 5, 3), (24,), (24,), (5,) -> (n, 24)");
  JaxhandSeedSettingsT<T> S;
  std::memcpy(S.lower, lower.typed_data(), sizeof(S.lower));
  std::memcpy(S.upper, upper.typed_data(), sizeof(S.upper));
  std::memcpy(S.ratios, ratios.typed_data(), sizeof(S.ratios));
  for (int f = 1; f < 5; ++f)
    for (int i = 0; i < 3; ++i) {
      const T lo = S.lower[kFirst[f]], t1 = lo + T(0.5) * static_cast<T>(i) * (S.upper[kFirst[f]] - lo);
      S.cmc[f - 1][i] = t1;
      S.cmc_cos[f - 1][i] = std::cos(t1);
      S.cmc_sin[f - 1][i] = std::sin(t1);
    }
  const T* tp = targets.typed_data();
  T* qp = q->typed_data();
  run_parallel(pool, n, [=](int64_t b, int64_t e) {
    if constexpr (DT == ffi::F64)
      variant().seed64(tp, qp, b, e, &g, &S);
    else
      variant().seed(tp, qp, b, e, &g, &S);
  });
  return ffi::Error::Success();
}

// What a keypoint or marker batch shares: the joint bounds (24,), the prior's weight and the
// poor-fit threshold in mm (2,), warm, the LM step count and the restart's step (3,) int32.
// Held by shared_ptr: pool tasks (run_parallel) may read it after the call returns.
template <ffi::DataType DT>
std::shared_ptr<JaxhandKeypointSettingsT<ffi::NativeType<DT>>> point_settings(const ffi::Buffer<DT>& lower,
                                                                              const ffi::Buffer<DT>& upper,
                                                                              const ffi::Buffer<DT>& params,
                                                                              const ffi::Buffer<ffi::S32>& flags) {
  auto S = std::make_shared<JaxhandKeypointSettingsT<ffi::NativeType<DT>>>();
  std::memcpy(S->lower, lower.typed_data(), sizeof(S->lower));
  std::memcpy(S->upper, upper.typed_data(), sizeof(S->upper));
  const auto pw = params.typed_data()[0];
  S->pw2 = pw * pw;
  S->poor_fit_mm = params.typed_data()[1];
  S->warm = flags.typed_data()[0] != 0;
  S->steps = std::max<int32_t>(flags.typed_data()[1], 0);
  S->restart_at = flags.typed_data()[2];
  return S;
}

// solve_keypoints: geometry, the side's sign (()), points (n, 21, 3; NaN: missing), weights
// (n, 21), priors and warm starts (n, 24), warm start poses (n, 12: R's rows, t), the joint
// bounds (24,), the prior's weight and the poor-fit threshold in mm (2,), warm, the LM
// step count and the restart's step (3,) int32 -> angles (n, 24), wrist frames (n, 4, 4), residuals in mm (n, 21),
// result codes, accepted steps (n,) int32, costs (n,). F32 or F64 (but the int32 flags).
template <ffi::DataType DT>
ffi::Error Keypoints(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
                     ffi::Buffer<DT> side, ffi::Buffer<DT> points, ffi::Buffer<DT> weights, ffi::Buffer<DT> prior,
                     ffi::Buffer<DT> q0, ffi::Buffer<DT> s0, ffi::Buffer<DT> lower, ffi::Buffer<DT> upper,
                     ffi::Buffer<DT> params, ffi::Buffer<ffi::S32> flags, ffi::ResultBuffer<DT> q,
                     ffi::ResultBuffer<DT> wrist, ffi::ResultBuffer<DT> resid, ffi::ResultBuffer<ffi::S32> code,
                     ffi::ResultBuffer<ffi::S32> iters, ffi::ResultBuffer<DT> cost) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (auto bad = read_sided_geometry(thumb, fingers, bases, side, "keypoints", g); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  const int64_t n = q->element_count() / kJ;
  if (q->element_count() != n * kJ || points.element_count() != n * 63 || weights.element_count() != n * 21 ||
      prior.element_count() != n * kJ || q0.element_count() != n * kJ || s0.element_count() != n * 12 ||
      wrist->element_count() != n * 16 || resid->element_count() != n * 21 || code->element_count() != n ||
      iters->element_count() != n || cost->element_count() != n || lower.element_count() != kJ ||
      upper.element_count() != kJ || params.element_count() != 2 || flags.element_count() != 3)
    return ffi::Error::InvalidArgument("jaxhand keypoints: shapes must be (n, 21, 3), (n, 21), (n, 24), (n, 24), "
                                       "(n, 12), (24,), (24,), (2,), (3,)");
  auto S = point_settings(lower, upper, params, flags);
  const T *yp = points.typed_data(), *wp = weights.typed_data(), *pp = prior.typed_data(), *qp0 = q0.typed_data(),
          *sp0 = s0.typed_data();
  T *qp = q->typed_data(), *wr = wrist->typed_data(), *rp = resid->typed_data(), *cp = cost->typed_data();
  int32_t *codep = code->typed_data(), *ip = iters->typed_data();
  run_parallel(pool, n, [=](int64_t b, int64_t e) {
    if constexpr (DT == ffi::F64)
      variant().keypoints64(yp, wp, pp, qp0, sp0, qp, wr, rp, codep, ip, cp, b, e, &g, S.get());
    else
      variant().keypoints(yp, wp, pp, qp0, sp0, qp, wr, rp, codep, ip, cp, b, e, &g, S.get());
  });
  return ffi::Error::Success();
}

// A marker layout from its buffers (kMarkerLayoutInts int32: palm flags, counts, indices,
// frames; kMarkerLayoutFloats in DT: palm points, offsets: JaxhandMarkerLayout's fields
// in order); an error message naming `what`, or empty. A layout the kernels would read
// out of bounds is refused, never run.
template <ffi::DataType DT>
std::string read_marker_layout(const ffi::Buffer<ffi::S32>& ilayout, const ffi::Buffer<DT>& flayout, const char* what,
                               JaxhandMarkerLayoutT<ffi::NativeType<DT>>& lay) {
  const std::string name = std::string("jaxhand ") + what + ": ";
  if (ilayout.element_count() != kMarkerLayoutInts || flayout.element_count() != kMarkerLayoutFloats)
    return name + "the layout must be (" + std::to_string(kMarkerLayoutInts) + ",) int32 and (" +
           std::to_string(kMarkerLayoutFloats) + ",) floats";
  const int32_t* il = ilayout.typed_data();
  std::memcpy(lay.palm, il, sizeof(lay.palm));
  std::memcpy(lay.count, il + kMaxMarkers, sizeof(lay.count));
  std::memcpy(lay.index, il + kMaxMarkers + 5, sizeof(lay.index));
  std::memcpy(lay.frame, il + kMaxMarkers + 5 + 5 * kMaxFingerMarkers, sizeof(lay.frame));
  std::memcpy(lay.palm_model, flayout.typed_data(), sizeof(lay.palm_model));
  std::memcpy(lay.offset, flayout.typed_data() + 3 * kMaxMarkers, sizeof(lay.offset));
  for (int f = 0; f < 5; ++f) {
    if (lay.count[f] < 0 || lay.count[f] > kMaxFingerMarkers) return name + "a finger's marker count is out of range";
    for (int i = 0; i < lay.count[f]; ++i)
      if (lay.index[f][i] < 0 || lay.index[f][i] >= kMaxMarkers || lay.frame[f][i] < 0 ||
          lay.frame[f][i] >= kCount[f])
        return name + "a marker's index or frame is out of range";
  }
  return "";
}

// A layout's points: q (n, 24) and the layout's buffers (read_marker_layout) -> (n, m, 3),
// m <= kMaxMarkers (a point the layout does not name: zero); with `jacobian`, their
// Jacobian in the angles, (n, m, 3, 24), in DT (float32 or float64; the points are float32
// only). The Jacobian has its own handlers: a library built before them lacks the symbols,
// and jaxhand then runs the XLA program.
template <bool jacobian, ffi::DataType DT = ffi::F32>
ffi::Error LayoutPoints(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
                        ffi::Buffer<DT> q, ffi::Buffer<ffi::S32> ilayout, ffi::Buffer<DT> flayout, int32_t left,
                        ffi::ResultBuffer<DT> out) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (!read_geometry(thumb, fingers, bases, left != 0, g))
    return ffi::Error::InvalidArgument("jaxhand layout points: geometry must be (3,), (4, 4), (5, 4, 4)");
  auto lay = std::make_shared<JaxhandMarkerLayoutT<T>>();  // shared with pool tasks
  if (auto bad = read_marker_layout(ilayout, flayout, "layout points", *lay); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  const auto od = out->dimensions();
  const int64_t n = q.element_count() / kJ;
  const size_t point_axis = jacobian ? 3 : 2;  // (n, m, 3) or (n, m, 3, 24)
  const int m = od.size() >= point_axis ? static_cast<int>(od[od.size() - point_axis]) : -1;
  const int64_t per_point = jacobian ? 3 * kJ : 3;
  if (q.element_count() != n * kJ || od.size() < point_axis || m < 0 || m > kMaxMarkers ||
      od[od.size() - point_axis + 1] != 3 || (jacobian && od.back() != kJ) ||
      out->element_count() != n * per_point * m)
    return ffi::Error::InvalidArgument("jaxhand layout points: shapes must be (n, 24) -> (n, m, 3) or, with the "
                                       "Jacobian, (n, m, 3, 24), m <= " + std::to_string(kMaxMarkers));
  for (int f = 0; f < 5; ++f)
    for (int i = 0; i < lay->count[f]; ++i)
      if (lay->index[f][i] >= m) return ffi::Error::InvalidArgument("jaxhand layout points: a point's index is >= m");
  const T* qp = q.typed_data();
  T* op = out->typed_data();
  run_parallel(pool, n, [qp, op, g, lay, m](int64_t b, int64_t e) {
    if constexpr (!jacobian)
      variant().points(qp, op, b, e, &g, lay.get(), m);
    else if constexpr (DT == ffi::F32)
      variant().jacobian(qp, op, b, e, &g, lay.get(), m);
    else
      variant().jacobian64(qp, op, b, e, &g, lay.get(), m);
  });
  return ffi::Error::Success();
}

// solve_markers: as Keypoints with kMaxMarkers points a frame (padded: NaN, weight 0),
// then the marker layout as kMarkerLayoutInts int32 (palm flags, counts, indices, frames) and
// kMarkerLayoutFloats in DT (palm points, offsets), JaxhandMarkerLayout's fields in order.
template <ffi::DataType DT>
ffi::Error Markers(ffi::ThreadPool pool, ffi::Buffer<DT> thumb, ffi::Buffer<DT> fingers, ffi::Buffer<DT> bases,
                   ffi::Buffer<DT> side, ffi::Buffer<DT> points, ffi::Buffer<DT> weights, ffi::Buffer<DT> prior,
                   ffi::Buffer<DT> q0, ffi::Buffer<DT> s0, ffi::Buffer<DT> lower, ffi::Buffer<DT> upper,
                   ffi::Buffer<DT> params, ffi::Buffer<ffi::S32> flags, ffi::Buffer<ffi::S32> ilayout,
                   ffi::Buffer<DT> flayout, ffi::ResultBuffer<DT> q, ffi::ResultBuffer<DT> wrist,
                   ffi::ResultBuffer<DT> resid, ffi::ResultBuffer<ffi::S32> code, ffi::ResultBuffer<ffi::S32> iters,
                   ffi::ResultBuffer<DT> cost) {
  using T = ffi::NativeType<DT>;
  JaxhandGeometryT<T> g;
  if (auto bad = read_sided_geometry(thumb, fingers, bases, side, "markers", g); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  constexpr int m = kMaxMarkers;
  const int64_t n = q->element_count() / kJ;
  if (q->element_count() != n * kJ || points.element_count() != n * m * 3 || weights.element_count() != n * m ||
      prior.element_count() != n * kJ || q0.element_count() != n * kJ || s0.element_count() != n * 12 ||
      wrist->element_count() != n * 16 || resid->element_count() != n * m || code->element_count() != n ||
      iters->element_count() != n || cost->element_count() != n || lower.element_count() != kJ ||
      upper.element_count() != kJ || params.element_count() != 2 || flags.element_count() != 3 ||
      ilayout.element_count() != kMarkerLayoutInts || flayout.element_count() != kMarkerLayoutFloats)
    return ffi::Error::InvalidArgument("jaxhand markers: shapes must be (n, " + std::to_string(m) + ", 3), (n, " +
                                       std::to_string(m) + "), (n, 24), (n, 24), (n, 12), (24,), (24,), (2,), (3,), (" +
                                       std::to_string(kMarkerLayoutInts) + ",), (" +
                                       std::to_string(kMarkerLayoutFloats) + ",)");
  auto lay = std::make_shared<JaxhandMarkerLayoutT<T>>();  // shared with pool tasks, as the settings
  if (auto bad = read_marker_layout(ilayout, flayout, "markers", *lay); !bad.empty())
    return ffi::Error::InvalidArgument(bad);
  auto S = point_settings(lower, upper, params, flags);
  const T *yp = points.typed_data(), *wp = weights.typed_data(), *pp = prior.typed_data(), *qp0 = q0.typed_data(),
          *sp0 = s0.typed_data();
  T *qp = q->typed_data(), *wr = wrist->typed_data(), *rp = resid->typed_data(), *cp = cost->typed_data();
  int32_t *codep = code->typed_data(), *ip = iters->typed_data();
  run_parallel(pool, n, [=](int64_t b, int64_t e) {
    if constexpr (DT == ffi::F64)
      variant().markers64(yp, wp, pp, qp0, sp0, qp, wr, rp, codep, ip, cp, b, e, &g, S.get(), lay.get());
    else
      variant().markers(yp, wp, pp, qp0, sp0, qp, wr, rp, codep, ip, cp, b, e, &g, S.get(), lay.get());
  });
  return ffi::Error::Success();
}

// The float32 closed forms' first arguments: the pool, then the geometry (thumb, fingers, bases).
auto bind_with_geometry() {
  using F32 = ffi::Buffer<ffi::F32>;
  return ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<F32>().Arg<F32>().Arg<F32>();
}

// A layout's kernels (its points, their Jacobian) in DT: the geometry, q, the layout's
// integers and floats, the side
template <ffi::DataType DT = ffi::F32>
auto bind_layout() {
  using B = ffi::Buffer<DT>;
  return ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().template Arg<B>().template Arg<B>().template Arg<B>()
      .template Arg<B>().template Arg<ffi::Buffer<ffi::S32>>().template Arg<B>().template Attr<int32_t>("left")
      .template Ret<B>();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandFingertipPosesF32, FingertipPosesF32,
                              bind_with_geometry()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Attr<int32_t>("left")
                                  .Attr<int32_t>("positions")
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandFingertipPosesCheckedF32, FingertipPosesCheckedF32,
                              bind_with_geometry()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Attr<int32_t>("left")
                                  .Attr<int32_t>("positions")
                                  .Attr<float>("limit")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandJointFramesF32, JointFramesF32,
                              bind_with_geometry()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q
                                  .Attr<int32_t>("left")
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandLayoutPointsF32, LayoutPoints<false>, bind_layout());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandLayoutJacobianF32, (LayoutPoints<true, ffi::F32>), bind_layout<ffi::F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandLayoutJacobianF64, (LayoutPoints<true, ffi::F64>), bind_layout<ffi::F64>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandTipErrorsF32, TipErrorsF32,
                              bind_with_geometry()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q_ref
                                  .Arg<ffi::Buffer<ffi::F32>>()  // q_rec
                                  .Attr<int32_t>("left")
                                  .Ret<ffi::Buffer<ffi::F32>>());

// the analytic IK's, the LM's, the seed's and the point solvers' first arguments, in DT: the
// geometry, the side's sign, the targets (tip poses or positions; keypoints or markers)
template <ffi::DataType DT>
auto bind_sided_targets() {
  using B = ffi::Buffer<DT>;
  return ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().template Arg<B>().template Arg<B>().template Arg<B>().template Arg<B>()
      .template Arg<B>();
}

template <ffi::DataType DT>
auto bind_lm() {
  using B = ffi::Buffer<DT>;
  return bind_sided_targets<DT>()
      .template Arg<B>()  // the targets' rotations (poses)
      .template Arg<B>()  // weights
      .template Arg<B>()  // priors
      .template Arg<B>()  // starts
      .template Arg<B>()  // lower bounds
      .template Arg<B>()  // upper bounds
      .template Arg<B>()  // coupling rows
      .template Arg<B>()  // their offsets
      .template Arg<B>()  // prior, coupling and rotation weights
      .template Arg<ffi::Buffer<ffi::S32>>()  // steps
      .template Ret<B>()
      .template Ret<ffi::Buffer<ffi::S32>>()
      .template Ret<ffi::Buffer<ffi::PRED>>()
      .template Ret<B>();
}

template <ffi::DataType DT>
auto bind_seed() {
  using B = ffi::Buffer<DT>;
  return bind_sided_targets<DT>()
      .template Arg<B>()  // lower bounds
      .template Arg<B>()  // upper bounds
      .template Arg<B>()  // coupling ratios
      .template Ret<B>();
}

template <ffi::DataType DT>
auto bind_analytic() {
  return bind_sided_targets<DT>()
      .template Arg<ffi::Buffer<DT>>()  // CMC priors
      .template Ret<ffi::Buffer<DT>>()
      .template Ret<ffi::Buffer<ffi::PRED>>();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandAnalyticIKF32, AnalyticIK<ffi::F32>, bind_analytic<ffi::F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandAnalyticIKF64, AnalyticIK<ffi::F64>, bind_analytic<ffi::F64>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandLMF32, LM<ffi::F32>, bind_lm<ffi::F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandLMF64, LM<ffi::F64>, bind_lm<ffi::F64>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandSeedPositionsF32, SeedPositions<ffi::F32>, bind_seed<ffi::F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandSeedPositionsF64, SeedPositions<ffi::F64>, bind_seed<ffi::F64>());

// The keypoint and marker handlers' arguments (the marker layout's two come after them),
// and their results
template <ffi::DataType DT>
auto bind_point_args() {
  using B = ffi::Buffer<DT>;
  return bind_sided_targets<DT>()              // the geometry, the side's sign, the points
      .template Arg<B>()                       // weights
      .template Arg<B>()                       // priors
      .template Arg<B>()                       // warm-start angles
      .template Arg<B>()                       // warm-start poses
      .template Arg<B>()                       // lower bounds
      .template Arg<B>()                       // upper bounds
      .template Arg<B>()                       // prior weight, poor-fit threshold (mm)
      .template Arg<ffi::Buffer<ffi::S32>>();  // warm, steps, restart_at
}

template <ffi::DataType DT, class Binding>
auto point_results(Binding binding) {
  using B = ffi::Buffer<DT>;
  using S32 = ffi::Buffer<ffi::S32>;
  return std::move(binding)  // a binding is consumed as it grows
      .template Ret<B>()       // angles
      .template Ret<B>()       // wrist frames
      .template Ret<B>()       // residuals (mm)
      .template Ret<S32>()     // result codes
      .template Ret<S32>()     // accepted steps
      .template Ret<B>();      // costs
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandKeypointsF32, Keypoints<ffi::F32>,
                              point_results<ffi::F32>(bind_point_args<ffi::F32>()));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandKeypointsF64, Keypoints<ffi::F64>,
                              point_results<ffi::F64>(bind_point_args<ffi::F64>()));

// the markers' layout after the keypoints' arguments: its integers, its palm points and offsets
template <ffi::DataType DT>
auto bind_marker_args() {
  return bind_point_args<DT>().template Arg<ffi::Buffer<ffi::S32>>().template Arg<ffi::Buffer<DT>>();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandMarkersF32, Markers<ffi::F32>,
                              point_results<ffi::F32>(bind_marker_args<ffi::F32>()));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxhandMarkersF64, Markers<ffi::F64>,
                              point_results<ffi::F64>(bind_marker_args<ffi::F64>()));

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
  variant().range(q, out, 0, n, g, 0, 0.0f, nullptr);
  return -1;
}

// Closed-form IK of n hands on the calling thread (jaxhand.RealTimeHand): tip poses
// (n, 5, 4, 4) and CMC priors (n, 4) -> q (n, 24), valid (n, 5); the side is g->left.
extern "C" void JaxhandAnalyticIK(const float* tips, const float* prior, float* q, bool* valid, int64_t n,
                                  const JaxhandGeometry* g) {
  variant().analytic(tips, prior, q, valid, 0, n, g);
}

#endif  // JAXHAND_VARIANT
