//! The plan's data types (serde-serialised; JSON for inspection, [`super::binary`] for compact files).

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::ckks_params::CkksParamsLiteral;

/// The plan format version this crate writes and reads. Bump it on any change that an older reader
/// would misinterpret (new op, changed semantics, renamed field); see docs/plan-format.md.
pub const PLAN_FORMAT_VERSION: u32 = 2;

/// A ciphertext value of the plan (SSA: defined by exactly one instruction). Printed `%N`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct CtId(pub u32);

impl fmt::Display for CtId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "%{}", self.0)
    }
}

/// A plaintext constant of the plan (index into [`Plan::constants`]). Printed `cN`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PtId(pub u32);

impl fmt::Display for PtId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "c{}", self.0)
    }
}

/// The whole plan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Must equal [`PLAN_FORMAT_VERSION`] for this reader.
    pub format_version: u32,
    /// Name of the model the plan was compiled from (for reports).
    pub model_name: String,
    /// Hex digest of the model file and the compile options; keys made for one plan are refused by another.
    pub model_fingerprint: String,
    /// Path of the model as given to the compiler (lets `fhec simulate` find the reference model).
    #[serde(default)]
    pub source_model: Option<String>,
    /// The CKKS parameters the plan was scheduled for.
    pub params: CkksParamsLiteral,
    /// Present when the parameters support bootstrapping (the plan may then contain `Bootstrap`).
    pub bootstrap: Option<BootstrapSpec>,
    /// Number of slots of every ciphertext (2^params.log_slots). Rotations are cyclic over this count.
    pub slots: usize,
    /// How each model input is packed into fresh ciphertexts.
    pub inputs: Vec<TensorSignature>,
    /// Where each model output is found in the final ciphertexts.
    pub outputs: Vec<TensorSignature>,
    /// Plaintext slot vectors, referenced by `PtId` (their index here).
    pub constants: Vec<Constant>,
    /// The schedule, in execution order.
    pub instrs: Vec<Instr>,
    /// Every rotation step the plan uses, normalised into 1..slots, sorted, no duplicates.
    /// Conjugation needs its own key: `needs_conjugation` says whether it is used.
    pub rotations: Vec<i64>,
    pub needs_conjugation: bool,
    /// Values that end a named block of the model (for per-block error reports).
    pub blocks: Vec<BlockMarker>,
    /// Value ranges the approximations were fitted for; a cleartext executor reports values outside.
    pub domains: Vec<DomainCheck>,
    /// IR node names, referenced by [`Instr::node`] (diagnostics and reports).
    pub nodes: Vec<String>,
}

/// What bootstrapping gives when the parameters declare it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BootstrapSpec {
    /// Level of a bootstrapped ciphertext (levels left for computation).
    pub output_level: u32,
    /// The lowest level a ciphertext may have when it is bootstrapped.
    pub min_input_level: u32,
    /// Largest |slot value| the bootstrap handles accurately; inputs must be scaled into this range.
    pub max_abs_input: f64,
    /// EvalMod's systematic error, which the simulator applies (absent in plans written before it
    /// existed: the arcsine model they were made for).
    #[serde(default)]
    pub evalmod_error: EvalModError,
    /// The refresh's noise, absolute at its input's label (the mean error of the preset's measured
    /// precision), of a full-slot and of a sparse-slot bootstrap: what the compiler's bootstrap-input
    /// scaling trades EvalMod's error against, and what a prediction of the refresh error adds to it.
    /// Absent: BOOT_N16_L10's.
    #[serde(default = "default_bootstrap_noise")]
    pub noise: f64,
    #[serde(default = "default_sparse_bootstrap_noise")]
    pub sparse_noise: f64,
}

/// BOOT_N16_L10's full-slot refresh noise, absolute at the input's label: 20.07-21.08 bits measured
/// at 2^16 (docs/bootstrapping.md), so 2^-20 (27 bits at 2^11, where this overstates it).
pub const DEFAULT_BOOTSTRAP_NOISE: f64 = 9.5e-7;

/// BOOT_N16_L10's sparse-slot circuits' noise: 24.0-25.7 bits measured at 2^16 (S6..S10), so 2^-24
/// (fewer DFT stages amplify less).
pub const DEFAULT_SPARSE_BOOTSTRAP_NOISE: f64 = 6.0e-8;

