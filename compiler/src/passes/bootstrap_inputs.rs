//! Bootstrap inputs scaled into the declared range (part of `manage-scales`, after placement).
//!
//! EvalMod reduces the coefficients t = Delta a of the message polynomial modulo q_0, and leaves a
//! systematic relative error of c (t / q_0)^p per coefficient: the arcsine-corrected sine
//! `EVALMOD_QUINTIC (t / q_0)^4` (BOOT_N16_L10), the sine alone `EVALMOD_CUBIC (t / q_0)^2`
//! (BOOT_N16_L14), as the plan's `BootstrapSpec::evalmod_error` says
//! (`fhec_ir::plan::simulate::evalmod_model_of`, which the simulator applies; checked against the
//! runtime in tests/tests/compiler_bootstrap_inputs.rs). Labelling a bootstrap input at Delta / B
//! instead of Delta keeps the message and makes its coefficients B times smaller, so that error
//! drops by B^p; the runtime's bootstrap returns t / (input scale), i.e. the message again at Delta,
//! and nothing after it changes. But the bootstrap's own noise (absolute at its input label,
//! `BootstrapSpec::noise`: ~2^-20 at the BOOT presets) grows by B. Per bootstrap, with e the simulated
//! EvalMod error at the waterline on the calibration frames, B minimises e / B^p + noise B:
//! B = (p e / noise)^(1/(p+1)), at most the input's bound over the declared range
//! (`BootstrapSpec::max_abs_input`); below 1.05 nothing is done. A message spread over many slots has
//! small coefficients (the bundled models' refreshes at BOOT_N16_L10: e ~ 1e-9 or less), so it is
//! left at the waterline; a large structured one (a constant, a replicated few values) is scaled.
//!
//! The label is lowered without a level where the input is a sum of plaintext or constant products
//! used nowhere else (the lazily rescaled end of a polynomial or matvec): each such product's factor
//! is encoded at 2^-log2(B) of its scale, and every value between it and the bootstrap carries the
//! lower label. Otherwise a product by 1 encoded at q_l / B and a rescale do it, when a level is left;
//! a bootstrap input at level 0 that cannot be folded stays as it is (counted in the report).

use std::collections::HashMap;

use rayon::prelude::*;
use serde::Serialize;

use fhec_ir::plan::{simulate, CtId, CtOp, Instr, Plan};

use crate::error::CompileError;

/// Calibration frames simulated to bound the bootstrap inputs.
pub const BOUND_FRAMES: usize = 2;

/// A plaintext factor is not encoded below this scale (its rounding is then 2^-24 of a unit).
const MIN_FACTOR_LOG_SCALE: f64 = 24.0;

/// Below this factor a bootstrap input is left at its label.
const MIN_FACTOR: f64 = 1.05;

/// What the scaling did (for the report).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BootstrapInputs {
    pub bootstraps: usize,
    /// Inputs whose bound exceeded the declared range: labelled lower by folding into their
    /// products, by an inserted product and rescale, or left (no level and nothing to fold into).
    pub folded: usize,
    pub inserted: usize,
    pub unscaled: usize,
    /// The largest input bound (margin included) before scaling, and the largest |m| / B after.
    pub max_bound: f64,
    pub max_scaled: f64,
    /// The largest factor B applied (1: none).
    pub max_factor: f64,
    /// The largest simulated EvalMod error of one bootstrap at the waterline, and what the chosen
    /// factors leave of it plus their amplified noise (the predicted worst refresh error).
    pub max_evalmod_error: f64,
    pub max_predicted_error: f64,
}

/// Values read by the plan's outputs or more than one operand: their label must not change.
fn use_counts(plan: &Plan) -> HashMap<CtId, usize> {
    let mut uses: HashMap<CtId, usize> = HashMap::new();
    for ins in &plan.instrs {
        for v in ins.op.operands() {
            *uses.entry(v).or_insert(0) += 1;
        }
    }
    for sig in &plan.outputs {
        for c in &sig.cts {
            *uses.entry(c.value).or_insert(0) += 2;
        }
    }
    uses
}

