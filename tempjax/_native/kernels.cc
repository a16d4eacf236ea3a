// CPU kernels for the passes XLA:CPU runs far below memory speed: the per-map weighted sum of int8
// states (sliding average), the histogram vote, the per-map selection of the strategies and their
// Monte-Carlo draw (the exponential race, its keys made with tempjax's own counter-based
// generator and logarithm and selected in cache). Called from compiled JAX code through the XLA
// FFI (the vote also from Python on host arrays: `vote` of the extension module); each computes
// what its pure-JAX counterpart computes (tempjax/models/sliding.py, tempjax/heading.py,
// tempjax/strategies.py), which serves other platforms and installs built without a C++
// compiler; the Monte-Carlo draw follows the same distribution, from other random numbers.
//
// Built by the package build (setup.py) into Python extension modules, one per instruction set
// (x86-64-v4, x86-64-v3, baseline; one plain build elsewhere), each holding the FFI handlers as
// capsules; the baseline module also tells which of the others this CPU runs
// (tempjax/_native/__init__.py picks one when the library loads).
#define PY_SSIZE_T_CLEAN
#include <Python.h>  // first, as Python asks

#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <system_error>
#include <thread>
#include <utility>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__) && defined(__BMI2__)
#define TEMPJAX_AVX512 1
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename To, typename From>
inline To BitCast(From value) {
  static_assert(sizeof(To) == sizeof(From));
  To result;
  std::memcpy(&result, &value, sizeof result);
  return result;
}

// Splits [0, count) into `chunks` ranges (ParallelFor's split): range `chunk`.
inline std::pair<int64_t, int64_t> Range(int64_t count, int64_t chunks, int64_t chunk) {
  const int64_t step = (count + chunks - 1) / chunks;
  return {std::min(count, chunk * step), std::min(count, (chunk + 1) * step)};
}

// Runs body(begin, end) over [0, count) split into one chunk per thread of `pool` (XLA's intra-op
// pool, or HostThreads; the caller's thread takes the last), and returns when all chunks are done.
template <typename Pool, typename Body>
void ParallelFor(Pool& pool, int64_t count, int64_t min_chunk, const Body& body) {
  const int64_t threads = std::max<int64_t>(pool.num_threads(), 1);
  const int64_t chunks =
      std::max<int64_t>(std::min(threads, count / std::max<int64_t>(min_chunk, 1)), 1);
  if (chunks == 1) {
    body(0, count);
    return;
  }
  std::mutex mutex;
  std::condition_variable finished;
  int64_t pending = chunks - 1;
  for (int64_t chunk = 0; chunk + 1 < chunks; ++chunk) {
    pool.Schedule([&, chunk] {
      const auto [begin, end] = Range(count, chunks, chunk);
      body(begin, end);
      std::lock_guard<std::mutex> lock(mutex);
      if (--pending == 0) finished.notify_one();
    });
  }
  const auto [begin, end] = Range(count, chunks, chunks - 1);
  body(begin, end);
  std::unique_lock<std::mutex> lock(mutex);
  finished.wait(lock, [&] { return pending == 0; });
}

float WeightedRow(const float* weights, const int8_t* states, int64_t steps) {
  int64_t step = 0;
  float total = 0.0f;
#if defined(__AVX512F__)
  __m512 low = _mm512_setzero_ps(), high = _mm512_setzero_ps();
  for (; step + 32 <= steps; step += 32) {
    const __m128i* bytes = reinterpret_cast<const __m128i*>(states + step);
    low = _mm512_fmadd_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(bytes))),
                          _mm512_loadu_ps(weights + step), low);
    high = _mm512_fmadd_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(bytes + 1))),
                           _mm512_loadu_ps(weights + step + 16), high);
  }
  total = _mm512_reduce_add_ps(_mm512_add_ps(low, high));
#elif defined(__AVX2__) && defined(__FMA__)
  // 16 states at a time in two 8-lane sums (a compiler vectorises the loop below 4 lanes wide).
  __m256 low = _mm256_setzero_ps(), high = _mm256_setzero_ps();
  for (; step + 16 <= steps; step += 16) {
    const __m128i bytes = _mm_loadu_si128(reinterpret_cast<const __m128i*>(states + step));
    low = _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(bytes)),
                          _mm256_loadu_ps(weights + step), low);
    high = _mm256_fmadd_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128(bytes, 8))),
                           _mm256_loadu_ps(weights + step + 8), high);
  }
  const __m256 both = _mm256_add_ps(low, high);
  __m128 four = _mm_add_ps(_mm256_castps256_ps128(both), _mm256_extractf128_ps(both, 1));
  four = _mm_add_ps(four, _mm_movehl_ps(four, four));
  total = _mm_cvtss_f32(_mm_add_ss(four, _mm_movehdup_ps(four)));
#endif
  // Without AVX-512 or AVX2, and for what they left: independent partial sums, which compilers
  // vectorise.
  float partial[16] = {0.0f};
  for (; step + 16 <= steps; step += 16)
    for (int lane = 0; lane < 16; ++lane)
      partial[lane] += weights[step + lane] * static_cast<float>(states[step + lane]);
  for (float value : partial) total += value;
  for (; step < steps; ++step) total += weights[step] * static_cast<float>(states[step]);
  return total;
}

// out[f] = sum_t weights[group[f], t] * states[f, t]; a group beyond the last row of weights is
// clamped to it, as XLA clamps gather indices (callers give groups in [0, M)).
ffi::Error WeightedByGroup(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> weights,
                           ffi::Buffer<ffi::S32> group, ffi::Buffer<ffi::S8> states,
                           ffi::ResultBuffer<ffi::F32> out) {
  const auto shape = states.dimensions();
  if (shape.size() != 2 || weights.dimensions().size() != 2 ||
      weights.dimensions()[1] != shape[1] || group.dimensions().size() != 1 ||
      group.dimensions()[0] != shape[0])
    return ffi::Error::InvalidArgument(
        "weighted_by_group: weights [M, T], group [F], states [F, T]");
  const int64_t features = shape[0], steps = shape[1];
  const int64_t groups = weights.dimensions()[0];
  const float* weight_rows = weights.typed_data();
  const int32_t* feature_group = group.typed_data();
  const int8_t* state_rows = states.typed_data();
  float* result = out->typed_data();
  if (groups == 0) {
    std::fill(result, result + features, 0.0f);
    return ffi::Error::Success();
  }
  // The hardware prefetcher alone leaves this loop at about 60% of a plain stream's speed:
  // fetch the states of the feature about 4 KB ahead.
  const int64_t ahead = std::max<int64_t>(4096 / std::max<int64_t>(steps, 1), 1);
  ParallelFor(pool, features, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t feature = begin; feature < end; ++feature) {
      if (feature + ahead < end) {
        const int8_t* later = state_rows + (feature + ahead) * steps;
        for (int64_t line = 0; line < steps; line += 64) __builtin_prefetch(later + line, 0, 3);
      }
      const int64_t row = std::clamp<int64_t>(feature_group[feature], 0, groups - 1);
      result[feature] = WeightedRow(weight_rows + row * steps, state_rows + feature * steps, steps);
    }
  });
  return ffi::Error::Success();
}

// body(chunk) for chunk in [0, chunks), spread over the threads of `pool`.
template <typename Pool, typename Body>
void ForEachChunk(Pool& pool, int64_t chunks, const Body& body) {
  ParallelFor(pool, chunks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t chunk = begin; chunk < end; ++chunk) body(chunk);
  });
}

