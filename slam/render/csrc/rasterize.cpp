// CPU rasteriser for isotropic 3D Gaussians with a hand-written backward.
//
// Semantics are defined by slam/render/reference.py (rasterize_naive); this file reproduces them:
// pinhole projection, per-axis footprint sigma = f r / z, alpha = min(0.99, o G), alpha threshold 1/255,
// early termination when T (1 - alpha) < 1e-4, culling z <= near, stable depth order.
//
// Structure: cull, stable-sort the survivors by depth (radix sort), project them into a depth-ordered
// array (so everything after the sort reads memory sequentially or per tile), bin them into 16x16 pixel
// tiles (count / prefix-sum / fill keeps the depth order inside each tile), then composite each tile
// front to back with the tile's Gaussians and values gathered into contiguous buffers. The forward
// stores per pixel the final transmittance and the number of tile-list entries up to the last
// contributor, so the backward can walk back to front, recovering T by division by (1 - alpha).
// Threads (ATen's pool, i.e. torch.get_num_threads()) take tiles in an interleaved static order, so
// results are deterministic for a given thread count; each thread accumulates gradients in its own
// buffers, reduced in thread order at the end.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <numeric>
#include <type_traits>
#include <vector>

namespace {

constexpr int kTile = 16;
// Most tangent directions one tangent pass carries (a pose twist has 6).
constexpr int64_t kMaxTangents = 16;
constexpr double kOpacityClamp = 0.99;
constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kTransmittanceMin = 1e-4;
// Widening of the screen-space cut-off so that rounding never drops a pixel the exact alpha test keeps;
// the exact test alpha >= 1/255 still decides per pixel.
constexpr double kCutoffRelMargin = 1e-5;
constexpr double kCutoffAbsMargin = 1e-5;
// Extra reach (pixels) of the pixel spans derived from the cut-off, against rounding (likewise harmless).
constexpr double kSpanMargin = 1e-3;

// Columns of the depth-ordered projection tensor saved between forward and backward.
// kSigmaX = |sigma_x|; kReachX, kReachY = half extents (pixels) of the cut-off ellipse.
enum ProjColumn { kU = 0, kV, kInvSx, kInvSy, kOpacity, kQMax, kSigmaX, kReachX, kReachY, kProjColumns };

template <typename scalar_t>
struct Splat {
  scalar_t u, v, inv_sx, inv_sy, opacity, q_max;  // q_max: squared Mahalanobis cut-off 2 ln(255 o)
  scalar_t sigma_x, reach_y;                      // |sigma_x| and the vertical half extent (pixels)
  int32_t rank;                                   // position in depth order
};

struct Camera {
  double fx, fy, cx, cy, near;
  int64_t width, height;
  int64_t tiles_x() const { return (width + kTile - 1) / kTile; }
  int64_t tiles_y() const { return (height + kTile - 1) / kTile; }
};

// floor(x) for x > -offset (offset a positive integer) without the libm call baseline x86-64 needs:
// truncation of a positive number. Rounding of x + offset can only raise the result by one, which
// widens the spans below (never narrows them).
inline int64_t floor_above(double x, int64_t offset) {
  return static_cast<int64_t>(x + static_cast<double>(offset)) - offset;
}

// Inclusive pixel range [lo, hi] of centres within distance `extent` of `centre`, clipped to [0, size).
inline bool pixel_span(double centre, double extent, int64_t size, int64_t& lo, int64_t& hi) {
  const double a = centre - extent, b = centre + extent, last = static_cast<double>(size - 1);
  if (!(a <= b) || b < 0.0 || a > last) return false;  // also rejects NaN
  const int64_t offset = size + 2;  // a, b are clipped to [-1, size] below
  lo = std::max<int64_t>(-floor_above(-std::max(a, -1.0), offset), 0);  // ceil(a) = -floor(-a)
  hi = std::min<int64_t>(floor_above(std::min(b, last + 1.0), offset), size - 1);
  return lo <= hi;
}

// Screen-space footprint of Gaussian i written to p[kProjColumns]; false if it can reach no pixel.
template <typename scalar_t>
struct Projector {
  const scalar_t *means, *radii, *opacities;
  scalar_t fx, fy, cx, cy, near;

  Projector(const scalar_t* m, const scalar_t* r, const scalar_t* o, const Camera& cam)
      : means(m),
        radii(r),
        opacities(o),
        fx(static_cast<scalar_t>(cam.fx)),
        fy(static_cast<scalar_t>(cam.fy)),
        cx(static_cast<scalar_t>(cam.cx)),
        cy(static_cast<scalar_t>(cam.cy)),
        near(static_cast<scalar_t>(cam.near)) {}

