//! Non-polynomial activations as polynomials (from fhec-approx): ReLU by a sign approximation (CompG by
//! default, the composite minimax sign on request), Tanh and Sigmoid by odd minimax fits on the
//! calibrated domain, Clip by two ReLUs.
//!
//! Each approximation is chosen for an absolute error target ([`ErrorBudget`]) and the calibrated
//! bound: the cheapest one (least depth, then fewest products) within the target, so a ReLU whose
//! inputs are small gets a shallower polynomial than one whose inputs reach 20. `--precision BITS`
//! replaces the budget by one relative precision for every activation (the older behaviour).

use std::collections::BTreeMap;

use fhec_approx::{CompgRelu, EvalPlan, MinimaxRelu};
use fhec_ir::plan::{CtId, DomainCheck};
use fhec_ir::{Graph, NodeId, Op, Tensor, Trace, ValueId};
use rayon::prelude::*;

use super::builder::CircuitBuilder;
use super::layout::GridLayout;
use super::poly::{checkpoints_on, emit_eval_plan, emit_plan_head, emit_plan_tail};
use crate::error::CompileError;
use crate::state::{ApproxChoice, Range, ReluMethod, ReluVariant};

/// Absolute error targets of the approximations, per activation kind (the default when no
/// `--precision` is given).
/// - ReLU: each ReLU node's target comes from [`plan_relu_budget`] (measured sensitivities); this
///   `relu` value is for the ReLUs the budget does not see (inside Clip) and for models without
///   calibrated ranges. 2e-3 worst case at M ~ 20-28 is CompG (3, 4, 2): 18 levels like the old
///   (3, 3, 3) of 10 bits, but 2x closer.
/// - Tanh/Sigmoid 5e-5 (worst case on the fitted domain): the policy head's errors reach the action
///   almost unattenuated, and with the Gemm's output prescaled a fit up to degree 255 takes 8 levels,
///   which with the Gemm's one fits in one bootstrap's 10, so a tight fit costs no bootstrap.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorBudget {
    pub relu: f64,
    pub odd: f64,
}

impl Default for ErrorBudget {
    fn default() -> Self {
        Self {
            relu: 2e-3,
            odd: 5e-5,
        }
    }
}

/// Settings shared by the activation lowerings.
#[derive(Clone, Copy, Debug)]
pub struct ActivationSettings {
    pub margin: f64,
    /// `Some(bits)`: one relative precision for every activation (`--precision`); `None`: `budget`.
    pub precision_bits: Option<u32>,
    pub budget: ErrorBudget,
    pub relu: ReluMethod,
}

/// A lowered activation: its result, what the report says, the domain checks on its inputs, and the
/// stage boundaries of its polynomials (ciphertext, levels of the stage starting there), where a
/// bootstrap refreshes one value instead of a half-evaluated stage's powers.
#[derive(Debug)]
pub struct Lowered {
    pub out: GridLayout,
    pub choices: Vec<ApproxChoice>,
    pub domains: Vec<DomainCheck>,
    pub checkpoints: Vec<(CtId, u32)>,
    /// Ciphertexts whose last ReLU stage was emitted fused and unfused (`manage-scales` keeps one).
    pub variants: Vec<ReluVariant>,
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

/// Emits `plan` on every ciphertext of `x` (gap slots go through it too: 0 maps to f(0), bounded);
/// returns the result and the plan's checkpoints on every ciphertext.
fn emit_per_ct(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    plan: &EvalPlan,
    node: &str,
    offset: f64,
) -> Result<(GridLayout, Vec<(CtId, u32)>), CompileError> {
    let mut cts = Vec::with_capacity(x.cts.len());
    let mut checkpoints = Vec::new();
    for &ct in &x.cts {
        let e = emit_eval_plan(b, ct, plan, node)?;
        checkpoints.extend(e.checkpoints);
        cts.push(b.add_const(e.out, offset));
    }
    Ok((x.with_cts(cts), checkpoints))
}

/// Emits a CompG ReLU's plan pair on every ciphertext of `x`: the shared stages once, then the fused
/// and the unfused last stage; the result is the fused one's.
fn emit_pair_per_ct(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    pair: &fhec_approx::ReluPlanPair,
    node: &str,
) -> Result<(GridLayout, Vec<(CtId, u32)>, Vec<ReluVariant>), CompileError> {
    let mut cts = Vec::with_capacity(x.cts.len());
    let mut checkpoints = Vec::new();
    let mut variants = Vec::new();
    for &ct in &x.cts {
        let vals = emit_plan_head(b, ct, &pair.fused, pair.shared_steps, node)?;
        checkpoints.extend(checkpoints_on(&vals, &pair.fused, node)?);
        let fused_from = b.next_id();
        let fused_out = emit_plan_tail(b, &vals, &pair.fused, node)?;
        let unfused_from = b.next_id();
        let unfused_out = emit_plan_tail(b, &vals, &pair.unfused, node)?;
        let last_stage_input = *vals.get(pair.last_stage_input).ok_or_else(|| {
            approx_err(node)(fhec_approx::ApproxError::InvalidParameter {
                what: "relu",
                name: "last stage input",
                value: pair.last_stage_input as f64,
                reason: "not among the shared values",
            })
        })?;
        variants.push(ReluVariant {
            input: ct,
            last_stage_input,
            last_stage_depth: pair.last_stage_depth,
            fused: (fused_from, unfused_from),
            fused_out,
            unfused: (unfused_from, b.next_id()),
            unfused_out,
        });
        cts.push(fused_out);
    }
    Ok((x.with_cts(cts), checkpoints, variants))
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
    let raw_or_scaled = |plan: Result<EvalPlan, fhec_approx::ApproxError>,
                         raw: Result<EvalPlan, fhec_approx::ApproxError>| {
        if prescaled.is_some() { plan } else { raw }.map_err(approx_err(node))
    };
    let pair_of = |r: &CompgRelu| r.plan_pair(prescaled.is_none()).map_err(approx_err(node));
    let (what, plan, bound, pair): (String, EvalPlan, f64, _) = match (s.relu, s.precision_bits) {
        (ReluMethod::CompG, Some(bits)) => {
            let alpha = f64::from(bits);
            let eps = 2f64.powi(-(bits as i32 - 2));
            let r = CompgRelu::new(m, alpha, eps).map_err(approx_err(node))?;
            let bound = r.error_bound().map_err(approx_err(node))?;
            (
                format!(
                    "relu: CompG {} eps 2^{:.0} M {m:.4}",
                    compg_name(&r.sign),
                    eps.log2()
                ),
                raw_or_scaled(r.plan(), r.plan_raw())?,
                bound,
                pair_of(&r)?,
            )
        }
        (ReluMethod::CompG, None) => {
            let r = CompgRelu::for_max_error(m, s.budget.relu).map_err(approx_err(node))?;
            let bound = r.residual_error().map_err(approx_err(node))?;
            (
                format!(
                    "relu: CompG {} for max error {:.0e} M {m:.4}",
                    compg_name(&r.sign),
                    s.budget.relu
                ),
                raw_or_scaled(r.plan(), r.plan_raw())?,
                bound,
                pair_of(&r)?,
            )
        }
        (ReluMethod::Minimax, bits) => {
            let r = match bits {
                Some(bits) => {
                    let (log_eps, degrees) = minimax_for(bits);
                    MinimaxRelu::new(m, 2f64.powi(log_eps), degrees)
                }
                None => MinimaxRelu::for_target_error(m, s.budget.relu, MINIMAX_MAX_DEPTH),
            }
            .map_err(approx_err(node))?;
            let degrees: Vec<usize> = r.sign.stages.iter().map(|st| st.degree).collect();
            (
                format!(
                    "relu: composite minimax {degrees:?} eps 2^{:.0} M {m:.4}",
                    r.sign.eps.log2()
                ),
                raw_or_scaled(r.plan(), r.plan_raw())?,
                r.error_bound(),
                None,
            )
        }
    };
    let (out, checkpoints, variants) = match &pair {
        Some(pair) => emit_pair_per_ct(b, x, pair, node)?,
        None => {
            let (out, checkpoints) = emit_per_ct(b, x, &plan, node, 0.0)?;
            (out, checkpoints, Vec::new())
        }
    };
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
        checkpoints,
        variants,
    })
}