// The pool of a call from Python (no XLA around it): each task on a thread of its own, joined
// when the pool goes; a task whose thread cannot be started runs in the caller's thread, as
// XLA's pool does.
class HostThreads {
 public:
  explicit HostThreads(int64_t threads) : threads_(std::max<int64_t>(threads, 1)) {}
  ~HostThreads() {
    for (std::thread& thread : running_) thread.join();
  }
  int64_t num_threads() const { return threads_; }
  template <typename F>
  void Schedule(F&& task) {
    try {
      running_.emplace_back(task);
    } catch (const std::system_error&) {
      task();
    }
  }

 private:
  int64_t threads_;
  std::vector<std::thread> running_;
};

struct VoteRule {
  int32_t bins, centre_bin;
  float bin_width, half, centre, last, tolerance;

  // The bin of a shift as tempjax.heading computes it: floor, then clip (NaN to bin 0).
  int32_t Bin(float dx) const {
    const float position = std::floor((dx + half) / bin_width) + centre;
    const float clipped = std::min(std::max(position, 0.0f), last);
    return position == position ? static_cast<int32_t>(clipped) : 0;
  }
};

// The end of the run of columns from `run` on (before `end`) that belong to the map of `run`,
// checked 16 columns at a time (a loop the compiler vectorises), then one at a time.
int64_t RunEnd(const int32_t* column_map, int64_t run, int64_t end) {
  const int32_t map = column_map[run];
  int64_t stop = run + 1;
  for (; stop + 16 <= end; stop += 16) {
    int32_t differ = 0;
    for (int lane = 0; lane < 16; ++lane) differ |= column_map[stop + lane] ^ map;
    if (differ) break;
  }
  while (stop < end && column_map[stop] == map) ++stop;
  return stop;
}

// Adds the matches of columns [begin, end) of one row to counts [maps * bins], a run of columns
// of one map at a time (single_map: all columns are of map 0). Consecutive matches of a map
// mostly fall into one bin: a run's matches are counted in kCopies interleaved copies of its
// histogram (copies: kCopies * (bins + 1) ints; the extra bin takes the entries that are not
// matches, so the loop has no branch), so that the increments do not wait on each other.
constexpr int kCopies = 4;
// Returns false, counting nothing more, at a map outside [0, maps). Sets non_finite where the dx
// of a match counted is not finite.
bool Count(const VoteRule& rule, const float* dx, const bool* mask, const int32_t* column_map,
           bool single_map, int64_t maps, int64_t begin, int64_t end, int32_t* counts,
           int32_t* copies, bool& non_finite) {
  constexpr float kLargest = std::numeric_limits<float>::max();
  uint8_t bad = 0;
  const uint8_t* matched = reinterpret_cast<const uint8_t*>(mask);  // vectorisable
  const VoteRule local = rule;  // in registers: the stores below cannot alias it
  const int32_t width = local.bins + 1;
  constexpr int64_t kBlock = 1024;
  int32_t block_bins[kBlock];
  for (int64_t run = begin; run < end;) {
    const int32_t map = column_map[run];
    const int64_t stop = single_map ? end : RunEnd(column_map, run, end);
    if (map < 0 || map >= maps) return false;
    int32_t* map_counts = counts + static_cast<int64_t>(map) * local.bins;
    if (stop - run < 64) {  // too short to pay for the copies
      for (int64_t k = run; k < stop; ++k)
        if (matched[k]) {
          ++map_counts[local.Bin(dx[k])];
          bad |= !(std::fabs(dx[k]) <= kLargest);
        }
      run = stop;
      continue;
    }
    std::fill(copies, copies + kCopies * width, 0);
    for (int64_t start = run; start < stop; start += kBlock) {
      const int64_t size = std::min(kBlock, stop - start);
      // The bins first, in a loop the compiler vectorises; then the increments.
      // Every bin computed, then selected: a load only where matched is a masked load, which
      // some CPUs (AMD Zen 1) run at a fraction of the speed of a plain one.
      for (int64_t j = 0; j < size; ++j) {
        const float value = dx[start + j];
        const int32_t bin = local.Bin(value);
        block_bins[j] = matched[start + j] ? bin : local.bins;
        bad |= matched[start + j] & !(std::fabs(value) <= kLargest);
      }
      int64_t j = 0;
      for (; j + kCopies <= size; j += kCopies)
        for (int copy = 0; copy < kCopies; ++copy) ++copies[copy * width + block_bins[j + copy]];
      for (; j < size; ++j) ++copies[block_bins[j]];
    }
    for (int32_t bin = 0; bin < local.bins; ++bin)
      for (int copy = 0; copy < kCopies; ++copy) map_counts[bin] += copies[copy * width + bin];
    run = stop;
  }
  non_finite |= bad != 0;
  return true;
}

// Marks the inliers of columns [begin, end) and adds their dx and count to sums and totals, a run
// of columns of one map at a time (a row's columns list their maps in order, in both layouts;
// single_map: all columns are of map 0).
void Inliers(const VoteRule& rule, const float* dx, const bool* mask, const int32_t* column_map,
             bool single_map, const float* centre, int64_t begin, int64_t end, bool* inliers,
             float* sums, int32_t* totals) {
  const uint8_t* matched = reinterpret_cast<const uint8_t*>(mask);  // vectorisable
  uint8_t* marked = reinterpret_cast<uint8_t*>(inliers);
  const float tolerance = rule.tolerance;
  for (int64_t run = begin; run < end;) {
    const int32_t map = column_map[run];
    const int64_t stop = single_map ? end : RunEnd(column_map, run, end);
    const float map_centre = centre[map];
    float sum = 0.0f;
    int32_t count = 0;
    int64_t k = run;
#ifdef TEMPJAX_AVX512
    const __m512 at = _mm512_set1_ps(map_centre), within = _mm512_set1_ps(tolerance);
    const __m128i one = _mm_set1_epi8(1);
    __m512 sums16 = _mm512_setzero_ps();
    for (; k + 16 <= stop; k += 16) {
      const __m512 value = _mm512_loadu_ps(dx + k);
      const __m128i bytes = _mm_loadu_si128(reinterpret_cast<const __m128i*>(matched + k));
      const __mmask16 inlier =
          _mm_test_epi8_mask(bytes, bytes) &
          _mm512_cmp_ps_mask(_mm512_abs_ps(_mm512_sub_ps(value, at)), within, _CMP_LT_OQ);
      _mm_storeu_si128(reinterpret_cast<__m128i*>(marked + k), _mm_maskz_mov_epi8(inlier, one));
      sums16 = _mm512_mask_add_ps(sums16, inlier, sums16, value);
      count += __builtin_popcount(static_cast<unsigned>(inlier));
    }
    sum = _mm512_reduce_add_ps(sums16);
#else
    // 16 partial sums, so that the loop vectorises (a single float sum would not).
    float lane_sums[16] = {0.0f};
    int32_t lane_counts[16] = {0};
    for (; k + 16 <= stop; k += 16)
      for (int lane = 0; lane < 16; ++lane) {
        const float value = dx[k + lane];
        const uint8_t inlier = matched[k + lane] & (std::fabs(value - map_centre) < tolerance);
        marked[k + lane] = inlier;
        lane_sums[lane] += inlier ? value : 0.0f;
        lane_counts[lane] += inlier;
      }
    for (int lane = 0; lane < 16; ++lane) {
      sum += lane_sums[lane];
      count += lane_counts[lane];
    }
#endif
    for (; k < stop; ++k) {
      const uint8_t inlier = matched[k] & (std::fabs(dx[k] - map_centre) < tolerance);
      marked[k] = inlier;
      sum += inlier ? dx[k] : 0.0f;
      count += inlier;
    }
    sums[map] += sum;
    totals[map] += count;
    run = stop;
  }
}