/// The instructions whose label drops when `v`'s does (`v`'s cone of single-use, scale-linear ops
/// down to plaintext or constant products), or None when some path ends elsewhere.
fn cone(
    v: CtId,
    k: f64,
    instrs: &[Instr],
    def: &HashMap<CtId, usize>,
    uses: &HashMap<CtId, usize>,
    out: &mut Vec<usize>,
) -> bool {
    let Some(&i) = def.get(&v) else {
        return false;
    };
    if uses.get(&v).copied().unwrap_or(0) != 1 {
        return false;
    }
    let mark = out.len();
    let ok = match instrs[i].op {
        CtOp::MulPlain { pt_log_scale, .. } | CtOp::MulConst { pt_log_scale, .. } => {
            pt_log_scale - k >= MIN_FACTOR_LOG_SCALE
        }
        CtOp::MulCt { a, b } => {
            a != b
                && (cone(a, k, instrs, def, uses, out) || {
                    out.truncate(mark);
                    cone(b, k, instrs, def, uses, out)
                })
        }
        CtOp::Add { a, b } | CtOp::Sub { a, b } => {
            a != b && cone(a, k, instrs, def, uses, out) && cone(b, k, instrs, def, uses, out)
        }
        CtOp::Rescale { x }
        | CtOp::DropLevel { x, .. }
        | CtOp::Relinearize { x }
        | CtOp::Neg { x }
        | CtOp::Conjugate { x }
        | CtOp::AddConst { x, .. }
        | CtOp::AddPlain { x, .. }
        | CtOp::Rotate { x, hoist: None, .. } => cone(x, k, instrs, def, uses, out),
        _ => false,
    };
    if ok {
        out.push(i);
    } else {
        out.truncate(mark);
    }
    ok
}

