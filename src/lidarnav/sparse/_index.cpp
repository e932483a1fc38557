// Index primitives of the sparse engine on CPU: each replaces a chain of torch ops whose
// dispatch and sorts dominate a forward pass on a few cores (see native.py, which compiles this
// file on first use and calls it through ctypes, and the torch-op twins that tests compare).
// Plain C++ with no torch headers, so it compiles in about a second; OpenMP resolves to the
// libgomp that torch has already loaded, so these loops share torch's thread pool. All loops are linear except
// one radix sort; none allocates more than the caller's sizes.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <utility>
#include <vector>

namespace {

constexpr int kDigitBits = 11;
constexpr int kDigits = 1 << kDigitBits;
// The longest run of consecutive deltas: a kernel column of 2 * MARGIN + 1 offsets (coords.py).
constexpr int64_t kMaxRun = 32;

// Stable LSD radix sort of (value, index) pairs on the low `bits` bits of the values; the result
// ends in the first pair of buffers.
template <typename U>
void radix_sort(U* val, int32_t* idx, U* val2, int32_t* idx2, int64_t n, int bits) {
  std::vector<int64_t> count(kDigits);
  bool in_first = true;
  for (int shift = 0; shift < bits; shift += kDigitBits) {
    std::fill(count.begin(), count.end(), 0);
    for (int64_t i = 0; i < n; ++i) ++count[(val[i] >> shift) & (kDigits - 1)];
    int64_t sum = 0;
    for (auto& c : count) { const int64_t k = c; c = sum; sum += k; }
    for (int64_t i = 0; i < n; ++i) {
      const int64_t p = count[(val[i] >> shift) & (kDigits - 1)]++;
      val2[p] = val[i];
      idx2[p] = idx[i];
    }
    std::swap(val, val2);
    std::swap(idx, idx2);
    in_first = !in_first;
  }
  if (!in_first) {  // the sorted pairs sit in the second buffers
    std::memcpy(val2, val, n * sizeof(U));
    std::memcpy(idx2, idx, n * sizeof(int32_t));
  }
}

template <typename U, typename K>
int64_t unique_sorted(const K* keys, int64_t n, K lo, int bits, K* uniq, int64_t* inverse) {
  std::vector<U> val(n), val2(n);
  std::vector<int32_t> idx(n), idx2(n);
  for (int64_t i = 0; i < n; ++i) {
    val[i] = static_cast<U>(static_cast<uint64_t>(keys[i]) - static_cast<uint64_t>(lo));
    idx[i] = static_cast<int32_t>(i);
  }
  radix_sort(val.data(), idx.data(), val2.data(), idx2.data(), n, bits);
  int64_t m = -1;
  for (int64_t i = 0; i < n; ++i) {
    if (i == 0 || val[i] != val[i - 1]) uniq[++m] = static_cast<K>(static_cast<uint64_t>(lo) + val[i]);
    inverse[idx[i]] = m;
  }
  return m + 1;
}

// Sorted unique keys and the row of every key among them: torch.unique(sorted=True,
// return_inverse=True). Returns the number of unique keys; n < 2^31.
template <typename K>
int64_t unique_inverse(const K* keys, int64_t n, K* uniq, int64_t* inverse) {
  if (n == 0) return 0;
  const auto [lo_it, hi_it] = std::minmax_element(keys, keys + n);
  const uint64_t range = static_cast<uint64_t>(*hi_it) - static_cast<uint64_t>(*lo_it);
  const int bits = range == 0 ? 0 : 64 - __builtin_clzll(range);
  if (bits <= 32) return unique_sorted<uint32_t>(keys, n, *lo_it, bits, uniq, inverse);
  return unique_sorted<uint64_t>(keys, n, *lo_it, bits, uniq, inverse);
}

// One run of consecutive deltas d, d + 1, ..., d + len - 1 (the z offsets of one (x, y) column of
// a kernel, z being the fastest digit of a key) over sites [lo, hi); the row of key keys[i] + d + m
// goes to out[i * kv + m]. `keys` ends in `len` + 1 sentinels above every query. A merge walk
// finds where keys[i] + d would sit; keys are unique integers, so key keys[i] + d + m can only be
// in one of the next m + 1 slots. The walk's first steps and the slot checks are branch-free: the
// walk's branch is what costs on random sites.
void search_run(const int64_t* keys, int64_t n, int64_t d, int64_t len, int64_t lo, int64_t hi, int32_t* out,
                int64_t kv) {
  int64_t p = std::lower_bound(keys, keys + n, keys[lo] + d) - keys;
  for (int64_t i = lo; i < hi; ++i) {
    const int64_t q = keys[i] + d;
    p += keys[p] < q;
    p += keys[p] < q;
    while (keys[p] < q) ++p;
    for (int64_t m = 0; m < len; ++m) {
      int64_t row = n;
      for (int64_t t = 0; t <= m; ++t) row = keys[p + t] == q + m ? p + t : row;
      out[i * kv + m] = static_cast<int32_t>(row);
    }
  }
}

// The gather table [n, kv] of a submanifold conv over sorted unique keys: out[i * kv + j] is the
// row of key keys[i] + deltas[j], or n where there is none (deltas in kernel order, so ascending).
// Runs of consecutive deltas share one walk; the sites are split between `threads` OpenMP threads
// (each entry is written once, so the result does not depend on the split).
template <typename K>
void neighbour_table(const K* keys, int64_t n, const int64_t* deltas, int64_t kv, int32_t* out, int threads) {
  if (n == 0) return;
  std::vector<std::pair<int64_t, int64_t>> runs;  // (first delta index, length)
  for (int64_t j = 0; j < kv; ++j) {
    if (!runs.empty() && deltas[j] == deltas[j - 1] + 1 && runs.back().second < kMaxRun) ++runs.back().second;
    else runs.emplace_back(j, 1);
  }
  std::vector<int64_t> padded(keys, keys + n);
  padded.resize(n + kMaxRun + 1, std::numeric_limits<int64_t>::max());
  threads = n < 4096 ? 1 : std::max(1, threads);
#pragma omp parallel for num_threads(threads) schedule(static, 1)
  for (int t = 0; t < threads; ++t) {
    const int64_t lo = n * t / threads, hi = n * (t + 1) / threads;
    if (lo == hi) continue;
    for (const auto& [j, len] : runs) search_run(padded.data(), n, deltas[j], len, lo, hi, out + j, kv);
  }
}

// Stable counting sort of keys in [0, bins): order[r] is the r-th row in key order (equal keys
// in row order), counts[b] the rows of key b. torch.sort(stable=True).indices with bincount.
// Returns -1 (writing no order) if a key lies outside [0, bins).
template <typename K>
int64_t bin_order(const K* keys, int64_t n, int64_t bins, int64_t* order, int64_t* counts) {
  std::fill(counts, counts + bins, 0);
  for (int64_t i = 0; i < n; ++i) {
    if (keys[i] < 0 || keys[i] >= bins) return -1;
    ++counts[keys[i]];
  }
  std::vector<int64_t> next(bins);
  int64_t sum = 0;
  for (int64_t b = 0; b < bins; ++b) { next[b] = sum; sum += counts[b]; }
  for (int64_t i = 0; i < n; ++i) order[next[keys[i]]++] = i;
  return 0;
}


// ---- convolution --------------------------------------------------------------------------------

// Eight floats in one register (GCC/Clang vector extension); the unaligned alias loads from rows.
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4), may_alias));