fn default_bootstrap_noise() -> f64 {
    DEFAULT_BOOTSTRAP_NOISE
}

fn default_sparse_bootstrap_noise() -> f64 {
    DEFAULT_SPARSE_BOOTSTRAP_NOISE
}

/// The systematic error of a bootstrap's EvalMod, as the simulator applies it
/// (`simulate::evalmod_model_of`): a coefficient t = Delta a of the message polynomial comes back as
/// a (1 - c y^p), y = 2 pi t / q_0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalModError {
    /// The arcsine-corrected sine, arcsin3(sin y) = y - (3/40) y^5 + O(y^7): c = 3/40, p = 4
    /// (BOOT_N16_L10 and every plan written before this field existed).
    #[default]
    ArcsineQuintic,
    /// The sine alone, sin y = y - y^3 / 6 + O(y^5): c = 1/6, p = 2 (BOOT_N16_L14).
    SineCubic,
}

impl EvalModError {
    /// The power p of y in the relative error c y^p.
    pub fn power(self) -> i32 {
        match self {
            Self::ArcsineQuintic => 4,
            Self::SineCubic => 2,
        }
    }
}

impl BootstrapSpec {
    /// A bootstrap refreshing to `output_level` from any level >= `min_input_level`, for inputs up to
    /// `max_abs_input`, with the arcsine-corrected EvalMod's error model and BOOT_N16_L10's noise
    /// (what a plan without these fields means). Build specs with this (and set the error model
    /// with [`Self::with_error_model`]), not a struct literal.
    pub fn new(output_level: u32, min_input_level: u32, max_abs_input: f64) -> Self {
        Self {
            output_level,
            min_input_level,
            max_abs_input,
            evalmod_error: EvalModError::default(),
            noise: DEFAULT_BOOTSTRAP_NOISE,
            sparse_noise: DEFAULT_SPARSE_BOOTSTRAP_NOISE,
        }
    }

    /// This spec with another EvalMod error model and noise floors (full-slot, sparse-slot).
    pub fn with_error_model(
        self,
        evalmod_error: EvalModError,
        noise: f64,
        sparse_noise: f64,
    ) -> Self {
        Self {
            evalmod_error,
            noise,
            sparse_noise,
            ..self
        }
    }

    /// The refresh noise of a bootstrap over `slots` slots (`None`: full packing).
    pub fn noise_over(&self, slots: Option<usize>) -> f64 {
        if slots.is_some() {
            self.sparse_noise
        } else {
            self.noise
        }
    }
}

/// One run of slots holding evenly spaced tensor elements: for k in 0..count, slot
/// `slot_start + k*slot_step` holds flat (row-major) element `element_start + k*element_step`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotRun {
    pub slot_start: usize,
    pub slot_step: usize,
    pub element_start: usize,
    pub element_step: usize,
    pub count: usize,
}

/// The layout of (part of) a tensor in one ciphertext. Slots not named by a run hold values that the
/// plan ignores (an encryptor puts zeros there). The pattern repeats every `period` slots: an encryptor
/// fills slots 0..period from the runs and replicates that block across all slots; a decryptor reads the
/// runs in the first block. `period` divides the slot count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PackedCt {
    pub value: CtId,
    pub level: u32,
    pub log_scale: f64,
    pub period: usize,
    pub runs: Vec<SlotRun>,
}

/// An input or output tensor and the ciphertexts that hold it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TensorSignature {
    /// The model's name for the tensor.
    pub name: String,
    /// Its static shape (batch 1).
    pub shape: Vec<usize>,
    /// Every ciphertext holding elements of it; together the runs cover each element at least once.
    pub cts: Vec<PackedCt>,
}

/// Values of a plaintext constant. The vector is periodic: element `s` of the slot vector is
/// `data[s % len]`, and `len` divides the slot count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ConstData {
    Real(Vec<f64>),
    Complex {
        re: Vec<f64>,
        im: Vec<f64>,
    },
    /// A real vector of `len` values, zero except on strided runs (what a convolution's diagonals in a
    /// gapped layout are: one weight per channel on its valid output slots). Where runs overlap their
    /// values add up.
    Runs {
        len: usize,
        runs: Vec<ConstRun>,
    },
}

