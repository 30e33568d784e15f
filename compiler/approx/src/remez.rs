//! Minimax polynomial fits by the Remez exchange algorithm.
//!
//! The best uniform approximation of degree `d` equioscillates: its error reaches `+-E` with alternating
//! signs at `d + 2` points (for odd fits, `m + 1` points of `(0, B]` for `m` odd terms). Remez alternates
//! between solving for the polynomial that levels the error on a reference set and moving the reference to
//! the extrema of the current error, until the extrema are level.
//!
//! The unknowns are Chebyshev coefficients (odd `T_(2j+1)(x/B)`, or `T_j` on `[a, b]`), which keeps the
//! linear systems well conditioned at high degree; power-basis coefficients are derived at the end.

use serde::{Deserialize, Serialize};

use crate::chebyshev::{self, check_interval, ChebSeries};
use crate::error::{ApproxError, Result};
use crate::grid;
use crate::plan::EvalPlan;
use crate::poly::OddPoly;

/// The odd minimax default degree for tanh: the best degree-<=8 fit of an odd function is odd of degree 7.
pub const DEFAULT_TANH_DEGREE: usize = 7;

/// An odd minimax fit on `[-bound, bound]` (or on `[lo, hi]` and its mirror for [`odd_minimax_on`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OddMinimax {
    /// Power basis: coefficients of x, x^3, ...; what a low-degree plan evaluates.
    pub poly: OddPoly,
    /// The same polynomial as a Chebyshev series on `[-hi, hi]` (even coefficients zero), for high degrees.
    pub series: ChebSeries,
    pub degree: usize,
    /// The fitted interval `[lo, hi]` of `|x|` (`lo = 0` for a fit on the whole `[-hi, hi]`).
    pub lo: f64,
    pub hi: f64,
    /// The largest error on the fitted domain, measured on a dense grid plus the refined extrema.
    pub max_error: f64,
    /// The levelled error of the final reference; `max_error` exceeds it by the convergence tolerance.
    pub levelled_error: f64,
    pub iterations: usize,
}

/// A general minimax fit on `[a, b]`, as a Chebyshev series.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Minimax {
    pub series: ChebSeries,
    pub degree: usize,
    pub max_error: f64,
    pub levelled_error: f64,
    pub iterations: usize,
}

/// The odd minimax polynomial of odd `degree` for an odd `f` on `[-bound, bound]`.
pub fn odd_minimax(f: impl Fn(f64) -> f64, bound: f64, degree: usize) -> Result<OddMinimax> {
    odd_minimax_on(f, 0.0, bound, degree)
}

/// The odd minimax polynomial fitted on the calibrated domain widened by a margin:
/// `[-B (1 + margin), B (1 + margin)]`. Outside its interval a fit diverges, so the margin is what keeps
/// inputs a little beyond the calibration frames accurate.
pub fn odd_minimax_calibrated(
    f: impl Fn(f64) -> f64,
    calibrated_bound: f64,
    margin: f64,
    degree: usize,
) -> Result<OddMinimax> {
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(ApproxError::InvalidParameter {
            what: "odd minimax",
            name: "margin",
            value: margin,
            reason: "the margin is a non-negative fraction of the calibrated bound",
        });
    }
    odd_minimax(f, calibrated_bound * (1.0 + margin), degree)
}

