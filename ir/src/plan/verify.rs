//! The plan verifier: recomputes every value's level, scale and degree from the ops and checks them
//! against the annotations, the modulus chain, the rotation set, liveness and the signatures.

use std::collections::{BTreeMap, BTreeSet};

use super::error::PlanError;
use super::format::{normalize_rotation, ConstData, CtId, CtOp, Plan, SlotRun};

/// Two log2 scales closer than this are equal (they are sums and differences of integers and of the
/// logs of small integers, so real mismatches are far larger).
pub const SCALE_EPSILON: f64 = 1e-6;

/// Bits of the modulus kept free above the scale at every level, for the message's magnitude and noise.
pub const SCALE_HEADROOM_BITS: f64 = 2.0;

/// What the verifier knows about one value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ValueFacts {
    pub level: u32,
    pub log_scale: f64,
    pub degree: u8,
}

/// Summary of a verified plan.
#[derive(Clone, Debug, PartialEq)]
pub struct VerifySummary {
    /// Facts for every value.
    pub values: BTreeMap<CtId, ValueFacts>,
    /// Levels consumed: the inputs' level minus the lowest level any value reaches (bootstraps aside).
    pub depth_used: u32,
    /// Largest number of values alive at once.
    pub peak_live: usize,
}

/// Checks the whole plan; returns the first problem found.
pub fn verify(plan: &Plan) -> Result<VerifySummary, PlanError> {
    plan.check_version()?;
    let slots = plan.slots;
    if slots == 0 || slots != 1usize << plan.params.log_slots {
        return Err(PlanError::Slots {
            slots,
            log_slots: plan.params.log_slots,
        });
    }
    for (i, c) in plan.constants.iter().enumerate() {
        let len = c.data.len();
        if len == 0 || !slots.is_multiple_of(len) {
            return Err(PlanError::ConstantPeriod {
                constant: super::PtId(i as u32),
                len,
                slots,
            });
        }
        if let ConstData::Runs { len, runs } = &c.data {
            for r in runs {
                r.check(*len).map_err(|message| PlanError::ConstantRun {
                    constant: super::PtId(i as u32),
                    message,
                })?;
            }
        }
    }
    let rotation_set: BTreeSet<i64> = plan.rotations.iter().copied().collect();
    for (k, &r) in plan.rotations.iter().enumerate() {
        let sorted = k == 0 || plan.rotations[k - 1] < r;
        if !(1..slots as i64).contains(&r) || !sorted {
            return Err(PlanError::UnusedRotation { steps: r });
        }
    }
    let output_values: BTreeSet<CtId> = plan
        .outputs
        .iter()
        .flat_map(|o| o.cts.iter().map(|c| c.value))
        .collect();

    let mut facts: BTreeMap<CtId, ValueFacts> = BTreeMap::new();
    let mut freed: BTreeSet<CtId> = BTreeSet::new();
    let mut used_rotations: BTreeSet<i64> = BTreeSet::new();
    let mut hoists: BTreeMap<u32, CtId> = BTreeMap::new();
    // Periods are only needed to check sparse-slot bootstraps.
    let periods = if plan.instrs.iter().any(|i| i.op.bootstrap_slots().is_some()) {
        Some(super::period::value_periods(plan)?)
    } else {
        None
    };
    let mut min_level = plan.max_level();
    let mut live = 0usize;
    let mut peak_live = 0usize;

    for (index, ins) in plan.instrs.iter().enumerate() {
        let op = ins.op.name();
        if let Some(node) = ins.node {
            if node as usize >= plan.nodes.len() {
                return Err(PlanError::UnknownNode {
                    index,
                    op,
                    node,
                    count: plan.nodes.len(),
                });
            }
        }
        let get = |v: CtId| -> Result<ValueFacts, PlanError> {
            if freed.contains(&v) {
                return Err(PlanError::UseAfterFree {
                    index,
                    op,
                    value: v,
                });
            }
            facts.get(&v).copied().ok_or(PlanError::Undefined {
                index,
                op,
                value: v,
            })
        };
        let need_linear = |v: CtId, f: ValueFacts| -> Result<(), PlanError> {
            if f.degree != 1 {
                return Err(PlanError::NotRelinearized {
                    index,
                    op,
                    value: v,
                });
            }
            Ok(())
        };
        if let Some(c) = ins.op.constant() {
            if c.0 as usize >= plan.constants.len() {
                return Err(PlanError::UnknownConstant {
                    index,
                    op,
                    constant: c,
                    count: plan.constants.len(),
                });
            }
        }
        let same_level_scale = |a: ValueFacts, b: ValueFacts| -> Result<(), PlanError> {
            if a.level != b.level {
                return Err(PlanError::OperandLevels {
                    index,
                    op,
                    a: a.level,
                    b: b.level,
                });
            }
            if (a.log_scale - b.log_scale).abs() > SCALE_EPSILON {
                return Err(PlanError::OperandScales {
                    index,
                    op,
                    a: a.log_scale,
                    b: b.log_scale,
                });
            }
            Ok(())
        };
        let computed = match ins.op {
            CtOp::Input { input, ct } => {
                let sig = plan
                    .inputs
                    .get(input as usize)
                    .and_then(|s| s.cts.get(ct as usize))
                    .ok_or_else(|| PlanError::UnknownValue {
                        what: format!("input instruction {index} (input {input}, ciphertext {ct})"),
                        value: ins.out,
                    })?;
                if sig.value != ins.out {
                    return Err(PlanError::UnknownValue {
                        what: format!("input {input} ciphertext {ct} signature"),
                        value: sig.value,
                    });
                }
                ValueFacts {
                    level: sig.level,
                    log_scale: sig.log_scale,
                    degree: 1,
                }
            }
            CtOp::Rotate { x, steps, hoist } => {
                let f = get(x)?;
                need_linear(x, f)?;
                let normalized = normalize_rotation(steps, slots);
                if normalized != 0 {
                    if !rotation_set.contains(&normalized) {
                        return Err(PlanError::MissingRotation {
                            index,
                            steps,
                            normalized,
                        });
                    }
                    used_rotations.insert(normalized);
                }
                if let Some(g) = hoist {
                    let first = *hoists.entry(g).or_insert(x);
                    if first != x {
                        return Err(PlanError::HoistGroup {
                            group: g,
                            first,
                            other: x,
                        });
                    }
                }
                f
            }
            CtOp::Conjugate { x } => {
                let f = get(x)?;
                need_linear(x, f)?;
                if !plan.needs_conjugation {
                    return Err(PlanError::MissingConjugation { index });
                }
                f
            }
            CtOp::Add { a, b } | CtOp::Sub { a, b } => {
                let (fa, fb) = (get(a)?, get(b)?);
                same_level_scale(fa, fb)?;
                ValueFacts {
                    degree: fa.degree.max(fb.degree),
                    ..fa
                }
            }
            CtOp::Neg { x } | CtOp::AddPlain { x, .. } | CtOp::AddConst { x, .. } => get(x)?,
            CtOp::MulPlain {
                x, pt_log_scale, ..
            }
            | CtOp::MulConst {
                x, pt_log_scale, ..
            } => {
                let f = get(x)?;
                ValueFacts {
                    log_scale: f.log_scale + pt_log_scale,
                    ..f
                }
            }
            CtOp::MulCt { a, b } => {
                let (fa, fb) = (get(a)?, get(b)?);
                need_linear(a, fa)?;
                need_linear(b, fb)?;
                if fa.level != fb.level {
                    return Err(PlanError::OperandLevels {
                        index,
                        op,
                        a: fa.level,
                        b: fb.level,
                    });
                }
                ValueFacts {
                    level: fa.level,
                    log_scale: fa.log_scale + fb.log_scale,
                    degree: 2,
                }
            }
            CtOp::Relinearize { x } => {
                let f = get(x)?;
                if f.degree != 2 {
                    return Err(PlanError::NeedlessRelinearize { index, value: x });
                }
                ValueFacts { degree: 1, ..f }
            }
            CtOp::Rescale { x } => {
                let f = get(x)?;
                if f.level == 0 {
                    return Err(PlanError::DepthExhausted {
                        index,
                        op,
                        value: x,
                        level: 0,
                        needed: 1,
                    });
                }
                let q = plan
                    .params
                    .log_q
                    .get(f.level as usize)
                    .copied()
                    .unwrap_or(0);
                ValueFacts {
                    level: f.level - 1,
                    log_scale: f.log_scale - f64::from(q),
                    ..f
                }
            }
            CtOp::DropLevel { x, levels } => {
                let f = get(x)?;
                if f.level < levels {
                    return Err(PlanError::DepthExhausted {
                        index,
                        op,
                        value: x,
                        level: f.level,
                        needed: levels,
                    });
                }
                ValueFacts {
                    level: f.level - levels,
                    ..f
                }
            }
            CtOp::Bootstrap { x, .. } => {
                let f = get(x)?;
                need_linear(x, f)?;
                let spec = plan
                    .bootstrap
                    .as_ref()
                    .ok_or(PlanError::NoBootstrapping { index })?;
                if let Some(n) = ins.op.bootstrap_slots() {
                    if !n.is_power_of_two() || n > slots {
                        return Err(PlanError::BootstrapSlots {
                            index,
                            value: x,
                            slots: n,
                            plan_slots: slots,
                        });
                    }
                    let period = periods
                        .as_ref()
                        .and_then(|p| p.get(&x).copied())
                        .unwrap_or(slots);
                    if !n.is_multiple_of(period) {
                        return Err(PlanError::SparseBootstrapPeriod {
                            index,
                            value: x,
                            slots: n,
                            period,
                        });
                    }
                }
                if f.level < spec.min_input_level {
                    return Err(PlanError::DepthExhausted {
                        index,
                        op,
                        value: x,
                        level: f.level,
                        needed: spec.min_input_level,
                    });
                }
                ValueFacts {
                    level: spec.output_level,
                    log_scale: f64::from(plan.params.log_default_scale),
                    degree: 1,
                }
            }
        };
        if computed.level != ins.level {
            return Err(PlanError::LevelMismatch {
                index,
                op,
                value: ins.out,
                annotated: ins.level,
                computed: computed.level,
            });
        }
        if (computed.log_scale - ins.log_scale).abs() > SCALE_EPSILON {
            return Err(PlanError::ScaleMismatch {
                index,
                op,
                value: ins.out,
                annotated: ins.log_scale,
                computed: computed.log_scale,
            });
        }
        let log_modulus: u32 = plan.params.log_q.iter().take(ins.level as usize + 1).sum();
        if ins.log_scale + SCALE_HEADROOM_BITS > f64::from(log_modulus) {
            return Err(PlanError::ScaleOverflow {
                index,
                op,
                log_scale: ins.log_scale,
                level: ins.level,
                log_modulus,
            });
        }
        if facts.insert(ins.out, computed).is_some() {
            return Err(PlanError::Redefined {
                index,
                value: ins.out,
            });
        }
        live += 1;
        peak_live = peak_live.max(live);
        min_level = min_level.min(ins.level);
        for &v in &ins.free_after {
            if !facts.contains_key(&v) {
                return Err(PlanError::Undefined {
                    index,
                    op,
                    value: v,
                });
            }
            if output_values.contains(&v) {
                return Err(PlanError::OutputFreed { index, value: v });
            }
            if !freed.insert(v) {
                return Err(PlanError::UseAfterFree {
                    index,
                    op,
                    value: v,
                });
            }
            live = live.saturating_sub(1);
        }
    }
    if let Some(&unused) = rotation_set.difference(&used_rotations).next() {
        return Err(PlanError::UnusedRotation { steps: unused });
    }

    let check_layout = |what: &str, period: usize, runs: &[SlotRun]| -> Result<(), PlanError> {
        let max_slot = runs
            .iter()
            .map(|r| r.slot_start + r.slot_step * r.count.saturating_sub(1))
            .max()
            .unwrap_or(0);
        if period == 0 || !slots.is_multiple_of(period) || (!runs.is_empty() && max_slot >= period)
        {
            return Err(PlanError::Layout {
                what: what.to_string(),
                period,
                slots,
                max_slot,
            });
        }
        Ok(())
    };
    let sigs = plan
        .inputs
        .iter()
        .map(|s| ("input", s))
        .chain(plan.outputs.iter().map(|s| ("output", s)))
        .chain(plan.blocks.iter().map(|b| ("block", &b.tensor)));
    for (kind, sig) in sigs {
        for c in &sig.cts {
            let what = format!("{kind} \"{}\"", sig.name);
            check_layout(&what, c.period, &c.runs)?;
            let f = facts.get(&c.value).ok_or_else(|| PlanError::UnknownValue {
                what: what.clone(),
                value: c.value,
            })?;
            if f.level != c.level || (f.log_scale - c.log_scale).abs() > SCALE_EPSILON {
                return Err(PlanError::SignatureMismatch {
                    what,
                    value: c.value,
                    annotated: c.level,
                    annotated_scale: c.log_scale,
                    level: f.level,
                    scale: f.log_scale,
                });
            }
        }
    }
    for d in &plan.domains {
        check_layout(&d.what, d.period, &d.runs)?;
        if !facts.contains_key(&d.value) {
            return Err(PlanError::UnknownValue {
                what: d.what.clone(),
                value: d.value,
            });
        }
    }
    let top = plan
        .inputs
        .iter()
        .flat_map(|s| s.cts.iter().map(|c| c.level))
        .max()
        .unwrap_or(min_level);
    let depth_used = top.saturating_sub(min_level);
    Ok(VerifySummary {
        values: facts,
        depth_used,
        peak_live,
    })
}