  bool operator()(int64_t i, scalar_t* p) const {
    const scalar_t x = means[3 * i], y = means[3 * i + 1], z = means[3 * i + 2];
    const scalar_t o = opacities[i];
    // alpha <= o, so o < 1/255 can never pass the alpha threshold.
    if (!(z > near) || !(o >= static_cast<scalar_t>(kAlphaMin))) return false;
    const scalar_t u = fx * x / z + cx, v = fy * y / z + cy;
    const scalar_t sx = fx * radii[i] / z, sy = fy * radii[i] / z;
    const bool finite = std::isfinite(u) && std::isfinite(v) && std::isfinite(sx) && std::isfinite(sy);
    if (!finite || sx == 0 || sy == 0) return false;
    const double q_max = 2.0 * std::log(255.0 * static_cast<double>(o));
    p[kU] = u;
    p[kV] = v;
    p[kInvSx] = scalar_t(1) / sx;
    p[kInvSy] = scalar_t(1) / sy;
    p[kOpacity] = o;
    const double q_cut = q_max * (1.0 + kCutoffRelMargin) + kCutoffAbsMargin;
    p[kQMax] = static_cast<scalar_t>(q_cut);
    p[kSigmaX] = std::abs(sx);
    p[kReachX] = static_cast<scalar_t>(std::sqrt(q_cut) * std::abs(static_cast<double>(sx)) + kSpanMargin);
    p[kReachY] = static_cast<scalar_t>(std::sqrt(q_cut) * std::abs(static_cast<double>(sy)) + kSpanMargin);
    return true;
  }
};

// Unsigned integer whose order is the order of the floating-point value (for values that are not NaN).
inline uint32_t sortable_bits(float z) {
  uint32_t b;
  z += 0.0f;  // -0 becomes +0, which compares equal
  std::memcpy(&b, &z, sizeof b);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}

inline uint64_t sortable_bits(double z) {
  uint64_t b;
  z += 0.0;
  std::memcpy(&b, &z, sizeof b);
  return (b & 0x8000000000000000ull) ? ~b : (b | 0x8000000000000000ull);
}

// Stable LSD radix sort of (key, value) pairs by key, 8 bits per pass; passes where all keys share the
// digit are skipped.
template <typename Key>
void radix_sort(std::vector<Key>& keys, std::vector<int32_t>& values) {
  const size_t n = keys.size();
  std::vector<Key> keys_tmp(n);
  std::vector<int32_t> values_tmp(n);
  for (unsigned shift = 0; shift < 8 * sizeof(Key); shift += 8) {
    size_t count[257] = {0};
    for (Key k : keys) ++count[((k >> shift) & 0xFF) + 1];
    if (std::any_of(count + 1, count + 257, [n](size_t c) { return c == n; })) continue;
    std::partial_sum(count, count + 257, count);
    for (size_t i = 0; i < n; ++i) {
      const size_t pos = count[(keys[i] >> shift) & 0xFF]++;
      keys_tmp[pos] = keys[i];
      values_tmp[pos] = values[i];
    }
    keys.swap(keys_tmp);
    values.swap(values_tmp);
  }
}

// Indices of the Gaussians that can reach a pixel, in the order of a stable sort by z.
template <typename scalar_t>
std::vector<int32_t> depth_order(const Projector<scalar_t>& project, int64_t n) {
  using Key = decltype(sortable_bits(scalar_t(0)));
  std::vector<Key> keys;
  std::vector<int32_t> order;
  scalar_t p[kProjColumns];
  for (int64_t i = 0; i < n; ++i) {
    if (!project(i, p)) continue;
    keys.push_back(sortable_bits(project.means[3 * i + 2]));
    order.push_back(static_cast<int32_t>(i));
  }
  radix_sort(keys, order);
  return order;
}

// Does the footprint reach any pixel centre of the tile? Uses the tile's point closest to the centre.
template <typename scalar_t>
inline bool touches_tile(const scalar_t* p, int64_t tx, int64_t ty, const Camera& cam) {
  const double x0 = static_cast<double>(tx * kTile);
  const double x1 = static_cast<double>(std::min<int64_t>(tx * kTile + kTile - 1, cam.width - 1));
  const double y0 = static_cast<double>(ty * kTile);
  const double y1 = static_cast<double>(std::min<int64_t>(ty * kTile + kTile - 1, cam.height - 1));
  const double u = p[kU], v = p[kV];
  const double dx = (std::min(std::max(u, x0), x1) - u) * static_cast<double>(p[kInvSx]);
  const double dy = (std::min(std::max(v, y0), y1) - v) * static_cast<double>(p[kInvSy]);
  return dx * dx + dy * dy <= static_cast<double>(p[kQMax]);
}

// Calls visit(tile_index) for every tile the footprint of projected Gaussian p touches.
template <typename scalar_t, typename Visit>
inline void for_each_tile(const scalar_t* p, const Camera& cam, Visit&& visit) {
  int64_t x_lo, x_hi, y_lo, y_hi;
  if (!pixel_span(p[kU], p[kReachX], cam.width, x_lo, x_hi)) return;
  if (!pixel_span(p[kV], p[kReachY], cam.height, y_lo, y_hi)) return;
  const int64_t tiles_x = cam.tiles_x();
  for (int64_t ty = y_lo / kTile; ty <= y_hi / kTile; ++ty)
    for (int64_t tx = x_lo / kTile; tx <= x_hi / kTile; ++tx)
      if (touches_tile(p, tx, ty, cam)) visit(ty * tiles_x + tx);
}

// Per-tile lists of depth ranks (increasing, so in depth order): ids[offsets[t] .. offsets[t + 1]).
template <typename scalar_t>
void bin_tiles(const scalar_t* proj, int64_t m, const Camera& cam, std::vector<int32_t>& offsets,
               std::vector<int32_t>& ids) {
  const int64_t n_tiles = cam.tiles_x() * cam.tiles_y();
  std::vector<int64_t> counts(n_tiles + 1, 0);
  for (int64_t r = 0; r < m; ++r)
    for_each_tile(proj + r * kProjColumns, cam, [&](int64_t t) { ++counts[t + 1]; });
  std::partial_sum(counts.begin(), counts.end(), counts.begin());
  TORCH_CHECK(counts[n_tiles] <= std::numeric_limits<int32_t>::max(),
              "rasterize_cpu: too many Gaussian-tile pairs (", counts[n_tiles], ")");
  offsets.assign(counts.begin(), counts.end());
  ids.resize(counts[n_tiles]);
  std::vector<int64_t> cursor(counts.begin(), counts.end() - 1);
  for (int64_t r = 0; r < m; ++r)
    for_each_tile(proj + r * kProjColumns, cam,
                  [&](int64_t t) { ids[cursor[t]++] = static_cast<int32_t>(r); });
}

struct TileRect {
  int64_t x0, x1, y0, y1;  // half-open pixel ranges
};

inline TileRect tile_rect(int64_t tile, const Camera& cam) {
  const int64_t tx = tile % cam.tiles_x(), ty = tile / cam.tiles_x();
  return {tx * kTile, std::min<int64_t>(tx * kTile + kTile, cam.width), ty * kTile,
          std::min<int64_t>(ty * kTile + kTile, cam.height)};
}

template <typename scalar_t>
void gather_splats(const scalar_t* proj, const int32_t* ids, int64_t count,
                   std::vector<Splat<scalar_t>>& out) {
  out.resize(count);
  for (int64_t n = 0; n < count; ++n) {
    const scalar_t* p = proj + static_cast<int64_t>(ids[n]) * kProjColumns;
    out[n] = {p[kU], p[kV], p[kInvSx], p[kInvSy], p[kOpacity], p[kQMax], p[kSigmaX], p[kReachY], ids[n]};
  }
}

// Prefetch distance (list entries) for the per-tile gathers and scatters of rows in [N, K] arrays.
constexpr int64_t kPrefetchAhead = 8;

// Prefetches the cache lines of row[0 .. length) for reading (kWrite = 0) or writing (kWrite = 1).
template <int kWrite, typename T>
inline void prefetch_row(const T* row, int64_t length) {
  const char* end = reinterpret_cast<const char*>(row + length);
  for (const char* p = reinterpret_cast<const char*>(row); p < end; p += 64) __builtin_prefetch(p, kWrite);
}

// The tile's rows of values [N, K] (channels `channels` only) into a contiguous [count, |channels|] buffer:
// one prefetched pass instead of cache misses inside the compositing loops.
template <typename scalar_t>
void gather_values(const scalar_t* values, int64_t k_channels, const int32_t* order,
                   const std::vector<Splat<scalar_t>>& splats, const std::vector<int64_t>& channels,
                   std::vector<scalar_t>& out) {
  const int64_t width = static_cast<int64_t>(channels.size()), count = static_cast<int64_t>(splats.size());
  out.resize(count * width);
  if (width == 0) return;
  const bool all = width == k_channels;  // channels is then 0 .. K-1
  for (int64_t n = 0; n < count; ++n) {
    if (n + kPrefetchAhead < count) {
      const int64_t ahead = order[splats[n + kPrefetchAhead].rank];
      prefetch_row<0>(values + ahead * k_channels, k_channels);
    }
    const scalar_t* row = values + static_cast<int64_t>(order[splats[n].rank]) * k_channels;
    scalar_t* dst = out.data() + n * width;
    if (all)
      for (int64_t c = 0; c < width; ++c) dst[c] = row[c];
    else
      for (int64_t c = 0; c < width; ++c) dst[c] = row[channels[c]];
  }
}

// Row lists of one tile: for every pixel row, the tile-list entries whose footprint reaches it (in depth
// order) with the squared vertical term and a conservative column span. Compositing then runs Gaussian
// by Gaussian over a row, so the work is proportional to the pixels a Gaussian reaches, not to the tile
// list length; per pixel the operations are exactly those of the front-to-back loop of the reference.
template <typename scalar_t>
struct RowEntry {
  int32_t n;           // position in the tile list
  int32_t x_lo, x_hi;  // inclusive pixel columns that may pass the cut-off (empty if x_lo > x_hi)
  scalar_t qy;         // ((py - v) / sigma_y)^2
};

template <typename scalar_t>
struct RowLists {
  std::vector<int32_t> start;  // [rows + 1]: entries of row y are [start[y], start[y + 1])
  std::vector<RowEntry<scalar_t>> entries;
  std::vector<int32_t> y_lo, y_hi, cursor;
};

template <typename scalar_t>
void build_rows(const std::vector<Splat<scalar_t>>& splats, const TileRect& r, RowLists<scalar_t>& rows) {
  const int64_t n_rows = r.y1 - r.y0, count = static_cast<int64_t>(splats.size());
  rows.start.assign(n_rows + 1, 0);
  rows.y_lo.resize(count);
  rows.y_hi.resize(count);
  for (int64_t n = 0; n < count; ++n) {
    const Splat<scalar_t>& g = splats[n];
    int64_t lo, hi;
    if (!pixel_span(g.v, g.reach_y, r.y1, lo, hi) || hi < r.y0) {
      rows.y_lo[n] = 1;
      rows.y_hi[n] = 0;
      continue;
    }
    rows.y_lo[n] = static_cast<int32_t>(std::max(lo, r.y0) - r.y0);
    rows.y_hi[n] = static_cast<int32_t>(hi - r.y0);
    for (int32_t y = rows.y_lo[n]; y <= rows.y_hi[n]; ++y) ++rows.start[y + 1];
  }
  std::partial_sum(rows.start.begin(), rows.start.end(), rows.start.begin());
  rows.entries.resize(rows.start[n_rows]);
  rows.cursor.assign(rows.start.begin(), rows.start.end() - 1);
  for (int64_t n = 0; n < count; ++n) {
    const Splat<scalar_t>& g = splats[n];
    for (int32_t y = rows.y_lo[n]; y <= rows.y_hi[n]; ++y) {
      const scalar_t b = (static_cast<scalar_t>(r.y0 + y) - g.v) * g.inv_sy;
      const scalar_t qy = b * b;
      RowEntry<scalar_t> e{static_cast<int32_t>(n), 1, 0, qy};
      int64_t lo, hi;
      if (qy <= g.q_max) {
        const double half =
            static_cast<double>(std::sqrt(g.q_max - qy) * g.sigma_x) * (1.0 + 1e-6) + kSpanMargin;
        if (pixel_span(g.u, half, r.x1, lo, hi) && hi >= r.x0) {
          e.x_lo = static_cast<int32_t>(std::max(lo, r.x0));
          e.x_hi = static_cast<int32_t>(hi);
        }
      }
      rows.entries[rows.cursor[y]++] = e;
    }
  }
}

// Per-thread scratch, allocated once per call instead of per tile or pixel.
template <typename scalar_t>
struct Scratch {
  std::vector<Splat<scalar_t>> splats;
  RowLists<scalar_t> rows;
};

// Runs body(slot) for slot = 0 .. slots-1 on ATen's thread pool.
template <typename Body>
void for_each_slot(int64_t slots, Body&& body) {
  at::parallel_for(0, slots, 1, [&](int64_t begin, int64_t end) {
    for (int64_t slot = begin; slot < end; ++slot) body(slot);
  });
}

template <typename scalar_t>
void forward_tiles(const scalar_t* values, int64_t k_channels, const int32_t* order, const scalar_t* proj,
                   const std::vector<int32_t>& offsets, const std::vector<int32_t>& ids, const Camera& cam,
                   scalar_t* image, scalar_t* alpha_out, scalar_t* final_t, int32_t* n_contrib) {
  const int64_t n_tiles = cam.tiles_x() * cam.tiles_y();
  const int64_t slots = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_tiles));
  const int64_t hw = cam.width * cam.height;
  const scalar_t clamp = static_cast<scalar_t>(kOpacityClamp);
  const scalar_t alpha_min = static_cast<scalar_t>(kAlphaMin);
  const scalar_t t_min = static_cast<scalar_t>(kTransmittanceMin);

  std::vector<int64_t> all_channels(k_channels);
  std::iota(all_channels.begin(), all_channels.end(), 0);

  for_each_slot(slots, [&](int64_t slot) {
    Scratch<scalar_t> s;
    std::vector<scalar_t> tile_values;  // [n, K]
    // Per pixel of one tile row: accumulated channels, transmittance, silhouette, list end, finished.
    std::vector<scalar_t> acc(kTile * k_channels);
    scalar_t t[kTile], silhouette[kTile];
    int32_t last[kTile];
    bool done[kTile];
    for (int64_t tile = slot; tile < n_tiles; tile += slots) {
      const TileRect r = tile_rect(tile, cam);
      gather_splats(proj, ids.data() + offsets[tile], offsets[tile + 1] - offsets[tile], s.splats);
      build_rows(s.splats, r, s.rows);
      gather_values(values, k_channels, order, s.splats, all_channels, tile_values);
      const int64_t width = r.x1 - r.x0;
      for (int64_t py = r.y0; py < r.y1; ++py) {
        std::fill(acc.begin(), acc.end(), scalar_t(0));
        std::fill(t, t + kTile, scalar_t(1));
        std::fill(silhouette, silhouette + kTile, scalar_t(0));
        std::fill(last, last + kTile, 0);
        std::fill(done, done + kTile, false);
        int64_t running = width;
        const int32_t e_end = s.rows.start[py - r.y0 + 1];
        for (int32_t e = s.rows.start[py - r.y0]; e < e_end && running > 0; ++e) {
          const RowEntry<scalar_t>& re = s.rows.entries[e];
          const Splat<scalar_t>& g = s.splats[re.n];
          const scalar_t* row = tile_values.data() + re.n * k_channels;
          for (int32_t px = re.x_lo; px <= re.x_hi; ++px) {
            const int64_t j = px - r.x0;
            if (done[j]) continue;
            const scalar_t a = (static_cast<scalar_t>(px) - g.u) * g.inv_sx;
            const scalar_t q = a * a + re.qy;
            if (q > g.q_max) continue;  // cheap cut-off test before the exponential
            const scalar_t alpha = std::min(clamp, g.opacity * std::exp(scalar_t(-0.5) * q));
            if (alpha < alpha_min) continue;
            const scalar_t t_next = t[j] * (scalar_t(1) - alpha);
            if (t_next < t_min) {
              done[j] = true;
              --running;
              continue;
            }
            const scalar_t w = alpha * t[j];
            scalar_t* out = acc.data() + j * k_channels;
            for (int64_t k = 0; k < k_channels; ++k) out[k] += w * row[k];
            silhouette[j] += w;
            t[j] = t_next;
            last[j] = re.n + 1;
          }
        }
        const int64_t row_pix = py * cam.width + r.x0;
        for (int64_t k = 0; k < k_channels; ++k)
          for (int64_t j = 0; j < width; ++j) image[k * hw + row_pix + j] = acc[j * k_channels + k];
        for (int64_t j = 0; j < width; ++j) {
          const int64_t pix = row_pix + j;
          alpha_out[pix] = silhouette[j];
          final_t[pix] = t[j];
          n_contrib[pix] = last[j];
        }
      }
    }
  });
}

