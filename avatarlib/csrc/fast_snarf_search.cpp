// Fast-SNARF's Broyden search as one fused loop per candidate (avatarlib/fast_snarf/kernel.py).
//
// The same arithmetic as avatarlib/fast_snarf/search.py's `start` and `advance`, for one candidate at a
// time, all of its state in registers: the trilinear lookup of the 12-channel transform grid,
// the residual g(x) = T(x) [x; 1] - x_d (SNARF Eq. 5), the first inverse Jacobian by the
// adjugate, "good" Broyden updates until the best residual is under `polish` or the residual is
// over `dvg_thresh` or the budget of steps is spent. Candidates are independent: the loop over
// them runs on torch's thread pool (at::parallel_for, OpenMP), with no compaction and no Python.
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <cmath>
#include <limits>
#include <tuple>

namespace {

template <typename T>
struct Grid {
  const T* values;  // (G, D, H, W, 12) node transforms, row-major 3 x 4
  int64_t D, H, W;
  T lo[3], hi[3], spacing[3];
};

// out (12) = the trilinear interpolation of grid g's transforms at x (3), as fast_snarf.trilinear:
// a NaN coordinate reads node 0, outside the box the nearest face's values are used.
template <typename T>
inline void trilinear(const Grid<T>& grid, int64_t g, const T x[3], T out[12]) {
  const int64_t size[3] = {grid.W, grid.H, grid.D};
  int64_t i[3];
  T f[3];
  for (int a = 0; a < 3; ++a) {
    T p = (x[a] - grid.lo[a]) / grid.spacing[a];
    if (std::isnan(p)) p = 0;
    p = std::min(std::max(p, T(0)), T(size[a] - 1));
    const T node = std::min(std::floor(p), T(size[a] - 2));
    f[a] = p - node;
    i[a] = static_cast<int64_t>(node);
  }
  const int64_t W = grid.W, H = grid.H;
  const T* base = grid.values + 12 * (g * grid.D * H * W + i[0] + W * (i[1] + H * i[2]));
  for (int c = 0; c < 12; ++c) out[c] = 0;
  for (int dz = 0; dz < 2; ++dz)
    for (int dy = 0; dy < 2; ++dy)
      for (int dx = 0; dx < 2; ++dx) {
        const T w = (dx ? f[0] : 1 - f[0]) * (dy ? f[1] : 1 - f[1]) * (dz ? f[2] : 1 - f[2]);
        const T* node = base + 12 * (dx + W * (dy + H * dz));
        for (int c = 0; c < 12; ++c) out[c] += w * node[c];
      }
}

// g (3) = T(x) [x; 1] - target, for the interpolated transform T (12, row-major 3 x 4).
template <typename T>
inline void residual(const T t[12], const T x[3], const T target[3], T g[3]) {
  for (int r = 0; r < 3; ++r)
    g[r] = t[4 * r] * x[0] + t[4 * r + 1] * x[1] + t[4 * r + 2] * x[2] + t[4 * r + 3] - target[r];
}

template <typename T>
inline T norm3(const T v[3]) {
  return std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
}

// J (9) = the inverse of the rotation part of t by the adjugate; the identity where it is
// singular or not finite (snarf.inverse3).
template <typename T>
inline void inverse3(const T t[12], T J[9]) {
  const T a = t[0], b = t[1], c = t[2], d = t[4], e = t[5], f = t[6], g = t[8], h = t[9],
          i = t[10];
  const T cof[9] = {e * i - f * h, c * h - b * i, b * f - c * e, f * g - d * i, a * i - c * g,
                    c * d - a * f, d * h - e * g, b * g - a * h, a * e - b * d};
  const T det = a * cof[0] + b * cof[3] + c * cof[6];
  const bool ok = std::abs(det) > T(1e-12) && std::isfinite(det);
  for (int k = 0; k < 9; ++k) J[k] = ok ? cof[k] / det : T(k % 4 == 0);
}

template <typename T>
void search_range(const Grid<T>& grid, const T* targets, const T* seeds, int64_t per_grid,
                  int64_t steps, T cvg, T dvg, T polish, T* best_x_out, bool* valid_out,
                  T* best_out, T* J_out, int64_t* steps_out, int64_t begin, int64_t end) {
  T t[12];
  for (int64_t m = begin; m < end; ++m) {
    const int64_t g_index = m / per_grid;
    const T* target = targets + 3 * m;
    T x[3] = {seeds[3 * m], seeds[3 * m + 1], seeds[3 * m + 2]};
    T g[3], J[9];
    trilinear(grid, g_index, x, t);
    residual(t, x, target, g);
    inverse3(t, J);
    T norm = norm3(g);
    T best = std::isfinite(norm) ? norm : std::numeric_limits<T>::infinity();
    T best_x[3] = {x[0], x[1], x[2]};
    int64_t taken = 0;
    for (; taken < steps; ++taken) {
      if (best < polish || !(norm <= dvg)) break;  // finished: converged or diverged
      T dx[3], g_new[3], dg[3], J_dg[3], dx_J[3], u[3];
      for (int r = 0; r < 3; ++r) dx[r] = -(J[3 * r] * g[0] + J[3 * r + 1] * g[1] + J[3 * r + 2] * g[2]);
      for (int r = 0; r < 3; ++r) x[r] += dx[r];
      trilinear(grid, g_index, x, t);
      residual(t, x, target, g_new);
      for (int r = 0; r < 3; ++r) dg[r] = g_new[r] - g[r];
      for (int r = 0; r < 3; ++r) J_dg[r] = J[3 * r] * dg[0] + J[3 * r + 1] * dg[1] + J[3 * r + 2] * dg[2];
      T denom = dx[0] * J_dg[0] + dx[1] * J_dg[1] + dx[2] * J_dg[2];
      if (std::abs(denom) < T(1e-12)) denom = T(1e-12);  // dx = 0: no update
      for (int c = 0; c < 3; ++c) dx_J[c] = dx[0] * J[c] + dx[1] * J[3 + c] + dx[2] * J[6 + c];
      for (int r = 0; r < 3; ++r) u[r] = (dx[r] - J_dg[r]) / denom;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) J[3 * r + c] += u[r] * dx_J[c];
      for (int r = 0; r < 3; ++r) g[r] = g_new[r];
      norm = norm3(g);
      if (norm < best) {  // false where norm is NaN
        best = norm;
        for (int r = 0; r < 3; ++r) best_x[r] = x[r];
      }
    }
    bool inside = true;
    for (int a = 0; a < 3; ++a) {
      best_x_out[3 * m + a] = best_x[a];
      inside = inside && best_x[a] >= grid.lo[a] && best_x[a] <= grid.hi[a];
    }
    valid_out[m] = best < cvg && norm <= dvg && inside;
    best_out[m] = best;
    for (int k = 0; k < 9; ++k) J_out[9 * m + k] = J[k];
    steps_out[m] = taken;
  }
}

