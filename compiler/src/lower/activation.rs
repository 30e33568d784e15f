//! Non-polynomial activations as polynomials (from fhec-approx): ReLU by a sign approximation (composite
//! minimax by default, CompG on request), Tanh and Sigmoid by odd minimax fits on the calibrated domain,
//! Clip by two ReLUs.

use fhec_approx::{CompgRelu, EvalPlan, MinimaxRelu};
use fhec_ir::plan::DomainCheck;

use super::builder::CircuitBuilder;
use super::layout::GridLayout;
use super::poly::emit_eval_plan;
use crate::error::CompileError;
use crate::state::{ApproxChoice, Range, ReluMethod};

/// Settings shared by the activation lowerings.
#[derive(Clone, Copy, Debug)]
pub struct ActivationSettings {
    pub margin: f64,
    pub precision_bits: u32,
    pub relu: ReluMethod,
}

/// A lowered activation: its result, what the report says, and the domain checks on its inputs.
#[derive(Debug)]
pub struct Lowered {
    pub out: GridLayout,
    pub choices: Vec<ApproxChoice>,
    pub domains: Vec<DomainCheck>,
}

/// One domain check per ciphertext of `x`, on its valid slots.
fn domains(x: &GridLayout, what: String, lo: f64, hi: f64) -> Vec<DomainCheck> {
    x.cts
        .iter()
        .enumerate()
        .map(|(k, &value)| DomainCheck {
            what: what.clone(),
            lo,
            hi,
            value,
            period: x.replica_period,
            runs: x.runs_of(k),
        })
        .collect()
}

/// Emits `plan` on every ciphertext of `x` (gap slots go through it too: 0 maps to f(0), bounded).
fn emit_per_ct(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    plan: &EvalPlan,
    node: &str,
    offset: f64,
) -> Result<GridLayout, CompileError> {
    let mut cts = Vec::with_capacity(x.cts.len());
    for &ct in &x.cts {
        let out = emit_eval_plan(b, ct, plan, node)?;
        cts.push(b.add_const(out, offset));
    }
    Ok(x.with_cts(cts))
}

fn approx_err(node: &str) -> impl Fn(fhec_approx::ApproxError) -> CompileError + '_ {
    move |e| CompileError::Approx {
        node: node.to_string(),
        message: e.to_string(),
    }
}

/// The ReLU bound M for a calibrated range: margin * max|y| (never 0).
pub fn relu_bound(range: Range, margin: f64) -> f64 {
    (range.max_abs() * margin).max(1e-6)
}

/// Composite-minimax degree sets by precision (eps, stage degrees): measured with fhec-approx, each the
/// shallowest set reaching a ReLU bound of about M 2^-(bits-1) (depth including the final product).
fn minimax_for(bits: u32) -> (i32, &'static [usize]) {
    match bits {
        0..=6 => (-5, &[15, 15]),     // depth 9, bound 1.6e-2 M
        7..=8 => (-6, &[15, 15]),     // depth 9, bound 1.2e-2 M
        9..=10 => (-8, &[7, 15, 27]), // depth 13, bound 2.0e-3 M
        _ => (-10, &[7, 15, 15, 27]), // depth 17, bound 4.9e-4 M
    }
}

/// ReLU(y) = M u (p(u) + 1) / 2, p ~ sign, u = y / M. If `prescaled`, the input already is u (the
/// producer's weights were divided by M), which saves a level.
pub fn lower_relu(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    range: Range,
    s: ActivationSettings,
    node: &str,
    prescaled: Option<f64>,
) -> Result<Lowered, CompileError> {
    let m = prescaled.unwrap_or_else(|| relu_bound(range, s.margin));
    let (what, plan, bound): (String, EvalPlan, f64) = match s.relu {
        ReluMethod::CompG => {
            let alpha = f64::from(s.precision_bits);
            let eps = 2f64.powi(-(s.precision_bits as i32 - 2));
            let r = CompgRelu::new(m, alpha, eps).map_err(approx_err(node))?;
            let plan = if prescaled.is_some() {
                r.plan()
            } else {
                r.plan_raw()
            }
            .map_err(approx_err(node))?;
            let bound = r.error_bound().map_err(approx_err(node))?;
            (
                format!(
                    "relu: CompG n={} dg={} df={} eps 2^{:.0} M {m:.4}",
                    r.sign.n,
                    r.sign.dg,
                    r.sign.df,
                    eps.log2()
                ),
                plan,
                bound,
            )
        }
        ReluMethod::Minimax => {
            let (log_eps, degrees) = minimax_for(s.precision_bits);
            let r = MinimaxRelu::new(m, 2f64.powi(log_eps), degrees).map_err(approx_err(node))?;
            let plan = if prescaled.is_some() {
                r.plan().map_err(approx_err(node))?
            } else {
                let mut pb = fhec_approx::PlanBuilder::new();
                let u = pb.mul_const(fhec_approx::PlanBuilder::INPUT, 1.0 / m);
                let inner = r.plan().map_err(approx_err(node))?;
                let out = pb.append(&inner, u);
                pb.finish(out).map_err(approx_err(node))?
            };
            (
                format!("relu: composite minimax {degrees:?} eps 2^{log_eps} M {m:.4}"),
                plan,
                r.error_bound(),
            )
        }
    };
    let out = emit_per_ct(b, x, &plan, node, 0.0)?;
    let (lo, hi) = if prescaled.is_some() {
        (-1.0, 1.0)
    } else {
        (-m, m)
    };
    Ok(Lowered {
        out,
        choices: vec![ApproxChoice {
            node: node.to_string(),
            what,
            domain: (-m, m),
            depth: plan.depth,
            error_bound: bound,
        }],
        domains: domains(x, format!("relu input of \"{node}\""), lo, hi),
    })
}