/// The lowest odd degree (up to `max_degree`) whose odd minimax error on `[-bound, bound]` is at most
/// `max_error`; for the compiler, which knows its precision target and the calibrated domain. The
/// minimax error does not grow with the degree (each degree's polynomials contain the lower ones), so
/// the degree is found by doubling and then bisection over odd degrees: about 2 log2(max_degree) fits
/// instead of one per degree (degree 255 would otherwise take 128).
pub fn odd_minimax_for_error(
    f: impl Fn(f64) -> f64,
    bound: f64,
    max_error: f64,
    max_degree: usize,
) -> Result<OddMinimax> {
    if max_degree == 0 {
        return Err(ApproxError::InvalidDegree {
            what: "odd minimax for a target error",
            degree: max_degree,
            reason: "max_degree must be at least 1",
        });
    }
    // Odd degrees are 2k + 1; search k in [0, k_max].
    let k_max = (max_degree - 1) / 2;
    let fit_k = |k: usize| odd_minimax(&f, bound, 2 * k + 1);
    // Doubling: the first k = 2^j - 1 (degrees 1, 3, 7, 15, ...) that meets the target; `lo` is the
    // least k not yet known to miss.
    let mut lo = 0usize;
    let mut k = 0usize;
    let (mut hi, mut best) = loop {
        let fit = fit_k(k)?;
        if fit.max_error <= max_error {
            break (k, fit);
        }
        lo = k + 1;
        if k == k_max {
            return Err(ApproxError::InvalidDegree {
                what: "odd minimax for a target error",
                degree: fit.degree,
                reason: "even the largest allowed degree misses the error target; allow a higher degree or narrow the domain",
            });
        }
        k = (2 * k + 1).min(k_max);
    };
    // Bisection in [lo, hi]: hi is the least k known to meet the target.
    while lo < hi {
        let mid = (lo + hi) / 2;
        let fit = fit_k(mid)?;
        if fit.max_error <= max_error {
            hi = mid;
            best = fit;
        } else {
            lo = mid + 1;
        }
    }
    Ok(best)
}

/// The odd minimax polynomial for an odd `f` on `[lo, hi] U [-hi, -lo]` with `0 <= lo < hi`. With `lo > 0`
/// this is the building block of the composite minimax sign (f = 1 on `[eps, 1]`).
pub fn odd_minimax_on(
    f: impl Fn(f64) -> f64,
    lo: f64,
    hi: f64,
    degree: usize,
) -> Result<OddMinimax> {
    check_interval("odd minimax", lo, hi)?;
    if lo < 0.0 {
        return Err(ApproxError::InvalidInterval {
            what: "odd minimax (lo must be >= 0)",
            lo,
            hi,
        });
    }
    if degree % 2 != 1 {
        return Err(ApproxError::InvalidDegree {
            what: "odd minimax",
            degree,
            reason: "an odd polynomial has odd degree",
        });
    }
    let m = degree.div_ceil(2);
    let basis = OddCheb { hi };
    // Initial reference: the nonnegative extrema of T_(2m+1)(x/hi) for lo = 0 (the error shape of the best
    // odd fit of x^(2m+1)), Chebyshev extrema of [lo, hi] otherwise.
    let init: Vec<f64> = if lo == 0.0 {
        (0..=m)
            .rev()
            .map(|k| hi * (std::f64::consts::PI * k as f64 / (2 * m + 1) as f64).cos())
            .collect()
    } else {
        extrema_points(lo, hi, m)
    };
    let r = remez(&f, lo, hi, m, basis, init, "odd minimax")?;
    let mut cheb = vec![0.0; 2 * m];
    for (j, c) in r.coeffs.iter().enumerate() {
        cheb[2 * j + 1] = *c;
    }
    let series = ChebSeries {
        a: -hi,
        b: hi,
        coeffs: cheb,
    };
    let power = series.to_poly();
    let poly = OddPoly::new((0..m).map(|j| power.coeffs[2 * j + 1]).collect());
    Ok(OddMinimax {
        poly,
        series,
        degree,
        lo,
        hi,
        max_error: r.max_error,
        levelled_error: r.levelled,
        iterations: r.iterations,
    })
}

/// The minimax polynomial of `degree` for any continuous `f` on `[a, b]` (sigmoid, for instance).
pub fn minimax(f: impl Fn(f64) -> f64, a: f64, b: f64, degree: usize) -> Result<Minimax> {
    check_interval("minimax", a, b)?;
    let m = degree + 1;
    let basis = FullCheb { a, b };
    let r = remez(&f, a, b, m, basis, extrema_points(a, b, m), "minimax")?;
    Ok(Minimax {
        series: ChebSeries {
            a,
            b,
            coeffs: r.coeffs,
        },
        degree,
        max_error: r.max_error,
        levelled_error: r.levelled,
        iterations: r.iterations,
    })
}

/// The power basis is used for a plan while its largest term at `|x| = hi` stays below this multiple of
/// the function's size: cancellation between terms then costs CKKS at most about 8 bits of headroom.
pub const POWER_BASIS_MAX_TERM_RATIO: f64 = 256.0;