// out[s, :] = sum over the pairs (k, r) of output s of x[r, :] @ w[k], the pairs of s being
// (lists[2 e], lists[2 e + 1]) for ptr[s] <= e < ptr[s + 1] (ln_row_ptr). Every output
// row is one thread's and summed in a fixed order, so the bits do not depend on the thread count.
// NB registers of 8 output channels hold the sum, in P partial sums over interleaved input
// channels so that P * NB independent FMA chains hide the FMA latency.
template <int NB>
void conv_rows(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
               const float* w, int64_t cout, int64_t c0, float* out, int threads) {
  constexpr int P = NB == 1 ? 8 : NB == 2 ? 4 : NB <= 4 ? 2 : 1;
#pragma omp parallel for num_threads(threads) schedule(static, 256)
  for (int64_t s = 0; s < n_out; ++s) {
    v8 acc[P][NB];
#pragma GCC unroll 8
    for (int p = 0; p < P; ++p)
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) acc[p][b] = v8{};
    const int32_t* pairs = lists + 2 * ptr[s];
    for (int64_t e = 0; e < ptr[s + 1] - ptr[s]; ++e) {
      const float* xr = x + static_cast<int64_t>(pairs[2 * e + 1]) * cin;
      const float* wk = w + static_cast<int64_t>(pairs[2 * e]) * cin * cout + c0;
      int64_t c = 0;
      for (; c + P <= cin; c += P) {
#pragma GCC unroll 8
        for (int p = 0; p < P; ++p) {
          const v8 v = v8{} + xr[c + p];
          const float* wc = wk + (c + p) * cout;
#pragma GCC unroll 8
          for (int b = 0; b < NB; ++b) acc[p][b] += v * *reinterpret_cast<const v8u*>(wc + 8 * b);
        }
      }
      for (; c < cin; ++c) {
        const v8 v = v8{} + xr[c];
        const float* wc = wk + c * cout;
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) acc[0][b] += v * *reinterpret_cast<const v8u*>(wc + 8 * b);
      }
    }
    float* dst = out + s * cout + c0;