// Per projected Gaussian in depth order: its screen-space motion (du, dv, dz for each of the T tangents,
// [M, 3, T]), 1 / z, and the tangents of the value channels that have any ([M, |channels|, T]). Built once
// per pass so that the tiles read them by depth rank, sequentially, instead of gathering them per tile.
template <typename scalar_t>
struct TangentMotion {
  std::vector<scalar_t> motion, inv_z, values;
};

template <typename scalar_t>
TangentMotion<scalar_t> tangent_motion(const scalar_t* means, const scalar_t* means_t, const scalar_t* values_t,
                                       int64_t k_channels, const std::vector<int64_t>& tangent_channels,
                                       int64_t n_tangents, const std::vector<int32_t>& order, const Camera& cam) {
  const int64_t m = static_cast<int64_t>(order.size()), T = n_tangents;
  const int64_t KT = static_cast<int64_t>(tangent_channels.size());
  TangentMotion<scalar_t> out{std::vector<scalar_t>(m * 3 * T), std::vector<scalar_t>(m),
                              std::vector<scalar_t>(m * KT * T)};
  const scalar_t fx = static_cast<scalar_t>(cam.fx), fy = static_cast<scalar_t>(cam.fy);
  at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t i = order[r];
      const scalar_t x = means[3 * i], y = means[3 * i + 1], inv_z = scalar_t(1) / means[3 * i + 2];
      const scalar_t* d_mean = means_t + i * 3 * T;  // [3, T]
      scalar_t* dst = out.motion.data() + r * 3 * T;
      for (int64_t d = 0; d < T; ++d) {
        const scalar_t dz = d_mean[2 * T + d];
        dst[d] = fx * inv_z * (d_mean[d] - x * inv_z * dz);
        dst[T + d] = fy * inv_z * (d_mean[T + d] - y * inv_z * dz);
        dst[2 * T + d] = dz;
      }
      out.inv_z[r] = inv_z;
      for (int64_t c = 0; c < KT; ++c)
        for (int64_t d = 0; d < T; ++d)
          out.values[(r * KT + c) * T + d] = values_t[(i * k_channels + tangent_channels[c]) * T + d];
    }
  });
  return out;
}