/// Slots `(start + k * step) % len` for `k < count` hold `values[k]`, or `values[0]` for every k when
/// `values` has one element. A run does not wrap onto itself: `(count - 1) * step < len`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConstRun {
    pub start: usize,
    pub step: usize,
    pub count: usize,
    pub values: Vec<f64>,
}

impl ConstRun {
    /// A run of one repeated value.
    pub fn uniform(start: usize, step: usize, count: usize, value: f64) -> Self {
        Self {
            start,
            step,
            count,
            values: vec![value],
        }
    }

    /// Value of element k of the run.
    pub fn value(&self, k: usize) -> f64 {
        match self.values.as_slice() {
            [v] => *v,
            vs => vs.get(k).copied().unwrap_or(0.0),
        }
    }

    /// Checks the run against the period `len`; `Err` says what is wrong.
    pub fn check(&self, len: usize) -> Result<(), String> {
        if self.step == 0 || self.count == 0 {
            return Err(format!(
                "run at {} has step {} and count {} (both must be >= 1)",
                self.start, self.step, self.count
            ));
        }
        if self.start >= len || (self.count - 1).saturating_mul(self.step) >= len {
            return Err(format!(
                "run at {} (step {}, count {}) does not fit in the period {len}",
                self.start, self.step, self.count
            ));
        }
        if self.values.len() != 1 && self.values.len() != self.count {
            return Err(format!(
                "run at {} has {} values for {} slots (need 1 or {})",
                self.start,
                self.values.len(),
                self.count,
                self.count
            ));
        }
        Ok(())
    }
}

impl ConstData {
    /// Length of the period.
    pub fn len(&self) -> usize {
        match self {
            ConstData::Real(v) => v.len(),
            ConstData::Complex { re, .. } => re.len(),
            ConstData::Runs { len, .. } => *len,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Slot `s` (periodic), as complex. For runs this scans every run; use [`ConstData::expand`] to
    /// read a whole vector.
    pub fn at(&self, s: usize) -> super::C64 {
        match self {
            ConstData::Real(v) => super::C64::real(v[s % v.len()]),
            ConstData::Complex { re, im } => super::C64::new(re[s % re.len()], im[s % im.len()]),
            ConstData::Runs { len, runs } => {
                let s = s % len;
                let mut acc = 0.0;
                for r in runs {
                    let d = (s + len - r.start % len) % len;
                    if r.step > 0 && d.is_multiple_of(r.step) && d / r.step < r.count {
                        acc += r.value(d / r.step);
                    }
                }
                super::C64::real(acc)
            }
        }
    }

    /// The period as a slot vector of `len()` values (runs expanded in one pass).
    pub fn expand(&self) -> Vec<super::C64> {
        match self {
            ConstData::Real(v) => v.iter().map(|&x| super::C64::real(x)).collect(),
            ConstData::Complex { re, im } => re
                .iter()
                .zip(im)
                .map(|(&a, &b)| super::C64::new(a, b))
                .collect(),
            ConstData::Runs { .. } => {
                let mut out = Vec::new();
                self.expand_into(&mut out);
                out
            }
        }
    }

    /// [`ConstData::expand`] into `out` (cleared first), reusing its allocation.
    pub fn expand_into(&self, out: &mut Vec<super::C64>) {
        out.clear();
        match self {
            ConstData::Runs { len, runs } => {
                out.resize(*len, super::C64::ZERO);
                for r in runs {
                    for k in 0..r.count {
                        let s = (r.start + k * r.step) % len;
                        out[s] = out[s] + super::C64::real(r.value(k));
                    }
                }
            }
            other => out.extend(other.expand()),
        }
    }

    /// The period of a real constant (`Real` or `Runs`) as `len()` f64 values into `out` (cleared
    /// first, allocation reused): runs summed in order from 0.0, exactly the real parts
    /// [`ConstData::expand_into`] gives. A `Complex` constant gives its real parts.
    pub fn expand_real_into(&self, out: &mut Vec<f64>) {
        out.clear();
        match self {
            ConstData::Real(v) => out.extend_from_slice(v),
            ConstData::Complex { re, .. } => out.extend_from_slice(re),
            ConstData::Runs { len, runs } => {
                if *len == 0 {
                    return;
                }
                out.resize(*len, 0.0);
                for r in runs {
                    // A checked run does not wrap (`(count - 1) * step < len`), but only a slot past
                    // the end wraps, so the modulo is needed only from there.
                    let start = r.start % len;
                    let direct = if r.step == 0 {
                        r.count
                    } else {
                        ((len - start).div_ceil(r.step)).min(r.count)
                    };
                    match r.values.as_slice() {
                        [v] => {
                            for k in 0..direct {
                                out[start + k * r.step] += *v;
                            }
                        }
                        _ => {
                            for k in 0..direct {
                                out[start + k * r.step] += r.value(k);
                            }
                        }
                    }
                    for k in direct..r.count {
                        let s = (r.start + k * r.step) % len;
                        out[s] += r.value(k);
                    }
                }
            }
        }
    }

    /// True if every value is real.
    pub fn is_real(&self) -> bool {
        matches!(self, ConstData::Real(_) | ConstData::Runs { .. })
    }

    /// Number of stored f64 values (the size of the constant in a plan file, runs' headers aside).
    pub fn stored_values(&self) -> usize {
        match self {
            ConstData::Real(v) => v.len(),
            ConstData::Complex { re, im } => re.len() + im.len(),
            ConstData::Runs { runs, .. } => runs.iter().map(|r| r.values.len()).sum(),
        }
    }
}

/// A plaintext constant: weights, a diagonal, a mask, a spectrum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Constant {
    /// What it is, for the printer (e.g. `fc1.diag3`).
    pub label: String,
    pub data: ConstData,
}

/// One step of the schedule. `out` is defined here; `level` and `log_scale` are the level and
/// log2(scale) of `out` as the compiler simulated them; `free_after` lists values whose last use is this
/// instruction (the executor may drop them once it has run).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instr {
    pub out: CtId,
    pub op: CtOp,
    pub level: u32,
    pub log_scale: f64,
    /// Index into [`Plan::nodes`]: the IR node this instruction implements.
    pub node: Option<u32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub free_after: Vec<CtId>,
}

