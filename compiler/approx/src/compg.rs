//! CompG sign approximation (Cheon, Kim, Kim, "Efficient Homomorphic Comparison Methods with Optimal
//! Complexity", eprint 2019/1234, Asiacrypt 2020).
//!
//! `sign(u) ~ f_n^(df)(g_n^(dg)(u))` for `eps <= |u| <= 1`: `g_n` pushes small inputs away from zero
//! quickly (`g_n'(0)` is 2 to 5.7), `f_n` then squeezes them onto +-1 (`f_n'(+-1) = 0`, which also damps
//! CKKS noise near +-1). Both are odd and map `[0, 1]` into `[0, 1]`, so the approximation keeps the sign
//! and stays within `[-1, 1]` everywhere on `[-1, 1]`, including the gap `|u| < eps`.

use serde::{Deserialize, Serialize};

use crate::error::{ApproxError, Result};
use crate::grid;
use crate::plan::EvalPlan;
use crate::poly::OddPoly;

/// `g_n` from the paper: coefficients of x, x^3, ... in units of 1/1024 (method-notes §2).
const G_COEFFS_1024: [&[f64]; 4] = [
    &[2126.0, -1359.0],
    &[3334.0, -6108.0, 3796.0],
    &[4589.0, -16577.0, 25614.0, -12860.0],
    &[5850.0, -34974.0, 97015.0, -113492.0, 46623.0],
];

/// The largest `n` with published `g_n`.
pub const MAX_N: u32 = 4;

fn check_n(n: u32) -> Result<usize> {
    if (1..=MAX_N).contains(&n) {
        Ok(n as usize)
    } else {
        Err(ApproxError::InvalidParameter {
            what: "compg",
            name: "n",
            value: f64::from(n),
            reason: "CompG is defined here for n = 1..=4 (the published g_n)",
        })
    }
}

/// `f_n(x) = sum_{i=0..n} 4^-i C(2i, i) x (1 - x^2)^i`, expanded from its closed form.
pub fn f_poly(n: u32) -> Result<OddPoly> {
    let n = check_n(n)?;
    let mut coeffs = vec![0.0; n + 1];
    for i in 0..=n {
        // 4^-i C(2i, i) x (1 - x^2)^i = w * sum_k C(i, k) (-1)^k x^(2k+1)
        let w = binomial(2 * i, i) / 4f64.powi(i as i32);
        for (k, c) in coeffs.iter_mut().enumerate().take(i + 1) {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            *c += w * sign * binomial(i, k);
        }
    }
    Ok(OddPoly::new(coeffs))
}

/// The published `g_n`.
pub fn g_poly(n: u32) -> Result<OddPoly> {
    let n = check_n(n)?;
    Ok(OddPoly::new(
        G_COEFFS_1024[n - 1].iter().map(|c| c / 1024.0).collect(),
    ))
}

fn binomial(n: usize, k: usize) -> f64 {
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// Depth and ciphertext products of one application of `f_n` (or `g_n`: same degree, same plan shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompositionCost {
    pub depth: u32,
    pub ct_mults: u32,
}

/// Cost of one composition step for `n`, read off the evaluation plan of `f_n`.
pub fn composition_cost(n: u32) -> Result<CompositionCost> {
    let plan = EvalPlan::odd_poly(&f_poly(n)?)?;
    Ok(CompositionCost {
        depth: plan.depth,
        ct_mults: plan.ct_mults,
    })
}

/// The composite sign approximation `f_nf^(df) o g_n^(dg)`: the paper's uses one `n` for both
/// (`nf = n`); a different `nf` gives stages of other depths (`f_1` 2 levels, `f_4` 4), which the
/// ReLU budget uses to fill the levels between refreshes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompG {
    pub n: u32,
    pub dg: u32,
    pub df: u32,
    /// The `n` of the `f` stages.
    pub nf: u32,
}

impl CompG {
    pub fn new(n: u32, dg: u32, df: u32) -> Result<Self> {
        Self::mixed(n, dg, n, df)
    }

    /// `f_nf^(df) o g_n^(dg)`.
    pub fn mixed(n: u32, dg: u32, nf: u32, df: u32) -> Result<Self> {
        check_n(n)?;
        check_n(nf)?;
        Ok(Self { n, dg, df, nf })
    }