// The histogram vote of tempjax.heading.vote: dx and mask [R, K] (rows x width); map of column
// k in row r: r * maps + group[k] (column_map). Writes shift and winner [R * maps], histogram
// [R * maps, bins], inliers [R, K]; returns false where a map is outside [0, maps) (maps >= 1,
// bins >= 1), and sets non_finite where the dx of a match is not finite. Rows are split over
// the threads; a row, when there are fewer rows than threads (the map layout: one row of every
// map's matches), is split by columns.
template <typename Pool>
bool VoteRows(Pool& pool, const float* all_dx, const bool* all_mask, int64_t rows, int64_t width,
              const int32_t* column_map, int64_t maps, int64_t bins, float bin_width,
              float tolerance, int64_t min_inliers, float* shift_out, int32_t* winner_out,
              int32_t* histogram_out, bool* inliers_out, bool& non_finite) {
  const int32_t centre_bin = static_cast<int32_t>(bins / 2);
  const VoteRule rule{static_cast<int32_t>(bins), centre_bin, bin_width, bin_width / 2.0f,
                      static_cast<float>(centre_bin), static_cast<float>(bins - 1), tolerance};
  const int64_t needed = std::max<int64_t>(min_inliers, 1);
  const int64_t slots = maps * bins;
  const int64_t threads = std::max<int64_t>(pool.num_threads(), 1);
  const int64_t column_chunks = rows >= threads ? 1 : std::min<int64_t>(threads, width / 4096 + 1);

  // The maps index the histograms: one outside [0, maps) is an error, not a write out of bounds.
  std::atomic<bool> out_of_range{false}, any_non_finite{false};
  // One row: counts, winners, inliers and shifts, with its columns in `column_chunks` parts.
  auto vote_row = [&](int64_t row, bool split) {
    const float* row_dx = all_dx + row * width;
    const bool* row_mask = all_mask + row * width;
    const int64_t parts = split ? column_chunks : 1;
    // The first part counts into the output, the others into their own histograms, added after.
    int32_t* row_counts = histogram_out + row * slots;
    std::fill(row_counts, row_counts + slots, 0);
    std::unique_ptr<int32_t[]> other_counts(new int32_t[(parts - 1) * slots]());
    std::unique_ptr<int32_t[]> copies(new int32_t[parts * kCopies * (bins + 1)]);
    auto count_part = [&](int64_t part) {
      const auto [begin, end] = Range(width, parts, part);
      int32_t* counts = part == 0 ? row_counts : other_counts.get() + (part - 1) * slots;
      bool part_non_finite = false;
      if (!Count(rule, row_dx, row_mask, column_map, maps == 1, maps, begin, end, counts,
                 copies.get() + part * kCopies * (bins + 1), part_non_finite))
        out_of_range = true;
      if (part_non_finite) any_non_finite = true;
    };
    if (split) ForEachChunk(pool, parts, count_part); else count_part(0);
    if (out_of_range) return;
    for (int64_t part = 1; part < parts; ++part)
      for (int64_t slot = 0; slot < slots; ++slot)
        row_counts[slot] += other_counts[(part - 1) * slots + slot];
    std::unique_ptr<float[]> centre(new float[maps]);
    int32_t* row_winner = winner_out + row * maps;
    for (int64_t map = 0; map < maps; ++map) {
      const int32_t* counts = row_counts + map * bins;
      const int64_t best = std::max_element(counts, counts + bins) - counts;  // the first maximum
      row_winner[map] = static_cast<int32_t>(best);
      centre[map] = static_cast<float>(best - rule.centre_bin) * bin_width;
    }
    std::unique_ptr<float[]> sums(new float[parts * maps]());
    std::unique_ptr<int32_t[]> totals(new int32_t[parts * maps]());
    bool* row_inliers = inliers_out + row * width;
    auto inlier_part = [&](int64_t part) {
      const auto [begin, end] = Range(width, parts, part);
      Inliers(rule, row_dx, row_mask, column_map, maps == 1, centre.get(), begin, end, row_inliers,
              sums.get() + part * maps, totals.get() + part * maps);
    };
    if (split) ForEachChunk(pool, parts, inlier_part); else inlier_part(0);
    float* row_shift = shift_out + row * maps;
    for (int64_t map = 0; map < maps; ++map) {
      float sum = 0.0f;
      int64_t total = 0;
      for (int64_t part = 0; part < parts; ++part) {
        sum += sums[part * maps + map];
        total += totals[part * maps + map];
      }
      row_shift[map] = total >= needed ? sum / static_cast<float>(total) : 0.0f;
    }
  };
  if (column_chunks > 1) {
    for (int64_t row = 0; row < rows; ++row) vote_row(row, true);
  } else {
    ParallelFor(pool, rows, 1, [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) vote_row(row, false);
    });
  }
  non_finite = any_non_finite;
  return !out_of_range;
}

// VoteRows as the FFI handler of tempjax._native.vote.
ffi::Error Vote(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> dx, ffi::Buffer<ffi::PRED> mask,
                ffi::Buffer<ffi::S32> group, int64_t maps, int64_t bins, float bin_width,
                float tolerance, int64_t min_inliers, ffi::ResultBuffer<ffi::F32> shift,
                ffi::ResultBuffer<ffi::S32> winner, ffi::ResultBuffer<ffi::S32> histogram,
                ffi::ResultBuffer<ffi::PRED> inliers) {
  const auto shape = dx.dimensions();
  if (shape.size() != 2 || mask.dimensions().size() != 2 || mask.dimensions()[0] != shape[0] ||
      mask.dimensions()[1] != shape[1] || group.dimensions().size() != 1 ||
      group.dimensions()[0] != shape[1] || maps < 1 || bins < 1)
    return ffi::Error::InvalidArgument("vote: dx and mask [R, K], group [K], maps >= 1, bins >= 1");
  bool non_finite = false;  // unchecked inside compiled code, as the pure-JAX kernel
  if (!VoteRows(pool, dx.typed_data(), mask.typed_data(), shape[0], shape[1], group.typed_data(),
                maps, bins, bin_width, tolerance, min_inliers, shift->typed_data(),
                winner->typed_data(), histogram->typed_data(), inliers->typed_data(),
                non_finite))
    return ffi::Error::InvalidArgument("vote: a match's map is outside [0, maps)");
  return ffi::Error::Success();
}

#ifdef TEMPJAX_AVX512
// The first `count` (< 16) lanes.
inline __mmask16 FirstLanes(int64_t count) {
  return static_cast<__mmask16>((1u << count) - 1);
}
#endif