/// `n=3 dg=5 df=2`, with `nf=` when the f stages use another n.
fn compg_name(sign: &fhec_approx::CompG) -> String {
    if sign.nf == sign.n {
        format!("n={} dg={} df={}", sign.n, sign.dg, sign.df)
    } else {
        format!("n={} dg={} nf={} df={}", sign.n, sign.dg, sign.nf, sign.df)
    }
}

/// Sign depth limit for the composite minimax ReLU under the error budget.
const MINIMAX_MAX_DEPTH: u32 = 40;

/// Highest odd degree tried for Tanh/Sigmoid (depth 8 on a prescaled input, 9 on a raw one: within one
/// bootstrap's 10 levels with the Gemm before it). Saturating activations with wide calibrated inputs
/// (|x| up to ~30) need it for tight targets; the Chebyshev-basis plan keeps such degrees stable.
pub const MAX_ODD_DEGREE: usize = 255;

/// The fitted half-width B of an odd activation: margin * max|x| (at least 1e-3).
pub fn odd_bound(range: Range, margin: f64) -> f64 {
    (range.max_abs() * margin).max(1e-3)
}

/// An odd function f plus `offset`, as the odd minimax fit of lowest degree (<= MAX_ODD_DEGREE) within
/// the target on [-B, B], B = margin * max|x|: the budget's absolute target, or 2^-precision. If
/// `prescaled` (= B), the input already is x / B (the producer's weights were divided by B), which saves
/// the Chebyshev series' affine level.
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
    prescaled: Option<f64>,
) -> Result<Lowered, CompileError> {
    let bound = prescaled.unwrap_or_else(|| odd_bound(range, s.margin));
    let target = match s.precision_bits {
        Some(bits) => 2f64.powi(-(bits as i32)),
        None => s.budget.odd,
    };
    let (fit, plan) = odd_fit(f, bound, target, prescaled.is_some()).map_err(approx_err(node))?;
    let (out, checkpoints) = emit_per_ct(b, x, &plan, node, offset)?;
    let (lo, hi) = if prescaled.is_some() {
        (-1.0, 1.0)
    } else {
        (-bound, bound)
    };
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
        domains: domains(x, format!("{name} input of \"{node}\""), lo, hi),
        checkpoints,
        variants: Vec::new(),
    })
}

/// The odd minimax fit of lowest degree within `target` on `[-bound, bound]` (the highest degree if
/// none is) and its plan: on `x / bound` if `unit` (the producer was divided by the bound), else on x.
fn odd_fit(
    f: impl Fn(f64) -> f64 + Copy,
    bound: f64,
    target: f64,
    unit: bool,
) -> Result<(fhec_approx::remez::OddMinimax, EvalPlan), fhec_approx::ApproxError> {
    let fit = match fhec_approx::remez::odd_minimax_for_error(f, bound, target, MAX_ODD_DEGREE) {
        Ok(fit) => fit,
        Err(_) => fhec_approx::remez::odd_minimax(f, bound, MAX_ODD_DEGREE)?,
    };
    let plan = if unit { fit.plan_unit() } else { fit.plan() }?;
    Ok((fit, plan))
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
    let mut checkpoints = Vec::new();
    let mut variants = Vec::new();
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
        checkpoints.extend(r.checkpoints);
        variants.extend(r.variants);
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
        checkpoints.extend(r.checkpoints);
        variants.extend(r.variants);
    }
    Ok(Lowered {
        out: x.with_cts(out),
        choices,
        domains,
        checkpoints,
        variants,
    })
}