    fn polys(&self) -> Result<(OddPoly, OddPoly)> {
        Ok((f_poly(self.nf)?, g_poly(self.n)?))
    }

    /// The approximation of `sign(u)` in f64.
    pub fn eval(&self, u: f64) -> Result<f64> {
        let (f, g) = self.polys()?;
        Ok(eval_composite(&f, &g, self.dg, self.df, u))
    }

    /// Levels and ciphertext products of the whole composition.
    pub fn cost(&self) -> Result<CompositionCost> {
        let (g, f) = (composition_cost(self.n)?, composition_cost(self.nf)?);
        Ok(CompositionCost {
            depth: g.depth * self.dg + f.depth * self.df,
            ct_mults: g.ct_mults * self.dg + f.ct_mults * self.df,
        })
    }

    /// The levels of each stage, in order (`dg` of `g_n`, then `df` of `f_n`): where a refresh may
    /// come between them.
    pub fn stage_depths(&self) -> Result<Vec<u32>> {
        let (g, f) = (
            composition_cost(self.n)?.depth,
            composition_cost(self.nf)?.depth,
        );
        let mut stages = vec![g; self.dg as usize];
        stages.extend(std::iter::repeat_n(f, self.df as usize));
        Ok(stages)
    }

    /// The evaluation plan: `dg` copies of the plan of `g_n`, then `df` of `f_nf`.
    pub fn plan(&self) -> Result<EvalPlan> {
        let (f, g) = self.polys()?;
        let gs = EvalPlan::repeated(&EvalPlan::odd_poly(&g)?, self.dg)?;
        let fs = EvalPlan::repeated(&EvalPlan::odd_poly(&f)?, self.df)?;
        gs.then(&fs)
    }

    /// The exact worst case of `|sign(u) - p(u)|` over `eps <= |u| <= 1`: the image of `[eps, 1]` is an
    /// interval, pushed through each `g_n` and `f_n` by their exact ranges (endpoints and critical points).
    pub fn sign_error(&self, eps: f64) -> Result<f64> {
        check_eps(eps)?;
        let (lo, hi) = self.image(eps, 1.0)?;
        Ok((1.0 - lo).abs().max((1.0 - hi).abs()))
    }

    /// The image of `[lo, hi]` (inside `[0, 1]`) under the composition, as an interval.
    pub fn image(&self, lo: f64, hi: f64) -> Result<(f64, f64)> {
        let (f, g) = self.polys()?;
        let mut r = (lo, hi);
        for _ in 0..self.dg {
            r = g.to_poly().range_on(r.0, r.1);
        }
        for _ in 0..self.df {
            r = f.to_poly().range_on(r.0, r.1);
        }
        Ok(r)
    }

    /// Comparison precision alpha in bits: `sign_error = 2^(1 - alpha)`.
    pub fn precision_bits(&self, eps: f64) -> Result<f64> {
        Ok(1.0 + grid::bits(self.sign_error(eps)?))
    }
}

pub(crate) fn eval_composite(f: &OddPoly, g: &OddPoly, dg: u32, df: u32, u: f64) -> f64 {
    let mut v = u;
    for _ in 0..dg {
        v = g.eval(v);
    }
    for _ in 0..df {
        v = f.eval(v);
    }
    v
}

fn check_eps(eps: f64) -> Result<()> {
    if eps > 0.0 && eps < 1.0 {
        Ok(())
    } else {
        Err(ApproxError::InvalidParameter {
            what: "compg",
            name: "eps",
            value: eps,
            reason: "the smallest |u| to classify must lie in (0, 1)",
        })
    }
}

/// Search limit on `dg` and `df` for [`choose`].
pub const DEFAULT_MAX_COMPOSITIONS: u32 = 32;

/// The CompG with the least depth, then the fewest ciphertext products, whose sign error on
/// `eps <= |u| <= 1` is at most `2^(1 - alpha_bits)` (so the comparison `(p + 1) / 2` is within
/// `2^-alpha_bits`). The winner is checked again by direct evaluation on a dense grid of `[eps, 1]`.
pub fn choose(alpha_bits: f64, eps: f64) -> Result<CompG> {
    choose_with_limit(alpha_bits, eps, DEFAULT_MAX_COMPOSITIONS)
}