/// The ciphertext operations. Semantics on the slot vector (what the simulator computes) and on the
/// {level, scale} annotations (what the verifier checks) are given per variant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum CtOp {
    /// Fresh ciphertext number `ct` of model input `input` (see [`Plan::inputs`]).
    Input { input: u32, ct: u32 },
    /// Left rotation: out[i] = x[(i + steps) mod slots]. Rotations sharing a `hoist` group have the same
    /// input and may share one key-switch decomposition (hoisting).
    Rotate {
        x: CtId,
        steps: i64,
        hoist: Option<u32>,
    },
    /// Complex conjugation of every slot.
    Conjugate { x: CtId },
    /// Slot-wise a + b; same level and scale.
    Add { a: CtId, b: CtId },
    /// Slot-wise a - b; same level and scale.
    Sub { a: CtId, b: CtId },
    /// Slot-wise -x.
    Neg { x: CtId },
    /// x + constant, the constant encoded at x's level and scale.
    AddPlain { x: CtId, c: PtId },
    /// x * constant, the constant encoded at x's level with scale 2^pt_log_scale; out scale adds.
    MulPlain { x: CtId, c: PtId, pt_log_scale: f64 },
    /// x + value (every slot), encoded at x's scale.
    AddConst { x: CtId, value: f64 },
    /// x * value (every slot), value encoded as an integer at scale 2^pt_log_scale; out scale adds.
    MulConst {
        x: CtId,
        value: f64,
        pt_log_scale: f64,
    },
    /// Slot-wise a * b (tensor product, a degree-2 ciphertext): same level; scales add.
    MulCt { a: CtId, b: CtId },
    /// Key-switch a degree-2 ciphertext back to degree 1.
    Relinearize { x: CtId },
    /// Divide by the last prime q_level: level - 1, log_scale - log_q[level].
    Rescale { x: CtId },
    /// Drop `levels` primes without dividing (mod-switch): level - levels, scale unchanged.
    DropLevel { x: CtId, levels: u32 },
    /// Refresh to [`BootstrapSpec::output_level`] at the default scale; slot values unchanged.
    /// `slots`: a sparse-slot bootstrap over that many slots (a power of two the value's slot period
    /// divides, `plan::period`), which the runtime refreshes with the smaller circuit; `None` (and
    /// every plan written before the field): over the plan's slots.
    Bootstrap {
        x: CtId,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        slots: Option<usize>,
    },
}