#pragma GCC unroll 8
    for (int b = 0; b < NB; ++b) {
      v8 sum = acc[0][b];
#pragma GCC unroll 8
      for (int p = 1; p < P; ++p) sum += acc[p][b];
      *reinterpret_cast<v8u*>(dst + 8 * b) = sum;
    }
  }
}

// The same sums for weights too large for L1 (w[k] is reused across the pairs of many rows only if
// it stays there): rows are taken in blocks of kBlock, and within a block offset by offset, every
// row's running sum parked in an L1 buffer between its pairs. Each row still sums its pairs in
// offset order (its pairs are sorted by offset, so one cursor per row finds them).
constexpr int kBlock = 32;
template <int NB>
void conv_blocked(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                  int64_t kv, const float* w, int64_t cout, int64_t c0, float* out, int threads) {
  constexpr int P = NB == 1 ? 8 : NB == 2 ? 4 : NB <= 4 ? 2 : 1;
  const int64_t blocks = (n_out + kBlock - 1) / kBlock;
#pragma omp parallel for num_threads(threads) schedule(static, 8)
  for (int64_t blk = 0; blk < blocks; ++blk) {
    const int64_t s0 = blk * kBlock, rows = std::min<int64_t>(kBlock, n_out - s0);
    v8 sum[kBlock][NB];
    int64_t cur[kBlock];
    for (int64_t i = 0; i < rows; ++i) {
      cur[i] = ptr[s0 + i];
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) sum[i][b] = v8{};
    }
    for (int64_t k = 0; k < kv; ++k) {
      const float* wk = w + k * cin * cout + c0;
      for (int64_t i = 0; i < rows; ++i) {
        const int64_t e = cur[i];
        if (e == ptr[s0 + i + 1] || lists[2 * e] != k) continue;
        cur[i] = e + 1;
        const float* xr = x + static_cast<int64_t>(lists[2 * e + 1]) * cin;
        v8 acc[P][NB];
#pragma GCC unroll 8
        for (int p = 0; p < P; ++p)
#pragma GCC unroll 8
          for (int b = 0; b < NB; ++b) acc[p][b] = v8{};
        int64_t c = 0;
        for (; c + P <= cin; c += P) {
#pragma GCC unroll 8
          for (int p = 0; p < P; ++p) {
            const v8 v = v8{} + xr[c + p];
            const float* wc = wk + (c + p) * cout;
#pragma GCC unroll 8
            for (int b = 0; b < NB; ++b) acc[p][b] += v * *reinterpret_cast<const v8u*>(wc + 8 * b);
          }
        }
        for (; c < cin; ++c) {
          const v8 v = v8{} + xr[c];
          const float* wc = wk + c * cout;
#pragma GCC unroll 8
          for (int b = 0; b < NB; ++b) acc[0][b] += v * *reinterpret_cast<const v8u*>(wc + 8 * b);
        }
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) {
          v8 pair = acc[0][b];
#pragma GCC unroll 8
          for (int p = 1; p < P; ++p) pair += acc[p][b];
          sum[i][b] += pair;
        }
      }
    }
    for (int64_t i = 0; i < rows; ++i)
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) *reinterpret_cast<v8u*>(out + (s0 + i) * cout + c0 + 8 * b) = sum[i][b];
  }
}

