//! ReLU from a sign approximation: `ReLU(y) = M u (p(u) + 1) / 2` with `u = y / M`, where `M` is the largest
//! `|y|` seen in calibration and `p ~ sign` on `eps <= |u| <= 1`.
//!
//! Error bound, for `|y| <= M`: write `ReLU(y) = M u (sign(u) + 1) / 2`, so the error is
//! `M |u| |p(u) - sign(u)| / 2`.
//! - where `|u| >= eps`, `|p - sign| <= delta` (the sign error), so the error is at most `M delta / 2`;
//! - where `|u| < eps`, `|p - sign| <= gap` (for CompG `gap = 1`: `p` keeps the sign of `u` and `|p| <= 1`),
//!   so the error is below `M eps gap / 2`.
//!
//! Hence `|ReLU(y) - R(y)| <= M max(eps gap / 2, delta / 2)`, which for CompG at `alpha` bits
//! (`delta <= 2^(1 - alpha)`) is `M max(eps / 2, 2^-alpha)`. Beyond `|y| > M` the polynomial diverges:
//! the calibrated bound must hold, with a margin.

use serde::{Deserialize, Serialize};

use crate::compg::{self, CompG};
use crate::error::{ApproxError, Result};
use crate::grid;
use crate::plan::{EvalPlan, PlanBuilder, ValueId};

/// ReLU built on CompG.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CompgRelu {
    pub sign: CompG,
    /// The input bound `M` (largest `|y|` from calibration, with any margin already applied).
    pub bound: f64,
    /// The smallest `|u| = |y| / M` that the sign approximation classifies to its precision.
    pub eps: f64,
}

impl CompgRelu {
    /// Choose CompG for `alpha_bits` and `eps` ([`compg::choose`]) and build the ReLU for inputs `|y| <= bound`.
    pub fn new(bound: f64, alpha_bits: f64, eps: f64) -> Result<Self> {
        check_bound(bound)?;
        Ok(Self {
            sign: compg::choose(alpha_bits, eps)?,
            bound,
            eps,
        })
    }

    /// The cheapest CompG ReLU whose bound `M max(eps / 2, 2^-alpha)` is at most `target` for `|y| <= bound`:
    /// `eps = 2 target / M` and `2^-alpha = target / M`.
    pub fn for_target_error(bound: f64, target: f64) -> Result<Self> {
        let (alpha, eps) = sign_target_for_relu(bound, target)?;
        Self::new(bound, alpha, eps)
    }

    /// The cheapest CompG ReLU whose measured worst case on `|y| <= bound` is at most `target`: the sign
    /// is chosen by its residual `max u |1 - p(u)| <= 2 target / M` ([`compg::choose_for_relu`]), which is
    /// tight where [`Self::for_target_error`]'s `eps` bound is loose (about 13x at 10 bits), so the same
    /// target costs fewer levels. `eps` is set as in `for_target_error`, for [`Self::error_bound`].
    pub fn for_max_error(bound: f64, target: f64) -> Result<Self> {
        let (_, eps) = sign_target_for_relu(bound, target)?;
        Ok(Self {
            sign: compg::choose_for_relu(2.0 * target / bound)?,
            bound,
            eps,
        })
    }

    /// `M / 2` times the sign's ReLU residual ([`compg::CompG::relu_residual`]): the worst case on
    /// `|y| <= M` measured on the residual grid.
    pub fn residual_error(&self) -> Result<f64> {
        Ok(self.bound * self.sign.relu_residual()? / 2.0)
    }

    /// A ReLU on a given CompG.
    pub fn with_sign(sign: CompG, bound: f64, eps: f64) -> Result<Self> {
        check_bound(bound)?;
        sign.sign_error(eps)?;
        Ok(Self { sign, bound, eps })
    }

    pub fn eval(&self, y: f64) -> Result<f64> {
        let u = y / self.bound;
        Ok(self.bound * u * (self.sign.eval(u)? + 1.0) / 2.0)
    }