// How many of keys[0..size) are >= bound.
inline int32_t CountAtLeast(const uint32_t* keys, int64_t size, uint32_t bound) {
  int32_t count = 0;
  int64_t i = 0;
#ifdef TEMPJAX_AVX512
  const __m512i bounds = _mm512_set1_epi32(static_cast<int32_t>(bound));
  for (; i + 16 <= size; i += 16)
    count += __builtin_popcount(_mm512_cmpge_epu32_mask(_mm512_loadu_si512(keys + i), bounds));
  if (i < size) {
    const __mmask16 rest = FirstLanes(size - i);
    count += __builtin_popcount(_mm512_mask_cmpge_epu32_mask(
        rest, _mm512_maskz_loadu_epi32(rest, keys + i), bounds));
    i = size;
  }
#endif
  for (; i < size; ++i) count += keys[i] >= bound;
  return count;
}

// keep[i] = keys[i] >= bound for i in [0, size).
inline void MarkAtLeast(const uint32_t* keys, int64_t size, uint32_t bound, bool* keep) {
  int64_t i = 0;
#ifdef TEMPJAX_AVX512
  const __m512i bounds = _mm512_set1_epi32(static_cast<int32_t>(bound));
  const __m128i ones = _mm_set1_epi8(1);
  for (; i + 16 <= size; i += 16)
    _mm_storeu_si128(reinterpret_cast<__m128i*>(keep + i),
                     _mm_maskz_mov_epi8(_mm512_cmpge_epu32_mask(
                                            _mm512_loadu_si512(keys + i), bounds), ones));
  if (i < size) {
    const __mmask16 rest = FirstLanes(size - i);
    const __mmask16 marked = _mm512_mask_cmpge_epu32_mask(
        rest, _mm512_maskz_loadu_epi32(rest, keys + i), bounds);
    _mm_mask_storeu_epi8(keep + i, rest, _mm_maskz_mov_epi8(marked, ones));
    i = size;
  }
#endif
  for (; i < size; ++i) keep[i] = keys[i] >= bound;
}

// keep[i] = keys[i] > bound for i in [0, size) (a loop the compiler vectorises).
inline void MarkAbove(const uint32_t* keys, int64_t size, uint32_t bound, bool* keep) {
  uint8_t* marked = reinterpret_cast<uint8_t*>(keep);
  for (int64_t i = 0; i < size; ++i) marked[i] = keys[i] > bound;
}

// Where the `want` largest of keys[0..size) (want in [1, size)) start, fixed bit by bit from the
// top: each bit costs one count of the keys at or above the candidate. Returns (bound, exact):
// exact where exactly `want` keys are >= bound (for scattered keys that happens after about
// log2(size) bits instead of 32), else bound is the want-th largest key and some keys equal it.
std::pair<uint32_t, bool> LargestAt(const uint32_t* keys, int64_t size, int64_t want) {
  // Bits above the highest one where the segment's keys differ, and below the lowest one, are
  // those of every key.
  uint32_t low = ~uint32_t{0}, high = 0, differing = 0;
  for (int64_t i = 0; i < size; ++i) {
    low = std::min(low, keys[i]);
    high = std::max(high, keys[i]);
    differing |= keys[i] ^ keys[0];
  }
  if (differing == 0) return {low, false};
  const int top = 31 - __builtin_clz(differing), bottom = __builtin_ctz(differing);
  uint32_t threshold = low & ~((uint32_t{2} << top) - 1);
  const int32_t needed = static_cast<int32_t>(want);
  for (int bit = top; bit >= bottom; --bit) {
    const uint32_t candidate = threshold | (uint32_t{1} << bit);
    const int32_t at_least = CountAtLeast(keys, size, candidate);
    if (at_least == needed) return {candidate, true};
    // Without a branch: whether a random key's bit is set is not predictable.
    threshold = at_least > needed ? candidate : threshold;
  }
  return {threshold | (keys[0] & ((uint32_t{1} << bottom) - 1)), false};
}

// Marks the `want` largest (want in [1, size)) of keys[0..size), in index order among equal keys,
// or every key equal to the threshold with `ties`: key i is feature index[i] (positions,
// ascending) of `keep` where Indexed, else feature i.
template <bool Indexed>
void KeepLargest(const uint32_t* keys, const int64_t* index, int64_t size, int64_t want,
                 bool ties, bool* keep) {
  auto at = [&](int64_t i) -> bool& { return keep[Indexed ? index[i] : i]; };
  auto mark_at_least = [&](uint32_t bound) {
    if constexpr (Indexed) {
      for (int64_t i = 0; i < size; ++i) at(i) = keys[i] >= bound;
    } else {
      MarkAtLeast(keys, size, bound, keep);
    }
  };
  const auto [threshold, exact] = LargestAt(keys, size, want);
  if (exact) return mark_at_least(threshold);
  int32_t above = 0, equal = 0;
  for (int64_t i = 0; i < size; ++i) {
    above += keys[i] > threshold;
    equal += keys[i] == threshold;
  }
  const int64_t equal_needed = want - above;
  if (ties || equal_needed >= equal) return mark_at_least(threshold);
  // Only some of the keys at the threshold: the first ones.
  int64_t left = equal_needed, i = 0;
#ifdef TEMPJAX_AVX512
  if constexpr (!Indexed) {
    const __m512i at_threshold = _mm512_set1_epi32(static_cast<int32_t>(threshold));
    const __m128i ones = _mm_set1_epi8(1);
    for (; i + 16 <= size; i += 16) {
      const __m512i block = _mm512_loadu_si512(keys + i);
      const uint32_t equal = _mm512_cmpeq_epu32_mask(block, at_threshold);
      const int32_t equal_count = __builtin_popcount(equal);
      // The lowest `left` of the equal lanes.
      const uint32_t taken = equal_count <= left ? equal : _pdep_u32((1u << left) - 1, equal);
      left -= __builtin_popcount(taken);
      const __mmask16 kept = _mm512_cmpgt_epu32_mask(block, at_threshold) | taken;
      _mm_storeu_si128(reinterpret_cast<__m128i*>(keep + i), _mm_maskz_mov_epi8(kept, ones));
    }
  }
#else
  if constexpr (!Indexed) {
    // Where the keys at the threshold stop being taken: 16 keys at a time while a block's
    // equal keys are all taken, then one at a time.
    int64_t stop = 0;
    for (; stop + 16 <= size; stop += 16) {
      int32_t block = 0;
      for (int lane = 0; lane < 16; ++lane) block += keys[stop + lane] == threshold;
      if (block >= left) break;
      left -= block;
    }
    for (; left > 0; ++stop) left -= keys[stop] == threshold;
    // Kept: keys >= threshold before `stop`, keys > threshold from there (no branch per key:
    // whether a key is above the threshold is not predictable).
    MarkAtLeast(keys, stop, threshold, keep);
    MarkAbove(keys + stop, size - stop, threshold, keep + stop);
    return;
  }
#endif
  for (; i < size; ++i) {
    const bool is_equal = keys[i] == threshold;
    at(i) = keys[i] > threshold || (is_equal && left > 0);
    left -= is_equal;
  }
}

// Where every segment starts when the segments are listed one after the other: [S + 1] offsets
// from sizes [S]; null if they add up to more than `count` features.
std::unique_ptr<int64_t[]> SegmentStarts(const int32_t* sizes, int64_t segments, int64_t count) {
  std::unique_ptr<int64_t[]> starts(new int64_t[segments + 1]);
  starts[0] = 0;
  for (int64_t s = 0; s < segments; ++s) starts[s + 1] = starts[s] + sizes[s];
  if (starts[segments] > count) starts.reset();
  return starts;
}