// Forward-mode derivatives (tangents) of the composited values and the silhouette along T directions of
// the camera-frame means (radii and opacities held fixed), plus tangents of chosen value channels: the
// Jacobian of a render w.r.t. a pose in one pass (tracking). Per tile Gaussian, u, v and the footprint move
// with the mean; sigma_x = fx r / z gives d sigma_x / sigma_x = -dz / z, so per pixel
// d alpha = alpha (dx / sx^2 du + dy / sy^2 dv - q / z dz) (zero where the opacity clamp is active), and
// compositing carries dT, dw = d alpha T + alpha dT, d out = dw v + w dv, dT' = dT (1 - alpha) - T d alpha.
// The discrete events (culling, the alpha threshold, early termination) are held fixed, as autograd does.
// kFixedT > 0 compiles the tangent loops for that many directions (unrolled and vectorised); 0 takes
// n_tangents at run time.
template <typename scalar_t, int kFixedT>
void tangent_tiles(const scalar_t* values, int64_t k_channels, const TangentMotion<scalar_t>& motion_of,
                   const std::vector<int64_t>& tangent_channels, int64_t n_tangents, const int32_t* order,
                   const scalar_t* proj, const std::vector<int32_t>& offsets, const std::vector<int32_t>& ids,
                   const Camera& cam, int64_t stride, scalar_t* image, scalar_t* alpha_out, scalar_t* image_t,
                   scalar_t* alpha_t) {
  const int64_t n_tiles = cam.tiles_x() * cam.tiles_y();
  const int64_t slots = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_tiles));
  const int64_t hw = cam.width * cam.height, sampled_width = (cam.width + stride - 1) / stride;
  const int64_t T = kFixedT > 0 ? kFixedT : n_tangents;
  const int64_t K = k_channels, KT = static_cast<int64_t>(tangent_channels.size());
  const scalar_t clamp = static_cast<scalar_t>(kOpacityClamp);
  const scalar_t alpha_min = static_cast<scalar_t>(kAlphaMin);
  const scalar_t t_min = static_cast<scalar_t>(kTransmittanceMin);
  std::vector<int64_t> all_channels(K);
  std::iota(all_channels.begin(), all_channels.end(), 0);
  const int64_t* channel_list = tangent_channels.data();

  for_each_slot(slots, [&](int64_t slot) {
    Scratch<scalar_t> s;
    std::vector<scalar_t> tile_values;   // [n, K]
    std::vector<scalar_t> tile_motion;   // [n, motion_width]: motion [3, T], value tangents [KT, T], 1 / z
    const int64_t motion_width = 3 * T + KT * T + 1;
    std::vector<scalar_t> acc(kTile * K), acc_t(kTile * K * T), t_t(kTile * T);
    scalar_t t[kTile], silhouette[kTile];
    bool done[kTile];
    for (int64_t tile = slot; tile < n_tiles; tile += slots) {
      const TileRect r = tile_rect(tile, cam);
      const int64_t count = offsets[tile + 1] - offsets[tile];
      gather_splats(proj, ids.data() + offsets[tile], count, s.splats);
      build_rows(s.splats, r, s.rows);
      gather_values(values, K, order, s.splats, all_channels, tile_values);
      tile_motion.resize(count * motion_width);  // read by every sampled row: contiguous per tile
      for (int64_t n = 0; n < count; ++n) {
        const int64_t rank = s.splats[n].rank;
        scalar_t* dst = tile_motion.data() + n * motion_width;
        std::copy_n(motion_of.motion.data() + rank * 3 * T, 3 * T, dst);
        std::copy_n(motion_of.values.data() + rank * KT * T, KT * T, dst + 3 * T);
        dst[motion_width - 1] = motion_of.inv_z[rank];
      }
      const int64_t width = r.x1 - r.x0;
      for (int64_t py = r.y0; py < r.y1; ++py) {
        const bool row_sampled = (py % stride) == 0;
        std::fill(acc.begin(), acc.end(), scalar_t(0));
        std::fill(acc_t.begin(), acc_t.end(), scalar_t(0));
        std::fill(t_t.begin(), t_t.end(), scalar_t(0));
        std::fill(t, t + kTile, scalar_t(1));
        std::fill(silhouette, silhouette + kTile, scalar_t(0));
        std::fill(done, done + kTile, false);
        int64_t running = width;
        const int32_t e_end = s.rows.start[py - r.y0 + 1];
        for (int32_t e = s.rows.start[py - r.y0]; e < e_end && running > 0; ++e) {
          const RowEntry<scalar_t>& re = s.rows.entries[e];
          const Splat<scalar_t>& g = s.splats[re.n];
          const scalar_t* row = tile_values.data() + re.n * K;
          const scalar_t* motion = tile_motion.data() + re.n * motion_width;
          const scalar_t* vt = motion + 3 * T;
          const scalar_t dy_term = (static_cast<scalar_t>(py) - g.v) * g.inv_sy * g.inv_sy;
          // One pixel's compositing step, with its tangents when `with_tangents` (a pixel of the grid).
          auto step = [&](int32_t px, auto with_tangents) {
            const int64_t j = px - r.x0;
            if (done[j]) return;
            const scalar_t dx = static_cast<scalar_t>(px) - g.u;
            const scalar_t a = dx * g.inv_sx;
            const scalar_t q = a * a + re.qy;
            if (q > g.q_max) return;
            const scalar_t o_gauss = g.opacity * std::exp(scalar_t(-0.5) * q);
            const scalar_t alpha = std::min(clamp, o_gauss);
            if (alpha < alpha_min) return;
            const scalar_t t_next = t[j] * (scalar_t(1) - alpha);
            if (t_next < t_min) {
              done[j] = true;
              --running;
              return;
            }
            const scalar_t w = alpha * t[j];
            scalar_t* __restrict out = acc.data() + j * K;
            for (int64_t k = 0; k < K; ++k) out[k] += w * row[k];
            if constexpr (decltype(with_tangents)::value) {
              // d alpha per direction (zero under the opacity clamp), dw = d alpha T + alpha dT.
              const bool free = o_gauss <= clamp;
              const scalar_t cu = free ? alpha * dx * g.inv_sx * g.inv_sx : scalar_t(0);
              const scalar_t cv = free ? alpha * dy_term : scalar_t(0);
              const scalar_t cz = free ? -alpha * q * motion[motion_width - 1] : scalar_t(0);
              const scalar_t one_minus = scalar_t(1) - alpha, tj_now = t[j];
              scalar_t* __restrict tj = t_t.data() + (j / stride) * T;
              scalar_t* __restrict out_t = acc_t.data() + (j / stride) * K * T;
              for (int64_t d = 0; d < T; ++d) {
                const scalar_t da = cu * motion[d] + cv * motion[T + d] + cz * motion[2 * T + d];
                const scalar_t dt = tj[d];
                const scalar_t dw = da * tj_now + alpha * dt;
                tj[d] = dt * one_minus - tj_now * da;
                for (int64_t k = 0; k < K; ++k) out_t[k * T + d] += dw * row[k];
              }
              for (int64_t c = 0; c < KT; ++c) {
                scalar_t* __restrict dst = out_t + channel_list[c] * T;
                const scalar_t* __restrict src = vt + c * T;
                for (int64_t d = 0; d < T; ++d) dst[d] += w * src[d];
              }
            }
            silhouette[j] += w;
            t[j] = t_next;
          };
          // Pixels are independent within one Gaussian's step, so the grid pixels of a sampled row take
          // their own loop: the tangent work then scales with the grid, not with the row.
          if (!row_sampled) {
            for (int32_t px = re.x_lo; px <= re.x_hi; ++px) step(px, std::false_type{});
          } else {
            const int32_t grid_mask = static_cast<int32_t>(stride - 1);  // stride is a power of two
            if (grid_mask != 0)
              for (int32_t px = re.x_lo; px <= re.x_hi; ++px)
                if ((px & grid_mask) != 0) step(px, std::false_type{});
            for (int32_t px = (re.x_lo + grid_mask) & ~grid_mask; px <= re.x_hi; px += stride)
              step(px, std::true_type{});
          }
        }
        const int64_t row_pix = py * cam.width + r.x0;
        for (int64_t j = 0; j < width; ++j) {
          alpha_out[row_pix + j] = silhouette[j];
          for (int64_t k = 0; k < K; ++k) image[k * hw + row_pix + j] = acc[j * K + k];
        }
        if (row_sampled) {  // the silhouette is 1 - T_final, so its tangent is -dT_final
          const int64_t sampled = (width + stride - 1) / stride;
          const int64_t first = (py / stride) * sampled_width + r.x0 / stride;
          std::copy(acc_t.begin(), acc_t.begin() + sampled * K * T, image_t + first * K * T);
          for (int64_t i = 0; i < sampled * T; ++i) alpha_t[first * T + i] = -t_t[i];
        }
      }
    }
  });
}