pub fn choose_with_limit(alpha_bits: f64, eps: f64, max_compositions: u32) -> Result<CompG> {
    check_eps(eps)?;
    if !(1.0..=50.0).contains(&alpha_bits) {
        return Err(ApproxError::InvalidParameter {
            what: "compg",
            name: "alpha_bits",
            value: alpha_bits,
            reason: "the precision must be between 1 and 50 bits (f64 resolves about 52)",
        });
    }
    let target = 2f64.powf(1.0 - alpha_bits);
    let mut candidates = Vec::new();
    for n in 1..=MAX_N {
        let cost = composition_cost(n)?;
        let f = f_poly(n)?.to_poly();
        let g = g_poly(n)?.to_poly();
        let mut after_g = (eps, 1.0);
        for dg in 0..=max_compositions {
            if dg > 0 {
                after_g = g.range_on(after_g.0, after_g.1);
            }
            // f_n iterates converge to 1 monotonically, so the first df that meets the target is the least.
            let mut r = after_g;
            for df in 0..=max_compositions {
                if df > 0 {
                    r = f.range_on(r.0, r.1);
                }
                if (1.0 - r.0).abs().max((1.0 - r.1).abs()) <= target {
                    let k = dg + df;
                    candidates.push((
                        cost.depth * k,
                        cost.ct_mults * k,
                        CompG { n, dg, df, nf: n },
                    ));
                    break;
                }
            }
        }
    }
    candidates.sort_by_key(|&(d, m, c)| (d, m, c.n, c.dg));
    let points: Vec<f64> = grid::dense_grid(eps, 1.0, 4096)
        .into_iter()
        .chain(grid::geometric_grid(eps, 1.0, 4096))
        .collect();
    for (_, _, c) in candidates {
        let (f, g) = c.polys()?;
        let err = grid::max_abs_error(&points, |u| eval_composite(&f, &g, c.dg, c.df, u), |_| 1.0);
        if err <= target {
            return Ok(c);
        }
    }
    Err(ApproxError::CompgUnreachable {
        alpha_bits,
        eps,
        max_compositions,
    })
}

/// Largest `dg` and `df` the ReLU chooser ([`choose_for_relu`]) tries: 8 + 8 compositions of `f_3` are
/// 48 levels, far beyond any error target the compiler sets.
pub const RELU_MAX_COMPOSITIONS: u32 = 8;

/// The points of `(0, 1]` where ReLU residuals are measured: 8,000 geometric points from 1e-9 (below it
/// `u |1 - p(u)| <= u` is under any target) and 16,000 uniform and Chebyshev-spaced points of `[0, 1]`.
fn residual_grid() -> Vec<f64> {
    let mut pts = grid::geometric_grid(1e-9, 1.0, 8_000);
    pts.extend(grid::dense_grid(0.0, 1.0, 8_000));
    pts
}

/// `max_i u_i |1 - p_i|`.
fn residual_of(u: &[f64], p: &[f64]) -> f64 {
    u.iter()
        .zip(p)
        .map(|(u, p)| u * (1.0 - p).abs())
        .fold(0.0, f64::max)
}

impl CompG {
    /// `max u |1 - p(u)|` over `u in (0, 1]` on the residual grid. The ReLU `M u (p(u) + 1) / 2` built on
    /// this sign errs by `M |u| |1 - p(u)| / 2` on `|y| <= M` (p is odd), so its worst case is `M / 2`
    /// times this: unlike [`CompgRelu::error_bound`](crate::CompgRelu::error_bound) it needs no `eps`
    /// and is tight in the gap near 0, where most activations sit (a measurement, not a proof).
    pub fn relu_residual(&self) -> Result<f64> {
        let (f, g) = self.polys()?;
        let u = residual_grid();
        let p: Vec<f64> = u
            .iter()
            .map(|&x| eval_composite(&f, &g, self.dg, self.df, x))
            .collect();
        Ok(residual_of(&u, &p))
    }
}

/// One ReLU candidate: the composition, its depth and products, its ReLU residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReluCandidate {
    pub sign: CompG,
    pub depth: u32,
    pub ct_mults: u32,
    /// `max u |1 - p(u)|` ([`CompG::relu_residual`]).
    pub residual: f64,
}