// A stable counting sort of the features by segment: order [count], the features of segment s at
// starts[s] .. starts[s + 1] in their order; put(at, i) stores feature i's value at place `at`.
// Features whose id is outside [0, S), or beyond their segment's size, are left out.
template <typename Put>
std::unique_ptr<int64_t[]> SortBySegment(const int32_t* id, int64_t count, int64_t segments,
                                         const int64_t* starts, const Put& put) {
  std::unique_ptr<int64_t[]> order(new int64_t[count]);
  std::unique_ptr<int64_t[]> next(new int64_t[segments]);
  std::copy(starts, starts + segments, next.get());
  for (int64_t i = 0; i < count; ++i) {
    const int32_t s = id[i];
    if (s < 0 || s >= segments || next[s] >= starts[s + 1]) continue;
    const int64_t at = next[s]++;
    order[at] = i;
    put(at, i);
  }
  return order;
}

// The order-preserving unsigned key of tempjax.strategies._keys: a float32 value's key (NaN
// lowest, -0.0 and subnormals equal to 0, which XLA flushes on the CPU), or a uint32 key as is.
inline uint32_t KeyOf(uint32_t key) { return key; }
inline uint32_t KeyOf(float value) {
  if (value != value) return 0;
  if (std::fabs(value) < std::numeric_limits<float>::min()) value = 0.0f;
  const uint32_t bits = BitCast<uint32_t>(value);
  return (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
}

// The selection of tempjax.strategies._keep_jax: keys [N] (uint32 keys, or float32 values whose
// keys are taken), segment [N] int32 in [0, S) (a feature outside is never kept), want and sizes
// [S] int32 (the features of every segment), listed [] bool (the segment ids never decrease),
// ties [] bool -> keep [N] bool: the want[s] largest keys of every segment s, ties at a
// segment's threshold broken by the lower index, or all kept with `ties`. Listed segments are
// read in place; others are first gathered by a stable counting sort.
template <ffi::DataType Type>
ffi::Error Keep(ffi::ThreadPool pool, ffi::Buffer<Type> keys, ffi::Buffer<ffi::S32> segment,
                ffi::Buffer<ffi::S32> want, ffi::Buffer<ffi::S32> sizes,
                ffi::Buffer<ffi::PRED> listed, ffi::Buffer<ffi::PRED> ties,
                ffi::ResultBuffer<ffi::PRED> keep) {
  const int64_t count = keys.element_count(), segments = want.element_count();
  if (static_cast<int64_t>(segment.element_count()) != count ||
      static_cast<int64_t>(sizes.element_count()) != segments || listed.element_count() != 1 ||
      ties.element_count() != 1)
    return ffi::Error::InvalidArgument("keep: keys and segment [N], want and sizes [S], "
                                       "listed and ties []");
  const auto* key = keys.typed_data();
  const int32_t* id = segment.typed_data();
  const int32_t* wanted = want.typed_data();
  const bool in_place = listed.typed_data()[0], keep_ties = ties.typed_data()[0];
  bool* kept = keep->typed_data();
  std::fill(kept, kept + count, false);
  const auto starts = SegmentStarts(sizes.typed_data(), segments, count);
  if (!starts)
    return ffi::Error::InvalidArgument("keep: the segment sizes add up to more than the keys");
  if (!in_place) {
    std::unique_ptr<uint32_t[]> sorted_keys(new uint32_t[count]);
    const auto order = SortBySegment(id, count, segments, starts.get(), [&](int64_t at, int64_t i) {
      sorted_keys[at] = KeyOf(key[i]);
    });
    ParallelFor(pool, segments, 64, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        const int64_t first = starts[s], size = starts[s + 1] - first;
        if (wanted[s] >= size) {
          for (int64_t i = first; i < first + size; ++i) kept[order[i]] = true;
        } else if (wanted[s] > 0) {
          KeepLargest<true>(sorted_keys.get() + first, order.get() + first, size, wanted[s],
                            keep_ties, kept);
        }
      }
    });
    return ffi::Error::Success();
  }
  constexpr bool kUnsigned = Type == ffi::DataType::U32;
  ParallelFor(pool, segments, 64, [&](int64_t begin, int64_t end) {
    std::vector<uint32_t> scratch;  // a listed segment's keys, where they must be taken
    for (int64_t s = begin; s < end; ++s) {
      const int64_t first = starts[s], size = starts[s + 1] - first;
      if (wanted[s] >= size) {
        std::fill(kept + first, kept + first + size, true);
        continue;
      }
      if (wanted[s] <= 0) continue;
      const uint32_t* segment_keys;
      if constexpr (kUnsigned) {
        segment_keys = key + first;
      } else {
        scratch.resize(size);
        for (int64_t i = 0; i < size; ++i) scratch[i] = KeyOf(key[first + i]);
        segment_keys = scratch.data();
      }
      KeepLargest<false>(segment_keys, nullptr, size, wanted[s], keep_ties, kept + first);
    }
  });
  return ffi::Error::Success();
}

// The features of every segment: segment [N] int32 -> sizes [S] int32 (ids outside [0, S) are
// not counted) and listed [] bool (the ids never decrease), in one pass split over the threads.
ffi::Error SegmentSizes(ffi::ThreadPool pool, ffi::Buffer<ffi::S32> segment,
                        ffi::ResultBuffer<ffi::S32> sizes, ffi::ResultBuffer<ffi::PRED> listed) {
  const int64_t count = segment.element_count(), segments = sizes->element_count();
  const int32_t* id = segment.typed_data();
  const int64_t threads = std::max<int64_t>(pool.num_threads(), 1);
  const int64_t parts = std::max<int64_t>(std::min(threads, count / (1 << 16)), 1);
  std::unique_ptr<int32_t[]> counts(new int32_t[parts * segments]());
  std::unique_ptr<bool[]> ordered(new bool[parts]);
  ForEachChunk(pool, parts, [&](int64_t part) {
    const auto [begin, end] = Range(count, parts, part);
    int32_t* part_counts = counts.get() + part * segments;
    bool in_order = true;
    // Run by run: one increment per feature would wait on the last one for the same segment.
    for (int64_t i = begin; i < end;) {
      const int32_t s = id[i];
      int64_t stop = i + 1;
#ifdef TEMPJAX_AVX512
      const __m512i run = _mm512_set1_epi32(s);
      for (; stop + 16 <= end; stop += 16) {
        const uint32_t other = _mm512_cmpneq_epi32_mask(_mm512_loadu_si512(id + stop), run);
        if (other) {
          stop += __builtin_ctz(other);
          break;
        }
      }
#endif
      while (stop < end && id[stop] == s) ++stop;
      if (s >= 0 && s < segments) part_counts[s] += static_cast<int32_t>(stop - i);
      in_order &= i == begin || id[i - 1] < s;
      i = stop;
    }
    ordered[part] = in_order;
  });
  bool in_order = true;
  for (int64_t part = 0; part < parts; ++part) {
    in_order &= ordered[part];
    const int64_t begin = Range(count, parts, part).first;
    if (begin > 0 && begin < count) in_order &= id[begin - 1] <= id[begin];
  }
  int32_t* total = sizes->typed_data();
  for (int64_t s = 0; s < segments; ++s) {
    int32_t sum = 0;
    for (int64_t part = 0; part < parts; ++part) sum += counts[part * segments + s];
    total[s] = sum;
  }
  listed->typed_data()[0] = in_order;
  return ffi::Error::Success();
}