impl CtOp {
    /// Stable printed name.
    pub fn name(&self) -> &'static str {
        match self {
            CtOp::Input { .. } => "input",
            CtOp::Rotate { .. } => "rotate",
            CtOp::Conjugate { .. } => "conjugate",
            CtOp::Add { .. } => "add",
            CtOp::Sub { .. } => "sub",
            CtOp::Neg { .. } => "neg",
            CtOp::AddPlain { .. } => "add_plain",
            CtOp::MulPlain { .. } => "mul_plain",
            CtOp::AddConst { .. } => "add_const",
            CtOp::MulConst { .. } => "mul_const",
            CtOp::MulCt { .. } => "mul_ct",
            CtOp::Relinearize { .. } => "relinearize",
            CtOp::Rescale { .. } => "rescale",
            CtOp::DropLevel { .. } => "drop_level",
            CtOp::Bootstrap { .. } => "bootstrap",
        }
    }

    /// The ciphertext operands.
    pub fn operands(&self) -> Vec<CtId> {
        match *self {
            CtOp::Input { .. } => Vec::new(),
            CtOp::Add { a, b } | CtOp::Sub { a, b } | CtOp::MulCt { a, b } => vec![a, b],
            CtOp::Rotate { x, .. }
            | CtOp::Conjugate { x }
            | CtOp::Neg { x }
            | CtOp::AddPlain { x, .. }
            | CtOp::MulPlain { x, .. }
            | CtOp::AddConst { x, .. }
            | CtOp::MulConst { x, .. }
            | CtOp::Relinearize { x }
            | CtOp::Rescale { x }
            | CtOp::DropLevel { x, .. }
            | CtOp::Bootstrap { x, .. } => vec![x],
        }
    }

    /// Rewrites every ciphertext operand through `f`.
    pub fn map_operands(&mut self, mut f: impl FnMut(CtId) -> CtId) {
        match self {
            CtOp::Input { .. } => {}
            CtOp::Add { a, b } | CtOp::Sub { a, b } | CtOp::MulCt { a, b } => {
                *a = f(*a);
                *b = f(*b);
            }
            CtOp::Rotate { x, .. }
            | CtOp::Conjugate { x }
            | CtOp::Neg { x }
            | CtOp::AddPlain { x, .. }
            | CtOp::MulPlain { x, .. }
            | CtOp::AddConst { x, .. }
            | CtOp::MulConst { x, .. }
            | CtOp::Relinearize { x }
            | CtOp::Rescale { x }
            | CtOp::DropLevel { x, .. }
            | CtOp::Bootstrap { x, .. } => *x = f(*x),
        }
    }

    /// A bootstrap of `x` over the plan's full slot count (what every plan did before sparse-slot
    /// bootstraps). Construct bootstraps through this rather than the variant's fields, which grow.
    pub fn bootstrap(x: CtId) -> Self {
        CtOp::Bootstrap { x, slots: None }
    }

    /// A bootstrap of `x` over `slots` slots (`None`: the plan's full slot count).
    pub fn bootstrap_over(x: CtId, slots: Option<usize>) -> Self {
        CtOp::Bootstrap { x, slots }
    }

    /// The slot count a bootstrap refreshes when it names one (a sparse-slot bootstrap); `None` for a
    /// bootstrap over the plan's full slot count and for every other op.
    pub fn bootstrap_slots(&self) -> Option<usize> {
        match self {
            CtOp::Bootstrap { slots, .. } => *slots,
            _ => None,
        }
    }

    /// The plaintext constant used, if any.
    pub fn constant(&self) -> Option<PtId> {
        match *self {
            CtOp::AddPlain { c, .. } | CtOp::MulPlain { c, .. } => Some(c),
            _ => None,
        }
    }
}

/// A value that ends a named block (e.g. "conv block 1"), with the layout of the IR tensor it holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BlockMarker {
    /// Block name as reported ("conv block 1", "linear block 2", "gym surrogate").
    pub name: String,
    /// Name of the IR node whose output this is (the plaintext reference value).
    pub ir_node: String,
    /// The tensor's shape and where its elements are.
    pub tensor: TensorSignature,
}

/// The range an approximation was fitted on, checked by cleartext executors on the valid slots.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DomainCheck {
    /// What is approximated ("relu of node fc1_relu").
    pub what: String,
    pub lo: f64,
    pub hi: f64,
    pub value: CtId,
    pub period: usize,
    pub runs: Vec<SlotRun>,
}