impl OddMinimax {
    pub fn eval(&self, x: f64) -> f64 {
        self.series.eval(x)
    }

    /// The largest `|c_j| hi^(2j+1)`: how big the power-basis terms get on the fitted interval.
    pub fn power_term_magnitude(&self) -> f64 {
        self.poly
            .coeffs
            .iter()
            .enumerate()
            .map(|(j, c)| c.abs() * self.hi.powi(2 * j as i32 + 1))
            .fold(0.0, f64::max)
    }

    /// The same polynomial in `t = x / hi`: coefficients `c_j hi^(2j+1)`, for a plan whose input has been
    /// scaled by `1 / hi` upstream.
    pub fn unit_poly(&self) -> OddPoly {
        OddPoly::new(
            self.poly
                .coeffs
                .iter()
                .enumerate()
                .map(|(j, c)| c * self.hi.powi(2 * j as i32 + 1))
                .collect(),
        )
    }

    /// Whether [`Self::plan`] evaluates the power basis (small terms) or the Chebyshev series.
    pub fn plan_uses_power_basis(&self) -> bool {
        let size = self.eval(self.hi).abs().max(self.max_error);
        self.power_term_magnitude() <= POWER_BASIS_MAX_TERM_RATIO * size
    }

    /// The evaluation plan on `t = x / hi` (the preceding linear layer divided by `hi`): the same basis
    /// choice as [`Self::plan`], without the Chebyshev series' level for the map to `[-1, 1]`.
    pub fn plan_unit(&self) -> Result<EvalPlan> {
        if self.plan_uses_power_basis() {
            EvalPlan::odd_poly(&self.unit_poly())
        } else {
            EvalPlan::chebyshev_unit(&self.series, crate::plan::PlanOptions::default())
        }
    }

    /// The evaluation plan on the raw input: the power basis while its terms stay small (degree 7 tanh on
    /// [-2, 2]: depth 3, 5 products), else the Chebyshev series (one more level for `x / hi`).
    pub fn plan(&self) -> Result<EvalPlan> {
        if self.plan_uses_power_basis() {
            EvalPlan::odd_poly(&self.poly)
        } else {
            EvalPlan::chebyshev(&self.series)
        }
    }
}

impl Minimax {
    pub fn eval(&self, x: f64) -> f64 {
        self.series.eval(x)
    }

    /// The Chebyshev-basis evaluation plan on the raw input.
    pub fn plan(&self) -> Result<EvalPlan> {
        EvalPlan::chebyshev(&self.series)
    }
}

/// `m + 1` Chebyshev extrema (of `T_m`) mapped to `[lo, hi]`, ascending.
fn extrema_points(lo: f64, hi: f64, m: usize) -> Vec<f64> {
    (0..=m)
        .map(|k| lo + (hi - lo) * 0.5 * (1.0 - (std::f64::consts::PI * k as f64 / m as f64).cos()))
        .collect()
}

/// The unknowns of a fit: basis values at a point, and a combination of them.
trait FitBasis {
    fn fill(&self, x: f64, out: &mut [f64]);
    fn dot(&self, x: f64, c: &[f64]) -> f64;
}

/// `T_1(x/hi), T_3(x/hi), ..., T_(2m-1)(x/hi)`.
struct OddCheb {
    hi: f64,
}

/// `T_0(t) .. T_(m-1)(t)` with `t = (2x - a - b) / (b - a)`.
struct FullCheb {
    a: f64,
    b: f64,
}

impl OddCheb {
    /// Calls `visit(j, T_(2j+1)(x/hi))` for `j = 0..m`.
    fn each(&self, x: f64, m: usize, mut visit: impl FnMut(usize, f64)) {
        let t = x / self.hi;
        let (mut a, mut b) = (1.0, t); // T_(k-1), T_k for odd k, starting at k = 1
        for j in 0..m {
            visit(j, b);
            let c = 2.0 * t * b - a;
            let d = 2.0 * t * c - b;
            a = c;
            b = d;
        }
    }
}

impl FitBasis for OddCheb {
    fn fill(&self, x: f64, out: &mut [f64]) {
        self.each(x, out.len(), |j, v| out[j] = v);
    }

