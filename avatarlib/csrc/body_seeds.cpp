// AG3D's posed-space seeds as one fused loop per posed point (avatarlib/fast_snarf/kernel.py).
//
// The same steps as avatarlib/ag3d/deformer.py's BodyDeformer.seeds, for one point at a time:
// its k nearest posed vertices by brute force (the distances in double, as scipy's k-d tree
// computes them), their inverse-distance average of the vertices' weights, its two most-weighted
// bones (torch.topk's selection, ties included), and the point moved back by the inverses of the
// three 4 x 4 transforms: the weights' blend and the two bones' own. Points are independent: the
// loop over them runs on torch's thread pool (at::parallel_for, OpenMP). Only ATen's headers:
// the Python binding is fast_snarf_search.cpp's, one extension for both kernels.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <utility>
#include <vector>

namespace {

// out (3) = the first three rows of m^-1 [x; 1] for a 4 x 4 m (16, row-major), by the
// adjugate from m's 2 x 2 minors (Laplace expansion along its first two and last two rows).
inline void inverse_apply(const double m[16], const double x[3], double out[3]) {
  const double s0 = m[0] * m[5] - m[4] * m[1], s1 = m[0] * m[6] - m[4] * m[2],
               s2 = m[0] * m[7] - m[4] * m[3], s3 = m[1] * m[6] - m[5] * m[2],
               s4 = m[1] * m[7] - m[5] * m[3], s5 = m[2] * m[7] - m[6] * m[3];
  const double c0 = m[8] * m[13] - m[12] * m[9], c1 = m[8] * m[14] - m[12] * m[10],
               c2 = m[8] * m[15] - m[12] * m[11], c3 = m[9] * m[14] - m[13] * m[10],
               c4 = m[9] * m[15] - m[13] * m[11], c5 = m[10] * m[15] - m[14] * m[11];
  const double det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0;
  const double inv[12] = {
      m[5] * c5 - m[6] * c4 + m[7] * c3,    -m[1] * c5 + m[2] * c4 - m[3] * c3,
      m[13] * s5 - m[14] * s4 + m[15] * s3, -m[9] * s5 + m[10] * s4 - m[11] * s3,
      -m[4] * c5 + m[6] * c2 - m[7] * c1,   m[0] * c5 - m[2] * c2 + m[3] * c1,
      -m[12] * s5 + m[14] * s2 - m[15] * s1, m[8] * s5 - m[10] * s2 + m[11] * s1,
      m[4] * c4 - m[5] * c2 + m[7] * c0,    -m[0] * c4 + m[1] * c2 - m[3] * c0,
      m[12] * s4 - m[13] * s2 + m[15] * s0, -m[8] * s4 + m[9] * s2 - m[11] * s0};
  for (int r = 0; r < 3; ++r)
    out[r] = (inv[4 * r] * x[0] + inv[4 * r + 1] * x[1] + inv[4 * r + 2] * x[2] + inv[4 * r + 3]) /
             det;
}

// torch.topk's order of (weight, bone) pairs, largest first: NaN above every number.
inline bool above(const std::pair<double, int64_t>& a, const std::pair<double, int64_t>& b) {
  return (std::isnan(a.first) && !std::isnan(b.first)) || a.first > b.first;
}

template <typename T>
void seeds_range(const T* x, const double* posed_soa, const T* weights, const T* bones, int64_t N,
                 int64_t P, int64_t J, int64_t k, T* out, int64_t begin, int64_t end) {
  const double inf = std::numeric_limits<double>::infinity();
  std::vector<double> d2(P), near_d(k);
  std::vector<int64_t> near_i(k);
  std::vector<T> w(J);
  std::vector<std::pair<double, int64_t>> queue(J);
  for (int64_t m = begin; m < end; ++m) {
    const int64_t b = m / N;
    const double* px = posed_soa + 3 * P * b;
    const double* py = px + P;
    const double* pz = py + P;
    const double xm[3] = {double(x[3 * m]), double(x[3 * m + 1]), double(x[3 * m + 2])};

    // squared distances to every posed vertex, summed as scipy's k-d tree sums them
    for (int64_t p = 0; p < P; ++p) {
      const double dx = xm[0] - px[p], dy = xm[1] - py[p], dz = xm[2] - pz[p];
      d2[p] = dx * dx + dy * dy + dz * dz;
    }
    // a bound on the k-th nearest: the farthest of the previous point's k nearest vertices
    // (points come along rays, each near the last), so that few vertices are sorted in;
    // infinity at a chunk's or batch's first point and after a point without neighbours
    double bound = inf;
    if (m > begin && (m - 1) / N == b && near_d[k - 1] < inf) {
      bound = 0;
      for (int64_t i = 0; i < k; ++i)
        if (!(d2[near_i[i]] <= bound)) bound = d2[near_i[i]];  // NaN where x is
      if (!(bound < inf)) bound = inf;
    }
    // the k nearest, nearest first, by insertion: a tie keeps the lower index, as a scan from
    // infinity would; none found: inf and the last vertex (the k-d tree's missing neighbour,
    // clamped)
    std::fill(near_d.begin(), near_d.end(), std::nextafter(bound, inf));
    std::fill(near_i.begin(), near_i.end(), P - 1);
    for (int64_t p = 0; p < P; ++p) {
      if (!(d2[p] < near_d[k - 1])) continue;
      int64_t slot = k - 1;
      for (; slot > 0 && d2[p] < near_d[slot - 1]; --slot) {
        near_d[slot] = near_d[slot - 1];
        near_i[slot] = near_i[slot - 1];
      }
      near_d[slot] = d2[p];
      near_i[slot] = p;
    }

    // inverse-distance weights of the k vertices' skinning weights (distances clamped at 1e-9, as
    // avatarlib.body.vertex_weights.NEAREST)
    std::fill(w.begin(), w.end(), T(0));
    T total = 0;
    for (int64_t i = 0; i < k; ++i) {
      const T inv = T(1) / std::max(static_cast<T>(std::sqrt(near_d[i])), T(1e-9));
      const T* row = weights + J * near_i[i];
      for (int64_t j = 0; j < J; ++j) w[j] += inv * row[j];
      total += inv;
    }
    for (int64_t j = 0; j < J; ++j) w[j] /= total;

    // the two most-weighted bones, selected as torch.topk(w, 2) selects them
    for (int64_t j = 0; j < J; ++j) queue[j] = {double(w[j]), j};
    if (2 * 64 <= J)
      std::partial_sort(queue.begin(), queue.begin() + 2, queue.end(), above);
    else
      std::nth_element(queue.begin(), queue.begin() + 1, queue.end(), above);

    // the three transforms (the blend, the two bones), each inverted and applied to x
    const T* B = bones + 16 * J * b;
    double blend[16] = {};
    for (int64_t j = 0; j < J; ++j)
      for (int c = 0; c < 16; ++c) blend[c] += double(w[j]) * double(B[16 * j + c]);
    double bone[2][16];
    for (int s = 0; s < 2; ++s)
      for (int c = 0; c < 16; ++c) bone[s][c] = B[16 * queue[s].second + c];
    const double* transforms[3] = {blend, bone[0], bone[1]};
    for (int s = 0; s < 3; ++s) {
      double seed[3];
      inverse_apply(transforms[s], xm, seed);
      for (int r = 0; r < 3; ++r) out[9 * m + 3 * s + r] = static_cast<T>(seed[r]);
    }
  }
}

}  // namespace

