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
use crate::plan::{EvalPlan, PlanBuilder};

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
        let (f, g) = (compg::f_poly(self.sign.n)?, compg::g_poly(self.sign.n)?);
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
        let (f, g) = (compg::f_poly(self.sign.n)?, compg::g_poly(self.sign.n)?);
        let sign = |u: f64| compg::eval_composite(&f, &g, self.sign.dg, self.sign.df, u);
        Ok(predicted_relu_error(sign, self.bound, self.eps))
    }

    /// The plan on the scaled input `u = y / M` (fold `1 / M` into the preceding linear layer): the sign plan,
    /// then `((M/2) u) * (p(u) + 1)`; `(M/2) u` is made at depth 1 alongside, so this adds one level and one
    /// product to the sign.
    pub fn plan(&self) -> Result<EvalPlan> {
        relu_plan(&self.sign.plan()?, self.bound, false)
    }

    /// The plan on the raw input `y`: one more level for the product by `1 / M`.
    pub fn plan_raw(&self) -> Result<EvalPlan> {
        relu_plan(&self.sign.plan()?, self.bound, true)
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
    fn plan_adds_one_level_and_one_product() {
        let r = CompgRelu::new(3.0, 10.0, 2f64.powi(-8)).unwrap();
        let sign = r.sign.cost().unwrap();
        let plan = r.plan().unwrap();
        assert_eq!(plan.depth, sign.depth + 1);
        assert_eq!(plan.ct_mults, sign.ct_mults + 1);
        let raw = r.plan_raw().unwrap();
        assert_eq!(raw.depth, sign.depth + 2);
        for y in [-3.0, -1.0, -0.001, 0.0, 0.004, 0.7, 2.9] {
            let want = r.eval(y).unwrap();
            // Same arithmetic, different association: 1e-12 absolute at |y| <= 3.
            assert!((raw.execute(y).unwrap() - want).abs() < 1e-12);
            assert!((plan.execute(y / 3.0).unwrap() - want).abs() < 1e-12);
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