// sum a[c] b[c] with eight independent partial sums: without -ffast-math the compiler must keep a single
// sum's order, which makes the plain loop a chain of dependent scalar additions.
template <typename scalar_t>
inline scalar_t dot_product(const scalar_t* a, const scalar_t* b, int64_t n) {
  constexpr int64_t kLanes = 8;
  scalar_t partial[kLanes] = {};
  int64_t c = 0;
  for (; c + kLanes <= n; c += kLanes)
    for (int64_t l = 0; l < kLanes; ++l) partial[l] += a[c + l] * b[c + l];
  scalar_t sum = 0;
  for (; c < n; ++c) sum += a[c] * b[c];
  for (int64_t l = 0; l < kLanes; ++l) sum += partial[l];
  return sum;
}

// Screen-space gradient terms of one Gaussian, accumulated per tile.
enum GeomGrad { kGu = 0, kGv, kGsx, kGsy, kGo, kGeomGrads };

// Where one thread accumulates its gradients (the outputs themselves, or a private copy).
template <typename scalar_t>
struct GradTargets {
  scalar_t *means, *radii, *opacities, *values;  // values is null when no value gradient is needed
};

// An incoming gradient of any strides (autograd often passes expanded ones, e.g. from .sum()).
template <typename scalar_t>
struct StridedGrad {
  const scalar_t* data;
  int64_t channel, row, col;  // element strides; channel is unused for the silhouette
  const scalar_t& at(int64_t c, int64_t y, int64_t x) const { return data[c * channel + y * row + x * col]; }
};

// Adds one tile's screen-space gradient terms of Gaussian i, chained to its inputs:
// u = fx x / z + cx, v = fy y / z + cy, sx = fx r / z, sy = fy r / z (linear, so per tile is exact).
template <typename scalar_t>
inline void add_chained(const double* g, int64_t i, const scalar_t* means, const scalar_t* radii,
                        const Camera& cam, const GradTargets<scalar_t>& out) {
  const double x = means[3 * i], y = means[3 * i + 1], inv_z = 1.0 / static_cast<double>(means[3 * i + 2]);
  const double r = radii[i];
  const double sx = cam.fx * r * inv_z, sy = cam.fy * r * inv_z;
  out.means[3 * i] += static_cast<scalar_t>(g[kGu] * cam.fx * inv_z);
  out.means[3 * i + 1] += static_cast<scalar_t>(g[kGv] * cam.fy * inv_z);
  out.means[3 * i + 2] += static_cast<scalar_t>(-(g[kGu] * cam.fx * x + g[kGv] * cam.fy * y) * inv_z * inv_z -
                                                (g[kGsx] * sx + g[kGsy] * sy) * inv_z);
  out.radii[i] += static_cast<scalar_t>((g[kGsx] * cam.fx + g[kGsy] * cam.fy) * inv_z);
  out.opacities[i] += static_cast<scalar_t>(g[kGo]);
}