// The Monte-Carlo noise: tempjax's own counter-based generator, SplitMix64 (Steele, Lea & Flood,
// "Fast splittable pseudorandom number generators", OOPSLA 2014): output n of the stream `seed`
// is Mix64(seed + n x kGamma). Element `counter` of a key's noise is output counter + 1 of the
// stream whose seed is the key's words folded in 64 bits at a time (KeySeed).
constexpr uint64_t kGamma = 0x9E3779B97F4A7C15ull;

inline uint64_t Mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// The seed of a key's stream: words [w0, w1, ...] as 64-bit chunks c_j = w_2j << 32 | w_2j+1
// (a last odd word alone), seed = Mix64(... Mix64(Mix64(c_0 + kGamma) ^ c_1 + kGamma) ...).
// Mix64 is a bijection: distinct keys of two words (threefry's) give distinct seeds.
inline uint64_t KeySeed(const uint32_t* words, int64_t count) {
  uint64_t seed = 0;
  for (int64_t i = 0; i < count; i += 2) {
    const uint64_t chunk = i + 1 < count ? (uint64_t{words[i]} << 32) | words[i + 1]
                                         : uint64_t{words[i]};
    seed = Mix64((seed ^ chunk) + kGamma);
  }
  return seed;
}

// The uniform of an element of the noise from its generator output `bits` (that of element
// `counter`: Mix64(seed + (counter + 1) x kGamma)): (2k + 1) / 2**24 for k the top 23 bits, in
// [2**-24, 1 - 2**-24] (exact in float32; never 0 or 1).
inline float UniformOf(uint64_t bits) {
  return static_cast<float>(static_cast<int32_t>(bits >> 40) | 1) * 0x1p-24f;
}

// tempjax's natural logarithm of a positive normal float32 x (no other input reaches it): x =
// 2**e m with m in [sqrt(1/2), sqrt(2)), and with f = m - 1 (exact) and s = f / (2 + f), |s| <=
// 0.172, log m = 2 atanh(s) = f - s (f - 2 s**2 P(s**2)) with P(z) = 1/3 + z/5 + z**2/7 + z**3/9,
// the atanh series to s**9 (its remainder is below 2e-9 of the result), plus e log 2 in two parts
// (Cody & Waite). No branches: loops calling it vectorise.
inline float Log(float x) {
  const uint32_t bits = BitCast<uint32_t>(x);
  // e: the exponent that puts m into [sqrt(1/2), sqrt(2)) (0x3F3504F3: sqrt(1/2)).
  const int32_t e = static_cast<int32_t>(bits - 0x3F3504F3u) >> 23;
  const float m = BitCast<float>(bits - (static_cast<uint32_t>(e) << 23));
  const float f = m - 1.0f;
  const float s = f / (2.0f + f);
  const float z = s * s;
  const float p = ((z * (1.0f / 9.0f) + (1.0f / 7.0f)) * z + (1.0f / 5.0f)) * z + (1.0f / 3.0f);
  const float exponent = static_cast<float>(e);
  constexpr float kLog2High = 0.693359375f, kLog2Low = -2.12194440e-4f;  // high part: 9 bits
  return exponent * kLog2High + (f - (s * (f - 2.0f * z * p) - exponent * kLog2Low));
}

// The power of two that brings a map's largest roulette weight into [1, 2) ([2, 4) at the top
// exponent), so that the keys w / E neither overflow nor underflow.
inline float WeightScale(float largest) {
  const uint32_t exponent = (BitCast<uint32_t>(largest) >> 23) & 0xFFu;
  return BitCast<float>((254u - std::clamp(exponent, 1u, 253u)) << 23);
}

// The Monte-Carlo key of tempjax.strategies._perturbed_jax: (weight x scale) / E, with the
// roulette weight value - lowest + eps of a finite value (lowest: the smallest finite value of
// its segment), +inf for +inf, 0 for -inf and NaN, and E = -log(u) ~ Exp(1) for the uniform u.
inline float MonteCarloKey(float value, float lowest, float scale, float eps, float uniform) {
  const float infinity = std::numeric_limits<float>::infinity();
  const float finite_weight = (value - lowest) + eps;
  const float weight = std::fabs(value) < infinity ? finite_weight
                                                   : (value == infinity ? infinity : 0.0f);
  return (weight * scale) / -Log(uniform);
}

// (smallest, largest) finite value of values[0..size) ((+inf, -inf) if none): 8 lanes at a time
// with AVX2 (compilers leave the loop below scalar), then one at a time.
std::pair<float, float> FiniteRange(const float* values, int64_t size) {
  const float infinity = std::numeric_limits<float>::infinity();
  float low = infinity, high = -infinity;
  int64_t i = 0;
#if defined(__AVX2__)
  const __m256 plus = _mm256_set1_ps(infinity), minus = _mm256_set1_ps(-infinity);
  const __m256 sign = _mm256_set1_ps(-0.0f);
  __m256 lows = plus, highs = minus;
  for (; i + 8 <= size; i += 8) {
    const __m256 value = _mm256_loadu_ps(values + i);
    const __m256 finite = _mm256_cmp_ps(_mm256_andnot_ps(sign, value), plus, _CMP_LT_OQ);
    lows = _mm256_min_ps(lows, _mm256_blendv_ps(plus, value, finite));
    highs = _mm256_max_ps(highs, _mm256_blendv_ps(minus, value, finite));
  }
  alignas(32) float lane_lows[8], lane_highs[8];
  _mm256_store_ps(lane_lows, lows);
  _mm256_store_ps(lane_highs, highs);
  low = *std::min_element(lane_lows, lane_lows + 8);
  high = *std::max_element(lane_highs, lane_highs + 8);
#endif
  for (; i < size; ++i)
    if (std::fabs(values[i]) < infinity) {
      low = std::min(low, values[i]);
      high = std::max(high, values[i]);
    }
  return {low, high};
}

// uniforms[i] = the uniform of noise element noise + i for i in [0, size): the generator's input
// advanced by an addition per element (not a 64-bit product, which AVX2 has no instruction
// for), in a loop that vectorises.
void ConsecutiveUniforms(uint64_t seed, uint64_t noise, int64_t size, float* __restrict uniforms) {
  uint64_t state = seed + (noise + 1) * kGamma;
  for (int64_t i = 0; i < size; ++i) {
    uniforms[i] = UniformOf(Mix64(state));
    state += kGamma;
  }
}

// keys[i] = KeyOf(MonteCarloKey(values[i], lowest, scale, eps, uniforms[i])) for i in [0, size),
// in a loop of its own that vectorises (with the noise's, it would not). A Monte-Carlo key is
// never negative nor NaN: its order key is its bits with the sign bit set, float32's subnormals
// as 0 (as KeyOf, without its other cases).
void MonteCarloOrderKeys(const float* __restrict values, const float* __restrict uniforms,
                         int64_t size, float lowest, float scale, float eps,
                         uint32_t* __restrict keys) {
  for (int64_t i = 0; i < size; ++i) {
    const uint32_t bits = BitCast<uint32_t>(MonteCarloKey(values[i], lowest, scale, eps,
                                                          uniforms[i]));
    keys[i] = (bits < 0x00800000u ? 0u : bits) | 0x80000000u;
  }
}