impl Plan {
    /// Number of slots as a power of two exponent.
    pub fn log_slots(&self) -> u32 {
        self.params.log_slots
    }

    /// Top level of a fresh ciphertext.
    pub fn max_level(&self) -> u32 {
        u32::try_from(self.params.log_q.len().saturating_sub(1)).unwrap_or(u32::MAX)
    }

    /// Number of instructions of each op name, sorted by name.
    pub fn op_counts(&self) -> std::collections::BTreeMap<&'static str, usize> {
        let mut m = std::collections::BTreeMap::new();
        for i in &self.instrs {
            *m.entry(i.op.name()).or_insert(0) += 1;
        }
        m
    }

    /// Serialises to pretty JSON.
    pub fn to_json(&self) -> Result<String, super::PlanError> {
        serde_json::to_string_pretty(self).map_err(|e| super::PlanError::Serde {
            message: e.to_string(),
        })
    }

    /// Parses JSON and checks the format version.
    pub fn from_json(text: &str) -> Result<Self, super::PlanError> {
        let plan: Plan = serde_json::from_str(text).map_err(|e| super::PlanError::Serde {
            message: e.to_string(),
        })?;
        plan.check_version()?;
        Ok(plan)
    }

    /// Refuses a plan written by another format version.
    pub fn check_version(&self) -> Result<(), super::PlanError> {
        if self.format_version != PLAN_FORMAT_VERSION {
            return Err(super::PlanError::Version {
                found: self.format_version,
                supported: PLAN_FORMAT_VERSION,
            });
        }
        Ok(())
    }
}

/// Normalises a rotation step into 0..slots.
pub fn normalize_rotation(steps: i64, slots: usize) -> i64 {
    let n = slots as i64;
    steps.rem_euclid(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_expansion_is_bitwise_the_complex_one() {
        // Overlapping runs (values add in run order), a uniform run, and a run whose start is given
        // past the period (wraps by the modulo): the real expansion must equal the real parts of the
        // complex one bit for bit, since the simulator switched to it without changing any result.
        let data = ConstData::Runs {
            len: 16,
            runs: vec![
                ConstRun {
                    start: 1,
                    step: 3,
                    count: 5,
                    values: vec![0.1, -0.2, 0.3, 1e-17, -0.0],
                },
                ConstRun::uniform(4, 2, 6, 0.7),
                ConstRun {
                    start: 30,
                    step: 5,
                    count: 3,
                    values: vec![1.0 / 3.0, 2.0, -1e300],
                },
            ],
        };
        let complex = data.expand();
        let mut real = vec![99.0; 3];
        data.expand_real_into(&mut real);
        assert_eq!(real.len(), 16);
        for (s, (r, c)) in real.iter().zip(&complex).enumerate() {
            assert_eq!(r.to_bits(), c.re.to_bits(), "slot {s}");
            assert_eq!(c.im, 0.0);
        }
        assert_eq!(real[4], -0.2 + 0.7, "slot 4 holds two runs");
    }

    #[test]
    fn a_bootstrap_spec_without_an_error_model_reads_as_the_arcsine_one() {
        // What plans wrote before the error model existed.
        let old = r#"{"output_level":10,"min_input_level":0,"max_abs_input":1.0}"#;
        let spec: BootstrapSpec = serde_json::from_str(old).unwrap();
        assert_eq!(spec, BootstrapSpec::new(10, 0, 1.0));
        assert_eq!(spec.evalmod_error, EvalModError::ArcsineQuintic);
        assert_eq!(spec.noise_over(None), DEFAULT_BOOTSTRAP_NOISE);
        assert_eq!(spec.noise_over(Some(512)), DEFAULT_SPARSE_BOOTSTRAP_NOISE);
        // A new one round-trips with its fields.
        let sine =
            BootstrapSpec::new(14, 0, 1.0).with_error_model(EvalModError::SineCubic, 1e-6, 1e-7);
        let text = serde_json::to_string(&sine).unwrap();
        assert!(text.contains(r#""evalmod_error":"sine_cubic""#), "{text}");
        assert_eq!(serde_json::from_str::<BootstrapSpec>(&text).unwrap(), sine);
    }
}