template <typename scalar_t>
void backward_tiles(const scalar_t* means, const scalar_t* radii, const scalar_t* values, int64_t k_channels,
                    const int32_t* order, const std::vector<int64_t>& active,
                    const StridedGrad<scalar_t>& grad_image,
                    const StridedGrad<scalar_t>& grad_alpha, const scalar_t* proj, const int32_t* offsets,
                    const int32_t* ids, const scalar_t* final_t, const int32_t* n_contrib, const Camera& cam,
                    int64_t n_gauss, const GradTargets<scalar_t>& outputs) {
  const int64_t n_tiles = cam.tiles_x() * cam.tiles_y();
  const int64_t slots = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_tiles));
  const int64_t k_active = static_cast<int64_t>(active.size());
  const bool need_values_grad = outputs.values != nullptr;
  const scalar_t clamp = static_cast<scalar_t>(kOpacityClamp);
  const scalar_t alpha_min = static_cast<scalar_t>(kAlphaMin);

  // Slot 0 accumulates straight into the outputs; the others into private buffers reduced below.
  const int64_t per_gaussian = 5 + (need_values_grad ? k_channels : 0);  // means 3, radii, opacities, values
  std::vector<std::vector<scalar_t>> buffers(slots - 1);
  auto targets_of = [&](int64_t slot) -> GradTargets<scalar_t> {
    if (slot == 0) return outputs;
    scalar_t* b = buffers[slot - 1].data();
    return {b, b + 3 * n_gauss, b + 4 * n_gauss, need_values_grad ? b + 5 * n_gauss : nullptr};
  };

  for_each_slot(slots, [&](int64_t slot) {
    if (slot > 0) buffers[slot - 1].assign(per_gaussian * n_gauss, scalar_t(0));
    const GradTargets<scalar_t> out = targets_of(slot);
    Scratch<scalar_t> s;
    std::vector<scalar_t> tile_values;      // [n, K_active] values of the tile's Gaussians
    std::vector<double> tile_geom;          // [n, 5]
    std::vector<scalar_t> tile_value_grad;  // [n, K_active]
    // Per pixel of one tile row: incoming gradient, transmittance (recovered back to front), the
    // "behind" term sum_j w_j (g . v_j) over later contributors, T_final, silhouette gradient, list end.
    std::vector<scalar_t> g_pix(kTile * k_active);
    double t[kTile], behind[kTile], t_final[kTile], g_sil[kTile];
    int32_t last[kTile];

    for (int64_t tile = slot; tile < n_tiles; tile += slots) {
      const int64_t count = offsets[tile + 1] - offsets[tile];
      if (count == 0) continue;
      const TileRect r = tile_rect(tile, cam);
      gather_splats(proj, ids + offsets[tile], count, s.splats);
      build_rows(s.splats, r, s.rows);
      gather_values(values, k_channels, order, s.splats, active, tile_values);
      tile_geom.assign(count * kGeomGrads, 0.0);
      if (need_values_grad) tile_value_grad.assign(count * k_active, scalar_t(0));
      const int64_t width = r.x1 - r.x0;

      for (int64_t py = r.y0; py < r.y1; ++py) {
        const scalar_t fpy = static_cast<scalar_t>(py);
        int32_t row_last = 0;
        const int64_t row_pix = py * cam.width + r.x0;
        for (int64_t j = 0; j < width; ++j) {
          last[j] = n_contrib[row_pix + j];
          row_last = std::max(row_last, last[j]);
          t[j] = t_final[j] = final_t[row_pix + j];
          behind[j] = 0;
          g_sil[j] = grad_alpha.at(0, py, r.x0 + j);
        }
        if (row_last == 0) continue;
        for (int64_t c = 0; c < k_active; ++c) {
          const scalar_t* plane = &grad_image.at(active[c], py, r.x0);
          for (int64_t j = 0; j < width; ++j) g_pix[j * k_active + c] = plane[j * grad_image.col];
        }
        const int32_t e_begin = s.rows.start[py - r.y0];
        for (int32_t e = s.rows.start[py - r.y0 + 1] - 1; e >= e_begin; --e) {
          const RowEntry<scalar_t>& re = s.rows.entries[e];
          if (re.n >= row_last) continue;
          const Splat<scalar_t>& g = s.splats[re.n];
          const scalar_t* v = tile_values.data() + re.n * k_active;
          scalar_t* vg = need_values_grad ? tile_value_grad.data() + re.n * k_active : nullptr;
          const double isx = g.inv_sx, isy = g.inv_sy;
          const double dy = fpy - g.v;
          double g_o = 0, g_u = 0, g_sx = 0, g_dq_dy = 0;  // d_q * dy-terms are summed, then scaled
          for (int32_t px = re.x_lo; px <= re.x_hi; ++px) {
            const int64_t j = px - r.x0;
            if (re.n >= last[j]) continue;
            const scalar_t dx = static_cast<scalar_t>(px) - g.u;
            const scalar_t a = dx * g.inv_sx;
            const scalar_t q = a * a + re.qy;
            if (q > g.q_max) continue;
            const scalar_t gauss = std::exp(scalar_t(-0.5) * q);
            const scalar_t o_gauss = g.opacity * gauss;
            const scalar_t alpha = std::min(clamp, o_gauss);
            if (alpha < alpha_min) continue;
            const double inv_one_minus = 1.0 / (1.0 - static_cast<double>(alpha));
            t[j] *= inv_one_minus;  // transmittance in front of this Gaussian
            const double w = static_cast<double>(alpha) * t[j];
            const scalar_t* gp = g_pix.data() + j * k_active;
            const scalar_t dot = dot_product(gp, v, k_active);
            if (vg != nullptr) {
              const scalar_t ws = static_cast<scalar_t>(w);
              for (int64_t c = 0; c < k_active; ++c) vg[c] += ws * gp[c];
            }
            // d out / d alpha = T v - behind / (1 - alpha); for the silhouette it is T_final / (1 - alpha).
            const double d_alpha = t[j] * dot + (g_sil[j] * t_final[j] - behind[j]) * inv_one_minus;
            behind[j] += w * dot;
            if (o_gauss > clamp) continue;  // the clamp is active: no gradient to o or G
            g_o += d_alpha * gauss;
            // G = exp(-q / 2), q = (dx / sx)^2 + (dy / sy)^2: dG/du = G dx / sx^2, dG/dsx = G dx^2 / sx^3.
            const double d_q = d_alpha * g.opacity * gauss;
            const double ddx = dx;
            g_u += d_q * ddx;
            g_sx += d_q * ddx * ddx;
            g_dq_dy += d_q;
          }
          double* gg = tile_geom.data() + re.n * kGeomGrads;
          gg[kGo] += g_o;
          gg[kGu] += g_u * isx * isx;
          gg[kGsx] += g_sx * isx * isx * isx;
          gg[kGv] += g_dq_dy * dy * isy * isy;
          gg[kGsy] += g_dq_dy * dy * dy * isy * isy * isy;
        }
      }
      const bool all_active = k_active == k_channels;
      for (int64_t n = 0; n < count; ++n) {
        if (n + kPrefetchAhead < count) {
          const int64_t ahead = order[s.splats[n + kPrefetchAhead].rank];
          prefetch_row<0>(means + 3 * ahead, 3);
          prefetch_row<1>(out.means + 3 * ahead, 3);
          if (need_values_grad) prefetch_row<1>(out.values + ahead * k_channels, k_channels);
        }
        const int64_t i = order[s.splats[n].rank];
        add_chained(tile_geom.data() + n * kGeomGrads, i, means, radii, cam, out);
        if (need_values_grad) {
          scalar_t* dst = out.values + i * k_channels;
          const scalar_t* src = tile_value_grad.data() + n * k_active;
          if (all_active)
            for (int64_t c = 0; c < k_active; ++c) dst[c] += src[c];
          else
            for (int64_t c = 0; c < k_active; ++c) dst[active[c]] += src[c];
        }
      }
    }
  });

  for (int64_t b = 0; b < slots - 1; ++b) {
    const GradTargets<scalar_t> src = targets_of(b + 1);
    for (int64_t i = 0; i < 3 * n_gauss; ++i) outputs.means[i] += src.means[i];
    for (int64_t i = 0; i < n_gauss; ++i) outputs.radii[i] += src.radii[i];
    for (int64_t i = 0; i < n_gauss; ++i) outputs.opacities[i] += src.opacities[i];
    if (need_values_grad)
      for (int64_t i = 0; i < n_gauss * k_channels; ++i) outputs.values[i] += src.values[i];
  }
}

void check_inputs(const at::Tensor& means, const at::Tensor& radii, const at::Tensor& opacities,
                  const at::Tensor& values) {
  for (const at::Tensor* t : {&means, &radii, &opacities, &values}) {
    TORCH_CHECK(t->device().is_cpu(), "rasterize_cpu: inputs must be CPU tensors");
    TORCH_CHECK(t->is_contiguous(), "rasterize_cpu: inputs must be contiguous");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "rasterize_cpu: inputs must share one dtype");
  }
  const int64_t n = means.size(0);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "rasterize_cpu: means_cam must be [N, 3]");
  TORCH_CHECK(radii.dim() == 1 && radii.size(0) == n, "rasterize_cpu: radii must be [N]");
  TORCH_CHECK(opacities.dim() == 1 && opacities.size(0) == n, "rasterize_cpu: opacities must be [N]");
  TORCH_CHECK(values.dim() == 2 && values.size(0) == n, "rasterize_cpu: values must be [N, K]");
}

Camera make_camera(double fx, double fy, double cx, double cy, int64_t width, int64_t height, double near) {
  TORCH_CHECK(width >= 0 && height >= 0, "rasterize_cpu: image size must be non-negative");
  return {fx, fy, cx, cy, near, width, height};
}

at::Tensor to_tensor(const std::vector<int32_t>& v) {
  at::Tensor t = at::empty({static_cast<int64_t>(v.size())}, at::kInt);
  std::copy(v.begin(), v.end(), t.data_ptr<int32_t>());
  return t;
}