    /// [`Self::eval`] on many inputs (the polynomials are built once).
    pub fn eval_slice(&self, ys: &[f64]) -> Result<Vec<f64>> {
        let (f, g) = (compg::f_poly(self.sign.nf)?, compg::g_poly(self.sign.n)?);
        Ok(ys
            .iter()
            .map(|&y| {
                let u = y / self.bound;
                let p = compg::eval_composite(&f, &g, self.sign.dg, self.sign.df, u);
                self.bound * u * (p + 1.0) / 2.0
            })
            .collect())
    }

    /// `M max(eps / 2, delta / 2)` with `delta` the exact CompG sign error on `[eps, 1]`; at most
    /// `M max(eps / 2, 2^-alpha)` for the `alpha` the CompG was chosen for.
    pub fn error_bound(&self) -> Result<f64> {
        let delta = self.sign.sign_error(self.eps)?;
        Ok(self.bound * (self.eps / 2.0).max(delta / 2.0))
    }

    /// The worst-case error on `|y| <= M` measured on a dense grid (geometric near 0, uniform elsewhere):
    /// `M max_u u |1 - p(u)| / 2` over `u in (0, 1]` (the negative side mirrors it, `p` being odd). Much tighter
    /// than [`Self::error_bound`] in the gap, where `p` already approaches 1; a prediction for the compiler's
    /// error report, not a proof.
    pub fn predicted_error(&self) -> Result<f64> {
        let (f, g) = (compg::f_poly(self.sign.nf)?, compg::g_poly(self.sign.n)?);
        let sign = |u: f64| compg::eval_composite(&f, &g, self.sign.dg, self.sign.df, u);
        Ok(predicted_relu_error(sign, self.bound, self.eps))
    }

    /// The plan on the scaled input `u = y / M` (fold `1 / M` into the preceding linear layer): the sign's
    /// stages, the last one fused with the product by `(M/2) u` ([`compg_relu_plan`]), so with two or more
    /// stages the ReLU takes exactly the sign's depth.
    pub fn plan(&self) -> Result<EvalPlan> {
        compg_relu_plan(&self.sign, self.bound, false)
    }

    /// The plan on the raw input `y`: one more level for the product by `1 / M`.
    pub fn plan_raw(&self) -> Result<EvalPlan> {
        compg_relu_plan(&self.sign, self.bound, true)
    }

    /// The fused plan ([`Self::plan`] or [`Self::plan_raw`]) and its unfused twin (the last stage,
    /// then the product by `(M/2) u` at one more level), sharing their first steps: the better one
    /// depends on levels only the bootstrap placement knows (the fused stage is held to the level of
    /// `u`, the unfused product only its last level). `None` for a sign of one stage (the fused plan
    /// is never deeper then).
    pub fn plan_pair(&self, raw: bool) -> Result<Option<ReluPlanPair>> {
        compg_relu_plan_pair(&self.sign, self.bound, raw)
    }
}

/// The sign target `(alpha_bits, eps)` that makes the ReLU bound `M max(eps / 2, 2^-alpha)` equal `target`:
/// `eps = 2 target / M`, `2^-alpha = target / M`.
pub(crate) fn sign_target_for_relu(bound: f64, target: f64) -> Result<(f64, f64)> {
    check_bound(bound)?;
    if !(target.is_finite() && target > 0.0 && target < bound) {
        return Err(ApproxError::InvalidParameter {
            what: "relu",
            name: "target",
            value: target,
            reason: "the target absolute error must be positive and below the input bound M",
        });
    }
    Ok((
        (bound / target).log2().max(1.0),
        (2.0 * target / bound).min(0.5),
    ))
}