// One tile of NB * 8 output channels, by rows or by blocks (when w's tile outgrows L1).
template <int NB>
void conv_tile(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out, int64_t kv,
               const float* w, int64_t cout, int64_t c0, float* out, int threads) {
  if (kv * cin * NB * 8 * static_cast<int64_t>(sizeof(float)) > (32 << 10))
    conv_blocked<NB>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, threads);
  else
    conv_rows<NB>(x, cin, ptr, lists, n_out, w, cout, c0, out, threads);
}

// Output channels not in whole blocks of 8.
void conv_rows_any(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                   const float* w, int64_t cout, int64_t c0, int64_t width, float* out, int threads) {
#pragma omp parallel for num_threads(threads) schedule(static, 256)
  for (int64_t s = 0; s < n_out; ++s) {
    float* dst = out + s * cout + c0;
    std::fill(dst, dst + width, 0.0f);
    const int32_t* pairs = lists + 2 * ptr[s];
    for (int64_t e = 0; e < ptr[s + 1] - ptr[s]; ++e) {
      const float* xr = x + static_cast<int64_t>(pairs[2 * e + 1]) * cin;
      for (int64_t c = 0; c < cin; ++c) {
        const float* wc = w + (static_cast<int64_t>(pairs[2 * e]) * cin + c) * cout + c0;
        for (int64_t o = 0; o < width; ++o) dst[o] += xr[c] * wc[o];
      }
    }
  }
}

}  // namespace