// Returns [image [K,H,W], alpha [H,W], final_T [H,W], n_contrib [H,W] int32, tile_offsets int32,
// tile_ids int32 (depth ranks), proj [M, kProjColumns] (depth order), order [M] int32 (rank -> input index)];
// all but the first two are the state the backward needs.
std::vector<at::Tensor> forward(const at::Tensor& means, const at::Tensor& radii, const at::Tensor& opacities,
                                const at::Tensor& values, double fx, double fy, double cx, double cy,
                                int64_t width, int64_t height, double near) {
  check_inputs(means, radii, opacities, values);
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, near);
  const int64_t n = means.size(0), k = values.size(1);
  const auto opts = means.options();
  at::Tensor image = at::empty({k, height, width}, opts);
  at::Tensor alpha = at::empty({height, width}, opts);
  at::Tensor final_t = at::empty({height, width}, opts);
  at::Tensor n_contrib = at::empty({height, width}, opts.dtype(at::kInt));
  at::Tensor proj, order_tensor;
  std::vector<int32_t> offsets, ids;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_cpu_forward", [&] {
    const Projector<scalar_t> project(means.data_ptr<scalar_t>(), radii.data_ptr<scalar_t>(),
                                      opacities.data_ptr<scalar_t>(), cam);
    const std::vector<int32_t> order = depth_order(project, n);
    const int64_t m = static_cast<int64_t>(order.size());
    proj = at::empty({m, kProjColumns}, opts);
    scalar_t* p = proj.data_ptr<scalar_t>();
    at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) project(order[r], p + r * kProjColumns);
    });
    bin_tiles(p, m, cam, offsets, ids);
    forward_tiles(values.data_ptr<scalar_t>(), k, order.data(), p, offsets, ids, cam,
                  image.data_ptr<scalar_t>(), alpha.data_ptr<scalar_t>(), final_t.data_ptr<scalar_t>(),
                  n_contrib.data_ptr<int32_t>());
    order_tensor = to_tensor(order);
  });
  return {image, alpha, final_t, n_contrib, to_tensor(offsets), to_tensor(ids), proj, order_tensor};
}

// The motion of the left-multiplied pose twist xi = (rho, phi) (slam.pose.se3_exp): d p / d xi = [I | -[p]x]
// for each camera-frame mean p, built from the means themselves (no [N, 3, 6] input), and the same dz as
// the tangent of the value channel `depth_channel` (camera depth; < 0: no value moves).
template <typename scalar_t>
TangentMotion<scalar_t> twist_motion(const scalar_t* means, int64_t depth_channel,
                                     const std::vector<int32_t>& order, const Camera& cam) {
  constexpr int64_t T = 6;
  const int64_t m = static_cast<int64_t>(order.size()), KT = depth_channel >= 0 ? 1 : 0;
  TangentMotion<scalar_t> out{std::vector<scalar_t>(m * 3 * T), std::vector<scalar_t>(m),
                              std::vector<scalar_t>(m * KT * T)};
  const scalar_t fx = static_cast<scalar_t>(cam.fx), fy = static_cast<scalar_t>(cam.fy);
  at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t i = order[r];
      const scalar_t x = means[3 * i], y = means[3 * i + 1], z = means[3 * i + 2];
      const scalar_t inv_z = scalar_t(1) / z;
      const scalar_t d_mean[3][T] = {{1, 0, 0, 0, z, -y}, {0, 1, 0, -z, 0, x}, {0, 0, 1, y, -x, 0}};
      scalar_t* dst = out.motion.data() + r * 3 * T;
      for (int64_t d = 0; d < T; ++d) {
        const scalar_t dz = d_mean[2][d];
        dst[d] = fx * inv_z * (d_mean[0][d] - x * inv_z * dz);
        dst[T + d] = fy * inv_z * (d_mean[1][d] - y * inv_z * dz);
        dst[2 * T + d] = dz;
        if (KT) out.values[r * T + d] = dz;
      }
      out.inv_z[r] = inv_z;
    }
  });
  return out;
}

// The passes shared by forward_tangents and forward_twist: projection, depth order and tile binning, then
// `motion_of(order)` (a TangentMotion) and the tangent compositing. Returns [image [K,H,W], alpha [H,W],
// image tangents [H',W',K,T], alpha tangents [H',W',T]] (pixel-major: the per-pixel Jacobians); tangents
// are computed on every `stride`-th pixel of every `stride`-th row only (H' = ceil(H / stride)).
template <typename MotionOf>
std::vector<at::Tensor> tangent_pass(const at::Tensor& means, const at::Tensor& radii, const at::Tensor& opacities,
                                     const at::Tensor& values, int64_t n_tangents,
                                     const std::vector<int64_t>& tangent_channels, const Camera& cam,
                                     int64_t stride, MotionOf&& motion_of) {
  const int64_t n = means.size(0), k = values.size(1), height = cam.height, width = cam.width;
  TORCH_CHECK(stride >= 1 && kTile % stride == 0 && (stride & (stride - 1)) == 0,
              "rasterize_cpu: the tangent stride must be a power of two dividing ", kTile);
  const auto opts = means.options();
  at::Tensor image = at::zeros({k, height, width}, opts);
  at::Tensor alpha = at::zeros({height, width}, opts);
  const int64_t rows = (height + stride - 1) / stride, cols = (width + stride - 1) / stride;
  at::Tensor image_t = at::zeros({rows, cols, k, n_tangents}, opts);
  at::Tensor alpha_t = at::zeros({rows, cols, n_tangents}, opts);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_cpu_tangent_pass", [&] {
    const Projector<scalar_t> project(means.data_ptr<scalar_t>(), radii.data_ptr<scalar_t>(),
                                      opacities.data_ptr<scalar_t>(), cam);
    const std::vector<int32_t> order = depth_order(project, n);
    const int64_t m = static_cast<int64_t>(order.size());
    std::vector<scalar_t> proj(m * kProjColumns);
    at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) project(order[r], proj.data() + r * kProjColumns);
    });
    std::vector<int32_t> offsets, ids;
    bin_tiles(proj.data(), m, cam, offsets, ids);
    const TangentMotion<scalar_t> motion = motion_of(scalar_t(0), order);
    auto run = [&](auto fixed) {
      tangent_tiles<scalar_t, decltype(fixed)::value>(
          values.data_ptr<scalar_t>(), k, motion, tangent_channels, n_tangents, order.data(), proj.data(),
          offsets, ids, cam, stride, image.data_ptr<scalar_t>(), alpha.data_ptr<scalar_t>(),
          image_t.data_ptr<scalar_t>(), alpha_t.data_ptr<scalar_t>());
    };
    if (n_tangents == 6)  // a pose twist
      run(std::integral_constant<int, 6>{});
    else
      run(std::integral_constant<int, 0>{});
  });
  return {image, alpha, image_t, alpha_t};
}