// The Monte-Carlo draw of tempjax.strategies._monte_carlo_with: values [N] float32 in segments
// (segment [N] int32 in [0, S), want and sizes [S], listed [] as for Keep) and a random key's
// data [K] uint32 (jax.random.key_data) -> keep [N] bool, the want[s] largest MonteCarloKey()s
// of every segment s (with its lowest finite value and the WeightScale() of its largest weight;
// ties by the lower index, as Keep), the keys made in cache one segment at a time, never
// stored. Feature i is column i % width of row i / width, and its noise is element
// row * noise_width + column of the key's stream: the noise is drawn for rows of
// noise_width >= width, so that padding a row never changes a feature's draw. A segment that
// keeps all or none of its features draws no noise.
ffi::Error MonteCarloKeep(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> values,
                          ffi::Buffer<ffi::S32> segment, ffi::Buffer<ffi::S32> want,
                          ffi::Buffer<ffi::S32> sizes, ffi::Buffer<ffi::PRED> listed,
                          ffi::Buffer<ffi::U32> key, int64_t width, int64_t noise_width,
                          float eps, ffi::ResultBuffer<ffi::PRED> keep) {
  const int64_t count = values.element_count(), segments = sizes.element_count();
  if (static_cast<int64_t>(segment.element_count()) != count ||
      static_cast<int64_t>(want.element_count()) != segments || listed.element_count() != 1 ||
      key.element_count() == 0 || width < 1 || noise_width < width || count % width != 0)
    return ffi::Error::InvalidArgument(
        "monte_carlo_keep: values and segment [R * width], want and sizes [S], listed [], key "
        "[K >= 1], noise_width >= width >= 1");
  const float* value = values.typed_data();
  const int32_t* id = segment.typed_data();
  const int32_t* wanted = want.typed_data();
  bool* kept = keep->typed_data();
  const uint64_t seed = KeySeed(key.typed_data(), static_cast<int64_t>(key.element_count()));
  // The noise element of feature i: its row's noise starts at row * noise_width.
  const auto noise_of = [width, skip = noise_width - width](int64_t i) {
    return static_cast<uint64_t>(i + i / width * skip);
  };
  const auto starts = SegmentStarts(sizes.typed_data(), segments, count);
  if (!starts)
    return ffi::Error::InvalidArgument(
        "monte_carlo_keep: the sizes add up to more than the values");
  std::fill(kept, kept + count, false);
  if (listed.typed_data()[0]) {
    ParallelFor(pool, segments, 64, [&](int64_t begin, int64_t end) {
      std::vector<float> uniforms;  // a segment's noise
      std::vector<uint32_t> keys;  // its keys
      for (int64_t s = begin; s < end; ++s) {
        const int64_t first = starts[s], size = starts[s + 1] - first;
        if (wanted[s] >= size) {
          std::fill(kept + first, kept + first + size, true);
          continue;
        }
        if (wanted[s] <= 0) continue;
        const auto [lowest, highest] = FiniteRange(value + first, size);
        uniforms.resize(size);
        keys.resize(size);
        // A listed segment lies within one row (its ids are row * groups + group): its noise
        // elements are consecutive.
        ConsecutiveUniforms(seed, noise_of(first), size, uniforms.data());
        MonteCarloOrderKeys(value + first, uniforms.data(), size, lowest,
                            WeightScale((highest - lowest) + eps), eps, keys.data());
        KeepLargest<false>(keys.data(), nullptr, size, wanted[s], false, kept + first);
      }
    });
    return ffi::Error::Success();
  }
  // Segments in no order: gathered first by a stable counting sort (as Keep does).
  std::unique_ptr<float[]> sorted_values(new float[count]);
  const auto order = SortBySegment(id, count, segments, starts.get(), [&](int64_t at, int64_t i) {
    sorted_values[at] = value[i];
  });
  ParallelFor(pool, segments, 64, [&](int64_t begin, int64_t end) {
    std::vector<float> uniforms;
    std::vector<uint32_t> keys;
    for (int64_t s = begin; s < end; ++s) {
      const int64_t first = starts[s], size = starts[s + 1] - first;
      const int64_t* index = order.get() + first;
      if (wanted[s] >= size) {
        for (int64_t i = 0; i < size; ++i) kept[index[i]] = true;
        continue;
      }
      if (wanted[s] <= 0) continue;
      const auto [lowest, highest] = FiniteRange(sorted_values.get() + first, size);
      uniforms.resize(size);
      keys.resize(size);
      for (int64_t i = 0; i < size; ++i)
        uniforms[i] = UniformOf(Mix64(seed + (noise_of(index[i]) + 1) * kGamma));
      MonteCarloOrderKeys(sorted_values.get() + first, uniforms.data(), size, lowest,
                          WeightScale((highest - lowest) + eps), eps, keys.data());
      KeepLargest<true>(keys.data(), index, size, wanted[s], false, kept);
    }
  });
  return ffi::Error::Success();
}

}  // namespace

#include "persistence.h"  // the persistence filter's update (uses ParallelFor)

XLA_FFI_DEFINE_HANDLER_SYMBOL(tempjax_weighted_by_group, WeightedByGroup,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S8>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

// The selection, for uint32 keys and for float32 values.
#define TEMPJAX_KEEP_HANDLER(name, type)                                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(name, Keep<type>,                       \
                                ffi::Ffi::Bind()                        \
                                    .Ctx<ffi::ThreadPool>()             \
                                    .Arg<ffi::Buffer<type>>()           \
                                    .Arg<ffi::Buffer<ffi::S32>>()       \
                                    .Arg<ffi::Buffer<ffi::S32>>()       \
                                    .Arg<ffi::Buffer<ffi::S32>>()       \
                                    .Arg<ffi::Buffer<ffi::PRED>>()      \
                                    .Arg<ffi::Buffer<ffi::PRED>>()      \
                                    .Ret<ffi::Buffer<ffi::PRED>>());
TEMPJAX_KEEP_HANDLER(tempjax_keep, ffi::U32)
TEMPJAX_KEEP_HANDLER(tempjax_keep_f32, ffi::F32)

