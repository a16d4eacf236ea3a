// The persistence filter's update (tempjax/models/persistence.py, `_update`) as a CPU kernel: per
// feature, its observations folded in step order into the log-space recursion
//   r_n = log(p(y_n | gone) / p(y_n | exists)) + logaddexp(r_{n-1}, log(S(t_{n-1}) - S(t_n))),
// with log S from log E1 (tempjax/_special.py's series and rational form), the vanishing
// probability of a short interval by Simpson's rule on the prior's density, the start set by the
// first valid observation: the pure-JAX kernel's recursion, branches and float32 storage, with
// fewer transcendental functions per step (one logarithm for log S, Simpson's sum in linear space
// relative to e^(-lambda_l t)), which changes results by float32 roundings.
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

// Natural logarithm, within 1 ulp (Cephes' logf): -inf at 0, NaN below 0 and for NaN, +inf at +inf;
// subnormals are scaled into the normal range first.
[[gnu::always_inline]] inline Vf Log(Vf x) {
  const Vi subnormal = x < std::numeric_limits<float>::min();
  const Vf scaled = Select(subnormal, x * 8388608.0f, x);  // 2^23
  const Vi bits = (Vi)scaled;
  Vi exponent = ((bits >> 23) & 0xff) - 126;  // x = m 2^exponent, m in [0.5, 1)
  exponent = subnormal ? exponent - 23 : exponent;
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
  Vf result = m + y + e * 0.693359375f;
  result = Select(x == kInf, Splat(kInf), result);
  result = Select(x == 0.0f, Splat(-kInf), result);
  return Select((x < 0.0f) | (x != x), Splat(kNan), result);
}

// e^x within 1-2 ulp (Cephes' expf); 0 below -87.3 (float32's normal range), +inf above 88.7.
[[gnu::always_inline]] inline Vf Exp(Vf x) {
  const Vf clamped = Max(Min(x, Splat(88.0f)), Splat(-88.0f));
  const Vf t = clamped * 1.44269504088896341f + 0.5f;
  Vi n = __builtin_convertvector(t, Vi);  // truncates: floor below
  n = (__builtin_convertvector(n, Vf) > t) ? n - 1 : n;
  const Vf nf = __builtin_convertvector(n, Vf);
  const Vf r = clamped - nf * 0.693359375f + nf * 2.12194440e-4f;
  Vf p = Splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  Vf result = p * (Vf)((n + 127) << 23);
  result = Select(x > 88.7228391f, Splat(kInf), result);
  result = Select(x < -87.3365447f, Splat(0.0f), result);
  return Select(x != x, x, result);
}

// e^x - 1 to a float32 rounding relative to itself: a Taylor polynomial of degree 8 for |x| <=
// 1/2 (next term < 1e-8 relative), e^x - 1 beyond.
[[gnu::always_inline]] inline Vf Expm1(Vf x) {
  Vf p = Splat(1.0f / 40320.0f);
  p = p * x + 1.0f / 5040.0f;
  p = p * x + 1.0f / 720.0f;
  p = p * x + 1.0f / 120.0f;
  p = p * x + 1.0f / 24.0f;
  p = p * x + 1.0f / 6.0f;
  p = p * x + 0.5f;
  p = p * x + 1.0f;
  return Select(Abs(x) <= 0.5f, p * x, Exp(x) - 1.0f);
}

// log(1 + y), y >= 0 (Goldberg's correction of the rounding of 1 + y).
[[gnu::always_inline]] inline Vf Log1p(Vf y) {
  const Vf u = y + 1.0f;
  const Vf d = u - 1.0f;
  return Select(d == 0.0f, y, Log(u) * (y / Select(d == 0.0f, Splat(1.0f), d)));
}

// log(1 - e^x) for x <= 0 (_special.log1mexp).
[[gnu::always_inline]] inline Vf Log1mexp(Vf x) { return Log(-Expm1(Min(x, Splat(0.0f)))); }

// jnp.logaddexp.
[[gnu::always_inline]] inline Vf LogAddExp(Vf a, Vf b) {
  const Vf delta = a - b;
  return Select(delta != delta, a + b, Max(a, b) + Log1p(Exp(-Abs(delta))));
}

// E1(x) = a e^c, given log x: (a, c) of _special.log_e1's series (x <= 1: c = 0) or rational
// form (x > 1: c = -x - log x), so that log E1(x) = log a + c.
struct E1Parts {
  Vf a, c;
};

