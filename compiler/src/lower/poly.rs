//! Emits an fhec-approx evaluation plan (a straight-line program of products, constant products and
//! additions over one input) as ciphertext ops. Depth and product counts are those of the plan; the
//! later passes add the rescales and relinearisations.

use fhec_approx::{EvalPlan, Step};
use fhec_ir::plan::CtId;

use super::builder::CircuitBuilder;
use crate::error::CompileError;

/// An emitted plan: the ciphertext holding its output, and its checkpoints (stage boundaries) as
/// (ciphertext, levels of the stage starting there).
#[derive(Debug)]
pub struct EmittedPlan {
    pub out: CtId,
    pub checkpoints: Vec<(CtId, u32)>,
}

fn bad_value(node: &str, v: usize) -> CompileError {
    CompileError::Approx {
        node: node.to_string(),
        message: format!("evaluation plan uses value {v} before defining it"),
    }
}

/// Emits `plan` on input `x`.
pub fn emit_eval_plan(
    b: &mut CircuitBuilder,
    x: CtId,
    plan: &EvalPlan,
    node: &str,
) -> Result<EmittedPlan, CompileError> {
    let mut vals: Vec<CtId> = Vec::with_capacity(plan.steps.len() + 1);
    vals.push(x);
    emit_steps(b, &mut vals, &plan.steps, node)?;
    let checkpoints = checkpoints_on(&vals, plan, node)?;
    let out = vals
        .get(plan.output)
        .copied()
        .ok_or_else(|| bad_value(node, plan.output))?;
    Ok(EmittedPlan { out, checkpoints })
}

/// Emits the first `count` steps of `plan` on input `x`; returns the values (the input's first).
pub fn emit_plan_head(
    b: &mut CircuitBuilder,
    x: CtId,
    plan: &EvalPlan,
    count: usize,
    node: &str,
) -> Result<Vec<CtId>, CompileError> {
    let mut vals = vec![x];
    emit_steps(
        b,
        &mut vals,
        plan.steps.get(..count).unwrap_or(&plan.steps),
        node,
    )?;
    Ok(vals)
}

/// The checkpoints of `plan` on emitted values `vals`.
pub fn checkpoints_on(
    vals: &[CtId],
    plan: &EvalPlan,
    node: &str,
) -> Result<Vec<(CtId, u32)>, CompileError> {
    plan.checkpoints
        .iter()
        .map(|c| {
            vals.get(c.value)
                .map(|&ct| (ct, c.stage_depth))
                .ok_or_else(|| bad_value(node, c.value))
        })
        .collect()
}

/// Emits the steps after the first `vals.len() - 1` of `plan` (those are already emitted, their
/// values in `vals`); returns the ciphertext of its output.
pub fn emit_plan_tail(
    b: &mut CircuitBuilder,
    vals: &[CtId],
    plan: &EvalPlan,
    node: &str,
) -> Result<CtId, CompileError> {
    let mut vals = vals.to_vec();
    let from = vals.len() - 1;
    emit_steps(b, &mut vals, plan.steps.get(from..).unwrap_or(&[]), node)?;
    vals.get(plan.output)
        .copied()
        .ok_or_else(|| bad_value(node, plan.output))
}

/// Emits `steps`, appending each one's value to `vals`.
fn emit_steps(
    b: &mut CircuitBuilder,
    vals: &mut Vec<CtId>,
    steps: &[Step],
    node: &str,
) -> Result<(), CompileError> {
    let bad = |v: usize| bad_value(node, v);
    for step in steps {
        let get = |v: usize| vals.get(v).copied().ok_or_else(|| bad(v));
        let out = match *step {
            Step::Mul { a, b: c } => {
                let (a, c) = (get(a)?, get(c)?);
                b.mul_ct(a, c)
            }
            Step::MulConst { a, c } => {
                let a = get(a)?;
                b.mul_const(a, c)
            }
            Step::Add { a, b: c } => {
                let (a, c) = (get(a)?, get(c)?);
                b.add(a, c)
            }
            Step::Sub { a, b: c } => {
                let (a, c) = (get(a)?, get(c)?);
                b.sub(a, c)
            }
            Step::AddConst { a, c } => {
                let a = get(a)?;
                b.emit(fhec_ir::plan::CtOp::AddConst { x: a, value: c })
            }
        };
        vals.push(out);
    }
    Ok(())
}