// Tangents along T directions of the means given as their Jacobian [N, 3, T], and of the values [N, K, T]
// (or an empty tensor: none); see tangent_pass for the outputs.
std::vector<at::Tensor> forward_tangents(const at::Tensor& means, const at::Tensor& radii,
                                         const at::Tensor& opacities, const at::Tensor& values,
                                         const at::Tensor& means_jacobian, const at::Tensor& values_jacobian,
                                         double fx, double fy, double cx, double cy, int64_t width,
                                         int64_t height, double near, int64_t stride) {
  check_inputs(means, radii, opacities, values);
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, near);
  const int64_t n = means.size(0), k = values.size(1);
  TORCH_CHECK(means_jacobian.dim() == 3 && means_jacobian.size(0) == n && means_jacobian.size(1) == 3,
              "rasterize_cpu: means_jacobian must be [N, 3, T]");
  TORCH_CHECK(means_jacobian.is_contiguous() && means_jacobian.scalar_type() == means.scalar_type(),
              "rasterize_cpu: means_jacobian must be contiguous with the inputs' dtype");
  const int64_t n_tangents = means_jacobian.size(2);
  TORCH_CHECK(n_tangents <= kMaxTangents, "rasterize_cpu: at most ", kMaxTangents, " tangents per pass");
  const bool has_values_jacobian = values_jacobian.numel() > 0;
  if (has_values_jacobian) {
    TORCH_CHECK(values_jacobian.sizes() == at::IntArrayRef({n, k, n_tangents}),
                "rasterize_cpu: values_jacobian must be [N, K, T]");
    TORCH_CHECK(values_jacobian.is_contiguous() && values_jacobian.scalar_type() == means.scalar_type(),
                "rasterize_cpu: values_jacobian must be contiguous with the inputs' dtype");
  }
  std::vector<int64_t> tangent_channels;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_cpu_tangent_channels", [&] {
    if (has_values_jacobian) {  // the channels whose tangent is non-zero somewhere
      const scalar_t* vt = values_jacobian.data_ptr<scalar_t>();
      std::vector<char> nonzero(k, 0);
      for (int64_t i = 0; i < n; ++i)
        for (int64_t c = 0; c < k; ++c)
          for (int64_t d = 0; d < n_tangents; ++d) nonzero[c] |= vt[(i * k + c) * n_tangents + d] != scalar_t(0);
      for (int64_t c = 0; c < k; ++c)
        if (nonzero[c]) tangent_channels.push_back(c);
    }
  });
  return tangent_pass(means, radii, opacities, values, n_tangents, tangent_channels, cam, stride,
                      [&](auto zero, const std::vector<int32_t>& order) {
                        using scalar_t = decltype(zero);
                        const scalar_t* vt = has_values_jacobian ? values_jacobian.data_ptr<scalar_t>() : nullptr;
                        return tangent_motion(means.data_ptr<scalar_t>(), means_jacobian.data_ptr<scalar_t>(), vt,
                                              k, tangent_channels, n_tangents, order, cam);
                      });
}

// Tangents along the 6 parameters of a pose twist applied to the camera-frame means (twist_motion), with
// `depth_channel` of the values the camera depth (< 0: constant values); see tangent_pass for the outputs.
std::vector<at::Tensor> forward_twist(const at::Tensor& means, const at::Tensor& radii,
                                      const at::Tensor& opacities, const at::Tensor& values, int64_t depth_channel,
                                      double fx, double fy, double cx, double cy, int64_t width, int64_t height,
                                      double near, int64_t stride) {
  check_inputs(means, radii, opacities, values);
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, near);
  TORCH_CHECK(depth_channel < values.size(1), "rasterize_cpu: depth_channel ", depth_channel, " is not below K = ",
              values.size(1));
  std::vector<int64_t> tangent_channels;
  if (depth_channel >= 0) tangent_channels.push_back(depth_channel);
  return tangent_pass(means, radii, opacities, values, 6, tangent_channels, cam, stride,
                      [&](auto zero, const std::vector<int32_t>& order) {
                        using scalar_t = decltype(zero);
                        return twist_motion(means.data_ptr<scalar_t>(), depth_channel, order, cam);
                      });
}

// Channels whose incoming gradient is non-zero somewhere; the others contribute nothing to any gradient.
template <typename scalar_t>
std::vector<int64_t> active_channels(const StridedGrad<scalar_t>& grad, int64_t k, const Camera& cam) {
  std::vector<int64_t> active;
  for (int64_t c = 0; c < k; ++c) {
    bool nonzero = false;
    for (int64_t y = 0; y < cam.height && !nonzero; ++y)
      for (int64_t x = 0; x < cam.width && !nonzero; ++x) nonzero = grad.at(c, y, x) != scalar_t(0);
    if (nonzero) active.push_back(c);
  }
  return active;
}

template <typename scalar_t>
StridedGrad<scalar_t> strided(const at::Tensor& grad) {
  const int64_t d = grad.dim();
  return {grad.data_ptr<scalar_t>(), d == 3 ? grad.stride(0) : 0, grad.stride(d - 2), grad.stride(d - 1)};
}

// Returns [grad_means [N,3], grad_radii [N], grad_opacities [N], grad_values [N,K] (empty if not needed)].
std::vector<at::Tensor> backward(const at::Tensor& grad_image, const at::Tensor& grad_alpha,
                                 const at::Tensor& means, const at::Tensor& radii,
                                 const at::Tensor& opacities, const at::Tensor& values,
                                 const at::Tensor& final_t, const at::Tensor& n_contrib,
                                 const at::Tensor& tile_offsets, const at::Tensor& tile_ids,
                                 const at::Tensor& proj, const at::Tensor& order, double fx, double fy,
                                 double cx, double cy, int64_t width, int64_t height, bool need_values_grad) {
  check_inputs(means, radii, opacities, values);
  const Camera cam = make_camera(fx, fy, cx, cy, width, height, 0.0);
  const int64_t n = means.size(0), k = values.size(1);
  TORCH_CHECK(grad_image.sizes() == at::IntArrayRef({k, height, width}),
              "rasterize_cpu: bad image grad shape");
  TORCH_CHECK(grad_alpha.sizes() == at::IntArrayRef({height, width}), "rasterize_cpu: bad alpha grad shape");
  TORCH_CHECK(grad_image.scalar_type() == means.scalar_type() &&
                  grad_alpha.scalar_type() == means.scalar_type(),
              "rasterize_cpu: gradients must have the inputs' dtype");
  const auto opts = means.options();
  at::Tensor g_means = at::zeros({n, 3}, opts);
  at::Tensor g_radii = at::zeros({n}, opts);
  at::Tensor g_opacities = at::zeros({n}, opts);
  at::Tensor g_values = need_values_grad ? at::zeros({n, k}, opts) : at::empty({0}, opts);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "rasterize_cpu_backward", [&] {
    const StridedGrad<scalar_t> image_grad = strided<scalar_t>(grad_image);
    const GradTargets<scalar_t> outputs{g_means.data_ptr<scalar_t>(), g_radii.data_ptr<scalar_t>(),
                                        g_opacities.data_ptr<scalar_t>(),
                                        need_values_grad ? g_values.data_ptr<scalar_t>() : nullptr};
    backward_tiles(means.data_ptr<scalar_t>(), radii.data_ptr<scalar_t>(), values.data_ptr<scalar_t>(), k,
                   order.data_ptr<int32_t>(), active_channels(image_grad, k, cam), image_grad,
                   strided<scalar_t>(grad_alpha), proj.data_ptr<scalar_t>(), tile_offsets.data_ptr<int32_t>(),
                   tile_ids.data_ptr<int32_t>(), final_t.data_ptr<scalar_t>(), n_contrib.data_ptr<int32_t>(),
                   cam, n, outputs);
  });
  return {g_means, g_radii, g_opacities, g_values};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "Tile-based CPU rasteriser for isotropic Gaussians (forward and hand-written backward)";
  // The kernels touch no Python object: they release the GIL, so tracking and mapping threads overlap.
  const auto no_gil = py::call_guard<py::gil_scoped_release>();
  m.def("forward", &forward, "Composite values front to back; returns outputs and the state for backward",
        no_gil);
  m.def("backward", &backward, "Gradients w.r.t. means_cam, radii, opacities and values", no_gil);
  m.def("forward_tangents", &forward_tangents,
        "Composite values and their forward-mode tangents along directions of the means and values", no_gil);
  m.def("forward_twist", &forward_twist,
        "Composite values and their forward-mode tangents along the 6 parameters of a camera pose twist", no_gil);
}