extern "C" {

int64_t ln_unique_inverse_i32(const int32_t* keys, int64_t n, int32_t* uniq, int64_t* inverse) {
  return unique_inverse(keys, n, uniq, inverse);
}
int64_t ln_unique_inverse_i64(const int64_t* keys, int64_t n, int64_t* uniq, int64_t* inverse) {
  return unique_inverse(keys, n, uniq, inverse);
}

void ln_neighbour_table_i32(const int32_t* keys, int64_t n, const int64_t* deltas, int64_t kv, int32_t* out,
                            int64_t threads) {
  neighbour_table(keys, n, deltas, kv, out, static_cast<int>(threads));
}
void ln_neighbour_table_i64(const int64_t* keys, int64_t n, const int64_t* deltas, int64_t kv, int32_t* out,
                            int64_t threads) {
  neighbour_table(keys, n, deltas, kv, out, static_cast<int>(threads));
}

// The entries below n of every row of a half table [h, n].
void ln_count_half(const int32_t* half, int64_t h, int64_t n, int64_t* counts) {
  for (int64_t j = 0; j < h; ++j) {
    int64_t c = 0;
    for (int64_t i = 0; i < n; ++i) c += half[j * n + i] < n;
    counts[j] = c;
  }
}

// The pairs of a half table [h, n], offset-major: sites[k] reads nbrs[k] (entries < n only).
// Branch-free: every entry is written and the next one overwrites it unless it counts, so both
// outputs need one spare slot.
void ln_compact_half(const int32_t* half, int64_t h, int64_t n, int64_t* sites, int64_t* nbrs) {
  int64_t k = 0;
  for (int64_t j = 0; j < h; ++j) {
    const int32_t* row = half + j * n;
    for (int64_t i = 0; i < n; ++i) {
      sites[k] = i;
      nbrs[k] = row[i];
      k += row[i] < n;
    }
  }
}

int64_t ln_bin_order_i32(const int32_t* keys, int64_t n, int64_t bins, int64_t* order, int64_t* counts) {
  return bin_order(keys, n, bins, order, counts);
}
int64_t ln_bin_order_i64(const int64_t* keys, int64_t n, int64_t bins, int64_t* order, int64_t* counts) {
  return bin_order(keys, n, bins, order, counts);
}

// The pairs of every output row of a gather table (table(s, k) = table[s * ts + k * tk] is the
// input row that output s reads at offset k, >= n_in where none) in CSR form: ptr [n_out + 1]
// first, then the (k, r) pairs of output s at pairs[2 ptr[s] ...], in offset order.
void ln_row_ptr(const int32_t* table, int64_t ts, int64_t tk, int64_t n_out, int64_t kv, int64_t n_in,
                int64_t* ptr, int64_t threads) {
  ptr[0] = 0;
#pragma omp parallel for num_threads(static_cast<int>(std::max<int64_t>(1, threads))) schedule(static, 1024)
  for (int64_t s = 0; s < n_out; ++s) {
    int64_t e = 0;
    for (int64_t k = 0; k < kv; ++k) e += table[s * ts + k * tk] < n_in;
    ptr[s + 1] = e;
  }
  for (int64_t s = 0; s < n_out; ++s) ptr[s + 1] += ptr[s];
}

// Branch-free into a local row (every entry is written, and the next overwrites it unless it
// counts), then copied: writing in place would spill into the next row, another thread's.
void ln_row_pairs(const int32_t* table, int64_t ts, int64_t tk, int64_t n_out, int64_t kv, int64_t n_in,
                  const int64_t* ptr, int32_t* pairs, int64_t threads) {
#pragma omp parallel num_threads(static_cast<int>(std::max<int64_t>(1, threads)))
  {
    std::vector<int32_t> row(2 * kv + 2);
#pragma omp for schedule(static, 1024)
    for (int64_t s = 0; s < n_out; ++s) {
      int64_t e = 0;
      for (int64_t k = 0; k < kv; ++k) {
        const int32_t r = table[s * ts + k * tk];
        row[2 * e] = static_cast<int32_t>(k);
        row[2 * e + 1] = r;
        e += r < n_in;
      }
      std::memcpy(pairs + 2 * ptr[s], row.data(), 2 * e * sizeof(int32_t));
    }
  }
}

// A sparse convolution over the CSR pairs of ln_row_ptr / ln_row_pairs: x [n_in, cin], w [kv, cin, cout], out [n_out, cout].
void ln_list_conv(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                  int64_t kv, const float* w, int64_t cout, float* out, int64_t threads) {
  const int t = static_cast<int>(std::max<int64_t>(1, threads));
  int64_t c0 = 0;
  for (; c0 + 64 <= cout; c0 += 64) conv_tile<8>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t);
  switch ((cout - c0) / 8) {  // what is left in whole blocks of 8, then the remainder
    case 1: conv_tile<1>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 2: conv_tile<2>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 3: conv_tile<3>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 4: conv_tile<4>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 5: conv_tile<5>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 6: conv_tile<6>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    case 7: conv_tile<7>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, t); break;
    default: break;
  }
  c0 += (cout - c0) / 8 * 8;
  if (c0 < cout) conv_rows_any(x, cin, ptr, lists, n_out, w, cout, c0, cout - c0, out, t);
}

}  // extern "C"