/// Highest odd degree tried for Tanh/Sigmoid (depth 7). Saturating activations with wide calibrated
/// inputs (|x| up to ~30) need it; the Chebyshev-basis plan keeps such degrees stable.
pub const MAX_ODD_DEGREE: usize = 127;

/// An odd function f plus `offset`, as the odd minimax fit of lowest degree (<= MAX_ODD_DEGREE) within
/// 2^-precision on [-B, B], B = margin * max|x|.
#[expect(
    clippy::too_many_arguments,
    reason = "one call site per activation kind; a struct would only rename them"
)]
pub fn lower_odd_fn(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    range: Range,
    s: ActivationSettings,
    node: &str,
    name: &str,
    f: impl Fn(f64) -> f64 + Copy,
    offset: f64,
) -> Result<Lowered, CompileError> {
    let bound = (range.max_abs() * s.margin).max(1e-3);
    let target = 2f64.powi(-(s.precision_bits as i32));
    let fit = match fhec_approx::remez::odd_minimax_for_error(f, bound, target, MAX_ODD_DEGREE) {
        Ok(fit) => fit,
        Err(_) => {
            fhec_approx::remez::odd_minimax(f, bound, MAX_ODD_DEGREE).map_err(approx_err(node))?
        }
    };
    let plan = fit.plan().map_err(approx_err(node))?;
    let out = emit_per_ct(b, x, &plan, node, offset)?;
    let choice = ApproxChoice {
        node: node.to_string(),
        what: format!(
            "{name}: odd minimax degree {} on [-{bound:.4}, {bound:.4}]",
            fit.degree
        ),
        domain: (-bound, bound),
        depth: plan.depth,
        error_bound: fit.max_error,
    };
    Ok(Lowered {
        out,
        choices: vec![choice],
        domains: domains(x, format!("{name} input of \"{node}\""), -bound, bound),
    })
}

/// clip(x, lo, hi) = x - ReLU(x - hi) + ReLU(lo - x); an infinite bound drops its ReLU.
pub fn lower_clip(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    range: Range,
    lo: f64,
    hi: f64,
    s: ActivationSettings,
    node: &str,
) -> Result<Lowered, CompileError> {
    let mut out = x.cts.clone();
    let mut choices = Vec::new();
    let mut domains = Vec::new();
    if hi.is_finite() {
        let shifted: Vec<_> = x.cts.iter().map(|&c| b.add_const(c, -hi)).collect();
        let r = lower_relu(
            b,
            &x.with_cts(shifted),
            Range {
                min: range.min - hi,
                max: range.max - hi,
            },
            s,
            node,
            None,
        )?;
        for (o, &c) in out.iter_mut().zip(&r.out.cts) {
            *o = b.sub(*o, c);
        }
        choices.extend(r.choices);
        domains.extend(r.domains);
    }
    if lo.is_finite() {
        let shifted: Vec<_> = x
            .cts
            .iter()
            .map(|&c| {
                let neg = b.emit(fhec_ir::plan::CtOp::Neg { x: c });
                b.add_const(neg, lo)
            })
            .collect();
        let r = lower_relu(
            b,
            &x.with_cts(shifted),
            Range {
                min: lo - range.max,
                max: lo - range.min,
            },
            s,
            node,
            None,
        )?;
        for (o, &c) in out.iter_mut().zip(&r.out.cts) {
            *o = b.add(*o, c);
        }
        choices.extend(r.choices);
        domains.extend(r.domains);
    }
    Ok(Lowered {
        out: x.with_cts(out),
        choices,
        domains,
    })
}
