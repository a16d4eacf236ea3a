// The persistence filter's update (tempjax/models/persistence.py, `_update`) as a CPU kernel: per
// feature, its observations folded in step order into the log-space recursion
//   r_n = log(p(y_n | gone) / p(y_n | exists)) + logaddexp(r_{n-1}, log(S(t_{n-1}) - S(t_n))),
// with log S from log E1 (tempjax/_special.py's series and rational form), the vanishing
// probability of a short interval by Simpson's rule on the prior's density, the start set by the
// first valid observation: the pure-JAX kernel's recursion, branches and float32 storage, with
// fewer transcendental functions per step, which changes results by float32 roundings: one
// logarithm and one division for log S, computed only at steps where an interval is long (a
// short one needs none; log S at the latest observation is caught up later), the vanishing
// probability in linear space relative to a log-space factor (Simpson's sum relative to
// e^(-lambda_l t), or 1 - S(t_n) / S(t_{n-1})), folded into the logaddexp with one exponential
// and one logarithm, the density's exponential shared with the next step's Simpson middle and
// skipped where it cannot change the density (lambda_u t > 36).
//
// Features step together in blocks of one vector register (GCC vector extensions: 16 lanes with
// AVX-512, 8 with AVX, 4 with SSE), with vectorisable log / exp of their own (libm's are scalar
// calls); each block's observations are first transposed into step-major tiles that stay in the
// L1 cache. Included by kernels.cc, after ParallelFor.
#ifndef TEMPJAX_NATIVE_PERSISTENCE_H_
#define TEMPJAX_NATIVE_PERSISTENCE_H_

#include <cstdint>
#include <cstring>
#include <limits>

#include "xla/ffi/api/ffi.h"