    fn dot(&self, x: f64, c: &[f64]) -> f64 {
        let mut s = 0.0;
        self.each(x, c.len(), |j, v| s += c[j] * v);
        s
    }
}

impl FitBasis for FullCheb {
    fn fill(&self, x: f64, out: &mut [f64]) {
        let t = (2.0 * x - self.a - self.b) / (self.b - self.a);
        let (mut prev, mut cur) = (1.0, t);
        for o in out.iter_mut() {
            *o = prev;
            let next = 2.0 * t * cur - prev;
            prev = cur;
            cur = next;
        }
    }

    fn dot(&self, x: f64, c: &[f64]) -> f64 {
        chebyshev::eval_unit(c, (2.0 * x - self.a - self.b) / (self.b - self.a))
    }
}

struct RemezResult {
    coeffs: Vec<f64>,
    max_error: f64,
    levelled: f64,
    iterations: usize,
}

const MAX_ITERATIONS: usize = 100;
/// Stop when the largest error exceeds the levelled one by less than this fraction (the exchange converges
/// quadratically, so the coefficients are then settled to f64 rounding).
const LEVEL_TOLERANCE: f64 = 1e-11;
/// At high degrees rounding in the error evaluation can keep the gap just above `LEVEL_TOLERANCE`; a fit
/// whose extrema are level to this fraction after all iterations is still accepted (the max error it reports
/// is measured, so nothing is overstated).
const STALLED_TOLERANCE: f64 = 1e-8;

fn remez(
    f: &impl Fn(f64) -> f64,
    lo: f64,
    hi: f64,
    m: usize,
    basis: impl FitBasis,
    mut reference: Vec<f64>,
    what: &'static str,
) -> Result<RemezResult> {
    if m == 0 {
        return Err(ApproxError::InvalidDegree {
            what,
            degree: 0,
            reason: "need at least one term",
        });
    }
    let grid = grid::dense_grid(lo, hi, 2000.max(100 * m));
    let fvals = grid
        .iter()
        .map(|&x| finite(f(x), x, what))
        .collect::<Result<Vec<f64>>>()?;
    let mut phi = vec![0.0; m];
    // Rounding floor: f64 evaluations of f - p cannot level the error below a few ulps of f's size.
    let floor = 1e-14 * fvals.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let mut last = None;
    for iteration in 1..=MAX_ITERATIONS {
        // Solve sum_j c_j phi_j(x_i) + (-1)^i E = f(x_i).
        let n = m + 1;
        let mut a = vec![vec![0.0; n + 1]; n];
        for (i, &x) in reference.iter().enumerate() {
            basis.fill(x, &mut phi);
            a[i][..m].copy_from_slice(&phi);
            a[i][m] = if i % 2 == 0 { 1.0 } else { -1.0 };
            a[i][n] = finite(f(x), x, what)?;
        }
        let sol = solve(a).ok_or(ApproxError::SingularSystem {
            iteration,
            degree: m,
        })?;
        let coeffs = sol[..m].to_vec();
        let levelled = sol[m].abs();
        let err = |x: f64, fx: f64| fx - basis.dot(x, &coeffs);
        // Sign runs of the error on the grid; the extreme of each run, refined.
        let mut extrema: Vec<(f64, f64)> = Vec::new(); // (x, e)
        let mut run: Option<(f64, usize, f64)> = None; // (sign, index of max, |e| max)
        let flush = |run: Option<(f64, usize, f64)>, extrema: &mut Vec<(f64, f64)>| {
            if let Some((s, i, _)) = run {
                let a = grid[i.saturating_sub(1)];
                let b = grid[(i + 1).min(grid.len() - 1)];
                let x = golden_max(|x| s * (f(x) - basis.dot(x, &coeffs)), a, b, grid[i]);
                extrema.push((x, f(x) - basis.dot(x, &coeffs)));
            }
        };
        for (i, (&x, &fx)) in grid.iter().zip(&fvals).enumerate() {
            let e = err(x, fx);
            if e == 0.0 {
                continue;
            }
            let s = e.signum();
            match run {
                Some((rs, _, best)) if rs == s => {
                    if e.abs() > best {
                        run = Some((s, i, e.abs()));
                    }
                }
                _ => {
                    flush(run, &mut extrema);
                    run = Some((s, i, e.abs()));
                }
            }
        }
        flush(run, &mut extrema);
        // Keep m + 1 alternating extrema containing the largest.
        while extrema.len() > m + 1 {
            if extrema.len() == m + 2 {
                let first = extrema[0].1.abs();
                let lastv = extrema[extrema.len() - 1].1.abs();
                if first < lastv {
                    extrema.remove(0);
                } else {
                    extrema.pop();
                }
                continue;
            }
            let (imin, _) =
                extrema
                    .iter()
                    .enumerate()
                    .fold((0, f64::INFINITY), |acc, (i, &(_, e))| {
                        if e.abs() < acc.1 {
                            (i, e.abs())
                        } else {
                            acc
                        }
                    });
            if imin == 0 || imin == extrema.len() - 1 {
                extrema.remove(imin);
            } else {
                // Removing an interior point leaves its two neighbours with equal signs: keep the larger.
                extrema.remove(imin);
                let (l, r) = (imin - 1, imin);
                if extrema[l].1.abs() < extrema[r].1.abs() {
                    extrema.remove(l);
                } else {
                    extrema.remove(r);
                }
            }
        }
        if extrema.len() < m + 1 {
            return Err(ApproxError::TooFewAlternations {
                iteration,
                found: extrema.len(),
                needed: m + 1,
            });
        }
        let max_error = extrema.iter().map(|e| e.1.abs()).fold(0.0, f64::max);
        let grid_max = grid
            .iter()
            .zip(&fvals)
            .map(|(&x, &fx)| err(x, fx).abs())
            .fold(0.0, f64::max);
        let max_error = max_error.max(grid_max);
        last = Some((levelled, max_error, coeffs.clone()));
        if max_error - levelled <= (LEVEL_TOLERANCE * max_error).max(floor) {
            return Ok(RemezResult {
                coeffs,
                max_error,
                levelled,
                iterations: iteration,
            });
        }
        reference = extrema.iter().map(|e| e.0).collect();
    }
    if let Some((levelled, max_error, coeffs)) = last.clone() {
        if max_error - levelled <= STALLED_TOLERANCE * max_error {
            return Ok(RemezResult {
                coeffs,
                max_error,
                levelled,
                iterations: MAX_ITERATIONS,
            });
        }
    }
    let (levelled, max_error) = last.map_or((f64::NAN, f64::NAN), |l| (l.0, l.1));
    Err(ApproxError::NoConvergence {
        iterations: MAX_ITERATIONS,
        levelled,
        max_error,
    })
}

