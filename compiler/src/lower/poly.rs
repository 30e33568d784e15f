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

/// Emits `plan` on input `x`.
pub fn emit_eval_plan(
    b: &mut CircuitBuilder,
    x: CtId,
    plan: &EvalPlan,
    node: &str,
) -> Result<EmittedPlan, CompileError> {
    let mut vals: Vec<CtId> = Vec::with_capacity(plan.steps.len() + 1);
    vals.push(x);
    let bad = |v: usize| CompileError::Approx {
        node: node.to_string(),
        message: format!("evaluation plan uses value {v} before defining it"),
    };
    for step in &plan.steps {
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
    let checkpoints = plan
        .checkpoints
        .iter()
        .map(|c| {
            vals.get(c.value)
                .map(|&ct| (ct, c.stage_depth))
                .ok_or_else(|| bad(c.value))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let out = vals
        .get(plan.output)
        .copied()
        .ok_or_else(|| bad(plan.output))?;
    Ok(EmittedPlan { out, checkpoints })
}