/// Largest action (graph output) deviation the ReLU budget allows on the sensitivity frames, summed
/// over the ReLUs: issue #6's 2e-3 with a 2x margin (the bundled models' target, 1e-3), and 1.4x more
/// for the Tanh fits, CKKS noise and the interplay of the ReLUs' errors. Session 8: 7e-4 (was 5e-4)
/// with the mean-error correction ([`BiasCorrection`]) and the refresh-priced search, measured on the
/// bundled models' held-out frames (`fhec simulate`, 16 small / 64 full): max error 2.1e-4 / 2.7e-4
/// (at 5e-4 without the correction: 2.3e-4 / 2.8e-4), every block's MAE <= 2.3e-4. (With 4
/// sensitivity frames the full model's worst frames were not seen and 3e-4 here gave 7.3e-4 on its
/// 64 test frames; at 1e-3 the priced search gave the full model 8.4e-4, too close to 1e-3.)
pub const BUDGET_OUTPUT_ERROR: f64 = 7e-4;

/// Largest mean deviation the ReLU budget allows at every activation and output (issue #7's per-block
/// MAE of 1e-3 with a 2x margin, and 1.25x for the same reasons as above; was 3e-4 before session 8).
pub const BUDGET_BLOCK_MAE: f64 = 4e-4;

/// Calibration frames on which the sensitivities are measured (the first ones; each costs one
/// interpreter run per ReLU rung looked at, downstream of it). 16, all the bundled models'
/// calibration frames: 4 saw a worst case ~2.5x below the full model's 64 held-out frames, which
/// forced a 2.5x tighter target than needed on the small model.
pub const SENSITIVITY_FRAMES: usize = 16;

/// The loosest ReLU error the budget starts from (worst case on the calibrated bound).
pub const BUDGET_RELU_LOOSEST: f64 = 4e-3;

/// The two targets of the ReLU budget: the largest summed output deviation and the largest summed mean
/// deviation at any activation, on the sensitivity frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BudgetTargets {
    pub output: f64,
    pub block_mae: f64,
}

impl Default for BudgetTargets {
    fn default() -> Self {
        Self {
            output: BUDGET_OUTPUT_ERROR,
            block_mae: BUDGET_BLOCK_MAE,
        }
    }
}

/// How one ReLU's error target was chosen (for the report).
#[derive(Clone, Debug, PartialEq)]
pub struct ReluTarget {
    /// Worst-case absolute error its CompG must meet on `|y| <= M`.
    pub max_error: f64,
    /// Largest deviation of the graph output with this ReLU alone approximated, measured.
    pub output_effect: f64,
    /// Largest mean deviation at any activation or output with this ReLU alone approximated.
    pub mae_effect: f64,
    /// The bias correction added to the approximated ReLU's output (empty: none): element `e` of the
    /// tensor (in IR order) gets `correction[e / correction_inner]`; see [`BiasCorrection`].
    pub correction: Vec<f64>,
    pub correction_inner: usize,
}

/// Whether the ReLU budget cancels each approximated ReLU's mean error ([`plan_relu_budget_priced`]).
///
/// CompG's ReLU errs by `-M u (1 - p(u)) / 2 <= 0` near `y = 0`: a bias of one sign whose mean over a
/// channel adds up coherently through the next linear layer (a convolution sums hundreds of taps of
/// it), while its fluctuation adds only as a square root. On the bundled models most of a ReLU's
/// measured output effect is that mean. Subtracting the mean error per channel (per element of a
/// flat tensor), fitted on calibration frames the effects are not measured on, costs one plaintext
/// addition and no level, and leaves the fluctuation: the budget then meets its targets with
/// shallower rungs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BiasCorrection {
    Off,
    On,
}

/// Calibration frames, after the sensitivity frames, on which each rung's mean error is fitted (when
/// the calibration set has fewer, the sensitivity frames themselves are used).
pub const CORRECTION_FRAMES: usize = 48;

/// (groups, elements per group) of a ReLU input for the bias correction: one group per channel of a
/// `[.., C, H, W]` tensor (element `e` in group `e / (H W)`), one per element otherwise.
fn correction_inner(shape: &[usize]) -> usize {
    match shape {
        [.., _, h, w] => (h * w).max(1),
        _ => 1,
    }
}

/// The correction that cancels `relu`'s mean error over `inputs`, per group of `inner` elements.
fn fit_correction(
    relu: &CompgRelu,
    inputs: &[Tensor],
    inner: usize,
) -> Result<Vec<f64>, CompileError> {
    let numel = inputs.first().map_or(0, |t| t.data.len());
    let groups = numel.div_ceil(inner.max(1));
    let mut sum = vec![0.0; groups];
    let mut count = vec![0usize; groups];
    for y in inputs {
        let approx = relu
            .eval_slice(&y.data)
            .map_err(approx_err("error budget"))?;
        for (i, (a, x)) in approx.iter().zip(&y.data).enumerate() {
            let g = i / inner.max(1);
            if let (Some(s), Some(c)) = (sum.get_mut(g), count.get_mut(g)) {
                *s += x.max(0.0) - a;
                *c += 1;
            }
        }
    }
    Ok(sum
        .iter()
        .zip(&count)
        .map(|(s, &c)| if c > 0 { s / c as f64 } else { 0.0 })
        .collect())
}

/// Adds `value(e)` to element `e` of `x` (IR order `c, y, x`) on its valid slots, one plaintext
/// addition per ciphertext (gap slots stay as they are; no level).
pub fn add_per_element(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    value: impl Fn(usize) -> f64,
    label: &str,
) -> GridLayout {
    let len = x.replica_period;
    let plane = x.height * x.width;
    let mut cts = x.cts.clone();
    for (k, ct) in cts.iter_mut().enumerate() {
        let mut runs = Vec::new();
        for (c, p) in x.places.iter().enumerate() {
            if p.ct != k {
                continue;
            }
            for y in 0..x.height {
                let values: Vec<f64> = (0..x.width)
                    .map(|col| value(c * plane + y * x.width + col))
                    .collect();
                if values.iter().all(|v| *v == 0.0) {
                    continue;
                }
                let uniform = values.iter().all(|v| *v == values[0]);
                runs.push(fhec_ir::plan::ConstRun {
                    start: p.base + y * x.row_step,
                    step: x.col_step,
                    count: x.width,
                    values: if uniform { vec![values[0]] } else { values },
                });
            }
        }
        if !runs.is_empty() {
            let c = b.constant(
                format!("{label}.correction{k}"),
                fhec_ir::plan::ConstData::Runs { len, runs },
            );
            *ct = b.add_plain(*ct, c);
        }
    }
    x.with_cts(cts)
}