// The seeds (B, N, 3, 3) of posed points x (B, N, 3) among posed vertices (B, P, 3) with skinning
// weights (P, J) under bones (B, J, 4, 4), from each point's k nearest vertices (1 <= k <= P).
at::Tensor body_seeds(const at::Tensor& x, const at::Tensor& posed, const at::Tensor& weights,
                      const at::Tensor& bones, int64_t k) {
  TORCH_CHECK(x.dim() == 3 && x.size(2) == 3, "x: expected (B, N, 3)");
  TORCH_CHECK(posed.dim() == 3 && posed.size(0) == x.size(0) && posed.size(2) == 3,
              "posed: expected (B, P, 3)");
  TORCH_CHECK(weights.dim() == 2 && weights.size(0) == posed.size(1) && weights.size(1) >= 2,
              "weights: expected (P, J), J >= 2");
  TORCH_CHECK(bones.dim() == 4 && bones.size(0) == x.size(0) && bones.size(1) == weights.size(1) &&
                  bones.size(2) == 4 && bones.size(3) == 4,
              "bones: expected (B, J, 4, 4)");
  TORCH_CHECK(1 <= k && k <= posed.size(1), "k: expected 1 <= k <= P");
  TORCH_CHECK(x.device().is_cpu() && posed.device().is_cpu() && weights.device().is_cpu() &&
                  bones.device().is_cpu(),
              "the kernel runs on the CPU");
  TORCH_CHECK(posed.scalar_type() == x.scalar_type() && weights.scalar_type() == x.scalar_type() &&
                  bones.scalar_type() == x.scalar_type(),
              "x, posed, weights, bones: expected one dtype");
  const int64_t B = x.size(0), N = x.size(1), P = posed.size(1), J = weights.size(1);
  auto xs = x.contiguous();
  auto w = weights.contiguous();
  auto bs = bones.contiguous();
  // the posed vertices as (B, 3, P) doubles: the distance loop reads each coordinate in a row
  auto soa = posed.to(at::kDouble).transpose(1, 2).contiguous();
  auto out = at::empty({B, N, 3, 3}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "body_seeds", [&] {
    const scalar_t* xp = xs.data_ptr<scalar_t>();
    const double* pp = soa.data_ptr<double>();
    const scalar_t* wp = w.data_ptr<scalar_t>();
    const scalar_t* bp = bs.data_ptr<scalar_t>();
    scalar_t* op = out.data_ptr<scalar_t>();
    at::parallel_for(0, B * N, 256, [&](int64_t begin, int64_t end) {
      seeds_range<scalar_t>(xp, pp, wp, bp, N, P, J, k, op, begin, end);
    });
  });
  return out;
}