/// `M max_u u |1 - p(u)| / 2` over `u in (0, 1]`, on 20,000 geometric points from `eps / 1000` and 40,000
/// uniform and Chebyshev-spaced points of `[0, 1]` (`p` odd, so the negative side mirrors it).
pub(crate) fn predicted_relu_error(sign: impl Fn(f64) -> f64, bound: f64, eps: f64) -> f64 {
    let worst = grid::geometric_grid(eps * 1e-3, 1.0, 20_000)
        .into_iter()
        .chain(grid::dense_grid(0.0, 1.0, 20_000))
        .map(|u| u * (1.0 - sign(u)).abs())
        .fold(0.0, f64::max);
    bound * worst / 2.0
}

/// `M u (p(u) + 1) / 2` around a plan of `p`; `raw` inputs are `y` and get `u = y / M` first.
pub(crate) fn relu_plan(sign: &EvalPlan, bound: f64, raw: bool) -> Result<EvalPlan> {
    let mut b = PlanBuilder::new();
    let u = if raw {
        b.mul_const(PlanBuilder::INPUT, 1.0 / bound)
    } else {
        PlanBuilder::INPUT
    };
    let p = b.append(sign, u);
    let p1 = b.add_const(p, 1.0);
    let half_y = b.mul_const(u, bound / 2.0);
    let out = b.mul(half_y, p1);
    b.finish(out)
}

/// `M u (p(u) + 1) / 2` for a CompG sign `p = q o r`, `q` its last stage (an odd polynomial
/// `sum_i c_i x^(2i+1)`) and `r` the stages before it, with the final product fused into `q`:
/// `(M/2) u + sum_i ((c_i M/2) u * x) * y^i`, `x = r(u)`, `y = x^2`. The factors `(c_i M/2) u` are
/// products by constants of `u`, which is shallower than `x` (it is the sign's input), so each leaf
/// `(c_i M/2) u * x` costs one level above `x`, like `c_i x` in the plain odd plan, and the sum, split
/// at powers of `y` ([`fused_odd_sum`]), has `q`'s depth. The ReLU thus saves the level the separate
/// product `((M/2) u) * (p + 1)` took, for a few more ciphertext products (3 for `f_3`).
/// When `r` is empty (`x = u`) on a prescaled input nothing is shallower than `x` and the depth is the
/// unfused one; on a raw input `y` the factors `(c_i / 2) y` skip `u`'s level, so the level is saved.
pub(crate) fn compg_relu_plan(sign: &CompG, bound: f64, raw: bool) -> Result<EvalPlan> {
    match compg_relu_plan_pair(sign, bound, raw)? {
        Some(pair) => Ok(pair.fused),
        None => compg_relu_fused(sign, bound, raw).map(|(plan, _, _)| plan),
    }
}

/// A fused ReLU plan and its unfused twin ([`CompgRelu::plan_pair`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ReluPlanPair {
    pub fused: EvalPlan,
    pub unfused: EvalPlan,
    /// The steps both plans begin with (the input scaling and every stage but the last), identical in
    /// both, so their values are shared.
    pub shared_steps: usize,
    /// The last stage's input (a shared value).
    pub last_stage_input: ValueId,
    /// Levels the last stage takes in either plan (the unfused one then takes one more).
    pub last_stage_depth: u32,
}

fn compg_relu_plan_pair(sign: &CompG, bound: f64, raw: bool) -> Result<Option<ReluPlanPair>> {
    if sign.dg + sign.df < 2 {
        return Ok(None);
    }
    let (fused, shared_steps, x) = compg_relu_fused(sign, bound, raw)?;
    let (prefix, last) = split_last_stage(sign)?;
    let last_plan = EvalPlan::odd_poly(&last)?;
    let mut b = PlanBuilder::new();
    let u = if raw {
        b.mul_const(PlanBuilder::INPUT, 1.0 / bound)
    } else {
        PlanBuilder::INPUT
    };
    let x2 = b.append(&prefix.plan()?, u);
    b.checkpoint(x2, last_plan.depth);
    let p = b.append(&last_plan, x2);
    let p1 = b.add_const(p, 1.0);
    let half_y = b.mul_const(u, bound / 2.0);
    let out = b.mul(half_y, p1);
    let unfused = b.finish(out)?;
    if x2 != x || unfused.steps.get(..shared_steps) != fused.steps.get(..shared_steps) {
        return Err(ApproxError::InvalidParameter {
            what: "relu",
            name: "shared steps",
            value: shared_steps as f64,
            reason: "the fused and unfused plans do not begin alike (a bug in their builders)",
        });
    }
    Ok(Some(ReluPlanPair {
        fused,
        unfused,
        shared_steps,
        last_stage_input: x,
        last_stage_depth: last_plan.depth,
    }))
}