[[gnu::always_inline]] inline E1Parts E1(Vf x, Vf log_x) {
  static constexpr float kEin[] = {1.0f, -1.0f / 4.0f, 1.0f / 18.0f, -1.0f / 96.0f,
                                   1.0f / 600.0f, -1.0f / 4320.0f, 1.0f / 35280.0f,
                                   -1.0f / 322560.0f, 1.0f / 3265920.0f, -1.0f / 36288000.0f,
                                   1.0f / 439084800.0f, -1.0f / 5748019200.0f,
                                   1.0f / 80951270400.0f, -1.0f / 1220496076800.0f};
  const Vi small = x <= 1.0f;
  const Vf below = Min(x, Splat(1.0f));
  Vf ein = Splat(kEin[13]);
  for (int k = 12; k >= 0; --k) ein = ein * below + kEin[k];
  const Vf series = -0.5772156649015329f - Min(log_x, Splat(0.0f)) + below * ein;
  const Vf u = 1.0f / Max(x, Splat(1.0f));
  const Vf numerator = (((0.2677737343f * u + 8.6347608925f) * u + 18.0590169730f) * u +
                        8.5733287401f) * u + 1.0f;
  const Vf denominator = (((3.9584969228f * u + 21.0996530827f) * u + 25.6329561486f) * u +
                          9.5733223454f) * u + 1.0f;
  return {Select(small, series, numerator / denominator), Select(small, Splat(0.0f), -x - log_x)};
}

// The prior's constants of a block of features; spread = lambda_u - lambda_l.
struct Prior {
  Vf lambda_l, lambda_u, log_lambda_l, log_lambda_u, log_norm, spread;
};

// log S(elapsed) for elapsed > 0 where `positive` (0 elsewhere), given log elapsed:
// log(E1(lambda_l t) - E1(lambda_u t)) - log_norm = c_l + log(a_l - a_u e^(c_u - c_l)) - log_norm
// (c_u <= c_l), the persistence module's log E1 difference with one logarithm.
[[gnu::always_inline]] inline Vf LogSurvival(Vi positive, Vf elapsed, Vf log_elapsed,
                                             const Prior& prior) {
  const E1Parts low = E1(prior.lambda_l * elapsed, prior.log_lambda_l + log_elapsed);
  const E1Parts high = E1(prior.lambda_u * elapsed, prior.log_lambda_u + log_elapsed);
  const Vf value = low.c + Log(low.a - high.a * Exp(high.c - low.c));
  return Select(positive, Min(value - prior.log_norm, Splat(0.0f)), Splat(0.0f));
}

// f(t) ln(lambda_u / lambda_l) e^(lambda_l t) = (1 - e^-(lambda_u - lambda_l) t) / t, t > 0: the
// prior's density without the factor e^(-lambda_l t) (taken out of Simpson's sum, where it would
// underflow).
[[gnu::always_inline]] inline Vf ScaledDensity(Vf elapsed, const Prior& prior) {
  return -Expm1(-prior.spread * elapsed) / elapsed;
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
  const Prior prior{lambda_l, lambda_u, Load(a.log_lambda_l, feature),
                    Load(a.log_lambda_u, feature), Load(a.log_norm, feature),
                    lambda_u - lambda_l};
  const Vf hit_ratio = Load(a.log_hit_ratio, feature), miss_ratio = Load(a.log_miss_ratio, feature);
  Vf start = Load(a.start, feature), latest = Load(a.latest, feature);
  Vf log_s = Load(a.log_survival, feature), log_ratio = Load(a.log_ratio, feature);
  // The scaled density at the latest observation (at elapsed 1 where none is positive, as the
  // pure-JAX kernel's log f).
  Vf density;
  {
    const Vf elapsed = latest - start;
    density = ScaledDensity(Select(elapsed > 0.0f, elapsed, Splat(1.0f)), prior);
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
      const Vf log_s_now = LogSurvival(positive, safe, Log(safe), prior);
      const Vf density_now = ScaledDensity(safe, prior);
      // log(S(earlier) - S(later)) for earlier = latest - start, later = elapsed (log_vanished):
      // Simpson's rule on the density over a short interval, the difference of log S otherwise;
      // each computed only where a lane needs it.
      const Vf earlier = latest - new_start;
      const Vf gap = elapsed - earlier;
      const Vi is_short = valid & (gap > 0.0f) & (gap < kShort * earlier) &
                          (gap * prior.lambda_l < kShort);
      const Vi is_long = valid & ~is_short;
      Vf vanished = Splat(0.0f);
      if (Any(is_short)) {
        // (gap / 6) (f(earlier) + 4 f(middle) + f(later)), with e^(-lambda_l later) /
        // ln(lambda_u / lambda_l) taken out: the scaled densities times e^(lambda_l (later - t)),
        // at most e^0.2 on a short interval.
        const Vf middle = Select(is_short, 0.5f * (earlier + elapsed), Splat(1.0f));
        const Vf half = Exp(0.5f * prior.lambda_l * Select(is_short, gap, Splat(0.0f)));
        const Vf sum = half * (half * density + 4.0f * ScaledDensity(middle, prior)) + density_now;
        const Vf simpson = Log(Select(is_short, gap, Splat(6.0f)) / 6.0f * sum) -
                           prior.lambda_l * safe - prior.log_norm;
        vanished = Select(is_short, simpson, vanished);
      }
      if (Any(is_long))
        vanished = Select(is_long, log_s + Log1mexp(log_s_now - log_s), vanished);
      const Vf new_ratio = Select(hit, hit_ratio, miss_ratio) + LogAddExp(log_ratio, vanished);
      start = Select(valid, new_start, start);
      latest = Select(valid, times, latest);
      log_s = Select(valid, log_s_now, log_s);
      density = Select(valid, density_now, density);
      log_ratio = Select(valid, new_ratio, log_ratio);
    }
  }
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