/// Labels every bootstrap input of `plan` at the waterline over the factor that minimises its
/// predicted refresh error (module doc), measured over `frames` (per frame, the flat inputs) with
/// the bound and the error widened by `margin` (the error as its (p + 1)-th power).
pub fn scale_bootstrap_inputs(
    plan: &mut Plan,
    frames: &[Vec<Vec<f64>>],
    margin: f64,
) -> Result<BootstrapInputs, CompileError> {
    let Some(spec) = plan.bootstrap.clone() else {
        return Ok(BootstrapInputs::default());
    };
    let boots: Vec<usize> = plan
        .instrs
        .iter()
        .enumerate()
        .filter(|(_, i)| matches!(i.op, CtOp::Bootstrap { .. }))
        .map(|(k, _)| k)
        .collect();
    let mut summary = BootstrapInputs {
        bootstraps: boots.len(),
        max_factor: 1.0,
        ..BootstrapInputs::default()
    };
    if boots.is_empty() || frames.is_empty() {
        return Ok(summary);
    }
    let sims = frames
        .par_iter()
        .map(|f| simulate(plan, f).map(|s| (s.bootstrap_input_max_abs, s.bootstrap_evalmod_error)))
        .collect::<Result<Vec<_>, _>>()?;
    let worst = |j: usize, evalmod: bool| {
        sims.iter()
            .filter_map(|(m, e)| if evalmod { e.get(j) } else { m.get(j) })
            .copied()
            .fold(0.0, f64::max)
    };
    let range = spec.max_abs_input.max(f64::MIN_POSITIVE);
    let def: HashMap<CtId, usize> = plan
        .instrs
        .iter()
        .enumerate()
        .map(|(k, i)| (i.out, k))
        .collect();
    let uses = use_counts(plan);
    let mut next = plan.instrs.iter().map(|i| i.out.0 + 1).max().unwrap_or(0);
    // Label drops (instruction -> bits) and, per bootstrap, the product and rescale inserted before it.
    let mut drops: HashMap<usize, f64> = HashMap::new();
    let mut inserts: HashMap<usize, [Instr; 2]> = HashMap::new();
    // The error's power in the coefficient: the absolute error grows as the bound's p + 1-th power.
    let power = spec.evalmod_error.power();
    for (j, &bi) in boots.iter().enumerate() {
        let b = margin * worst(j, false);
        let e = margin.powi(power + 1) * worst(j, true);
        summary.max_bound = summary.max_bound.max(b);
        summary.max_evalmod_error = summary.max_evalmod_error.max(e);
        let noise = spec.noise_over(plan.instrs[bi].op.bootstrap_slots());
        let factor = (f64::from(power) * e / noise)
            .powf(1.0 / f64::from(power + 1))
            .min(b / range);
        if factor < MIN_FACTOR {
            summary.max_scaled = summary.max_scaled.max(b / margin);
            summary.max_predicted_error = summary.max_predicted_error.max(e + noise);
            continue;
        }
        let k = factor.log2();
        let CtOp::Bootstrap { x, slots } = plan.instrs[bi].op else {
            continue;
        };
        let mut cone_of = Vec::new();
        if cone(x, k, &plan.instrs, &def, &uses, &mut cone_of) {
            for i in cone_of {
                drops.insert(i, k);
            }
            summary.folded += 1;
        } else {
            let Some(&xi) = def.get(&x) else { continue };
            let xs = &plan.instrs[xi];
            if xs.level == 0 {
                summary.unscaled += 1;
                summary.max_scaled = summary.max_scaled.max(b / margin);
                summary.max_predicted_error = summary.max_predicted_error.max(e + noise);
                continue;
            }
            let q = f64::from(plan.params.log_q[xs.level as usize]);
            let pt = q - k;
            let product = Instr {
                out: CtId(next),
                op: CtOp::MulConst {
                    x,
                    value: 1.0,
                    pt_log_scale: pt,
                },
                level: xs.level,
                log_scale: xs.log_scale + pt,
                node: plan.instrs[bi].node,
                free_after: Vec::new(),
            };
            let rescale = Instr {
                out: CtId(next + 1),
                op: CtOp::Rescale { x: CtId(next) },
                level: xs.level - 1,
                log_scale: xs.log_scale + pt - q,
                node: plan.instrs[bi].node,
                free_after: Vec::new(),
            };
            next += 2;
            plan.instrs[bi].op = CtOp::bootstrap_over(rescale.out, slots);
            inserts.insert(bi, [product, rescale]);
            summary.inserted += 1;
        }
        summary.max_scaled = summary.max_scaled.max(b / margin / factor);
        summary.max_factor = summary.max_factor.max(factor);
        summary.max_predicted_error = summary
            .max_predicted_error
            .max(e / factor.powi(power) + noise * factor);
    }
    for (&i, &k) in &drops {
        let ins = &mut plan.instrs[i];
        ins.log_scale -= k;
        if let CtOp::MulPlain { pt_log_scale, .. } | CtOp::MulConst { pt_log_scale, .. } =
            &mut ins.op
        {
            *pt_log_scale -= k;
        }
    }
    if !inserts.is_empty() {
        let old = std::mem::take(&mut plan.instrs);
        plan.instrs.reserve(old.len() + 2 * inserts.len());
        for (k, ins) in old.into_iter().enumerate() {
            if let Some(pair) = inserts.remove(&k) {
                plan.instrs.extend(pair);
            }
            plan.instrs.push(ins);
        }
    }
    // Block markers state their values' labels.
    let label: HashMap<CtId, f64> = plan.instrs.iter().map(|i| (i.out, i.log_scale)).collect();
    for blk in &mut plan.blocks {
        for c in &mut blk.tensor.cts {
            if let Some(&s) = label.get(&c.value) {
                c.log_scale = s;
            }
        }
    }
    Ok(summary)
}