/// The sign's stages but the last, and the last one's polynomial.
fn split_last_stage(sign: &CompG) -> Result<(CompG, crate::poly::OddPoly)> {
    match (sign.dg, sign.df) {
        (_, 1..) => Ok((
            CompG {
                df: sign.df - 1,
                ..*sign
            },
            compg::f_poly(sign.nf)?,
        )),
        (1.., 0) => Ok((
            CompG {
                dg: sign.dg - 1,
                ..*sign
            },
            compg::g_poly(sign.n)?,
        )),
        (0, 0) => Err(ApproxError::InvalidParameter {
            what: "relu",
            name: "stages",
            value: 0.0,
            reason: "a sign of no stages has no last stage to fuse the product into",
        }),
    }
}

/// The fused plan, the number of steps before its last stage, and the last stage's input.
fn compg_relu_fused(sign: &CompG, bound: f64, raw: bool) -> Result<(EvalPlan, usize, ValueId)> {
    check_bound(bound)?;
    if sign.dg + sign.df == 0 {
        let plan = relu_plan(&sign.plan()?, bound, raw)?;
        return Ok((plan, 0, PlanBuilder::INPUT));
    }
    let (prefix, last) = split_last_stage(sign)?;
    // The input is u (prescaled) or y = M u (raw); `k` turns a factor of u into one of the input.
    let k = if raw { 1.0 / bound } else { 1.0 };
    let mut b = PlanBuilder::new();
    let u = if raw {
        b.mul_const(PlanBuilder::INPUT, k)
    } else {
        PlanBuilder::INPUT
    };
    let x = b.append(&prefix.plan()?, u);
    b.checkpoint(x, EvalPlan::odd_poly(&last)?.depth);
    let shared = b.step_count();
    let factors: Vec<f64> = last.coeffs.iter().map(|c| c * k * bound / 2.0).collect();
    let sum = fused_odd_sum(&mut b, x, &factors)?;
    let half_y = b.mul_const(PlanBuilder::INPUT, k * bound / 2.0);
    let out = b.add(half_y, sum);
    Ok((b.finish(out)?, shared, x))
}

/// `sum_i (c_i input * x) * y^i` with `y = x^2`, split recursively at `y^(2^m)`: the leaves at depth
/// `max(1, depth x) + 1`, each split one level more, so `k + 1` terms take `ceil(log2(k + 1))` levels
/// above the leaves. Zero factors are skipped.
fn fused_odd_sum(b: &mut PlanBuilder, x: ValueId, factors: &[f64]) -> Result<ValueId> {
    let size = factors.len().next_power_of_two();
    // y^(2^m) for 2^m < size, made on first use.
    let mut powers: Vec<ValueId> = Vec::new();
    fn split(
        b: &mut PlanBuilder,
        x: ValueId,
        factors: &[f64],
        lo: usize,
        size: usize,
        powers: &mut Vec<ValueId>,
    ) -> Option<ValueId> {
        if size == 1 {
            let c = factors.get(lo).copied().filter(|c| *c != 0.0)?;
            let scaled = b.mul_const(PlanBuilder::INPUT, c);
            return Some(b.mul(scaled, x));
        }
        let half = size / 2;
        let low = split(b, x, factors, lo, half, powers);
        let Some(high) = split(b, x, factors, lo + half, half, powers) else {
            return low;
        };
        let m = half.trailing_zeros() as usize;
        while powers.len() <= m {
            let next = match powers.last() {
                Some(&p) => b.mul(p, p),
                None => b.mul(x, x),
            };
            powers.push(next);
        }
        let shifted = b.mul(high, powers[m]);
        Some(match low {
            Some(l) => b.add(l, shifted),
            None => shifted,
        })
    }
    split(b, x, factors, 0, size, &mut powers).ok_or(ApproxError::InvalidParameter {
        what: "relu",
        name: "last stage",
        value: 0.0,
        reason: "the sign's last stage has no nonzero coefficient",
    })
}