namespace {
namespace persistence {

// One vector register of floats per value.
#if defined(__AVX512F__)
constexpr int kLanes = 16;
#elif defined(__AVX__)
constexpr int kLanes = 8;
#else
constexpr int kLanes = 4;
#endif
constexpr int64_t kTile = 256;  // steps per transposed tile: at most 16 x 256 x 9 bytes, in L1

typedef float Vf __attribute__((vector_size(kLanes * sizeof(float))));
typedef int32_t Vi __attribute__((vector_size(kLanes * sizeof(int32_t))));

[[gnu::always_inline]] inline Vf Splat(float value) { return Vf{} + value; }
[[gnu::always_inline]] inline Vf Select(Vi condition, Vf yes, Vf no) {
  return condition ? yes : no;
}
// A NaN `a` propagates, as in jnp.minimum / jnp.maximum.
[[gnu::always_inline]] inline Vf Min(Vf a, Vf b) { return a > b ? b : a; }
[[gnu::always_inline]] inline Vf Max(Vf a, Vf b) { return a < b ? b : a; }
[[gnu::always_inline]] inline bool Any(Vi condition) {
  int32_t any = 0;
  for (int lane = 0; lane < kLanes; ++lane) any |= condition[lane];
  return any != 0;
}
[[gnu::always_inline]] inline Vf Abs(Vf x) { return (Vf)((Vi)x & 0x7fffffff); }

constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kNan = std::numeric_limits<float>::quiet_NaN();

// Natural logarithm (Cephes' logf, within 1 ulp) of a positive finite x whose bits are those of
// a normal float32 divided by 2^adjust (adjust 23 for a subnormal scaled by 2^23, else 0).
[[gnu::always_inline]] inline Vf LogCore(Vf x, Vi adjust) {
  const Vi bits = (Vi)x;
  Vi exponent = ((bits >> 23) & 0xff) - 126 - adjust;  // x = m 2^exponent, m in [0.5, 1)
  Vf m = (Vf)((bits & 0x007fffff) | 0x3f000000);
  const Vi low = m < 0.707106781186547524f;
  exponent = low ? exponent - 1 : exponent;
  m = Select(low, m + m - 1.0f, m - 1.0f);  // in [sqrt(1/2) - 1, sqrt(2) - 1)
  const Vf z = m * m;
  Vf y = Splat(7.0376836292e-2f);
  y = y * m - 1.1514610310e-1f;
  y = y * m + 1.1676998740e-1f;
  y = y * m - 1.2420140846e-1f;
  y = y * m + 1.4249322787e-1f;
  y = y * m - 1.6668057665e-1f;
  y = y * m + 2.0000714765e-1f;
  y = y * m - 2.4999993993e-1f;
  y = y * m + 3.3333331174e-1f;
  y = y * m * z;
  const Vf e = __builtin_convertvector(exponent, Vf);
  y = y + e * -2.12194440e-4f - 0.5f * z;
  return m + y + e * 0.693359375f;
}

// log x for a normal finite x > 0 (arguments known to be, such as 1 + y for y in [0, 1]).
[[gnu::always_inline]] inline Vf LogNormal(Vf x) { return LogCore(x, Vi{}); }

// log x for a finite x > 0, subnormals included (scaled into the normal range first).
[[gnu::always_inline]] inline Vf LogPositive(Vf x) {
  const Vi subnormal = x < std::numeric_limits<float>::min();
  return LogCore(Select(subnormal, x * 8388608.0f, x), subnormal & 23);  // 2^23
}

// Natural logarithm, within 1 ulp: -inf at 0, NaN below 0 and for NaN, +inf at +inf.
[[gnu::always_inline]] inline Vf Log(Vf x) {
  Vf result = LogPositive(x);
  result = Select(x == kInf, Splat(kInf), result);
  result = Select(x == 0.0f, Splat(-kInf), result);
  return Select((x < 0.0f) | (x != x), Splat(kNan), result);
}

// e^x (Cephes' expf, within 1-2 ulp) for x in [-88, 88]; below -87.3 (float32's normal range)
// a subnormal, or 0 where the scale 2^n is 2^-127 (its exponent field 0).
[[gnu::always_inline]] inline Vf ExpCore(Vf x) {
  const Vf t = x * 1.44269504088896341f + 0.5f;
  Vi n = __builtin_convertvector(t, Vi);  // truncates: floor below
  n = (__builtin_convertvector(n, Vf) > t) ? n - 1 : n;
  const Vf nf = __builtin_convertvector(n, Vf);
  const Vf r = x - nf * 0.693359375f + nf * 2.12194440e-4f;
  Vf p = Splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  return p * (Vf)((n + 127) << 23);
}

// e^x; 0 below -87.3 (float32's normal range), +inf above 88.7, NaN for NaN.
[[gnu::always_inline]] inline Vf Exp(Vf x) {
  Vf result = ExpCore(Max(Min(x, Splat(88.0f)), Splat(-88.0f)));
  result = Select(x > 88.7228391f, Splat(kInf), result);
  result = Select(x < -87.3365447f, Splat(0.0f), result);
  return Select(x != x, x, result);
}

// e^x for x <= 0 or -inf (not NaN), without Exp's checks (below -87.3 a subnormal or 0).
[[gnu::always_inline]] inline Vf ExpNonPositive(Vf x) { return ExpCore(Max(x, Splat(-88.0f))); }

// e^x for |x| <= 0.1: Taylor's polynomial of degree 5 (next term < 2e-9 relative).
[[gnu::always_inline]] inline Vf ExpSmall(Vf x) {
  Vf p = Splat(1.0f / 120.0f);
  p = p * x + 1.0f / 24.0f;
  p = p * x + 1.0f / 6.0f;
  p = p * x + 0.5f;
  p = p * x + 1.0f;
  return p * x + 1.0f;
}

// (e^x - 1) / x for |x| <= 1/2: Taylor's polynomial of degree 7 (next term < 1e-8 relative).
[[gnu::always_inline]] inline Vf Expm1OverX(Vf x) {
  Vf p = Splat(1.0f / 40320.0f);
  p = p * x + 1.0f / 5040.0f;
  p = p * x + 1.0f / 720.0f;
  p = p * x + 1.0f / 120.0f;
  p = p * x + 1.0f / 24.0f;
  p = p * x + 1.0f / 6.0f;
  p = p * x + 0.5f;
  return p * x + 1.0f;
}

// 1 - e^-y for y >= 0 given e^-y (`exp_minus_y`), as -Expm1(-y) (its polynomial only where a
// lane needs it).
[[gnu::always_inline]] inline Vf OneMinusExpMinus(Vf y, Vf exp_minus_y) {
  const Vi small = y <= 0.5f;
  const Vf result = 1.0f - exp_minus_y;
  return Any(small) ? Select(small, Expm1OverX(-y) * y, result) : result;
}

// logaddexp(r, k + log g) for g >= 0 (a probability in linear space, relative to e^k): for
// q = r - k >= 0 r + log(1 + g e^-q), below k + log(e^q + g), one exponential and one logarithm
// of a number in (0, 2.3] (0 only with g = 0). g = 0 leaves r as it is; r = -inf gives
// k + log g, r = +inf +inf, and NaN in r, k or g gives NaN (through e^-|q|).
[[gnu::always_inline]] inline Vf LogAddScaled(Vf r, Vf k, Vf g) {
  const Vf q = r - k;
  const Vf e = ExpNonPositive(-Abs(q));
  const Vi above = q >= 0.0f;
  const Vf inner = Select(above, g * e + 1.0f, e + g);
  const Vf sum = Select(above, r, k) + LogPositive(inner);
  return Select(g == 0.0f, r, Select(inner != inner, inner, sum));
}

// E1(x) = (n / d) e^c, given log x and u = 1 / max(x, 1): (n, d, c) of _special.log_e1's
// series (x <= 1: d = 1, c = 0) or rational form (x > 1: c = -x - log x), so that
// log E1(x) = log(n / d) + c.
struct E1Parts {
  Vf n, d, c;
};

// The series, for x <= 1.
[[gnu::always_inline]] inline Vf E1Series(Vf x, Vf log_x) {
  // The series' terms beyond x^10 / (10 10!) are below 3e-9 for x <= 1.
  static constexpr float kEin[] = {1.0f, -1.0f / 4.0f, 1.0f / 18.0f, -1.0f / 96.0f,
                                   1.0f / 600.0f, -1.0f / 4320.0f, 1.0f / 35280.0f,
                                   -1.0f / 322560.0f, 1.0f / 3265920.0f, -1.0f / 36288000.0f};
  const Vf below = Min(x, Splat(1.0f));
  Vf ein = Splat(kEin[9]);
  for (int k = 8; k >= 0; --k) ein = ein * below + kEin[k];
  return -0.5772156649015329f - Min(log_x, Splat(0.0f)) + below * ein;
}

// The rational form, for x > 1.
[[gnu::always_inline]] inline E1Parts E1Rational(Vf x, Vf log_x, Vf u) {
  const Vf numerator = (((0.2677737343f * u + 8.6347608925f) * u + 18.0590169730f) * u +
                        8.5733287401f) * u + 1.0f;
  const Vf denominator = (((3.9584969228f * u + 21.0996530827f) * u + 25.6329561486f) * u +
                          9.5733223454f) * u + 1.0f;
  return {numerator, denominator, -x - log_x};
}

// Each form computed only where a lane needs it.
[[gnu::always_inline]] inline E1Parts E1(Vf x, Vf log_x, Vf u) {
  const Vi small = x <= 1.0f;
  if (!Any(small)) return E1Rational(x, log_x, u);
  const Vf series = E1Series(x, log_x);
  if (!Any(~small)) return {series, Splat(1.0f), Splat(0.0f)};
  const E1Parts rational = E1Rational(x, log_x, u);
  return {Select(small, series, rational.n), Select(small, Splat(1.0f), rational.d),
          Select(small, Splat(0.0f), rational.c)};
}

// The prior's constants of a block of features; spread = lambda_u - lambda_l, inverse_l and
// inverse_u = 1 / lambda_l and 1 / lambda_u (+inf and 0 where a rate is 0 or +inf in float32).
struct Prior {
  Vf lambda_l, lambda_u, log_lambda_l, log_lambda_u, log_norm, spread, inverse_l, inverse_u;
};

// log S(elapsed) for elapsed > 0 where `positive` (0 elsewhere), given log elapsed and
// 1 / elapsed: log(E1(lambda_l t) - E1(lambda_u t)) - log_norm
// = c_l + log((n_l d_u - n_u d_l e^(c_u - c_l)) / (d_l d_u)) - log_norm (c_u <= c_l), the
// persistence module's log E1 difference with one logarithm and one division.
[[gnu::always_inline]] inline Vf LogSurvival(Vi positive, Vf elapsed, Vf log_elapsed,
                                             Vf inverse, const Prior& prior) {
  // 1 / max(lambda t, 1) as min(1, (1 / lambda) (1 / t)), which is 1 where a product is NaN.
  const E1Parts low = E1(prior.lambda_l * elapsed, prior.log_lambda_l + log_elapsed,
                         Min(Splat(1.0f), prior.inverse_l * inverse));
  const E1Parts high = E1(prior.lambda_u * elapsed, prior.log_lambda_u + log_elapsed,
                          Min(Splat(1.0f), prior.inverse_u * inverse));
  const Vf value = low.c + Log((low.n * high.d - high.n * low.d * Exp(high.c - low.c)) /
                               (low.d * high.d));
  return Select(positive, Min(value - prior.log_norm, Splat(0.0f)), Splat(0.0f));
}

// log S(elapsed), 0 for elapsed <= 0 (or NaN).
[[gnu::always_inline]] inline Vf SurvivalAt(Vf elapsed, const Prior& prior) {
  const Vi positive = elapsed > 0.0f;
  const Vf safe = Select(positive, elapsed, Splat(1.0f));
  return LogSurvival(positive, safe, Log(safe), 1.0f / safe, prior);
}

// The prior's density at elapsed t > 0 without its factor e^(-lambda_l t) / ln(lambda_u /
// lambda_l), f(t) ln(lambda_u / lambda_l) e^(lambda_l t) = (1 - e^(-(lambda_u - lambda_l) t)) / t
// (`value`; the factor taken out of Simpson's sum, where it would underflow), given 1 / t, and
// `root` = e^(-(lambda_u - lambda_l) t / 2), whose products give the density between two times.
struct Density {
  Vf value, root;
};

[[gnu::always_inline]] inline Density DensityAt(Vf elapsed, Vf inverse, const Prior& prior) {
  const Vf y = prior.spread * elapsed;
  // Beyond y = 36 (the usual case: observations over many times 1 / lambda_u) 1 - e^-y is 1
  // in float32, and so is 1 - e^-y' for the products of roots (y' > y): the roots are 0.
  const Vi far = y > 36.0f;
  if (!Any(~far)) return {inverse, Splat(0.0f)};
  const Vf root = ExpNonPositive(-0.5f * y);
  return {OneMinusExpMinus(y, root * root) * inverse, root};
}

constexpr float kShort = 0.2f;  // persistence._SHORT

// The inputs and outputs of one call, [F] each unless noted.
struct Arrays {
  const float* times;    // [G, T]
  const bool* mask;      // [G, T]
  const int8_t* states;  // [F, T]
  const int32_t* group;  // [F] rows of times / mask, or null: row f is feature f
  int64_t rows, steps;
  const float *start, *latest, *log_survival, *log_ratio, *lambda_l, *lambda_u, *log_lambda_l,
      *log_lambda_u, *log_norm, *log_hit_ratio, *log_miss_ratio;
  float *out_start, *out_latest, *out_log_survival, *out_log_ratio;
};

[[gnu::always_inline]] inline Vf Load(const float* values, const int64_t* feature) {
  Vf v;
  for (int lane = 0; lane < kLanes; ++lane) v[lane] = values[feature[lane]];
  return v;
}

// Features [begin, begin + count), count <= kLanes (the lanes beyond repeat the last feature,
// with no valid observation).
void Block(const Arrays& a, int64_t begin, int count) {
  int64_t feature[kLanes], row[kLanes];
  for (int lane = 0; lane < kLanes; ++lane) {
    feature[lane] = begin + std::min(lane, count - 1);
    row[lane] = a.group ? std::clamp<int64_t>(a.group[feature[lane]], 0, a.rows - 1)
                        : feature[lane];
  }
  const Vf lambda_l = Load(a.lambda_l, feature), lambda_u = Load(a.lambda_u, feature);
  const Prior prior{lambda_l,
                    lambda_u,
                    Load(a.log_lambda_l, feature),
                    Load(a.log_lambda_u, feature),
                    Load(a.log_norm, feature),
                    lambda_u - lambda_l,
                    1.0f / lambda_l,
                    1.0f / lambda_u};
  const Vf hit_ratio = Load(a.log_hit_ratio, feature), miss_ratio = Load(a.log_miss_ratio, feature);
  Vf start = Load(a.start, feature), latest = Load(a.latest, feature);
  Vf log_s = Load(a.log_survival, feature), log_ratio = Load(a.log_ratio, feature);
  Vi stale{};  // lanes whose log_s is not yet log S(latest - start)
  // The scaled density at the latest observation (at elapsed 1 where none is positive, as the
  // pure-JAX kernel's log f).
  Density density;
  {
    const Vf elapsed = latest - start;
    const Vf safe = Select(elapsed > 0.0f, elapsed, Splat(1.0f));
    density = DensityAt(safe, 1.0f / safe, prior);
  }
  alignas(64) float tile_times[kTile][kLanes];
  alignas(64) int32_t tile_valid[kTile][kLanes];
  alignas(64) int32_t tile_hit[kTile][kLanes];
  for (int64_t first = 0; first < a.steps; first += kTile) {
    const int64_t length = std::min(kTile, a.steps - first);
    for (int lane = 0; lane < kLanes; ++lane) {
      const float* times = a.times + row[lane] * a.steps + first;
      const bool* mask = a.mask + row[lane] * a.steps + first;
      const int8_t* states = a.states + feature[lane] * a.steps + first;
      const bool real = lane < count;
      for (int64_t step = 0; step < length; ++step) {
        tile_times[step][lane] = times[step];
        tile_valid[step][lane] = (real && mask[step]) ? -1 : 0;
        tile_hit[step][lane] = states[step] == 1 ? -1 : 0;
      }
    }
    for (int64_t step = 0; step < length; ++step) {
      Vi valid, hit;
      Vf times;
      std::memcpy(&valid, tile_valid[step], sizeof valid);
      if (!Any(valid)) continue;  // padding steps, or none of these features observed
      std::memcpy(&hit, tile_hit[step], sizeof hit);
      std::memcpy(&times, tile_times[step], sizeof times);
      const Vf new_start = Select(valid & (start != start), times, start);
      const Vf elapsed = times - new_start;
      const Vi positive = elapsed > 0.0f;
      const Vf safe = Select(positive, elapsed, Splat(1.0f));
      const Vf inverse = 1.0f / safe;
      const Density density_now = DensityAt(safe, inverse, prior);
      // log(S(earlier) - S(later)) for earlier = latest - start, later = elapsed (log_vanished):
      // Simpson's rule on the density over a short interval, the difference of log S otherwise;
      // each computed only where a lane needs it, and folded into logaddexp(r, .).
      const Vf earlier = latest - new_start;
      const Vf gap = elapsed - earlier;
      const Vi is_short = valid & (gap > 0.0f) & (gap < kShort * earlier) &
                          (gap * prior.lambda_l < kShort);
      const Vi is_long = valid & ~is_short;
      // vanished = k + log g: Simpson's sum relative to e^(-lambda_l later) (short), or
      // 1 - S(later) / S(earlier) relative to S(earlier) (long); 0 (g = 0) where not valid.
      Vf k = Splat(0.0f), g = Splat(0.0f);
      if (Any(is_short)) {
        // (gap / 6) (f(earlier) + 4 f(middle) + f(later)) = g e^k, k = -lambda_l later - log_norm:
        // the scaled densities times e^(lambda_l (later - t)), at most e^0.2 on a short
        // interval; e^(lambda_l gap / 2) by a polynomial (its argument is below 0.1), the
        // middle's density from the roots at both ends.
        const Vf middle = Select(is_short, 0.5f * (earlier + elapsed), Splat(1.0f));
        const Vf short_gap = Select(is_short, gap, Splat(0.0f));
        const Vf half = ExpSmall(0.5f * prior.lambda_l * short_gap);
        const Vf density_middle =
            OneMinusExpMinus(prior.spread * middle, density.root * density_now.root) / middle;
        g = short_gap * (1.0f / 6.0f) *
            (half * (half * density.value + 4.0f * density_middle) + density_now.value);
        k = Select(is_short, -(prior.lambda_l * safe + prior.log_norm), k);
      }
      if (Any(is_long)) {
        // log S at both ends: a step with only short intervals leaves log S stale (it needs
        // none), computed here where a long interval needs it, or at the end.
        if (Any(is_long & stale)) {
          log_s = Select(stale, SurvivalAt(earlier, prior), log_s);
          stale = Vi{};
        }
        const Vf log_s_now = LogSurvival(positive, safe, Log(safe), inverse, prior);
        const Vf x = Min(log_s_now - log_s, Splat(0.0f));  // NaN stays NaN
        g = Select(is_long, OneMinusExpMinus(-x, ExpNonPositive(x)), g);
        k = Select(is_long, log_s, k);
        log_s = Select(valid, log_s_now, log_s);
        stale &= ~valid;
      } else {
        stale |= valid;
      }
      const Vf sum_ratio = LogAddScaled(log_ratio, k, g);
      log_ratio = Select(valid, Select(hit, hit_ratio, miss_ratio) + sum_ratio, log_ratio);
      start = Select(valid, new_start, start);
      latest = Select(valid, times, latest);
      density.value = Select(valid, density_now.value, density.value);
      density.root = Select(valid, density_now.root, density.root);
    }
  }
  if (Any(stale)) log_s = Select(stale, SurvivalAt(latest - start, prior), log_s);
  for (int lane = 0; lane < count; ++lane) {
    a.out_start[begin + lane] = start[lane];
    a.out_latest[begin + lane] = latest[lane];
    a.out_log_survival[begin + lane] = log_s[lane];
    a.out_log_ratio[begin + lane] = log_ratio[lane];
  }
}

using F32 = ffi::Buffer<ffi::F32>;

ffi::Error Update(ffi::ThreadPool pool, F32 times, ffi::Buffer<ffi::PRED> mask,
                  ffi::Buffer<ffi::S8> states, ffi::Buffer<ffi::S32> group, F32 start, F32 latest,
                  F32 log_survival, F32 log_ratio, F32 lambda_l, F32 lambda_u, F32 log_lambda_l,
                  F32 log_lambda_u, F32 log_norm, F32 log_hit_ratio, F32 log_miss_ratio,
                  ffi::ResultBuffer<ffi::F32> out_start, ffi::ResultBuffer<ffi::F32> out_latest,
                  ffi::ResultBuffer<ffi::F32> out_log_survival,
                  ffi::ResultBuffer<ffi::F32> out_log_ratio) {
  const auto shape = states.dimensions();
  const auto rows_shape = times.dimensions();
  if (shape.size() != 2 || rows_shape.size() != 2 || rows_shape[1] != shape[1] ||
      mask.dimensions().size() != 2 || mask.dimensions()[0] != rows_shape[0] ||
      mask.dimensions()[1] != shape[1] || group.dimensions().size() != 1)
    return ffi::Error::InvalidArgument(
        "persistence: times and mask [G, T], states [F, T], group [F] or [0]");
  const int64_t features = shape[0];
  const bool grouped = group.dimensions()[0] != 0;
  if ((grouped && group.dimensions()[0] != features) ||
      (!grouped && rows_shape[0] != features) || (grouped && features > 0 && rows_shape[0] == 0))
    return ffi::Error::InvalidArgument(
        "persistence: group [F] with G >= 1 rows, or group [0] with G = F");
  for (const F32* buffer : {&start, &latest, &log_survival, &log_ratio, &lambda_l, &lambda_u,
                            &log_lambda_l, &log_lambda_u, &log_norm, &log_hit_ratio,
                            &log_miss_ratio})
    if (buffer->dimensions().size() != 1 || buffer->dimensions()[0] != features)
      return ffi::Error::InvalidArgument("persistence: every statistic must be [F]");
  const Arrays arrays{times.typed_data(),         mask.typed_data(),
                      states.typed_data(),        grouped ? group.typed_data() : nullptr,
                      rows_shape[0],              shape[1],
                      start.typed_data(),         latest.typed_data(),
                      log_survival.typed_data(),  log_ratio.typed_data(),
                      lambda_l.typed_data(),      lambda_u.typed_data(),
                      log_lambda_l.typed_data(),  log_lambda_u.typed_data(),
                      log_norm.typed_data(),      log_hit_ratio.typed_data(),
                      log_miss_ratio.typed_data(), out_start->typed_data(),
                      out_latest->typed_data(),   out_log_survival->typed_data(),
                      out_log_ratio->typed_data()};
  const int64_t blocks = (features + kLanes - 1) / kLanes;
  ParallelFor(pool, blocks, 16, [&](int64_t first, int64_t last) {
    for (int64_t block = first; block < last; ++block) {
      const int64_t begin = block * kLanes;
      Block(arrays, begin, static_cast<int>(std::min<int64_t>(kLanes, features - begin)));
    }
  });
  return ffi::Error::Success();
}

}  // namespace persistence
}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(tempjax_persistence, persistence::Update,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // times
                                  .Arg<ffi::Buffer<ffi::PRED>>()  // mask
                                  .Arg<ffi::Buffer<ffi::S8>>()    // states
                                  .Arg<ffi::Buffer<ffi::S32>>()   // group
                                  .Arg<ffi::Buffer<ffi::F32>>()   // start
                                  .Arg<ffi::Buffer<ffi::F32>>()   // latest
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_survival
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_ratio
                                  .Arg<ffi::Buffer<ffi::F32>>()   // lambda_l
                                  .Arg<ffi::Buffer<ffi::F32>>()   // lambda_u
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_lambda_l
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_lambda_u
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_norm
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_hit_ratio
                                  .Arg<ffi::Buffer<ffi::F32>>()   // log_miss_ratio
                                  .Ret<ffi::Buffer<ffi::F32>>()   // start
                                  .Ret<ffi::Buffer<ffi::F32>>()   // latest
                                  .Ret<ffi::Buffer<ffi::F32>>()   // log_survival
                                  .Ret<ffi::Buffer<ffi::F32>>());  // log_ratio

#endif  // TEMPJAX_NATIVE_PERSISTENCE_H_