/// The residual of every `(n, dg, df)` with `dg, df <= RELU_MAX_COMPOSITIONS`, computed once per
/// process (the table does not depend on the bound or the target).
fn relu_candidates() -> &'static [ReluCandidate] {
    static TABLE: std::sync::OnceLock<Vec<ReluCandidate>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let u = residual_grid();
        let mut out = Vec::new();
        for n in 1..=MAX_N {
            let (Ok(g), Ok(g_cost)) = (g_poly(n), composition_cost(n)) else {
                continue;
            };
            let mut after_g = u.clone();
            for dg in 0..=RELU_MAX_COMPOSITIONS {
                if dg > 0 {
                    after_g.iter_mut().for_each(|v| *v = g.eval(*v));
                }
                for nf in 1..=MAX_N {
                    let (Ok(f), Ok(f_cost)) = (f_poly(nf), composition_cost(nf)) else {
                        continue;
                    };
                    // Without g stages the f stages alone are the uniform composition of nf.
                    if dg == 0 && nf != n {
                        continue;
                    }
                    let mut p = after_g.clone();
                    for df in 0..=RELU_MAX_COMPOSITIONS {
                        if df > 0 {
                            p.iter_mut().for_each(|v| *v = f.eval(*v));
                        }
                        out.push(ReluCandidate {
                            sign: CompG { n, dg, df, nf },
                            depth: g_cost.depth * dg + f_cost.depth * df,
                            ct_mults: g_cost.ct_mults * dg + f_cost.ct_mults * df,
                            residual: residual_of(&u, &p),
                        });
                    }
                }
            }
        }
        out
    })
}

/// The ReLU trade-off curve: for each depth, the candidate with the smallest residual, kept only if it
/// beats every shallower one; ordered by depth (so by falling residual). What an error budget chooses
/// from when it trades levels for accuracy between activations.
pub fn relu_ladder() -> Vec<ReluCandidate> {
    let mut all: Vec<ReluCandidate> = relu_candidates().to_vec();
    all.sort_by(|a, b| {
        (a.depth, a.ct_mults)
            .cmp(&(b.depth, b.ct_mults))
            .then(a.residual.total_cmp(&b.residual))
    });
    let mut ladder: Vec<ReluCandidate> = Vec::new();
    for c in all {
        let beats = ladder.last().is_none_or(|l| c.residual < l.residual);
        if !beats {
            continue;
        }
        match ladder.last_mut() {
            Some(l) if l.depth == c.depth => *l = c,
            _ => ladder.push(c),
        }
    }
    ladder
}