pub(crate) fn check_bound(bound: f64) -> Result<()> {
    if bound.is_finite() && bound > 0.0 {
        Ok(())
    } else {
        Err(ApproxError::InvalidParameter {
            what: "relu",
            name: "bound",
            value: bound,
            reason: "the calibrated input bound M must be positive and finite",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn relu(y: f64) -> f64 {
        y.max(0.0)
    }

    #[test]
    fn error_within_bound_on_dense_grid() {
        for (alpha, log_eps) in [(8.0, -6), (10.0, -8), (12.0, -10)] {
            let eps = 2f64.powi(log_eps);
            let r = CompgRelu::new(5.0, alpha, eps).unwrap();
            let bound = r.error_bound().unwrap();
            // The stated bound M max(eps/2, 2^-alpha) holds for the exact one.
            assert!(bound <= 5.0 * (eps / 2.0).max(2f64.powf(-alpha)));
            let pts = grid::dense_grid(-5.0, 5.0, 50_000);
            let err = grid::max_abs_error(&pts, |y| r.eval(y).unwrap(), relu);
            // Tolerance: the bound itself (f64 rounding is ~1e-15 relative, far below it).
            assert!(err <= bound, "alpha {alpha}: err {err:e} > bound {bound:e}");
            // The prediction matches an independent grid of y to 1% (both sample the same smooth maximum).
            let predicted = r.predicted_error().unwrap();
            assert!(predicted <= bound);
            assert!(
                (err - predicted).abs() <= 0.01 * predicted,
                "alpha {alpha}: {err:e} vs {predicted:e}"
            );
        }
    }

    #[test]
    fn plan_fuses_the_final_product_into_the_last_stage() {
        let r = CompgRelu::new(3.0, 10.0, 2f64.powi(-8)).unwrap();
        let sign = r.sign.cost().unwrap();
        assert!(r.sign.dg + r.sign.df >= 2);
        let plan = r.plan().unwrap();
        // The sign's depth exactly (the unfused plan took one more level); the fused f_3 (4 leaves,
        // y and y^2, 3 splits: 9 products) costs 3 more than f_3's 5 and the separate product.
        assert_eq!(r.sign.n, 3);
        assert_eq!(plan.depth, sign.depth);
        assert_eq!(plan.ct_mults, sign.ct_mults + 1 + 3);
        let raw = r.plan_raw().unwrap();
        assert_eq!(raw.depth, sign.depth + 1);
        for y in [-3.0, -1.0, -0.001, 0.0, 0.004, 0.7, 2.9] {
            let want = r.eval(y).unwrap();
            // Same polynomial, different association: 1e-12 absolute at |y| <= 3.
            assert!((raw.execute(y).unwrap() - want).abs() < 1e-12);
            assert!((plan.execute(y / 3.0).unwrap() - want).abs() < 1e-12);
        }
    }

    #[test]
    fn fused_plan_matches_the_unfused_one_for_every_shape() {
        // Every n, a last stage of g or of f, and a sign of one stage (nothing to fuse into):
        // against the unfused plan of the same sign, at 1e-11 absolute on |y| <= M = 20 (the fused
        // sum's terms reach ~3 M before cancelling; f64 rounding there is ~1e-14 relative).
        for n in 1..=compg::MAX_N {
            for (dg, df) in [(0, 1), (1, 0), (2, 0), (0, 2), (2, 1), (3, 2)] {
                let sign = CompG::new(n, dg, df).unwrap();
                let r = CompgRelu::with_sign(sign, 20.0, 0.01).unwrap();
                let unfused = relu_plan(&sign.plan().unwrap(), 20.0, false).unwrap();
                let fused = r.plan().unwrap();
                // The level is saved with two or more stages; on a raw input the factors come from
                // y itself, shallower than u = y / M, so also with one. (The 3 and 5 terms of n = 2
                // and 4 split unevenly, which may save one more.)
                let saved = u32::from(dg + df >= 2);
                assert!(
                    fused.depth + saved <= unfused.depth,
                    "n {n} dg {dg} df {df}"
                );
                assert!(r.plan_raw().unwrap().depth <= unfused.depth);
                if (n + 1).is_power_of_two() {
                    assert_eq!(fused.depth + saved, unfused.depth, "n {n} dg {dg} df {df}");
                }
                // One checkpoint per stage, the last one's input included.
                assert_eq!(fused.checkpoints.len(), (dg + df) as usize);
                // The pair: the fused plan and the unfused one, alike up to the last stage.
                if let Some(pair) = r.plan_pair(false).unwrap() {
                    assert_eq!(pair.fused, fused);
                    assert_eq!(pair.unfused.depth, unfused.depth);
                    assert_eq!(
                        pair.fused.steps[..pair.shared_steps],
                        pair.unfused.steps[..pair.shared_steps]
                    );
                    for y in [-20.0, -0.3, 0.0, 2e-3, 19.9] {
                        let want = unfused.execute(y / 20.0).unwrap();
                        assert!((pair.unfused.execute(y / 20.0).unwrap() - want).abs() < 1e-11);
                    }
                } else {
                    assert!(dg + df < 2);
                }
                for y in [-20.0, -7.5, -0.3, -1e-4, 0.0, 2e-3, 0.9, 13.0, 19.9] {
                    let want = unfused.execute(y / 20.0).unwrap();
                    assert!((fused.execute(y / 20.0).unwrap() - want).abs() < 1e-11);
                    assert!((r.plan_raw().unwrap().execute(y).unwrap() - want).abs() < 1e-11);
                }
            }
        }
    }

    #[test]
    fn target_error_is_met() {
        let r = CompgRelu::for_target_error(8.0, 0.01).unwrap();
        assert!(r.error_bound().unwrap() <= 0.01);
        let err = grid::max_abs_error(
            &grid::dense_grid(-8.0, 8.0, 50_000),
            |y| r.eval(y).unwrap(),
            relu,
        );
        assert!(err <= 0.01);
        assert!(CompgRelu::for_target_error(8.0, 9.0).is_err());
    }

    #[test]
    fn max_error_target_is_met_on_a_dense_grid() {
        // Against f64 ReLU on 100k points of [-M, M]: the measured worst case stays within the target
        // and within 1% of the residual prediction (same smooth peak, different samples).
        for (m, target) in [(27.7, 2e-3), (3.45, 1e-3), (19.2, 1e-3)] {
            let r = CompgRelu::for_max_error(m, target).unwrap();
            let err = grid::max_abs_error(
                &grid::dense_grid(-m, m, 50_000),
                |y| r.eval(y).unwrap(),
                relu,
            );
            let predicted = r.residual_error().unwrap();
            assert!(predicted <= target, "M {m}: predicted {predicted:e}");
            assert!(err <= predicted * 1.01, "M {m}: {err:e} vs {predicted:e}");
            // Never deeper than the eps-bound chooser for the same target.
            let loose = CompgRelu::for_target_error(m, target).unwrap();
            assert!(r.sign.cost().unwrap().depth <= loose.sign.cost().unwrap().depth);
        }
    }

    #[test]
    fn bad_bound_is_an_error() {
        assert!(CompgRelu::new(0.0, 8.0, 0.01).is_err());
        assert!(CompgRelu::new(f64::NAN, 8.0, 0.01).is_err());
    }
}
