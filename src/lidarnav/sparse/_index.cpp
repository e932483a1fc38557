// The engine's native CPU path (see native.py, which compiles this file on first use and calls it
// through ctypes; the torch-op twins are what the tests compare it with): the index work of a pass
// (voxels, coarse grids, kernel maps as CSR row lists, their transposes) in linear loops and radix
// sorts, and the convolutions forward and backward, each output row summed in vector registers.
// Plain C++ with no torch headers, so it compiles in a few seconds; OpenMP resolves to the libgomp
// that torch has already loaded, so these loops share torch's thread pool.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include <omp.h>

namespace {

constexpr int kDigitBits = 11;
constexpr int kDigits = 1 << kDigitBits;
// The longest run of consecutive deltas: a kernel column of 2 * MARGIN + 1 offsets (coords.py).
constexpr int64_t kMaxRun = 32;

// Stable LSD radix sort of (value, index) pairs on the low `bits` bits of the values; the result
// ends in the first pair of buffers. Each pass splits the pairs into `threads` contiguous parts:
// every part counts its digits, and scatters to the places its counts give it behind the
// earlier parts', so the result is the one stable order at any thread count.
template <typename U>
void radix_sort(U* val, int32_t* idx, U* val2, int32_t* idx2, int64_t n, int bits, int threads) {
  threads = n < 65536 ? 1 : std::max(1, threads);
  std::vector<int64_t> count(static_cast<size_t>(threads) * kDigits);
  bool in_first = true;
  for (int shift = 0; shift < bits; shift += kDigitBits) {
#pragma omp parallel num_threads(threads)
    {
      // the team may be smaller than asked (a nested call): the parts follow the team
      const int parts = omp_get_num_threads(), t = omp_get_thread_num();
      const int64_t lo = n * t / parts, hi = n * (t + 1) / parts;
      int64_t* mine = count.data() + static_cast<size_t>(t) * kDigits;
      std::fill(mine, mine + kDigits, 0);
      for (int64_t i = lo; i < hi; ++i) ++mine[(val[i] >> shift) & (kDigits - 1)];
#pragma omp barrier
#pragma omp single
      {
        int64_t sum = 0;
        for (int d = 0; d < kDigits; ++d)
          for (int u = 0; u < parts; ++u) {
            int64_t& c = count[static_cast<size_t>(u) * kDigits + d];
            const int64_t k = c;
            c = sum;
            sum += k;
          }
      }
      for (int64_t i = lo; i < hi; ++i) {
        const int64_t p = mine[(val[i] >> shift) & (kDigits - 1)]++;
        val2[p] = val[i];
        idx2[p] = idx[i];
      }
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

// The rows of `keys` in stable sorted order (radix sort on the key offsets from the minimum):
// order[i] is the i-th row, and first[u] the place in `order` where unique key u starts, u < the
// returned count (first has a last entry n). n < 2^31.
template <typename K>
int64_t sorted_runs(const K* keys, int64_t n, std::vector<int32_t>& order, std::vector<int64_t>& first,
                    int threads) {
  order.resize(n);
  first.clear();
  if (n == 0) {
    first.push_back(0);
    return 0;
  }
  const auto [lo_it, hi_it] = std::minmax_element(keys, keys + n);
  const uint64_t lo = static_cast<uint64_t>(*lo_it);
  const uint64_t range = static_cast<uint64_t>(*hi_it) - lo;
  const int bits = range == 0 ? 0 : 64 - __builtin_clzll(range);
  std::vector<int32_t> idx2(n);
  auto runs = [&](auto zero) {
    using U = decltype(zero);
    std::vector<U> val(n), val2(n);
    for (int64_t i = 0; i < n; ++i) {
      val[i] = static_cast<U>(static_cast<uint64_t>(keys[i]) - lo);
      order[i] = static_cast<int32_t>(i);
    }
    radix_sort(val.data(), order.data(), val2.data(), idx2.data(), n, bits, threads);
    first.reserve(n + 1);
    for (int64_t i = 0; i < n; ++i)
      if (i == 0 || val[i] != val[i - 1]) first.push_back(i);
  };
  if (bits <= 32) runs(uint32_t{});
  else runs(uint64_t{});
  first.push_back(n);
  return static_cast<int64_t>(first.size()) - 1;
}

// Sorted unique keys and the row of every key among them: torch.unique(sorted=True,
// return_inverse=True). Returns the number of unique keys.
template <typename K>
int64_t unique_inverse(const K* keys, int64_t n, K* uniq, int64_t* inverse, int threads) {
  std::vector<int32_t> order;
  std::vector<int64_t> first;
  const int64_t m = sorted_runs(keys, n, order, first, threads);
  for (int64_t u = 0; u < m; ++u) {
    uniq[u] = keys[order[first[u]]];
    for (int64_t i = first[u]; i < first[u + 1]; ++i) inverse[order[i]] = u;
  }
  return m;
}

// One coarsening, run alone (ln_coarsen) or on one thread beside a neighbour search
// (ln_neighbour_rows): the stride-`factor` grid over sites coords [n, 4] (batch, x, y, z). Results:
// coarse [m, 4] the unique (b, floor(x / f), floor(y / f), floor(z / f)) in lexicographic order,
// keys [m] their packed keys (sum of (coord - lo[d]) * place[d], the coarse CoordPacker's),
// inverse [n] the coarse row of every site, codes [n] its place in its block (coords.block_codes),
// and the row lists of the strided conv with kernel = stride (see ln_row_ptr): child_ptr [m + 1],
// child_pairs [n, 2] coarse row u's (code, fine row), in code order; then m. Outputs have room for
// m = n.
struct Coarsening {
  const int32_t* coords;
  int64_t n, factor;
  int64_t lo[4], place[4];
  int32_t* coarse;
  int64_t* keys;
  int64_t* inverse;
  int32_t* codes;
  int64_t* child_ptr;
  int32_t* child_pairs;
  int64_t m;
};

// A coarsening (see coarsen) with floor_div(v) = floor(v / factor).
template <typename FloorDiv>
void coarsen_by(Coarsening& job, int threads, FloorDiv floor_div) {
  const int64_t n = job.n, factor = job.factor;
  const int32_t* coords = job.coords;
  std::vector<int64_t> keys(n);
  for (int64_t i = 0; i < n; ++i) {
    int64_t key = (coords[4 * i] - job.lo[0]) * job.place[0];
    int64_t code = 0;
    for (int a = 1; a < 4; ++a) {
      const int64_t q = floor_div(coords[4 * i + a]);
      key += (q - job.lo[a]) * job.place[a];
      code = code * factor + (coords[4 * i + a] - q * factor);
    }
    keys[i] = key;
    job.codes[i] = static_cast<int32_t>(code);
  }
  std::vector<int32_t> order;
  std::vector<int64_t> first;
  const int64_t m = sorted_runs(keys.data(), n, order, first, threads);
  // a coarse site's run holds its fine sites in row order (the sort is stable): its child list is
  // the run sorted by code, by insertion (a block has at most factor^3 sites)
  std::copy(first.begin(), first.end(), job.child_ptr);
  for (int64_t u = 0; u < m; ++u) {
    const int64_t i0 = order[first[u]];
    job.keys[u] = keys[i0];
    job.coarse[4 * u] = coords[4 * i0];
    for (int a = 1; a < 4; ++a) job.coarse[4 * u + a] = static_cast<int32_t>(floor_div(coords[4 * i0 + a]));
    int32_t* row = job.child_pairs + 2 * first[u];
    for (int64_t e = 0; e < first[u + 1] - first[u]; ++e) {
      const int32_t i = order[first[u] + e];
      job.inverse[i] = u;
      int64_t f = e;
      for (; f > 0 && row[2 * (f - 1)] > job.codes[i]; --f) {
        row[2 * f] = row[2 * (f - 1)];
        row[2 * f + 1] = row[2 * (f - 1) + 1];
      }
      row[2 * f] = job.codes[i];
      row[2 * f + 1] = i;
    }
  }
  job.m = m;
}

void coarsen(Coarsening& job, int threads) {
  const int64_t factor = job.factor;
  // a power-of-two factor (every stride here) divides by an arithmetic shift: floor division, with
  // no idiv per coordinate, and no test of which division in the loops
  if ((factor & (factor - 1)) == 0) {
    const int shift = __builtin_ctzll(static_cast<uint64_t>(factor));
    coarsen_by(job, threads, [shift](int64_t v) { return v >> shift; });
  } else {
    coarsen_by(job, threads, [factor](int64_t v) { return v >= 0 ? v / factor : -((-v + factor - 1) / factor); });
  }
}

// The hits of one run of `len` consecutive deltas from walk position pr (see neighbour_rows),
// appended branch-free as (offset, row) pairs at dst[2 e ...]; returns the new count. The keys
// from pr on are unique, sorted and >= q, so slot pr + t holds key q + m for some m >= t: slot t
// is a hit exactly when its distance d = keys[pr + t] - q is below len, at offset j0 + d, and the
// hits come in ascending offsets. Unsigned, so the sentinels' distances stay huge. Inlined, so
// that a literal length unrolls it.
__attribute__((always_inline)) inline int64_t append_run(const int64_t* keys, int64_t pr, int64_t q, int32_t j0,
                                                         int64_t len, int32_t* dst, int64_t e) {
#pragma GCC unroll 8
  for (int64_t t = 0; t < len; ++t) {
    const uint64_t d = static_cast<uint64_t>(keys[pr + t]) - static_cast<uint64_t>(q);
    dst[2 * e] = j0 + static_cast<int32_t>(d);
    dst[2 * e + 1] = static_cast<int32_t>(pr + t);
    e += d < static_cast<uint64_t>(len);
  }
  return e;
}

// A kernel's runs of consecutive deltas (see neighbour_rows): the r-th starts at delta[r], offset
// first[r], and has len[r] deltas.
struct Runs {
  const int64_t* delta;
  const int64_t* first;
  const int64_t* len;
  int64_t count;
};

// The walks of sites [lo, hi), from positions p on (see neighbour_rows): their pairs appended at
// dst, each site's count at ptr[i + 1]; returns the pairs. Len > 0: every run has that length, a
// constant that the appends unroll with (a 3x3x3 kernel's; a switch on each run's length costs 5 %
// of the walk).
template <int64_t Len>
int64_t walk_sites(const int64_t* keys, const Runs& runs, int64_t lo, int64_t hi, int64_t* p, int64_t* ptr,
                   int32_t* dst) {
  int64_t e = 0;
  for (int64_t i = lo; i < hi; ++i) {
    const int64_t start = e;
    for (int64_t r = 0; r < runs.count; ++r) {
      const int64_t q = keys[i] + runs.delta[r];
      int64_t pr = p[r];
      pr += keys[pr] < q;
      pr += keys[pr] < q;
      while (keys[pr] < q) ++pr;
      p[r] = pr;
      const int32_t j0 = static_cast<int32_t>(runs.first[r]);
      if constexpr (Len > 0) {
        e = append_run(keys, pr, q, j0, Len, dst, e);
      } else {
        switch (runs.len[r]) {  // the common lengths unrolled
          case 1: e = append_run(keys, pr, q, j0, 1, dst, e); break;
          case 3: e = append_run(keys, pr, q, j0, 3, dst, e); break;
          default: e = append_run(keys, pr, q, j0, runs.len[r], dst, e);
        }
      }
    }
    ptr[i + 1] = e - start;
  }
  return e;
}

// The pairs of a submanifold conv over sorted unique keys, row by row in CSR form: site i reads
// row r at offset j when keys[r] = keys[i] + deltas[j] (deltas in kernel order, so ascending);
// ptr [n + 1], then its (j, r) pairs at pairs[2 ptr[i] ...], in offset order. Returns the pairs.
//
// Deltas come in runs d, d + 1, ..., d + len - 1 (the z offsets of one (x, y) column of the
// kernel, z being the fastest digit of a key), and each run has one merge walk: its pointer finds
// where keys[i] + d would sit, and since keys are unique integers, key keys[i] + d + m can only be
// in one of the next m + 1 slots. Site by site, all walks advance together. The walks' first steps,
// the slot checks and the appends are branch-free (the walk's branch is what costs on random
// sites); `keys` gets kMaxRun + 1 sentinels above every query. The sites are cut into chunks, each
// written where its sites' pairs could be at most (kv each; `pairs` has room for n kv), and the
// chunks are then moved together: the result does not depend on the split. `beside` (if not null)
// is a coarsening that the calling thread runs before it joins the walks: a level's next grid is
// a serial sort, which thus overlaps the level's search. The calling thread, because it is running
// already, where the others may still be waking or be held up by another process on their core.
template <typename K>
int64_t neighbour_rows(const K* keys_in, int64_t n, const int64_t* deltas, int64_t kv, int64_t* ptr, int32_t* pairs,
                       int threads, Coarsening* beside) {
  ptr[0] = 0;
  if (n == 0) {
    if (beside) coarsen(*beside, threads);
    return 0;
  }
  std::vector<int64_t> run_delta, run_first, run_len;
  for (int64_t j = 0; j < kv; ++j) {
    if (!run_len.empty() && deltas[j] == deltas[j - 1] + 1 && run_len.back() < kMaxRun) {
      ++run_len.back();
    } else {
      run_delta.push_back(deltas[j]);
      run_first.push_back(j);
      run_len.push_back(1);
    }
  }
  const Runs runs{run_delta.data(), run_first.data(), run_len.data(), static_cast<int64_t>(run_len.size())};
  const bool threes = std::all_of(run_len.begin(), run_len.end(), [](int64_t len) { return len == 3; });
  std::vector<int64_t> padded(keys_in, keys_in + n);
  padded.resize(n + kMaxRun + 1, std::numeric_limits<int64_t>::max());
  const int64_t* keys = padded.data();
  threads = n < 4096 ? 1 : std::max(1, threads);
  // several chunks a thread, handed out as threads come free: a thread slowed by another process
  // on its core does not hold up the rest
  const int64_t chunks = threads == 1 ? 1 : std::min<int64_t>(8 * threads, n / 1024);
  std::vector<int64_t> found(chunks, 0);
#pragma omp parallel num_threads(threads)
  {
#pragma omp master
    if (beside) coarsen(*beside, 1);
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < chunks; ++t) {
      const int64_t lo = n * t / chunks, hi = n * (t + 1) / chunks;
      if (lo == hi) continue;
      std::vector<int64_t> p(runs.count);
      for (int64_t r = 0; r < runs.count; ++r) p[r] = std::lower_bound(keys, keys + n, keys[lo] + runs.delta[r]) - keys;
      int32_t* dst = pairs + 2 * lo * kv;
      found[t] = threes ? walk_sites<3>(keys, runs, lo, hi, p.data(), ptr, dst)
                        : walk_sites<0>(keys, runs, lo, hi, p.data(), ptr, dst);
    }
  }
  for (int64_t i = 0; i < n; ++i) ptr[i + 1] += ptr[i];
  for (int64_t t = 1; t < chunks; ++t) {  // each range moves left onto the end of the previous one
    const int64_t lo = n * t / chunks;
    std::memmove(pairs + 2 * ptr[lo], pairs + 2 * lo * kv, found[t] * 2 * sizeof(int32_t));
  }
  return ptr[n];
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
// One float in all eight lanes: a single broadcast load (0 + v, the other spelling, costs an add
// on the FMA ports).
inline v8 splat(float v) { return v8{v, v, v, v, v, v, v, v}; }

// The forward conv's register: 16 floats where the CPU has AVX-512 (half the loads per
// multiply-add of 8), else 8.
#if defined(__AVX512F__)
constexpr int kLanes = 16;
typedef float vw __attribute__((vector_size(64)));
typedef float vwu __attribute__((vector_size(64), aligned(4), may_alias));
inline vw splatw(float v) { return vw{v, v, v, v, v, v, v, v, v, v, v, v, v, v, v, v}; }
#else
constexpr int kLanes = 8;
typedef v8 vw;
typedef v8u vwu;
inline vw splatw(float v) { return splat(v); }
#endif

// What a conv's output goes through before it is stored (each part optional): times scale plus
// shift per output channel (an eval-mode BatchNorm), plus a residual row, then ReLU.
struct Epilogue {
  const float* scale;
  const float* shift;
  const float* residual;  // [n_out, cout]
  bool relu;

  vw apply(vw v, int64_t s, int64_t cout, int64_t o) const {
    if (scale) v = v * *reinterpret_cast<const vwu*>(scale + o) + *reinterpret_cast<const vwu*>(shift + o);
    if (residual) v += *reinterpret_cast<const vwu*>(residual + s * cout + o);
    if (relu) v = v > vw{} ? v : vw{};
    return v;
  }
  float apply(float v, int64_t s, int64_t cout, int64_t o) const {
    if (scale) v = v * scale[o] + shift[o];
    if (residual) v += residual[s * cout + o];
    if (relu) v = v > 0.0f ? v : 0.0f;
    return v;
  }
};

// acc += one pair's product x[r, :] @ w[k][:, tile] (xr = x[r], wk = w[k] at the tile), input
// channels in turn into the P partial sums (the last cin mod P into the first).
template <int NB, int P>
inline void pair_product(const float* xr, const float* wk, int64_t cin, int64_t cout, vw (&acc)[P][NB]) {
  int64_t c = 0;
  for (; c + P <= cin; c += P) {
#pragma GCC unroll 8
    for (int p = 0; p < P; ++p) {
      const vw v = splatw(xr[c + p]);
      const float* wc = wk + (c + p) * cout;
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) acc[p][b] += v * *reinterpret_cast<const vwu*>(wc + kLanes * b);
    }
  }
  for (; c < cin; ++c) {
    const vw v = splatw(xr[c]);
    const float* wc = wk + c * cout;
#pragma GCC unroll 8
    for (int b = 0; b < NB; ++b) acc[0][b] += v * *reinterpret_cast<const vwu*>(wc + kLanes * b);
  }
}

// out[s, :] = sum over the pairs (k, r) of output s of x[r, :] @ w[k], the pairs of s being
// (lists[2 e], lists[2 e + 1]) for ptr[s] <= e < ptr[s + 1] (ln_row_ptr). Every output
// row is one thread's and summed in a fixed order, so the bits do not depend on the thread count.
// NB registers of kLanes output channels hold the sum, in P partial sums over interleaved input
// channels so that P * NB independent FMA chains hide the FMA latency.
template <int NB, int P>
void conv_rows(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
               const float* w, int64_t cout, int64_t c0, float* out, const Epilogue& ep, int threads) {
#pragma omp parallel for num_threads(threads) schedule(dynamic, 256)
  for (int64_t s = 0; s < n_out; ++s) {
    vw acc[P][NB];
#pragma GCC unroll 8
    for (int p = 0; p < P; ++p)
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) acc[p][b] = vw{};
    const int32_t* pairs = lists + 2 * ptr[s];
    for (int64_t e = 0; e < ptr[s + 1] - ptr[s]; ++e) {
      pair_product<NB, P>(x + static_cast<int64_t>(pairs[2 * e + 1]) * cin,
                          w + static_cast<int64_t>(pairs[2 * e]) * cin * cout + c0, cin, cout, acc);
    }
    float* dst = out + s * cout + c0;
#pragma GCC unroll 8
    for (int b = 0; b < NB; ++b) {
      vw sum = acc[0][b];
#pragma GCC unroll 8
      for (int p = 1; p < P; ++p) sum += acc[p][b];
      *reinterpret_cast<vwu*>(dst + kLanes * b) = ep.apply(sum, s, cout, c0 + kLanes * b);
    }
  }
}

// The same sums for weights too large for L1 (w[k] is reused across the pairs of many rows only if
// it stays there): rows are taken in blocks of kBlock, and within a block offset by offset, every
// row's running sum parked in an L1 buffer between its pairs. Each row still sums its pairs in
// offset order (its pairs are sorted by offset, so one cursor per row finds them).
constexpr int kBlock = 32;
template <int NB, int P>
void conv_blocked(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                  int64_t kv, const float* w, int64_t cout, int64_t c0, float* out, const Epilogue& ep, int threads) {
  const int64_t blocks = (n_out + kBlock - 1) / kBlock;
#pragma omp parallel for num_threads(threads) schedule(dynamic, 8)
  for (int64_t blk = 0; blk < blocks; ++blk) {
    const int64_t s0 = blk * kBlock, rows = std::min<int64_t>(kBlock, n_out - s0);
    vw sum[kBlock][NB];
    int64_t cur[kBlock];
    for (int64_t i = 0; i < rows; ++i) {
      cur[i] = ptr[s0 + i];
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b) sum[i][b] = vw{};
    }
    for (int64_t k = 0; k < kv; ++k) {
      const float* wk = w + k * cin * cout + c0;
      for (int64_t i = 0; i < rows; ++i) {
        const int64_t e = cur[i];
        if (e == ptr[s0 + i + 1] || lists[2 * e] != k) continue;
        cur[i] = e + 1;
        vw acc[P][NB];
#pragma GCC unroll 8
        for (int p = 0; p < P; ++p)
#pragma GCC unroll 8
          for (int b = 0; b < NB; ++b) acc[p][b] = vw{};
        pair_product<NB, P>(x + static_cast<int64_t>(lists[2 * e + 1]) * cin, wk, cin, cout, acc);
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) {
          vw pair = acc[0][b];
#pragma GCC unroll 8
          for (int p = 1; p < P; ++p) pair += acc[p][b];
          sum[i][b] += pair;
        }
      }
    }
    for (int64_t i = 0; i < rows; ++i)
#pragma GCC unroll 8
      for (int b = 0; b < NB; ++b)
        *reinterpret_cast<vwu*>(out + (s0 + i) * cout + c0 + kLanes * b) =
            ep.apply(sum[i][b], s0 + i, cout, c0 + kLanes * b);
  }
}