/// One rung of a ReLU's options under the budget, with its measured effect once measured.
struct Rung {
    depth: u32,
    /// Levels of each stage (where refreshes may come between them).
    stages: Vec<u32>,
    /// Worst-case error on `|y| <= M`.
    error: f64,
    sign: fhec_approx::CompG,
    /// (largest output deviation, mean deviation per probe) over the sensitivity frames.
    effect: Option<(f64, Vec<f64>)>,
    /// Its bias correction (empty when off), fitted when the effect is measured.
    correction: Vec<f64>,
}

/// One ReLU under the budget.
struct BudgetedRelu {
    node: NodeId,
    input: ValueId,
    bound: f64,
    /// The ladder rungs within `BUDGET_RELU_LOOSEST`, loosest first.
    rungs: Vec<Rung>,
    /// Ciphertexts its input spans (about), to weight its levels.
    weight: f64,
    /// Its input on the correction frames (empty when the correction is off).
    fit_inputs: Vec<Tensor>,
    inner: usize,
}

/// Re-runs the graph from `node` with its output replaced by `value`; returns the values that changed.
fn rerun_from(
    graph: &Graph,
    order: &[NodeId],
    base: &Trace,
    node: NodeId,
    value: Tensor,
) -> Result<BTreeMap<ValueId, Tensor>, CompileError> {
    let mut changed = BTreeMap::new();
    changed.insert(ValueId::of(node), value);
    let start = order
        .iter()
        .position(|&n| n == node)
        .map_or(order.len(), |p| p + 1);
    for &id in &order[start..] {
        let operands = graph.operands(id)?;
        if !operands.iter().any(|v| changed.contains_key(v)) {
            continue;
        }
        let args = operands
            .iter()
            .map(|v| {
                changed
                    .get(v)
                    .or_else(|| base.get(*v))
                    .ok_or(CompileError::Invalid {
                        what: "error budget".into(),
                        message: format!("value {v:?} has no reference value"),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let out = fhec_ir::eval_op(graph.op(id)?, &args)?;
        changed.insert(ValueId::of(id), out);
    }
    Ok(changed)
}

/// The effect of replacing ReLU `r` alone by `sign`'s CompG in the reference interpreter, on every
/// trace: (largest output deviation, mean deviation per probe, averaged over the traces).
fn measure_effect(
    graph: &Graph,
    order: &[NodeId],
    traces: &[Trace],
    probes: &[ValueId],
    r: &BudgetedRelu,
    sign: fhec_approx::CompG,
    correction: &[f64],
) -> Result<(f64, Vec<f64>), CompileError> {
    // eps only enters CompgRelu's loose bound, not its evaluation.
    let relu = CompgRelu::with_sign(sign, r.bound, 0.5).map_err(approx_err("error budget"))?;
    let inner = r.inner.max(1);
    let per_frame = traces
        .par_iter()
        .map(|t| -> Result<(f64, Vec<f64>), CompileError> {
            let y = t.get(r.input).ok_or(CompileError::Invalid {
                what: "error budget".into(),
                message: "a ReLU input has no reference value".into(),
            })?;
            let mut approx = relu
                .eval_slice(&y.data)
                .map_err(approx_err("error budget"))?;
            if !correction.is_empty() {
                for (i, a) in approx.iter_mut().enumerate() {
                    *a += correction.get(i / inner).copied().unwrap_or(0.0);
                }
            }
            let changed = rerun_from(
                graph,
                order,
                t,
                r.node,
                Tensor::new(y.shape.clone(), approx)?,
            )?;
            let dev = |v: &ValueId| -> (f64, f64) {
                match (changed.get(v), t.get(*v)) {
                    (Some(a), Some(b)) => {
                        let (max, sum) = a
                            .data
                            .iter()
                            .zip(&b.data)
                            .map(|(x, y)| (x - y).abs())
                            .fold((0.0f64, 0.0), |(m, s), d| (m.max(d), s + d));
                        (max, sum / a.data.len().max(1) as f64)
                    }
                    _ => (0.0, 0.0),
                }
            };
            let out = graph
                .outputs()
                .iter()
                .map(|o| dev(&o.value).0)
                .fold(0.0, f64::max);
            Ok((out, probes.iter().map(|p| dev(p).1).collect()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let n = per_frame.len().max(1) as f64;
    let out = per_frame.iter().map(|f| f.0).fold(0.0, f64::max);
    let mut mae = vec![0.0; probes.len()];
    for (_, maes) in &per_frame {
        for (a, m) in mae.iter_mut().zip(maes) {
            *a += m / n;
        }
    }
    Ok((out, mae))
}

/// Per ReLU node (outside Clip), the worst-case error target its CompG is chosen for, so that the
/// model as a whole stays within `BUDGET_OUTPUT_ERROR` at the output and `BUDGET_BLOCK_MAE` at every
/// activation, with the fewest levels.
///
/// Effects are measured, not bounded: on the first `SENSITIVITY_FRAMES` calibration frames, one ReLU
/// at a time is replaced by a candidate CompG in the reference interpreter and the deviations
/// downstream (at the output, and the mean at every activation) are recorded. CompG errs by
/// `-M u (1 - p(u)) / 2 <= 0` near `y = 0`, a bias of one sign, so its effect adds up through the
/// following layers rather than averaging out, and early ReLUs get tighter targets. The effects of
/// several ReLUs are taken to add. From each ReLU's loosest rung of the CompG ladder (within
/// `BUDGET_RELU_LOOSEST`), the one-rung step that removes the most excess over the targets per added
/// level (weighted by the ciphertexts the ReLU runs on) is taken until the targets hold or no step
/// helps; each rung's effect is measured when the search first looks at it.
pub fn plan_relu_budget(
    graph: &Graph,
    ranges: &BTreeMap<ValueId, Range>,
    frames: &[Vec<Tensor>],
    margin: f64,
    slots: usize,
) -> Result<BTreeMap<NodeId, ReluTarget>, CompileError> {
    plan_relu_budget_priced(
        graph,
        ranges,
        frames,
        margin,
        slots,
        None,
        BudgetTargets::default(),
        BiasCorrection::Off,
    )
}

/// [`plan_relu_budget`], and with bootstrapping (`levels`) the choice then re-priced by refreshes:
/// the level-greedy ends where the targets first hold, which is not where the fewest refreshes are
/// (a rung 3 levels deeper costs a refresh or nothing, depending on where the stages meet the
/// refresh boundaries). From there a local search over one- and two-ReLU rung changes keeps the
/// targets and minimises the refreshes the greedy placement rule would make ([`RefreshModel`]),
/// each priced at its ciphertexts and circuit, plus a small price per level.
pub fn plan_relu_budget_priced(
    graph: &Graph,
    ranges: &BTreeMap<ValueId, Range>,
    frames: &[Vec<Tensor>],
    margin: f64,
    slots: usize,
    levels: Option<LevelModel>,
    targets: BudgetTargets,
    correct: BiasCorrection,
) -> Result<BTreeMap<NodeId, ReluTarget>, CompileError> {
    let order = graph.topo_order()?;
    // The correction frames: after the sensitivity frames, else those themselves.
    let fit_frames = match correct {
        BiasCorrection::Off => &frames[..0],
        BiasCorrection::On if frames.len() > SENSITIVITY_FRAMES => {
            &frames[SENSITIVITY_FRAMES..frames.len().min(SENSITIVITY_FRAMES + CORRECTION_FRAMES)]
        }
        BiasCorrection::On => frames,
    };
    let fit_traces = fit_frames
        .par_iter()
        .map(|f| fhec_ir::interpret_trace(graph, f))
        .collect::<Result<Vec<_>, _>>()?;
    let probes: Vec<ValueId> = order
        .iter()
        .filter(|&&id| {
            matches!(
                graph.op(id),
                Ok(Op::Relu | Op::Tanh | Op::Sigmoid | Op::Clip { .. })
            )
        })
        .map(|&id| ValueId::of(id))
        .chain(graph.outputs().iter().map(|o| o.value))
        .collect();
    let frames = &frames[..frames.len().min(SENSITIVITY_FRAMES)];
    let traces = frames
        .par_iter()
        .map(|f| fhec_ir::interpret_trace(graph, f))
        .collect::<Result<Vec<_>, _>>()?;
    let ladder = fhec_approx::compg::relu_ladder();
    let mut relus = Vec::new();
    for &id in &order {
        if !matches!(graph.op(id)?, Op::Relu) {
            continue;
        }
        let Some(&input) = graph.operands(id)?.first() else {
            continue;
        };
        let Some(range) = ranges.get(&input) else {
            continue;
        };
        let bound = relu_bound(*range, margin);
        let mut rungs: Vec<Rung> = ladder
            .iter()
            .map(|c| Rung {
                depth: c.depth,
                stages: c.sign.stage_depths().unwrap_or_else(|_| vec![c.depth]),
                error: bound * c.residual / 2.0,
                sign: c.sign,
                effect: None,
                correction: Vec::new(),
            })
            .collect();
        let first = rungs
            .iter()
            .position(|r| r.error <= BUDGET_RELU_LOOSEST)
            .unwrap_or(rungs.len().saturating_sub(1));
        rungs.drain(..first);
        if rungs.is_empty() {
            continue;
        }
        let shape = graph.shape(input)?;
        let numel: usize = shape.iter().product();
        let fit_inputs = fit_traces
            .iter()
            .map(|t| {
                t.get(input).cloned().ok_or(CompileError::Invalid {
                    what: "error budget".into(),
                    message: "a ReLU input has no reference value".into(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        relus.push(BudgetedRelu {
            node: id,
            input,
            bound,
            rungs,
            weight: numel.div_ceil(slots.max(1)).max(1) as f64,
            fit_inputs,
            inner: correction_inner(shape),
        });
    }
    let measure = |relus: &mut Vec<BudgetedRelu>, k: usize, i: usize| -> Result<(), CompileError> {
        if relus[k].rungs[i].effect.is_none() {
            let r = &relus[k];
            let correction = if r.fit_inputs.is_empty() {
                Vec::new()
            } else {
                let relu = CompgRelu::with_sign(r.rungs[i].sign, r.bound, 0.5)
                    .map_err(approx_err("error budget"))?;
                fit_correction(&relu, &r.fit_inputs, r.inner)?
            };
            let e = measure_effect(
                graph,
                &order,
                &traces,
                &probes,
                r,
                r.rungs[i].sign,
                &correction,
            )?;
            relus[k].rungs[i].effect = Some(e);
            relus[k].rungs[i].correction = correction;
        }
        Ok(())
    };
    let excess = |relus: &[BudgetedRelu], pick: &[usize]| -> f64 {
        let effect = |k: usize| relus[k].rungs[pick[k]].effect.as_ref();
        let out: f64 = (0..relus.len()).filter_map(&effect).map(|e| e.0).sum();
        let mut total = (out / targets.output - 1.0).max(0.0);
        for p in 0..probes.len() {
            let mae: f64 = (0..relus.len())
                .filter_map(&effect)
                .map(|e| e.1.get(p).copied().unwrap_or(0.0))
                .sum();
            total += (mae / targets.block_mae - 1.0).max(0.0);
        }
        total
    };
    let mut pick = vec![0usize; relus.len()];
    for k in 0..relus.len() {
        measure(&mut relus, k, 0)?;
    }
    loop {
        let now = excess(&relus, &pick);
        if now <= 0.0 {
            break;
        }
        let mut best: Option<(f64, usize)> = None;
        for k in 0..relus.len() {
            if pick[k] + 1 >= relus[k].rungs.len() {
                continue;
            }
            measure(&mut relus, k, pick[k] + 1)?;
            let mut next = pick.clone();
            next[k] += 1;
            let levels =
                f64::from(relus[k].rungs[pick[k] + 1].depth - relus[k].rungs[pick[k]].depth);
            let gain = (now - excess(&relus, &next)) / (levels.max(1.0) * relus[k].weight);
            if gain > 0.0 && best.is_none_or(|(g, _)| gain > g) {
                best = Some((gain, k));
            }
        }
        match best {
            Some((_, k)) => pick[k] += 1,
            None => break,
        }
    }
    if let Some(model) = levels {
        if excess(&relus, &pick) <= 0.0 {
            let chain = RefreshModel::new(graph, &order, ranges, &relus, margin, model)?;
            pick = chain.search(
                &mut relus,
                pick,
                |relus: &mut Vec<BudgetedRelu>, k, i| measure(relus, k, i),
                |relus: &[BudgetedRelu], pick: &[usize]| excess(relus, pick),
            )?;
        }
    }
    Ok(relus
        .iter()
        .zip(&pick)
        .map(|(r, &i)| {
            let rung = &r.rungs[i];
            let (out, mae) = rung.effect.clone().unwrap_or_default();
            (
                r.node,
                ReluTarget {
                    max_error: rung.error,
                    output_effect: out,
                    mae_effect: mae.iter().copied().fold(0.0, f64::max),
                    correction: rung.correction.clone(),
                    correction_inner: r.inner,
                },
            )
        })
        .collect())
}

/// Where a bootstrapping compilation's inputs start and what a refresh gives: what the ReLU budget
/// prices its choices by ([`plan_relu_budget_priced`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelModel {
    /// Level of the encrypted inputs.
    pub input_level: u32,
    /// Level a refresh returns.
    pub refresh_level: u32,
    /// Lowest level a refresh takes.
    pub min_input_level: u32,
    pub log_n: u32,
    pub slots: usize,
}

impl LevelModel {
    /// The model of a compilation with bootstrapping (`None` without: the budget then only counts
    /// levels).
    pub fn of_options(o: &crate::state::CompileOptions) -> Option<Self> {
        let spec = o.bootstrap.as_ref()?;
        Some(Self {
            input_level: crate::passes::manage_scales::bootstrapping_input_level(&o.params),
            refresh_level: spec.output_level,
            min_input_level: spec.min_input_level,
            log_n: o.params.log_n,
            slots: 1usize << o.params.log_slots,
        })
    }
}

/// Price of one level of one ciphertext, in full-slot bootstraps: measured on the bundled small model
/// (`fhec infer --json`, 2 threads, session 8 base): 26.4 s of the run outside bootstraps, key reads
/// and key swaps over its 131 levels of one ciphertext is 0.20 s a level, against 5.8 s a full-slot
/// bootstrap (`cost.rs`). (Was 0.08, from OpenFHE-anchored prices that overweighed bootstraps.)
const LEVEL_PRICE: f64 = 0.035;

/// Rung changes the search tries per ReLU, in each direction.
const SEARCH_STEPS: i64 = 3;

/// What one node does to the levels in [`RefreshModel`]'s walk.
#[derive(Clone, Debug)]
enum Walk {
    /// A fresh ciphertext at the input level.
    Input,
    /// A plaintext (no level constraint).
    Plain,
    /// No level (additions, reshapes): the operands' lowest.
    Free,
    /// One segment of this many levels (a linear layer, a Tanh or Sigmoid fit, a product).
    Levels(u32),
    /// Budgeted ReLU `k` at its picked rung; `raw` when its input is not prescaled (one level more).
    Relu { k: usize, raw: bool },
    /// A ReLU the budget does not tune (inside Clip): fixed stages on a raw input.
    Stages(Vec<u32>),
}

/// The refreshes a choice of ReLU rungs costs, by the rule the greedy placement follows
/// (`manage-scales`): every node or stage whose input has fewer levels left than it needs is
/// preceded by a refresh of that input to the refresh level. A walk over the graph in topological
/// order, each refresh priced at the ciphertexts of the value refreshed times its circuit's fraction
/// of a full bootstrap (`bootstrap_cost::sparse_fraction` for flat values, the dense layers'), and
/// each level at [`LEVEL_PRICE`] per ciphertext. The placement search of `manage-scales` may do
/// better where widths change; this is the baseline it starts from. Convolutions are taken at the
/// packed lowering's one level.
struct RefreshModel {
    model: LevelModel,
    steps: Vec<(NodeId, Vec<ValueId>, Walk)>,
    /// Ciphertexts x circuit fraction of refreshing each value.
    price: BTreeMap<ValueId, f64>,
}

impl RefreshModel {
    fn new(
        graph: &Graph,
        order: &[NodeId],
        ranges: &BTreeMap<ValueId, Range>,
        relus: &[BudgetedRelu],
        margin: f64,
        model: LevelModel,
    ) -> Result<Self, CompileError> {
        let mut steps = Vec::with_capacity(order.len());
        let mut price = BTreeMap::new();
        // Whether a value is flat (a dense layer's output and what follows it elementwise).
        let mut flat: BTreeMap<ValueId, bool> = BTreeMap::new();
        let odd = ErrorBudget::default().odd;
        for &id in order {
            let op = graph.op(id)?;
            let operands = graph.operands(id)?;
            let v = ValueId::of(id);
            // A linear output read only by one activation is divided by its bound (lower.rs).
            let prescaled = |x: &ValueId| {
                let users = graph.users(*x);
                let is_output = graph.outputs().iter().any(|o| o.value == *x);
                users.len() == 1
                    && !is_output
                    && matches!(graph.op(x.node), Ok(Op::Conv { .. } | Op::Dense { .. }))
            };
            let first = operands.first();
            let walk = match op {
                Op::Input { .. } => Walk::Input,
                Op::Constant { .. } => Walk::Plain,
                Op::Conv { .. } | Op::Dense { .. } | Op::BatchNorm { .. } => Walk::Levels(1),
                Op::Binary { kind } | Op::BinaryConst { kind, .. } => match kind {
                    fhec_ir::BinaryKind::Mul | fhec_ir::BinaryKind::Div => Walk::Levels(1),
                    _ => Walk::Free,
                },
                Op::Reshape { .. } => Walk::Free,
                Op::Relu => match relus.iter().position(|r| r.node == id) {
                    Some(k) => Walk::Relu {
                        k,
                        raw: !first.is_some_and(prescaled),
                    },
                    None => Walk::Free,
                },
                Op::Tanh | Op::Sigmoid => {
                    let range = first.and_then(|x| ranges.get(x));
                    match range {
                        Some(r) => {
                            let f: fn(f64) -> f64 = if matches!(op, Op::Tanh) {
                                f64::tanh
                            } else {
                                |x| 1.0 / (1.0 + (-x).exp()) - 0.5
                            };
                            let unit = first.is_some_and(prescaled);
                            let (_, plan) = odd_fit(f, odd_bound(*r, margin), odd, unit)
                                .map_err(approx_err("error budget"))?;
                            Walk::Levels(plan.depth)
                        }
                        None => Walk::Free,
                    }
                }
                Op::Clip { .. } => match first.and_then(|x| ranges.get(x)) {
                    Some(r) => {
                        let relu = CompgRelu::for_max_error(
                            relu_bound(*r, margin),
                            ErrorBudget::default().relu,
                        )
                        .map_err(approx_err("error budget"))?;
                        let mut stages = relu
                            .sign
                            .stage_depths()
                            .map_err(approx_err("error budget"))?;
                        if let Some(s) = stages.first_mut() {
                            *s += 1;
                        }
                        Walk::Stages(stages)
                    }
                    None => Walk::Free,
                },
                #[allow(
                    unreachable_patterns,
                    reason = "the IR's op set grows; an op unknown here takes no level"
                )]
                _ => Walk::Free,
            };
            let is_flat = match op {
                Op::Input { .. } | Op::Dense { .. } => true,
                Op::Conv { .. } => false,
                _ => first.and_then(|x| flat.get(x)).copied().unwrap_or(false),
            };
            flat.insert(v, is_flat);
            let numel: usize = graph.shape(v)?.iter().product();
            let cts = numel.div_ceil(model.slots.max(1)).max(1);
            let fraction = if is_flat && crate::bootstrap_cost::RUNTIME_RUNS_SPARSE {
                let period = numel.max(1).next_power_of_two().min(model.slots);
                crate::bootstrap_cost::choose_slots(period, model.slots, model.log_n)
                    .map_or(1.0, |n| {
                        crate::bootstrap_cost::sparse_fraction(model.log_n, n.trailing_zeros())
                    })
            } else {
                1.0
            };
            price.insert(v, cts as f64 * fraction);
            steps.push((id, operands, walk));
        }
        Ok(Self {
            model,
            steps,
            price,
        })
    }

    /// The price of `pick` (refreshes plus levels, in full bootstraps).
    fn cost(&self, relus: &[BudgetedRelu], pick: &[usize]) -> f64 {
        let r = i64::from(self.model.refresh_level);
        let lo = i64::from(self.model.min_input_level);
        let mut level: BTreeMap<ValueId, i64> = BTreeMap::new();
        let mut total = 0.0;
        for (id, operands, walk) in &self.steps {
            let input = operands.iter().filter_map(|v| level.get(v)).copied().min();
            let price = operands
                .first()
                .and_then(|v| self.price.get(v))
                .copied()
                .unwrap_or(1.0);
            // One segment of `d` levels from level `l`: a refresh first when it does not fit.
            let segment = |l: i64, d: i64, total: &mut f64| -> i64 {
                *total += price * LEVEL_PRICE * d as f64;
                if l < d + lo && d < r {
                    *total += price;
                    r - d
                } else {
                    l - d
                }
            };
            let out = match (walk, input) {
                (Walk::Input, _) => Some(i64::from(self.model.input_level)),
                (Walk::Plain, _) | (_, None) => None,
                (Walk::Free, Some(l)) => Some(l),
                (Walk::Levels(d), Some(l)) => Some(segment(l, i64::from(*d), &mut total)),
                (Walk::Relu { k, raw }, Some(l)) => {
                    let stages = relus
                        .get(*k)
                        .and_then(|rl| rl.rungs.get(pick.get(*k).copied().unwrap_or(0)))
                        .map(|rung| rung.stages.clone())
                        .unwrap_or_default();
                    Some(self.relu_walk(l, &stages, *raw, price, &mut total))
                }
                (Walk::Stages(stages), Some(l)) => {
                    Some(self.relu_walk(l, stages, false, price, &mut total))
                }
            };
            if let Some(o) = out {
                level.insert(ValueId::of(*id), o);
            }
        }
        total
    }

    /// The level after a CompG ReLU with these stages from level `l` (its input's); adds its price.
    /// The last stage is fused with the product by `(M/2) u` when that ends higher
    /// (`manage-scales`: fused `min(L_u - 1, L_x) - d`, unfused `min(L_u - 1, L_x - d) - 1`); when
    /// even that is below the lowest level a refresh takes, `u` is refreshed too.
    fn relu_walk(&self, l: i64, stages: &[u32], raw: bool, price: f64, total: &mut f64) -> i64 {
        let r = i64::from(self.model.refresh_level);
        let lo = i64::from(self.model.min_input_level);
        let (mut x, mut lu) = (l, l);
        let (mut last_input, mut last_depth) = (l, 0);
        let count = stages.len();
        for (i, &d) in stages.iter().enumerate() {
            let d = i64::from(d) + i64::from(raw && i == 0);
            *total += price * LEVEL_PRICE * d as f64;
            if x < d + lo {
                *total += price;
                x = r;
                if i == 0 {
                    lu = r;
                }
            }
            (last_input, last_depth) = (x, d);
            x = if i + 1 < count {
                x - d
            } else if count == 1 {
                x - d - 1
            } else {
                let fused = (lu - 1).min(x) - d;
                let unfused = (lu - 1).min(x - d) - 1;
                fused.max(unfused)
            };
        }
        if x < lo {
            // The final products' operand `u` is refreshed as well.
            *total += price;
            x = (r - 1).min(last_input) - last_depth;
        }
        x
    }

    /// From `start` (meeting the targets), moves of one ReLU by up to [`SEARCH_STEPS`] rungs, or of
    /// one looser and another tighter, taking the cheapest move that keeps the targets until none is
    /// cheaper. A rung's effect is measured only when a move to it would be cheaper.
    fn search(
        &self,
        relus: &mut Vec<BudgetedRelu>,
        start: Vec<usize>,
        mut measure: impl FnMut(&mut Vec<BudgetedRelu>, usize, usize) -> Result<(), CompileError>,
        excess: impl Fn(&[BudgetedRelu], &[usize]) -> f64,
    ) -> Result<Vec<usize>, CompileError> {
        let mut pick = start;
        let mut now = self.cost(relus, &pick);
        loop {
            let n = relus.len();
            let mut moves: Vec<Vec<(usize, i64)>> = Vec::new();
            let steps = || (-SEARCH_STEPS..=SEARCH_STEPS).filter(|&a| a != 0);
            for k in 0..n {
                for a in steps() {
                    moves.push(vec![(k, a)]);
                    for j in k + 1..n {
                        for b in steps() {
                            moves.push(vec![(k, a), (j, b)]);
                        }
                    }
                }
            }
            let mut candidates: Vec<(f64, Vec<usize>)> = moves
                .iter()
                .filter_map(|mv| {
                    let mut next = pick.clone();
                    for &(k, a) in mv {
                        let i = i64::try_from(next[k]).ok()? + a;
                        let i = usize::try_from(i).ok()?;
                        if i >= relus[k].rungs.len() {
                            return None;
                        }
                        next[k] = i;
                    }
                    let c = self.cost(relus, &next);
                    (c < now - 1e-9).then_some((c, next))
                })
                .collect();
            candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut taken = None;
            for (c, next) in candidates {
                for (k, &i) in next.iter().enumerate() {
                    measure(relus, k, i)?;
                }
                if excess(relus, &next) <= 0.0 {
                    taken = Some((c, next));
                    break;
                }
            }
            match taken {
                Some((c, next)) => {
                    now = c;
                    pick = next;
                }
                None => return Ok(pick),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fhec_ir::plan::CtOp;

    /// Pseudo-random values in [-1, 1) (xorshift), as the test utilities make them.
    fn values(seed: u64, n: usize) -> Vec<f64> {
        crate::testutil::pseudo_random(seed, n)
    }

    #[test]
    fn the_correction_cancels_the_mean_error_per_channel() {
        // A [2, 3, 4] input over 5 frames; CompG n=3 dg=2 df=2 on M = 2 errs visibly near 0.
        let sign = fhec_approx::CompG::new(3, 2, 2).unwrap();
        let relu = CompgRelu::with_sign(sign, 2.0, 0.5).unwrap();
        let frames: Vec<Tensor> = (0..5)
            .map(|f| Tensor::new(vec![2, 3, 4], values(7 + f, 24)).unwrap())
            .collect();
        let inner = correction_inner(&[2, 3, 4]);
        assert_eq!(inner, 12, "one group per channel of [C, H, W]");
        assert_eq!(
            correction_inner(&[1, 40]),
            1,
            "per element of a flat tensor"
        );
        let c = fit_correction(&relu, &frames, inner).unwrap();
        assert_eq!(c.len(), 2);
        for (g, &cg) in c.iter().enumerate() {
            // CompG's ReLU errs by -M u (1 - p(u)) / 2 <= 0, so the correction is positive.
            assert!(cg > 0.0, "channel {g}: correction {cg}");
            // After the correction the channel's mean error over the fit frames is 0 (to rounding);
            // the reference is f64::max(y, 0).
            let mut sum = 0.0;
            for f in &frames {
                let approx = relu.eval_slice(&f.data).unwrap();
                for i in g * inner..(g + 1) * inner {
                    sum += approx[i] + cg - f.data[i].max(0.0);
                }
            }
            assert!(sum.abs() <= 1e-12, "channel {g}: mean error left {sum:e}");
        }
    }

    #[test]
    fn per_element_values_land_on_valid_slots_only() {
        // Two channels of 2 x 3 in a gapped layout (column step 2, row step 8) in one ciphertext of
        // period 32: channel 1 starts at slot 1 (multiplexed into channel 0's gaps).
        let params = fhec_ir::ckks_params::CkksParamsLiteral::preset("N16_L30").unwrap();
        let mut b = CircuitBuilder::new(crate::passes::select_conv::scratch_plan(&params));
        let x = b.emit(CtOp::Input { input: 0, ct: 0 });
        let layout = GridLayout {
            cts: vec![x],
            channels: 2,
            height: 2,
            width: 3,
            row_step: 8,
            col_step: 2,
            places: vec![
                super::super::layout::ChannelPlace { ct: 0, base: 0 },
                super::super::layout::ChannelPlace { ct: 0, base: 1 },
            ],
            replica_period: 32,
        };
        layout.validate(32).unwrap();
        let out = add_per_element(&mut b, &layout, |e| 1.0 + e as f64, "t");
        let plan = b.finish();
        let (CtOp::AddPlain { c, .. }, Some(&y)) =
            (plan.instrs.last().unwrap().op.clone(), out.cts.first())
        else {
            panic!("expected one plaintext addition");
        };
        assert_eq!(plan.instrs.last().unwrap().out, y);
        let data = plan.constants[c.0 as usize].data.expand();
        assert_eq!(data.len(), 32);
        let mut expected = vec![0.0; 32];
        for ch in 0..2 {
            for row in 0..2 {
                for col in 0..3 {
                    let (_, s) = layout.slot(ch, row, col);
                    expected[s] = 1.0 + (ch * 6 + row * 3 + col) as f64;
                }
            }
        }
        let got: Vec<f64> = data.iter().map(|v| v.re).collect();
        assert_eq!(got, expected);
    }
}
