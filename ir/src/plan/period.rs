//! Slot periods of plan values: for every value, a block length p (a power of two dividing the slot
//! count) with `v[s] = v[s mod p]` for every slot s, proven from the ops.
//!
//! Why: a value whose slots repeat every p slots is, as a CKKS plaintext, a polynomial in X^(N/2p) (a
//! sparse packing of p slots), so a bootstrap of it only needs a circuit for p slots (smaller
//! CoeffsToSlots / SlotsToCoeffs after a trace). The compiler picks such circuits from these periods
//! and the verifier checks them.
//!
//! Rules (all periods divide the slot count, which is a power of two, so lcm = max):
//! - an input ciphertext has its signature's `period`;
//! - rotations, conjugation, negation, scalar ops, relinearisation, rescaling, level drops and
//!   bootstraps keep the period (a cyclic rotation of a p-periodic vector over a multiple of p slots
//!   is p-periodic);
//! - a binary op or a product with a constant has the larger of its operands' periods (a constant's
//!   period is its `len`);
//! - except a fold: `x + rot(x, r)` with x of period p and r = p/2 (mod p) has period p/2, since
//!   y[s + p/2] = x[s + p/2] + x[s + p] = y[s]. This is how a matrix-vector product with fewer outputs
//!   than inputs ends (its rotate-and-add folds), which is what makes the dense layers' values short.
//!
//! The result is an upper bound: a value may repeat more often than proven (say, a product of two
//! vectors that are each not periodic but whose product is).

use std::collections::HashMap;

use super::error::PlanError;
use super::format::{CtId, CtOp, Plan};

/// The proven period of every value of `plan`, in definition order. A value used before its definition
/// is `PlanError::Undefined` (as the verifier reports it).
pub fn value_periods(plan: &Plan) -> Result<HashMap<CtId, usize>, PlanError> {
    let slots = plan.slots.max(1);
    let mut period: HashMap<CtId, usize> = HashMap::with_capacity(plan.instrs.len());
    // Each rotation's input and step, to recognise folds.
    let mut rotation: HashMap<CtId, (CtId, i64)> = HashMap::new();
    for (index, ins) in plan.instrs.iter().enumerate() {
        let get = |v: CtId| {
            period.get(&v).copied().ok_or(PlanError::Undefined {
                index,
                op: ins.op.name(),
                value: v,
            })
        };
        let p = match ins.op {
            CtOp::Input { input, ct } => plan
                .inputs
                .get(input as usize)
                .and_then(|sig| sig.cts.get(ct as usize))
                .map_or(slots, |c| c.period),
            CtOp::Add { a, b } => {
                let (pa, pb) = (get(a)?, get(b)?);
                let folds = |x: CtId, px: usize, r: CtId| {
                    px >= 2
                        && rotation.get(&r).is_some_and(|&(input, steps)| {
                            input == x && steps.rem_euclid(px as i64) == (px / 2) as i64
                        })
                };
                if folds(a, pa, b) || folds(b, pb, a) {
                    pa.min(pb) / 2
                } else {
                    pa.max(pb)
                }
            }
            CtOp::Sub { a, b } | CtOp::MulCt { a, b } => get(a)?.max(get(b)?),
            CtOp::AddPlain { x, c } | CtOp::MulPlain { x, c, .. } => {
                let len = plan
                    .constants
                    .get(c.0 as usize)
                    .map_or(slots, |k| k.data.len());
                get(x)?.max(len)
            }
            CtOp::Rotate { x, .. }
            | CtOp::Conjugate { x }
            | CtOp::Neg { x }
            | CtOp::AddConst { x, .. }
            | CtOp::MulConst { x, .. }
            | CtOp::Relinearize { x }
            | CtOp::Rescale { x }
            | CtOp::DropLevel { x, .. }
            | CtOp::Bootstrap { x, .. } => get(x)?,
        };
        // A period that does not divide the slot count (a malformed signature or constant, which the
        // verifier refuses) proves nothing: fall back to the whole vector.
        let p = if p == 0 || !slots.is_multiple_of(p) {
            slots
        } else {
            p
        };
        if let CtOp::Rotate { x, steps, .. } = ins.op {
            rotation.insert(ins.out, (x, steps));
        }
        period.insert(ins.out, p);
    }
    Ok(period)
}

/// The smallest of `offered` slot counts that is a multiple of `period` (periods and slot counts are
/// powers of two, so: the smallest offered count >= period), or `None` when none is.
pub fn smallest_slot_count(period: usize, offered: &[usize]) -> Option<usize> {
    offered
        .iter()
        .copied()
        .filter(|&n| n > 0 && n.is_multiple_of(period.max(1)))
        .min()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smallest_count_is_the_least_multiple_offered() {
        let offered = [512, 1024, 32768, 256];
        assert_eq!(smallest_slot_count(300, &offered), None, "300 divides none");
        assert_eq!(smallest_slot_count(256, &offered), Some(256));
        assert_eq!(smallest_slot_count(512, &offered), Some(512));
        assert_eq!(smallest_slot_count(2048, &offered), Some(32768));
        assert_eq!(smallest_slot_count(65536, &offered), None);
    }
}