// Enough partial sums for NB * P >= 8 FMA chains, but no more than the input channels fill.
template <int NB, bool Blocked>
void conv_partials(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out, int64_t kv,
                   const float* w, int64_t cout, int64_t c0, float* out, const Epilogue& ep, int threads) {
  constexpr int P = NB == 1 ? 8 : NB == 2 ? 4 : NB <= 4 ? 2 : 1;
  auto run = [&](auto partials) {
    constexpr int Q = decltype(partials)::value;
    if constexpr (Blocked) conv_blocked<NB, Q>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, threads);
    else conv_rows<NB, Q>(x, cin, ptr, lists, n_out, w, cout, c0, out, ep, threads);
  };
  if (cin >= P) run(std::integral_constant<int, P>{});
  else if (cin >= 4 && P >= 4) run(std::integral_constant<int, (P >= 4 ? 4 : 1)>{});
  else if (cin >= 2 && P >= 2) run(std::integral_constant<int, (P >= 2 ? 2 : 1)>{});
  else run(std::integral_constant<int, 1>{});
}

// One tile of NB * kLanes output channels, by rows or by blocks (when w's tile outgrows L1).
template <int NB>
void conv_tile(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out, int64_t kv,
               const float* w, int64_t cout, int64_t c0, float* out, const Epilogue& ep, int threads) {
  if (kv * cin * NB * kLanes * static_cast<int64_t>(sizeof(float)) > (32 << 10))
    conv_partials<NB, true>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, threads);
  else
    conv_partials<NB, false>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, threads);
}