fn finite(v: f64, x: f64, what: &'static str) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ApproxError::NonFinite { what, x })
    }
}

/// Maximise `g` on `[a, b]` by golden-section search, starting from the grid point `x0` as a fallback.
fn golden_max(g: impl Fn(f64) -> f64, a: f64, b: f64, x0: f64) -> f64 {
    let r = 0.5 * (5f64.sqrt() - 1.0);
    let (mut a, mut b) = (a, b);
    let mut c = b - r * (b - a);
    let mut d = a + r * (b - a);
    let (mut gc, mut gd) = (g(c), g(d));
    for _ in 0..80 {
        if b - a <= 1e-15 * (a.abs() + b.abs()).max(1e-300) {
            break;
        }
        if gc > gd {
            b = d;
            d = c;
            gd = gc;
            c = b - r * (b - a);
            gc = g(c);
        } else {
            a = c;
            c = d;
            gc = gd;
            d = a + r * (b - a);
            gd = g(d);
        }
    }
    let x = 0.5 * (a + b);
    // The run's maximum may sit at an endpoint of the bracket (the interval ends); never return worse than x0.
    [x, x0, a, b]
        .into_iter()
        .fold((x0, g(x0)), |best, t| {
            let v = g(t);
            if v > best.1 {
                (t, v)
            } else {
                best
            }
        })
        .0
}