XLA_FFI_DEFINE_HANDLER_SYMBOL(tempjax_segment_sizes, SegmentSizes,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(tempjax_monte_carlo_keep, MonteCarloKeep,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Attr<int64_t>("width")
                                  .Attr<int64_t>("noise_width")
                                  .Attr<float>("eps")
                                  .Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(tempjax_vote, Vote,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Attr<int64_t>("maps")
                                  .Attr<int64_t>("bins")
                                  .Attr<float>("bin_width")
                                  .Attr<float>("tolerance")
                                  .Attr<int64_t>("min_inliers")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());

// -- the Python extension module ---------------------------------------------------------------
// `targets`: {FFI target name: capsule of its handler} (for jax.ffi.register_ffi_target);
// `variant`: the instruction set this module was built for; `cpu_variants()`: the variants this
// CPU runs, best first (the baseline module is imported first to ask).
#ifndef TEMPJAX_MODULE
#error "build with -DTEMPJAX_MODULE=<module name> -DTEMPJAX_VARIANT=<variant> (setup.py does)"
#endif
#define TEMPJAX_STRING_(x) #x
#define TEMPJAX_STRING(x) TEMPJAX_STRING_(x)
#define TEMPJAX_INIT_(name) PyInit_##name
#define TEMPJAX_INIT(name) TEMPJAX_INIT_(name)

namespace {

// A C-contiguous buffer of a Python object (released when it goes), checked for its item size
// and number of items.
class HostBuffer {
 public:
  HostBuffer(PyObject* object, const char* name, Py_ssize_t itemsize, Py_ssize_t items,
             bool writable) {
    const int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(object, &view_, flags) < 0) return;
    held_ = true;
    if (view_.itemsize != itemsize || view_.len != itemsize * items) {
      PyErr_Format(PyExc_ValueError, "vote: %s must hold %zd items of %zd bytes, got %zd bytes",
                   name, items, itemsize, view_.len);
      return;
    }
    ok_ = true;
  }
  ~HostBuffer() {
    if (held_) PyBuffer_Release(&view_);
  }
  bool ok() const { return ok_; }
  template <typename T>
  T* data() const {
    return static_cast<T*>(view_.buf);
  }

 private:
  Py_buffer view_{};
  bool held_ = false, ok_ = false;
};

// vote(dx, mask, group, rows, width, maps, bins, bin_width, tolerance, min_inliers, threads,
// shift, winner, histogram, inliers): VoteRows on host buffers (dx float32 and mask bool
// [rows * width], group int32 [width]; outputs shift float32 and winner int32 [rows * maps],
// histogram int32 [rows * maps * bins], inliers bool [rows * width]) on `threads` threads, the
// GIL released. Returns -1, or where the dx of a match is not finite the index of the first such
// match (the outputs then mean nothing).
PyObject* HostVote(PyObject*, PyObject* args) {
  PyObject *dx_object, *mask_object, *group_object, *shift_object, *winner_object,
      *histogram_object, *inliers_object;
  long long rows, width, maps, bins, min_inliers, threads;
  float bin_width, tolerance;
  if (!PyArg_ParseTuple(args, "OOOLLLLffLLOOOO", &dx_object, &mask_object, &group_object, &rows,
                        &width, &maps, &bins, &bin_width, &tolerance, &min_inliers, &threads,
                        &shift_object, &winner_object, &histogram_object, &inliers_object))
    return nullptr;
  if (rows < 0 || width < 0 || maps < 1 || bins < 1 || rows > (1LL << 40) / std::max(width, 1LL) ||
      maps > (1LL << 40) / bins) {
    PyErr_SetString(PyExc_ValueError, "vote: rows, width >= 0, maps, bins >= 1");
    return nullptr;
  }
  const Py_ssize_t count = rows * width, per_map = rows * maps;
  const HostBuffer dx(dx_object, "dx", 4, count, false);
  if (!dx.ok()) return nullptr;
  const HostBuffer mask(mask_object, "mask", 1, count, false);
  if (!mask.ok()) return nullptr;
  const HostBuffer group(group_object, "group", 4, width, false);
  if (!group.ok()) return nullptr;
  const HostBuffer shift(shift_object, "shift", 4, per_map, true);
  if (!shift.ok()) return nullptr;
  const HostBuffer winner(winner_object, "winner", 4, per_map, true);
  if (!winner.ok()) return nullptr;
  const HostBuffer histogram(histogram_object, "histogram", 4, per_map * bins, true);
  if (!histogram.ok()) return nullptr;
  const HostBuffer inliers(inliers_object, "inliers", 1, count, true);
  if (!inliers.ok()) return nullptr;
  int64_t first_non_finite = -1;
  bool in_range = true;
  Py_BEGIN_ALLOW_THREADS
  HostThreads pool(threads);
  bool non_finite = false;
  in_range = VoteRows(pool, dx.data<float>(), mask.data<bool>(), rows, width,
                      group.data<int32_t>(), maps, bins, bin_width, tolerance, min_inliers,
                      shift.data<float>(), winner.data<int32_t>(), histogram.data<int32_t>(),
                      inliers.data<bool>(), non_finite);
  // Found only where the vote saw one (rare): one pass more.
  for (int64_t i = 0; non_finite && i < count; ++i)
    if (mask.data<bool>()[i] && !(std::fabs(dx.data<float>()[i]) <=
                                   std::numeric_limits<float>::max())) {
      first_non_finite = i;
      break;
    }
  Py_END_ALLOW_THREADS
  if (!in_range) {
    PyErr_SetString(PyExc_ValueError, "vote: a match's map is outside [0, maps)");
    return nullptr;
  }
  return PyLong_FromLongLong(first_non_finite);
}

PyObject* CpuVariants(PyObject*, PyObject*) {
  PyObject* variants = PyList_New(0);
  if (!variants) return nullptr;
#if defined(__x86_64__) && ((defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12) || \
                            (defined(__clang__) && __clang_major__ >= 18))
  __builtin_cpu_init();
  // Also checks that the operating system saves the vector registers (XGETBV).
  const bool v3 = __builtin_cpu_supports("x86-64-v3");
  const bool v4 = v3 && __builtin_cpu_supports("x86-64-v4");
  for (const char* name : {v4 ? "x86-64-v4" : nullptr, v3 ? "x86-64-v3" : nullptr}) {
    if (!name) continue;
    PyObject* item = PyUnicode_FromString(name);
    if (!item || PyList_Append(variants, item) < 0) {
      Py_XDECREF(item);
      Py_DECREF(variants);
      return nullptr;
    }
    Py_DECREF(item);
  }
#endif
  return variants;
}

PyMethodDef kMethods[] = {
    {"cpu_variants", CpuVariants, METH_NOARGS,
     "The instruction-set variants of the kernels this CPU runs, best first (x86-64-v4, "
     "x86-64-v3); the baseline always runs."},
    {"vote", HostVote, METH_VARARGS,
     "The histogram vote on host buffers, without XLA (see HostVote in kernels.cc)."},
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, TEMPJAX_STRING(TEMPJAX_MODULE),
                       "tempjax's C++ CPU kernels (XLA FFI handlers).", -1, kMethods,
                       nullptr, nullptr, nullptr, nullptr};

int AddTarget(PyObject* targets, const char* name, void* handler) {
  PyObject* capsule = PyCapsule_New(handler, nullptr, nullptr);
  if (!capsule) return -1;
  const int status = PyDict_SetItemString(targets, name, capsule);
  Py_DECREF(capsule);
  return status;
}

}  // namespace

PyMODINIT_FUNC TEMPJAX_INIT(TEMPJAX_MODULE)(void) {
  PyObject* module = PyModule_Create(&kModule);
  if (!module) return nullptr;
  PyObject* targets = PyDict_New();
  const bool ok =
      targets && AddTarget(targets, "tempjax_weighted_by_group",
                           reinterpret_cast<void*>(&tempjax_weighted_by_group)) == 0 &&
      AddTarget(targets, "tempjax_vote", reinterpret_cast<void*>(&tempjax_vote)) == 0 &&
      AddTarget(targets, "tempjax_keep", reinterpret_cast<void*>(&tempjax_keep)) == 0 &&
      AddTarget(targets, "tempjax_keep_f32", reinterpret_cast<void*>(&tempjax_keep_f32)) == 0 &&
      AddTarget(targets, "tempjax_segment_sizes",
                reinterpret_cast<void*>(&tempjax_segment_sizes)) == 0 &&
      AddTarget(targets, "tempjax_monte_carlo_keep",
                reinterpret_cast<void*>(&tempjax_monte_carlo_keep)) == 0 &&
      AddTarget(targets, "tempjax_persistence",
                reinterpret_cast<void*>(&tempjax_persistence)) == 0 &&
      PyModule_AddObject(module, "targets", targets) == 0;
  if (!ok ||
      PyModule_AddStringConstant(module, "variant", TEMPJAX_STRING(TEMPJAX_VARIANT)) < 0) {
    if (!ok) Py_XDECREF(targets);
    Py_DECREF(module);
    return nullptr;
  }
  return module;
}