// The search of M = G * per_grid candidates: targets and seeds (M, 3), candidate m on grid
// m / per_grid of values (G, D, H, W, 12); lo, hi, spacing (3,). Returns best_x (M, 3),
// valid (M,), best residual (M,), the final inverse Jacobian (M, 9) and the steps taken (M,).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> search(
    const at::Tensor& values, const at::Tensor& targets, const at::Tensor& seeds,
    int64_t per_grid, const at::Tensor& lo, const at::Tensor& hi, const at::Tensor& spacing,
    int64_t steps, double cvg, double dvg, double polish) {
  TORCH_CHECK(values.dim() == 5 && values.size(4) == 12, "values: expected (G, D, H, W, 12)");
  TORCH_CHECK(values.device().is_cpu(), "the kernel runs on the CPU");
  const int64_t M = targets.size(0);
  auto v = values.contiguous();
  auto tg = targets.contiguous();
  auto sd = seeds.contiguous();
  auto best_x = at::empty({M, 3}, targets.options());
  auto valid = at::empty({M}, targets.options().dtype(at::kBool));
  auto best = at::empty({M}, targets.options());
  auto J = at::empty({M, 9}, targets.options());
  auto taken = at::empty({M}, targets.options().dtype(at::kLong));
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "fast_snarf_search", [&] {
    Grid<scalar_t> grid{v.data_ptr<scalar_t>(), v.size(1), v.size(2), v.size(3), {}, {}, {}};
    auto l = lo.to(at::kDouble).contiguous(), h = hi.to(at::kDouble).contiguous(),
         s = spacing.to(at::kDouble).contiguous();
    for (int a = 0; a < 3; ++a) {
      grid.lo[a] = static_cast<scalar_t>(l.data_ptr<double>()[a]);
      grid.hi[a] = static_cast<scalar_t>(h.data_ptr<double>()[a]);
      grid.spacing[a] = static_cast<scalar_t>(s.data_ptr<double>()[a]);
    }
    const scalar_t* t = tg.data_ptr<scalar_t>();
    const scalar_t* x0 = sd.data_ptr<scalar_t>();
    scalar_t* bx = best_x.data_ptr<scalar_t>();
    bool* ok = valid.data_ptr<bool>();
    scalar_t* b = best.data_ptr<scalar_t>();
    scalar_t* j = J.data_ptr<scalar_t>();
    int64_t* n = taken.data_ptr<int64_t>();
    at::parallel_for(0, M, 256, [&](int64_t begin, int64_t end) {
      search_range<scalar_t>(grid, t, x0, per_grid, steps, cvg, dvg, polish, bx, ok, b, j, n,
                             begin, end);
    });
  });
  return {best_x, valid, best, J, taken};
}

}  // namespace

// AG3D's posed-space seeds (body_seeds.cpp), bound here: one extension, one build, both kernels.
at::Tensor body_seeds(const at::Tensor& x, const at::Tensor& posed, const at::Tensor& weights,
                      const at::Tensor& bones, int64_t k);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("search", &search, "Fast-SNARF's fused Broyden search (see avatarlib/fast_snarf/kernel.py)");
  m.def("body_seeds", &body_seeds, "AG3D's fused posed-space seeds (see avatarlib/ag3d/deformer.py)");
}