// Output channels not in whole registers.
void conv_rows_any(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                   const float* w, int64_t cout, int64_t c0, int64_t width, float* out, const Epilogue& ep,
                   int threads) {
#pragma omp parallel for num_threads(threads) schedule(dynamic, 256)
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
    for (int64_t o = 0; o < width; ++o) dst[o] = ep.apply(dst[o], s, cout, c0 + o);
  }
}

// One task of the weight gradient: the output-channel tile [o0, o0 + NB * 8) of dw[k] over the
// pairs [lo, hi) of offset k (pair e: output s = cols[2 e], input r = cols[2 e + 1], in output
// order). The pairs are taken in blocks small enough for L1 (their rows are read from memory
// once), and within a block, CB input channels at a time, CB x NB registers holding that part
// of the tile. One thread per task and a fixed pair order: the bits do not depend on the thread
// count.
constexpr int64_t kPairBlock = 256;
template <int CB, int NB>
void weight_grad_tile(const float* x, int64_t cin, const float* grad, int64_t cout, const int32_t* cols,
                      int64_t lo, int64_t hi, int64_t o0, float* dwk) {
  const int64_t cfull = cin / CB * CB;
  for (int64_t c = 0; c < cin; ++c)
    for (int64_t o = o0; o < o0 + NB * 8; ++o) dwk[c * cout + o] = 0.0f;
  for (int64_t blk = lo; blk < hi; blk += kPairBlock) {
    const int64_t bhi = std::min(hi, blk + kPairBlock);
    for (int64_t c0 = 0; c0 < cfull; c0 += CB) {
      v8 acc[CB][NB];
#pragma GCC unroll 8
      for (int c = 0; c < CB; ++c)
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) acc[c][b] = *reinterpret_cast<const v8u*>(dwk + (c0 + c) * cout + o0 + 8 * b);
      for (int64_t e = blk; e < bhi; ++e) {
        const float* g = grad + static_cast<int64_t>(cols[2 * e]) * cout + o0;
        const float* xr = x + static_cast<int64_t>(cols[2 * e + 1]) * cin + c0;
        v8 gv[NB];
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) gv[b] = *reinterpret_cast<const v8u*>(g + 8 * b);
#pragma GCC unroll 8
        for (int c = 0; c < CB; ++c) {
          const v8 v = splat(xr[c]);
#pragma GCC unroll 8
          for (int b = 0; b < NB; ++b) acc[c][b] += v * gv[b];
        }
      }
#pragma GCC unroll 8
      for (int c = 0; c < CB; ++c)
#pragma GCC unroll 8
        for (int b = 0; b < NB; ++b) *reinterpret_cast<v8u*>(dwk + (c0 + c) * cout + o0 + 8 * b) = acc[c][b];
    }
    for (int64_t c = cfull; c < cin; ++c)  // input channels past the last whole CB
      for (int64_t e = blk; e < bhi; ++e) {
        const float v = x[static_cast<int64_t>(cols[2 * e + 1]) * cin + c];
        const float* g = grad + static_cast<int64_t>(cols[2 * e]) * cout + o0;
        for (int64_t o = 0; o < NB * 8; ++o) dwk[c * cout + o0 + o] += v * g[o];
      }
  }
}

