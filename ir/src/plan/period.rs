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
use super::format::{Constant, CtId, CtOp, Instr, Plan, TensorSignature};

/// The proven period of every value of `plan`, in definition order. A value used before its definition
/// is `PlanError::Undefined` (as the verifier reports it).
pub fn value_periods(plan: &Plan) -> Result<HashMap<CtId, usize>, PlanError> {
    periods_of(&plan.instrs, &plan.inputs, &plan.constants, plan.slots)
}

/// [`value_periods`] of an instruction list over a plan's inputs, constants and slot count (for a
/// compiler pass that holds the instructions apart from the plan).
pub fn periods_of(
    instrs: &[Instr],
    inputs: &[TensorSignature],
    constants: &[Constant],
    slots: usize,
) -> Result<HashMap<CtId, usize>, PlanError> {
    let mut tracker = PeriodTracker::new(inputs, constants, slots);
    for (index, ins) in instrs.iter().enumerate() {
        tracker.record(index, ins.out, &ins.op)?;
    }
    Ok(tracker.period)
}

/// The periods of values as they are defined, one instruction at a time (what [`periods_of`] runs,
/// and what a pass that emits instructions keeps beside them). Holds the input periods and constant
/// lengths it needs, not the plan.
#[derive(Clone, Debug)]
pub struct PeriodTracker {
    /// `input_periods[i][c]`: the period of ciphertext c of input i.
    input_periods: Vec<Vec<usize>>,
    constant_lens: Vec<usize>,
    slots: usize,
    period: HashMap<CtId, usize>,
    /// Each rotation's input and step, to recognise folds.
    rotation: HashMap<CtId, (CtId, i64)>,
}

impl PeriodTracker {
    pub fn new(inputs: &[TensorSignature], constants: &[Constant], slots: usize) -> Self {
        Self {
            input_periods: inputs
                .iter()
                .map(|s| s.cts.iter().map(|c| c.period).collect())
                .collect(),
            constant_lens: constants.iter().map(|c| c.data.len()).collect(),
            slots: slots.max(1),
            period: HashMap::new(),
            rotation: HashMap::new(),
        }
    }

    /// The proven period of a recorded value.
    pub fn get(&self, v: CtId) -> Option<usize> {
        self.period.get(&v).copied()
    }

    /// Records `out = op` (instruction `index`, for the error) and returns the period of `out`.
    pub fn record(&mut self, index: usize, out: CtId, op: &CtOp) -> Result<usize, PlanError> {
        let slots = self.slots;
        let get = |v: CtId| {
            self.period.get(&v).copied().ok_or(PlanError::Undefined {
                index,
                op: op.name(),
                value: v,
            })
        };
        let p = match *op {
            CtOp::Input { input, ct } => self
                .input_periods
                .get(input as usize)
                .and_then(|cts| cts.get(ct as usize))
                .copied()
                .unwrap_or(slots),
            CtOp::Add { a, b } => {
                let (pa, pb) = (get(a)?, get(b)?);
                let folds = |x: CtId, px: usize, r: CtId| {
                    px >= 2
                        && self.rotation.get(&r).is_some_and(|&(input, steps)| {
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
                let len = self
                    .constant_lens
                    .get(c.0 as usize)
                    .copied()
                    .unwrap_or(slots);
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
        if let CtOp::Rotate { x, steps, .. } = *op {
            self.rotation.insert(out, (x, steps));
        }
        self.period.insert(out, p);
        Ok(p)
    }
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