/// The CompG with the least depth, then the fewest ciphertext products, whose ReLU residual
/// `max u |1 - p(u)|` ([`CompG::relu_residual`]) is at most `max_residual`: the cheapest ReLU within
/// `M max_residual / 2` of the exact one on `|y| <= M`.
pub fn choose_for_relu(max_residual: f64) -> Result<CompG> {
    if !(max_residual.is_finite() && max_residual > 0.0) {
        return Err(ApproxError::InvalidParameter {
            what: "compg relu",
            name: "max_residual",
            value: max_residual,
            reason: "the residual target must be positive and finite",
        });
    }
    let table = relu_candidates();
    table
        .iter()
        .filter(|c| c.residual <= max_residual)
        .min_by_key(|c| (c.depth, c.ct_mults, c.sign.n, c.sign.nf, c.sign.dg))
        .map(|c| c.sign)
        .ok_or(ApproxError::ReluResidualUnreachable {
            max_residual,
            best: table
                .iter()
                .map(|c| c.residual)
                .fold(f64::INFINITY, f64::min),
            max_compositions: RELU_MAX_COMPOSITIONS,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f_n listed in method-notes §2, as (numerators of x, x^3, ...) / denominator.
    const F_LISTED: [(&[f64], f64); 4] = [
        (&[3.0, -1.0], 2.0),
        (&[15.0, -10.0, 3.0], 8.0),
        (&[35.0, -35.0, 21.0, -5.0], 16.0),
        (&[315.0, -420.0, 378.0, -180.0, 35.0], 128.0),
    ];

    #[test]
    fn closed_form_f_matches_the_listed_coefficients() {
        for n in 1..=4u32 {
            let (num, den) = F_LISTED[n as usize - 1];
            let f = f_poly(n).unwrap();
            assert_eq!(f.coeffs.len(), num.len());
            for (got, want) in f.coeffs.iter().zip(num) {
                // The binomial sums are exact dyadic rationals: equality up to one rounding.
                assert!((got - want / den).abs() < 1e-14, "n={n}: {:?}", f.coeffs);
            }
            // f_n(1) = 1 and f_n'(1) = 0 (flat at the target), by construction.
            assert!((f.eval(1.0) - 1.0).abs() < 1e-14);
            assert!(f.to_poly().derivative().eval(1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn f_and_g_map_unit_interval_into_itself() {
        // Needed for the ReLU bound in the gap |u| < eps: p(u) in [0, 1] for u in [0, 1].
        for n in 1..=4u32 {
            for p in [f_poly(n).unwrap(), g_poly(n).unwrap()] {
                let (lo, hi) = p.to_poly().range_on(0.0, 1.0);
                assert!(lo >= 0.0 && hi <= 1.0, "n={n}: range [{lo}, {hi}]");
            }
        }
    }

    #[test]
    fn composition_costs_match_method_notes() {
        // method-notes §2 lists (2,2), (3,3), (3,5), (4,7). For n = 4 the planner finds 5 products at the
        // same depth 4: with baby steps x and x^3 (y = x^2, x^3 = x y), z = y^2,
        // p = (c1 x + c3 x^3) + z ((c5 x + c7 x^3) + z (c9 x)): products y, x^3, z, z (c9 x), z (...).
        let want = [(2, 2), (3, 3), (3, 5), (4, 5)];
        for n in 1..=4u32 {
            let c = composition_cost(n).unwrap();
            assert_eq!((c.depth, c.ct_mults), want[n as usize - 1], "n={n}");
            let g = EvalPlan::odd_poly(&g_poly(n).unwrap()).unwrap();
            assert_eq!((g.depth, g.ct_mults), (c.depth, c.ct_mults));
        }
    }

    #[test]
    fn chooser_reproduces_method_notes_table() {
        // method-notes §2: (alpha, eps) -> n=3, (dg, df), total depth.
        let table = [
            (8.0, -6, 2, 3, 15),
            (10.0, -8, 3, 3, 18),
            (12.0, -10, 4, 3, 21),
            (16.0, -12, 5, 3, 24),
        ];
        for (alpha, log_eps, dg, df, depth) in table {
            let eps = 2f64.powi(log_eps);
            let c = choose(alpha, eps).unwrap();
            assert_eq!(c.cost().unwrap().depth, depth, "alpha {alpha}: {c:?}");
            assert_eq!((c.n, c.dg, c.df), (3, dg, df), "alpha {alpha}");
        }
    }

    #[test]
    fn chosen_sign_meets_precision_on_a_very_dense_grid() {
        // Independent check of the interval bound: 200k points, uniform and geometric, on [eps, 1] and the
        // mirror [-1, -eps], against f64 signum. Tolerance: exactly the target 2^(1 - alpha).
        let (alpha, eps) = (10.0, 2f64.powi(-8));
        let c = choose(alpha, eps).unwrap();
        let target = 2f64.powf(1.0 - alpha);
        let pts: Vec<f64> = grid::dense_grid(eps, 1.0, 100_000)
            .into_iter()
            .chain(grid::geometric_grid(eps, 1.0, 100_000))
            .flat_map(|u| [u, -u])
            .collect();
        let err = grid::max_abs_error(&pts, |u| c.eval(u).unwrap(), f64::signum);
        assert!(err <= target, "err {err:e} > {target:e}");
        let bound = c.sign_error(eps).unwrap();
        // The grid can only see less than the exact worst case (up to rounding in the range computation).
        assert!(
            err <= bound * (1.0 + 1e-9),
            "grid {err:e} above interval bound {bound:e}"
        );
        assert!(c.precision_bits(eps).unwrap() >= alpha);
    }

    #[test]
    fn plan_executes_the_composition() {
        let c = CompG::new(3, 2, 3).unwrap();
        let plan = c.plan().unwrap();
        let cost = c.cost().unwrap();
        assert_eq!((plan.depth, plan.ct_mults), (cost.depth, cost.ct_mults));
        for u in [-1.0, -0.3, -2f64.powi(-6), 0.0, 0.01, 0.5, 1.0] {
            // Same operations in a different association order: agreement to 1e-12 absolute.
            assert!((plan.execute(u).unwrap() - c.eval(u).unwrap()).abs() < 1e-12);
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(128))]

        // The property the ReLU bound rests on: p keeps the sign of u and |p| <= 1 on [-1, 1], for every
        // n and small composition counts. |p| may exceed 1 by f64 rounding of Horner near 1: 1e-15 slack.
        #[test]
        fn sign_is_kept_and_bounded(n in 1u32..=4, dg in 0u32..4, df in 0u32..4, u in -1.0f64..1.0) {
            let p = CompG::new(n, dg, df).unwrap().eval(u).unwrap();
            proptest::prop_assert!(p.abs() <= 1.0 + 1e-15, "p({u}) = {p}");
            proptest::prop_assert!(p * u >= 0.0, "p({u}) = {p}");
        }
    }

    #[test]
    fn relu_chooser_meets_its_residual_on_an_independent_grid() {
        // The chooser measures on its own grid; check the winner on 200k other points (uniform and
        // geometric), against exact f64 ReLU of u. Tolerance: 1% above the target (the two grids sample
        // the same smooth peak of u |1 - p(u)|).
        for target in [1e-2, 1e-3, 1.4e-4, 3e-5] {
            let c = choose_for_relu(target).unwrap();
            let pts: Vec<f64> = grid::dense_grid(0.0, 1.0, 100_000)
                .into_iter()
                .chain(grid::geometric_grid(1e-9, 1.0, 100_000))
                .collect();
            let worst = pts
                .iter()
                .map(|&u| u * (1.0 - c.eval(u).unwrap()).abs())
                .fold(0.0, f64::max);
            assert!(worst <= target * 1.01, "{c:?}: {worst:e} > {target:e}");
            assert!((c.relu_residual().unwrap() - worst).abs() <= 0.01 * worst);
        }
        // The least depth: no composition one level shallower or cheaper meets the target, e.g. at
        // 1.4e-4 the depth-18 (3, 4, 2) beats the (3, 3, 3) that --precision 10 picks (residual 2.9e-4).
        let c = choose_for_relu(1.5e-4).unwrap();
        assert_eq!((c.n, c.dg, c.df), (3, 4, 2));
        assert_eq!(c.cost().unwrap().depth, 18);
        assert!(CompG::new(3, 3, 3).unwrap().relu_residual().unwrap() > 2.5e-4);
    }

    #[test]
    fn relu_ladder_trades_depth_for_residual() {
        let ladder = relu_ladder();
        assert!(ladder.len() >= 8, "{ladder:?}");
        for w in ladder.windows(2) {
            assert!(
                w[0].depth < w[1].depth && w[0].residual > w[1].residual,
                "{w:?}"
            );
        }
        // Each rung is what the chooser returns for its own residual (same depth).
        for c in &ladder {
            let chosen = choose_for_relu(c.residual).unwrap();
            assert_eq!(chosen.cost().unwrap().depth, c.depth);
        }
    }

    #[test]
    fn mixed_composition_applies_g_of_n_then_f_of_nf() {
        let c = CompG::mixed(3, 2, 4, 1).unwrap();
        assert_eq!(c.stage_depths().unwrap(), vec![3, 3, 4]);
        assert_eq!(c.cost().unwrap().depth, 10);
        let (f4, g3) = (f_poly(4).unwrap(), g_poly(3).unwrap());
        let plan = c.plan().unwrap();
        assert_eq!(plan.depth, 10);
        for u in [-0.9, -0.3, -0.01, 0.02, 0.4, 1.0] {
            let want = f4.eval(g3.eval(g3.eval(u)));
            // Same polynomials, other evaluation order: f64 rounding only.
            assert!((c.eval(u).unwrap() - want).abs() < 1e-12);
            assert!((plan.execute(u).unwrap() - want).abs() < 1e-9);
        }
        // The ladder holds mixed rungs (depths that are no multiple of 3) beating the shallower ones.
        let ladder = relu_ladder();
        assert!(ladder.iter().any(|r| r.sign.nf != r.sign.n));
        assert!(ladder.windows(2).all(|w| w[1].residual < w[0].residual));
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert!(CompG::new(5, 1, 1).is_err());
        assert!(choose(8.0, 0.0).is_err());
        assert!(choose(0.5, 0.1).is_err());
        assert!(matches!(
            choose_with_limit(40.0, 1e-9, 2),
            Err(ApproxError::CompgUnreachable { .. })
        ));
        assert!(choose_for_relu(0.0).is_err());
        assert!(matches!(
            choose_for_relu(1e-300),
            Err(ApproxError::ReluResidualUnreachable { .. })
        ));
    }
}