/// Gaussian elimination with partial pivoting on an augmented `n x (n+1)` system.
fn solve(mut a: Vec<Vec<f64>>) -> Option<Vec<f64>> {
    let n = a.len();
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 || !a[piv][col].is_finite() {
            return None;
        }
        a.swap(col, piv);
        let (top, rest) = a.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for row in rest.iter_mut() {
            let factor = row[col] / pivot_row[col];
            if factor != 0.0 {
                for (r, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                    *r -= factor * p;
                }
            }
        }
    }
    let mut x = vec![0.0; n];
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|k| a[row][k] * x[k]).sum();
        x[row] = (a[row][n] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Chebyshev interpolation error for comparison with a minimax fit (a fit can only do better).
pub fn chebyshev_interpolation_error(
    f: impl Fn(f64) -> f64 + Copy,
    a: f64,
    b: f64,
    degree: usize,
) -> Result<f64> {
    Ok(chebyshev::interpolate(f, a, b, degree)?.max_error(f, 4000))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_degree7_on_2_reproduces_method_notes() {
        let fit = odd_minimax(f64::tanh, 2.0, 7).unwrap();
        let want = [
            0.98706113691,
            -0.27681288708,
            0.058967341492,
            -0.0053521420541,
        ];
        for (got, want) in fit.poly.coeffs.iter().zip(want) {
            // The listed figures agree with ours to 10 significant digits; beyond that ours is the better fit:
            // on 2e6 points of [0, 2] (numpy) its max error is 2.5276581073e-3 against 2.5276581342e-3.
            assert!(
                (got - want).abs() <= 2e-10 * want.abs(),
                "{:?}",
                fit.poly.coeffs
            );
        }
        // Listed max error 2.53e-3 (3 digits).
        assert!(
            (fit.max_error - 2.53e-3).abs() < 0.005e-3,
            "{}",
            fit.max_error
        );
        // Independent check against std tanh on a fresh dense grid: the same error, about 8.6 bits.
        let err = grid::max_abs_error(
            &grid::dense_grid(-2.0, 2.0, 50_000),
            |x| fit.poly.eval(x),
            f64::tanh,
        );
        assert!(
            err <= fit.max_error * (1.0 + 1e-6),
            "grid {err} vs fit {}",
            fit.max_error
        );
        assert!(grid::bits(err) > 8.6);
        // Power form and Chebyshev form are the same polynomial (degree 7: no cancellation to speak of).
        for x in [-2.0, -0.7, 0.3, 1.9] {
            assert!((fit.poly.eval(x) - fit.series.eval(x)).abs() < 1e-14);
        }
    }

    #[test]
    fn minimax_beats_the_chebyshev_figures() {
        // method-notes §4: Chebyshev interpolation 3.69e-3; that figure is the interpolant at the 9 nodes of
        // degree 8 (odd f: its even coefficients vanish, so it is again odd of degree 7). Degree 7 at 8 nodes
        // gives 3.95e-3. Minimax must be lower than both.
        let interp = chebyshev_interpolation_error(f64::tanh, -2.0, 2.0, 8).unwrap();
        assert!((interp - 3.69e-3).abs() < 0.01e-3, "{interp}");
        let fit = odd_minimax(f64::tanh, 2.0, 7).unwrap();
        assert!(fit.max_error < interp);
    }

    #[test]
    fn wide_tanh_reaches_a_tight_target_with_a_unit_plan() {
        // The small navigation model's first Tanh sees |x| up to 27 (34 with the margin). At 5e-5 the
        // lowest degree is above 127; the plan on x / 34 (the Gemm divided upstream) takes
        // ceil(log2(degree + 1)) levels and matches f64 tanh to the fit's error plus 1e-9 of rounding.
        let fit = odd_minimax_for_error(f64::tanh, 34.0, 5e-5, 255).unwrap();
        assert!(
            fit.degree > 127 && fit.degree <= 255,
            "degree {}",
            fit.degree
        );
        assert!(
            odd_minimax(f64::tanh, 34.0, fit.degree - 2)
                .unwrap()
                .max_error
                > 5e-5
        );
        let plan = fit.plan_unit().unwrap();
        assert_eq!(plan.depth, 8);
        for x in grid::dense_grid(-34.0, 34.0, 2_000) {
            let got = plan.execute(x / 34.0).unwrap();
            assert!(
                (got - x.tanh()).abs() <= fit.max_error + 1e-9,
                "x {x}: {got}"
            );
        }
    }

    #[test]
    fn error_falls_with_degree_and_target_picks_degree() {
        // tanh on a wide calibrated domain [-6, 6]: degree 7 is poor, the chooser raises it.
        let mut prev = f64::INFINITY;
        for d in [7, 15, 31] {
            let fit = odd_minimax(f64::tanh, 6.0, d).unwrap();
            assert!(fit.max_error < prev, "degree {d}: {}", fit.max_error);
            prev = fit.max_error;
        }
        let fit = odd_minimax_for_error(f64::tanh, 6.0, 1e-3, 63).unwrap();
        assert!(fit.max_error <= 1e-3);
        let below = odd_minimax(f64::tanh, 6.0, fit.degree - 2).unwrap();
        assert!(
            below.max_error > 1e-3,
            "degree {} was enough",
            fit.degree - 2
        );
        let err = grid::max_abs_error(
            &grid::dense_grid(-6.0, 6.0, 20_000),
            |x| fit.eval(x),
            f64::tanh,
        );
        assert!(err <= 1e-3);
    }

    #[test]
    fn calibrated_fit_covers_the_margin() {
        let fit = odd_minimax_calibrated(f64::tanh, 2.0, 0.25, 7).unwrap();
        assert_eq!(fit.hi, 2.5);
        let err = grid::max_abs_error(
            &grid::dense_grid(-2.5, 2.5, 10_000),
            |x| fit.poly.eval(x),
            f64::tanh,
        );
        assert!(err <= fit.max_error * (1.0 + 1e-6));
        assert!(odd_minimax_calibrated(f64::tanh, 2.0, -0.1, 7).is_err());
    }

    #[test]
    fn sigmoid_general_minimax_equioscillates() {
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
        let fit = minimax(sigmoid, -8.0, 8.0, 8).unwrap();
        let interp = chebyshev_interpolation_error(sigmoid, -8.0, 8.0, 8).unwrap();
        assert!(fit.max_error < interp, "{} vs {interp}", fit.max_error);
        let err = grid::max_abs_error(
            &grid::dense_grid(-8.0, 8.0, 20_000),
            |x| fit.eval(x),
            sigmoid,
        );
        // The dense grid sees the same maximum as the fit's own measurement (the levelled error + 1e-10).
        assert!(
            (err - fit.max_error).abs() <= 1e-6 * fit.max_error,
            "{err} vs {}",
            fit.max_error
        );
        assert!(fit.max_error - fit.levelled_error <= 1e-9 * fit.max_error);
    }

    #[test]
    fn plan_basis_follows_term_size() {
        let narrow = odd_minimax(f64::tanh, 2.0, 7).unwrap();
        assert!(narrow.plan_uses_power_basis());
        let p = narrow.plan().unwrap();
        assert_eq!((p.depth, p.ct_mults), (3, 5));
        // Degree 31 on [-6, 6]: power-basis terms reach ~1e3 or more times tanh's size: Chebyshev.
        let wide = odd_minimax(f64::tanh, 6.0, 31).unwrap();
        assert!(
            !wide.plan_uses_power_basis(),
            "{}",
            wide.power_term_magnitude()
        );
        let p = wide.plan().unwrap();
        assert_eq!(p.depth, 1 + 5);
        for x in [-6.0, -2.5, 0.1, 3.3, 6.0] {
            // Plan vs Clenshaw: 1e-12 absolute (bounded Chebyshev terms).
            assert!((p.execute(x).unwrap() - wide.eval(x)).abs() < 1e-12);
        }
        let unit = narrow.unit_poly();
        assert!((unit.eval(0.35) - narrow.poly.eval(0.7)).abs() < 1e-15);
        let sig = minimax(|x: f64| 1.0 / (1.0 + (-x).exp()), -8.0, 8.0, 8).unwrap();
        let p = sig.plan().unwrap();
        assert_eq!(p.depth, 1 + 4);
        assert!((p.execute(1.5).unwrap() - sig.eval(1.5)).abs() < 1e-12);
    }

    #[test]
    fn even_degree_odd_fit_is_refused() {
        assert!(matches!(
            odd_minimax(f64::tanh, 2.0, 8),
            Err(ApproxError::InvalidDegree { .. })
        ));
        assert!(odd_minimax(f64::tanh, -1.0, 7).is_err());
    }
}