// keys[i] = sum over a of (coords[i, a] - lo[a]) * place[a] for sites [n, 4] (CoordPacker.pack);
// returns whether the keys strictly ascend (sorted and unique).
template <typename K>
int64_t pack_keys(const int32_t* coords, int64_t n, const int64_t* lo, const int64_t* place, K* keys) {
  bool ascending = true;
  for (int64_t i = 0; i < n; ++i) {
    int64_t key = 0;
    for (int a = 0; a < 4; ++a) key += (coords[4 * i + a] - lo[a]) * place[a];
    keys[i] = static_cast<K>(key);
    ascending &= i == 0 || keys[i] > keys[i - 1];
  }
  return ascending;
}

}  // namespace

extern "C" {

int64_t ln_unique_inverse_i32(const int32_t* keys, int64_t n, int32_t* uniq, int64_t* inverse, int64_t threads) {
  return unique_inverse(keys, n, uniq, inverse, static_cast<int>(threads));
}
int64_t ln_unique_inverse_i64(const int64_t* keys, int64_t n, int64_t* uniq, int64_t* inverse, int64_t threads) {
  return unique_inverse(keys, n, uniq, inverse, static_cast<int>(threads));
}

// The smallest and largest coordinate of sites [n, 4] per column, n > 0 (torch.aminmax over dim 0
// is a slow reduction on so narrow a tensor): a row is one vector of four.
void ln_bounds(const int32_t* coords, int64_t n, int64_t* lo, int64_t* hi) {
  typedef int32_t v4i __attribute__((vector_size(16)));
  typedef int32_t v4iu __attribute__((vector_size(16), aligned(4), may_alias));
  v4i small = *reinterpret_cast<const v4iu*>(coords), large = small;
  for (int64_t i = 1; i < n; ++i) {
    const v4i row = *reinterpret_cast<const v4iu*>(coords + 4 * i);
    small = row < small ? row : small;
    large = row > large ? row : large;
  }
  for (int a = 0; a < 4; ++a) {
    lo[a] = small[a];
    hi[a] = large[a];
  }
}

int64_t ln_pack_keys_i32(const int32_t* coords, int64_t n, const int64_t* lo, const int64_t* place, int32_t* keys) {
  return pack_keys(coords, n, lo, place, keys);
}
int64_t ln_pack_keys_i64(const int32_t* coords, int64_t n, const int64_t* lo, const int64_t* place, int64_t* keys) {
  return pack_keys(coords, n, lo, place, keys);
}

int64_t ln_neighbour_rows_i32(const int32_t* keys, int64_t n, const int64_t* deltas, int64_t kv, int64_t* ptr,
                              int32_t* pairs, int64_t threads, Coarsening* beside) {
  return neighbour_rows(keys, n, deltas, kv, ptr, pairs, static_cast<int>(threads), beside);
}
int64_t ln_neighbour_rows_i64(const int64_t* keys, int64_t n, const int64_t* deltas, int64_t kv, int64_t* ptr,
                              int32_t* pairs, int64_t threads, Coarsening* beside) {
  return neighbour_rows(keys, n, deltas, kv, ptr, pairs, static_cast<int>(threads), beside);
}

void ln_coarsen(Coarsening* job, int64_t threads) { coarsen(*job, static_cast<int>(threads)); }

// The gather table [n_out, kv] of CSR row pairs: entry (s, k) the input row that s reads at
// offset k, n_in where none.
void ln_rows_table(const int64_t* ptr, const int32_t* pairs, int64_t n_out, int64_t kv, int64_t n_in,
                   int32_t* table) {
  std::fill(table, table + n_out * kv, static_cast<int32_t>(n_in));
  for (int64_t s = 0; s < n_out; ++s)
    for (int64_t e = ptr[s]; e < ptr[s + 1]; ++e) table[s * kv + pairs[2 * e]] = pairs[2 * e + 1];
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
#pragma omp parallel for num_threads(static_cast<int>(std::max<int64_t>(1, threads))) schedule(dynamic, 1024)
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
#pragma omp for schedule(dynamic, 1024)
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

// A sparse convolution over the CSR pairs of ln_row_ptr / ln_row_pairs, through the Epilogue
// (null scale / residual and relu = 0 for none): x [n_in, cin], w [kv, cin, cout], out [n_out, cout].
void ln_list_conv(const float* x, int64_t cin, const int64_t* ptr, const int32_t* lists, int64_t n_out,
                  int64_t kv, const float* w, int64_t cout, float* out, const float* scale, const float* shift,
                  const float* residual, int64_t relu, int64_t threads) {
  const int t = static_cast<int>(std::max<int64_t>(1, threads));
  const Epilogue ep{scale, shift, residual, relu != 0};
  int64_t c0 = 0;
  constexpr int kTile = 64 / kLanes;  // registers per tile of 64 output channels
  for (; c0 + 64 <= cout; c0 += 64) conv_tile<kTile>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t);
  switch ((cout - c0) / kLanes) {  // what is left in whole registers, then the remainder
    case 1: conv_tile<1>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 2: conv_tile<2>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 3: conv_tile<3>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 4: conv_tile<4>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 5: conv_tile<5>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 6: conv_tile<6>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    case 7: conv_tile<7>(x, cin, ptr, lists, n_out, kv, w, cout, c0, out, ep, t); break;
    default: break;
  }
  c0 += (cout - c0) / kLanes * kLanes;
  if (c0 < cout) conv_rows_any(x, cin, ptr, lists, n_out, w, cout, c0, cout - c0, out, ep, t);
}

// Voxels of points [n, c] (x, y, z first) at `voxel_size`: coords [m, 3] = unique floor(xyz / size)
// in lexicographic order, feats [m, c] the mean of each voxel's points (summed in point order,
// as a serial index_add would), inverse [n] the voxel of every point; the outputs have room for
// m = n. Returns m, or -1 if a voxel coordinate reaches 2^30 (int32 keys and coords stay exact) or
// a value is not finite (the caller's checks then say which).
int64_t ln_voxelize(const float* points, int64_t n, int64_t c, float voxel_size, int32_t* coords, float* feats,
                    int64_t* inverse, int64_t threads) {
  const int t = static_cast<int>(std::max<int64_t>(1, threads));
  std::vector<int32_t> grid(3 * n);
  int64_t lo[3], hi[3];
  bool far = false;
  {  // branch-free; with four columns, one vector division per point
    typedef float v4 __attribute__((vector_size(16)));
    typedef float v4u __attribute__((vector_size(16), aligned(4), may_alias));
    const v4 size = {voxel_size, voxel_size, voxel_size, voxel_size};
    int32_t amin[3], amax[3];
    for (int a = 0; a < 3; ++a) {
      amin[a] = std::numeric_limits<int32_t>::max();
      amax[a] = std::numeric_limits<int32_t>::min();
    }
    for (int64_t i = 0; i < n; ++i) {
      float q[4];
      if (c == 4) {
        const v4 d = *reinterpret_cast<const v4u*>(points + 4 * i) / size;
        for (int a = 0; a < 3; ++a) q[a] = d[a];
        far |= !(std::fabs(d[3]) <= std::numeric_limits<float>::max());
      } else {
        for (int a = 0; a < 3; ++a) q[a] = points[i * c + a] / voxel_size;
        for (int64_t a = 3; a < c; ++a) far |= !(std::fabs(points[i * c + a]) <= std::numeric_limits<float>::max());
      }
      for (int a = 0; a < 3; ++a) {
        const float g = std::floor(q[a]);
        far |= !(std::fabs(g) < 1073741824.0f);
        const int32_t v = static_cast<int32_t>(g);
        grid[3 * i + a] = v;
        amin[a] = std::min(amin[a], v);
        amax[a] = std::max(amax[a], v);
      }
    }
    for (int a = 0; a < 3; ++a) {
      lo[a] = amin[a];
      hi[a] = amax[a];
    }
  }
  if (far) return -1;
  // exact mixed-radix keys over the bounding box, lexicographic in (x, y, z)
  const int64_t ry = hi[1] - lo[1] + 1, rz = hi[2] - lo[2] + 1;
  std::vector<int64_t> keys(n);
  for (int64_t i = 0; i < n; ++i)
    keys[i] = ((grid[3 * i] - lo[0]) * ry + grid[3 * i + 1] - lo[1]) * rz + grid[3 * i + 2] - lo[2];
  std::vector<int32_t> order;
  std::vector<int64_t> first;
  const int64_t m = sorted_runs(keys.data(), n, order, first, t);
  // voxel by voxel: its points come in point order (the sort is stable), so each mean sums in
  // point order, as a serial index_add does
#pragma omp parallel for num_threads(t) schedule(dynamic, 1024)
  for (int64_t u = 0; u < m; ++u) {
    const int64_t i0 = order[first[u]];
    for (int a = 0; a < 3; ++a) coords[3 * u + a] = grid[3 * i0 + a];
    float* f = feats + u * c;
    std::fill(f, f + c, 0.0f);
    for (int64_t e = first[u]; e < first[u + 1]; ++e) {
      const int64_t i = order[e];
      inverse[i] = u;
      for (int64_t a = 0; a < c; ++a) f[a] += points[i * c + a];
    }
    const float count = static_cast<float>(first[u + 1] - first[u]);
    for (int64_t a = 0; a < c; ++a) f[a] /= count;
  }
  return m;
}

// The gather table of the transposed conv [n_in, kv]: out[i * kv + k] = o where table(o, k) = i
// (each input feeds at most one output per offset), n_out where none; absent entries go to the
// scratch row n_in (out has n_in + 1 rows). Sequential reads of the table, one thread.
void ln_transpose_table(const int32_t* table, int64_t ts, int64_t tk, int64_t n_out, int64_t kv, int64_t n_in,
                        int32_t* out) {
  std::fill(out, out + (n_in + 1) * kv, static_cast<int32_t>(n_out));
  for (int64_t o = 0; o < n_out; ++o)
    for (int64_t k = 0; k < kv; ++k) {
      const int64_t i = std::min<int64_t>(table[o * ts + k * tk], n_in);
      out[i * kv + k] = static_cast<int32_t>(o);
    }
}

// The row pairs of a mirrored map's transpose: row s's pairs (k, r) as (kv - 1 - k, r), reversed
// so that their offsets ascend.
void ln_mirror_rows(const int64_t* ptr, const int32_t* pairs, int64_t n, int64_t kv, int32_t* out) {
  for (int64_t s = 0; s < n; ++s)
    for (int64_t e = ptr[s], f = ptr[s + 1] - 1; e < ptr[s + 1]; ++e, --f) {
      out[2 * f] = static_cast<int32_t>(kv - 1 - pairs[2 * e]);
      out[2 * f + 1] = pairs[2 * e + 1];
    }
}

// The CSR pairs of ln_row_ptr / ln_row_pairs regrouped offset by offset (a counting sort on the
// offset, stable, so each offset's pairs stay in output order): ptr [kv + 1], then the
// (output s, input r) pairs of offset k at cols[2 ptr[k] ...].
void ln_offset_pairs(const int64_t* row_ptr, const int32_t* pairs, int64_t n_out, int64_t kv, int64_t* ptr,
                     int32_t* cols) {
  const int64_t total = row_ptr[n_out];
  std::vector<int64_t> next(kv + 1, 0);
  for (int64_t e = 0; e < total; ++e) ++next[pairs[2 * e] + 1];
  for (int64_t k = 0; k < kv; ++k) next[k + 1] += next[k];
  std::copy(next.begin(), next.end(), ptr);
  for (int64_t s = 0; s < n_out; ++s)
    for (int64_t e = row_ptr[s]; e < row_ptr[s + 1]; ++e) {
      const int64_t slot = next[pairs[2 * e]]++;
      cols[2 * slot] = static_cast<int32_t>(s);
      cols[2 * slot + 1] = pairs[2 * e + 1];
    }
}

// The weight gradient of a conv over its offset-by-offset pairs (ln_col_ptr): dw[k] = sum over the
// pairs (s, r) of offset k of x[r]^T grad[s], [kv, cin, cout], in tasks of (offset, 16 output
// channels) spread over the threads; output channels past the last whole 8 one by one.
void ln_weight_grad(const float* x, int64_t cin, const float* grad, int64_t cout, const int64_t* ptr,
                    const int32_t* cols, int64_t kv, float* dw, int64_t threads) {
  const int64_t oblocks = (cout + 15) / 16;
#pragma omp parallel for num_threads(static_cast<int>(std::max<int64_t>(1, threads))) schedule(dynamic, 1)
  for (int64_t task = 0; task < kv * oblocks; ++task) {
    const int64_t k = task / oblocks, o0 = task % oblocks * 16;
    float* dwk = dw + k * cin * cout;
    const int64_t lo = ptr[k], hi = ptr[k + 1];
    const int64_t width = std::min<int64_t>(16, cout - o0);
    if (width == 16) weight_grad_tile<4, 2>(x, cin, grad, cout, cols, lo, hi, o0, dwk);
    else if (width >= 8) weight_grad_tile<8, 1>(x, cin, grad, cout, cols, lo, hi, o0, dwk);
    for (int64_t o = o0 + width / 8 * 8; o < o0 + width; ++o)
      for (int64_t c = 0; c < cin; ++c) {
        float sum = 0.0f;
        for (int64_t e = lo; e < hi; ++e)
          sum += x[static_cast<int64_t>(cols[2 * e + 1]) * cin + c] *
                 grad[static_cast<int64_t>(cols[2 * e]) * cout + o];
        dwk[c * cout + o] = sum;
      }
  }
}

// The rows of points [n, c] (x, y, z first) that are finite and at least sqrt(min_r2) from the
// origin, in order, into out (room for n rows); returns their number. The same float32 arithmetic
// as data.points.filter_points' torch ops (no FMA contraction), so the same rows.
__attribute__((optimize("fp-contract=off"))) int64_t ln_filter_points(const float* points, int64_t n, int64_t c,
                                                                      float min_r2, float* out) {
  int64_t m = 0;
  for (int64_t i = 0; i < n; ++i) {
    const float* p = points + i * c;
    const float r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    float total = r2;
    for (int64_t a = 3; a < c; ++a) total += p[a];
    std::memcpy(out + m * c, p, c * sizeof(float));
    m += (r2 >= min_r2) & std::isfinite(total);
  }
  return m;
}

}  // extern "C"
