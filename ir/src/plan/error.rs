//! Errors of the plan format, verifier and simulator.

use super::format::{CtId, PtId};

/// Everything that can be wrong with a plan, or go wrong reading or simulating one.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    #[error("plan format version {found} is not supported (this build reads version {supported}); recompile the model")]
    Version { found: u32, supported: u32 },
    #[error("plan (de)serialisation failed: {message}")]
    Serde { message: String },
    #[error("binary plan is malformed: {message}")]
    Binary { message: String },
    #[error("instruction {index} ({op}) uses {value}, which is not defined before it")]
    Undefined {
        index: usize,
        op: &'static str,
        value: CtId,
    },
    #[error("instruction {index} ({op}) uses {value} after it was freed")]
    UseAfterFree {
        index: usize,
        op: &'static str,
        value: CtId,
    },
    #[error("instruction {index} redefines {value}")]
    Redefined { index: usize, value: CtId },
    #[error("instruction {index} ({op}) uses constant {constant}, but the plan has only {count} constants")]
    UnknownConstant {
        index: usize,
        op: &'static str,
        constant: PtId,
        count: usize,
    },
    #[error("constant {constant} has a bad run: {message}; the plan file is corrupt or was written by a buggy compiler")]
    ConstantRun { constant: PtId, message: String },
    #[error("constant {constant} has period {len}, which does not divide the {slots} slots")]
    ConstantPeriod {
        constant: PtId,
        len: usize,
        slots: usize,
    },
    #[error("instruction {index} ({op}) defines {value} at level {annotated}, but its operands give level {computed}")]
    LevelMismatch {
        index: usize,
        op: &'static str,
        value: CtId,
        annotated: u32,
        computed: u32,
    },
    #[error("instruction {index} ({op}) defines {value} at scale 2^{annotated}, but its operands give 2^{computed}")]
    ScaleMismatch {
        index: usize,
        op: &'static str,
        value: CtId,
        annotated: f64,
        computed: f64,
    },
    #[error(
        "instruction {index} ({op}): operands at different levels ({a} and {b}); insert drop_level"
    )]
    OperandLevels {
        index: usize,
        op: &'static str,
        a: u32,
        b: u32,
    },
    #[error(
        "instruction {index} ({op}): operands at different scales (2^{a} and 2^{b}); rescale first"
    )]
    OperandScales {
        index: usize,
        op: &'static str,
        a: f64,
        b: f64,
    },
    #[error("instruction {index} ({op}) needs level >= {needed} but its input {value} is at level {level}: depth exhausted")]
    DepthExhausted {
        index: usize,
        op: &'static str,
        value: CtId,
        level: u32,
        needed: u32,
    },
    #[error("instruction {index} ({op}): scale 2^{log_scale} leaves no room in the modulus of level {level} (2^{log_modulus})")]
    ScaleOverflow {
        index: usize,
        op: &'static str,
        log_scale: f64,
        level: u32,
        log_modulus: u32,
    },
    #[error("instruction {index} rotates by {steps} (normalised {normalized}), which is not in the plan's rotation set")]
    MissingRotation {
        index: usize,
        steps: i64,
        normalized: i64,
    },
    #[error("the rotation set lists {steps}, which no instruction uses (or it is not normalised into 1..slots)")]
    UnusedRotation { steps: i64 },
    #[error("instruction {index} conjugates but the plan does not declare needs_conjugation")]
    MissingConjugation { index: usize },
    #[error("instruction {index} ({op}) takes {value} of degree 2; relinearize it first")]
    NotRelinearized {
        index: usize,
        op: &'static str,
        value: CtId,
    },
    #[error("instruction {index} relinearizes {value}, which is already of degree 1")]
    NeedlessRelinearize { index: usize, value: CtId },
    #[error("hoist group {group} rotates different inputs ({first} and {other})")]
    HoistGroup {
        group: u32,
        first: CtId,
        other: CtId,
    },
    #[error("instruction {index} bootstraps but the plan's parameters declare no bootstrapping")]
    NoBootstrapping { index: usize },
    #[error("instruction {index} bootstraps {value} over {slots} slots, but a bootstrap's slot count must be a power of two of at most the plan's {plan_slots} slots; recompile the model")]
    BootstrapSlots {
        index: usize,
        value: CtId,
        slots: usize,
        plan_slots: usize,
    },
    #[error("instruction {index} bootstraps {value} over {slots} slots, but the value is only proven to repeat every {period} slots (the period must divide the slot count, else the trace mixes distinct slots); recompile the model")]
    SparseBootstrapPeriod {
        index: usize,
        value: CtId,
        slots: usize,
        period: usize,
    },
    #[error("instruction {index} ({op}) refers to node {node}, but the plan has only {count} node names")]
    UnknownNode {
        index: usize,
        op: &'static str,
        node: u32,
        count: usize,
    },
    #[error("{what} refers to {value}, which the plan never defines")]
    UnknownValue { what: String, value: CtId },
    #[error("{what} says {value} is at level {annotated} / scale 2^{annotated_scale}, but the schedule gives level {level} / 2^{scale}")]
    SignatureMismatch {
        what: String,
        value: CtId,
        annotated: u32,
        annotated_scale: f64,
        level: u32,
        scale: f64,
    },
    #[error("{what}: layout period {period} does not divide {slots} slots, or a run reaches slot {max_slot} beyond it")]
    Layout {
        what: String,
        period: usize,
        slots: usize,
        max_slot: usize,
    },
    #[error("output {value} is freed by instruction {index}; outputs must stay live")]
    OutputFreed { index: usize, value: CtId },
    #[error("the plan has {slots} slots but params.log_slots = {log_slots}")]
    Slots { slots: usize, log_slots: u32 },
    #[error(
        "simulation input {index}: expected {expected} values for tensor \"{name}\", got {got}"
    )]
    SimInput {
        index: usize,
        name: String,
        expected: usize,
        got: usize,
    },
    #[error("simulation needs {expected} input tensors, got {got}")]
    SimInputCount { expected: usize, got: usize },
}
