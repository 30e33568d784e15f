//! The slot-level simulator: runs a plan on cleartext complex slot vectors with the same op semantics as
//! the CKKS executor (cyclic rotations over the slot count, constants periodic, approximations exactly as
//! scheduled) but no encryption and no noise. Levels and scales are not tracked here (the verifier does
//! that); rescaling and level drops leave the message unchanged, bootstrapping is the identity.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use super::complex::C64;
use super::error::PlanError;
use super::format::{ConstData, CtId, CtOp, PackedCt, Plan, SlotRun, TensorSignature};

/// What a slot holds in the simulation: complex in general, f64 when the plan is real throughout.
trait Slot:
    Copy
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Neg<Output = Self>
{
    fn real(v: f64) -> Self;
    fn from_c64(c: C64) -> Self;
    fn scale(self, k: f64) -> Self;
    fn conj(self) -> Self;
    fn re(self) -> f64;
}

impl Slot for C64 {
    fn real(v: f64) -> Self {
        C64::real(v)
    }
    fn from_c64(c: C64) -> Self {
        c
    }
    fn scale(self, k: f64) -> Self {
        C64::scale(self, k)
    }
    fn conj(self) -> Self {
        C64::conj(self)
    }
    fn re(self) -> f64 {
        self.re
    }
}

impl Slot for f64 {
    fn real(v: f64) -> Self {
        v
    }
    fn from_c64(c: C64) -> Self {
        c.re
    }
    fn scale(self, k: f64) -> Self {
        self * k
    }
    fn conj(self) -> Self {
        self
    }
    fn re(self) -> f64 {
        self
    }
}

/// A slot value outside the domain an approximation was fitted for.
#[derive(Clone, Debug, PartialEq)]
pub struct DomainViolation {
    pub what: String,
    pub lo: f64,
    pub hi: f64,
    /// Smallest and largest value seen on the checked slots.
    pub min: f64,
    pub max: f64,
}

/// What one simulated run produced.
#[derive(Clone, Debug, PartialEq)]
pub struct SimOutput {
    /// Each output tensor, flat row-major (real parts of the slots).
    pub outputs: Vec<Vec<f64>>,
    /// Each block marker's tensor, in plan order: (block name, flat values).
    pub blocks: Vec<(String, Vec<f64>)>,
    /// Approximation inputs found outside their fitted domain.
    pub domain_violations: Vec<DomainViolation>,
    /// Number of bootstraps executed (each the identity here).
    pub bootstraps: usize,
}

/// The slot vector an encryptor builds for `ct` from the flat tensor `values`.
pub fn encode_layout(ct: &PackedCt, values: &[f64], slots: usize) -> Vec<C64> {
    let mut block = vec![C64::ZERO; ct.period.max(1)];
    for run in &ct.runs {
        for k in 0..run.count {
            let s = run.slot_start + k * run.slot_step;
            let e = run.element_start + k * run.element_step;
            if let (Some(dst), Some(&v)) = (block.get_mut(s), values.get(e)) {
                *dst = C64::real(v);
            }
        }
    }
    (0..slots).map(|s| block[s % block.len()]).collect()
}

/// Reads the elements named by `runs` out of `slots` into `out` (real parts).
pub fn decode_runs(runs: &[SlotRun], slots: &[C64], out: &mut [f64]) {
    decode_runs_of(runs, slots, out);
}

fn decode_runs_of<T: Slot>(runs: &[SlotRun], slots: &[T], out: &mut [f64]) {
    for run in runs {
        for k in 0..run.count {
            let s = run.slot_start + k * run.slot_step;
            let e = run.element_start + k * run.element_step;
            if let (Some(dst), Some(v)) = (out.get_mut(e), slots.get(s)) {
                *dst = v.re();
            }
        }
    }
}

fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

fn decode_tensor<T: Slot>(
    sig: &TensorSignature,
    values: &HashMap<CtId, Vec<T>>,
) -> Result<Vec<f64>, PlanError> {
    let mut out = vec![0.0; numel(&sig.shape)];
    for c in &sig.cts {
        let v = values
            .get(&c.value)
            .ok_or_else(|| PlanError::UnknownValue {
                what: format!("tensor \"{}\"", sig.name),
                value: c.value,
            })?;
        decode_runs_of(&c.runs, v, &mut out);
    }
    Ok(out)
}

/// Runs `plan` on one frame: `inputs[i]` is the flat row-major tensor of model input i.
pub fn simulate(plan: &Plan, inputs: &[Vec<f64>]) -> Result<SimOutput, PlanError> {
    // A plan without complex constants or conjugations keeps every slot real: simulate in f64
    // (half the memory traffic and a quarter of the multiplications of complex slots).
    let real = !plan.needs_conjugation
        && plan.constants.iter().all(|c| c.data.is_real())
        && !plan
            .instrs
            .iter()
            .any(|i| matches!(i.op, CtOp::Conjugate { .. }));
    if real {
        run::<f64>(plan, inputs)
    } else {
        run::<C64>(plan, inputs)
    }
}

/// `out = f(a, b)` slot-wise (a generic closure, so the loop is inlined and vectorised).
fn zip_into<T: Slot>(out: &mut Vec<T>, a: &[T], b: &[T], f: impl Fn(T, T) -> T) {
    out.extend(a.iter().zip(b).map(|(&x, &y)| f(x, y)));
}

/// `out[s] = f(v[s], c[s % c.len()])`: a periodic constant applied to a slot vector. The period
/// divides the slot count in a verified plan, so the vector is walked in whole periods (no division
/// per slot); any other length falls back to the modulo.
fn zip_periodic<T: Copy, K: Copy>(out: &mut Vec<T>, v: &[T], c: &[K], f: impl Fn(T, K) -> T) {
    let len = c.len();
    if len == 0 {
        return;
    }
    if v.len().is_multiple_of(len) {
        for chunk in v.chunks(len) {
            out.extend(chunk.iter().zip(c).map(|(&x, &k)| f(x, k)));
        }
    } else {
        out.extend(v.iter().enumerate().map(|(s, &x)| f(x, c[s % len])));
    }
}

fn run<T: Slot>(plan: &Plan, inputs: &[Vec<f64>]) -> Result<SimOutput, PlanError> {
    if inputs.len() != plan.inputs.len() {
        return Err(PlanError::SimInputCount {
            expected: plan.inputs.len(),
            got: inputs.len(),
        });
    }
    for (index, (sig, data)) in plan.inputs.iter().zip(inputs).enumerate() {
        if data.len() != numel(&sig.shape) {
            return Err(PlanError::SimInput {
                index,
                name: sig.name.clone(),
                expected: numel(&sig.shape),
                got: data.len(),
            });
        }
    }
    let slots = plan.slots;
    let n = slots as i64;
    // Which block markers and domain checks read each value, so they are read when it is defined
    // (the value may be freed before the end).
    let block_values_used: BTreeSet<CtId> = plan
        .blocks
        .iter()
        .flat_map(|m| m.tensor.cts.iter().map(|c| c.value))
        .collect();
    let mut pinned: HashMap<CtId, Vec<T>> = HashMap::new();
    let mut domain_of: BTreeMap<CtId, Vec<usize>> = BTreeMap::new();
    for (d, c) in plan.domains.iter().enumerate() {
        domain_of.entry(c.value).or_default().push(d);
    }
    let mut violations = Vec::new();
    let mut bootstraps = 0usize;
    let mut values: HashMap<CtId, Vec<T>> = HashMap::new();
    let mut pool: Vec<Vec<T>> = Vec::new();
    let mut scratch: Vec<C64> = Vec::new();
    let mut real_scratch: Vec<f64> = Vec::new();
    let mut typed: Vec<T> = Vec::new();

    for (index, ins) in plan.instrs.iter().enumerate() {
        let op = ins.op.name();
        let get = |v: CtId| {
            values.get(&v).ok_or(PlanError::Undefined {
                index,
                op,
                value: v,
            })
        };
        let constant = |c: super::PtId| {
            plan.constants
                .get(c.0 as usize)
                .ok_or(PlanError::UnknownConstant {
                    index,
                    op,
                    constant: c,
                    count: plan.constants.len(),
                })
        };
        // Slot vectors are recycled through `pool` (a fresh 2^15-slot vector per instruction made
        // allocation and page faults most of the simulation time).
        let mut out = pool.pop().unwrap_or_default();
        out.clear();
        match ins.op {
            CtOp::Input { input, ct } => {
                let sig = plan
                    .inputs
                    .get(input as usize)
                    .and_then(|s| s.cts.get(ct as usize))
                    .ok_or(PlanError::Undefined {
                        index,
                        op,
                        value: ins.out,
                    })?;
                out.extend(
                    encode_layout(sig, &inputs[input as usize], slots)
                        .into_iter()
                        .map(T::from_c64),
                );
            }
            CtOp::Rotate { x, steps, .. } => {
                let v = get(x)?;
                let r = steps.rem_euclid(n) as usize;
                out.extend_from_slice(&v[r..]);
                out.extend_from_slice(&v[..r]);
            }
            CtOp::Conjugate { x } => out.extend(get(x)?.iter().map(|c| c.conj())),
            CtOp::Add { a, b } => zip_into(&mut out, get(a)?, get(b)?, |x, y| x + y),
            CtOp::Sub { a, b } => zip_into(&mut out, get(a)?, get(b)?, |x, y| x - y),
            CtOp::MulCt { a, b } => zip_into(&mut out, get(a)?, get(b)?, |x, y| x * y),
            CtOp::Neg { x } => out.extend(get(x)?.iter().map(|&c| -c)),
            CtOp::AddPlain { x, c } | CtOp::MulPlain { x, c, .. } => {
                let data = &constant(c)?.data;
                let v = get(x)?;
                let add = matches!(ins.op, CtOp::AddPlain { .. });
                match data {
                    ConstData::Real(d) if add => {
                        zip_periodic(&mut out, v, d, |x, k| x + T::real(k))
                    }
                    ConstData::Real(d) => zip_periodic(&mut out, v, d, |x, k| x.scale(k)),
                    ConstData::Runs { .. } => {
                        // Expanded as real values (the product is the one with the slot as a
                        // complex number of zero imaginary part, as when it was expanded complex).
                        data.expand_real_into(&mut real_scratch);
                        if add {
                            zip_periodic(&mut out, v, &real_scratch, |x, k| x + T::real(k));
                        } else {
                            zip_periodic(&mut out, v, &real_scratch, |x, k| x * T::real(k));
                        }
                    }
                    ConstData::Complex { .. } => {
                        data.expand_into(&mut scratch);
                        typed.clear();
                        typed.extend(scratch.iter().map(|&c| T::from_c64(c)));
                        if add {
                            zip_periodic(&mut out, v, &typed, |x, k| x + k);
                        } else {
                            zip_periodic(&mut out, v, &typed, |x, k| x * k);
                        }
                    }
                }
            }
            CtOp::AddConst { x, value } => out.extend(get(x)?.iter().map(|&v| v + T::real(value))),
            CtOp::MulConst { x, value, .. } => out.extend(get(x)?.iter().map(|&v| v.scale(value))),
            CtOp::Relinearize { x } | CtOp::Rescale { x } | CtOp::DropLevel { x, .. } => {
                out.extend_from_slice(get(x)?)
            }
            CtOp::Bootstrap { x } => {
                bootstraps += 1;
                out.extend_from_slice(get(x)?)
            }
        }
        let result = out;
        values.insert(ins.out, result);
        if let Some(ds) = domain_of.get(&ins.out) {
            for &d in ds {
                let dc = &plan.domains[d];
                let mut flat = vec![
                    f64::NAN;
                    dc.runs
                        .iter()
                        .map(|r| r.element_start + r.element_step * r.count)
                        .max()
                        .unwrap_or(0)
                ];
                decode_runs_of(&dc.runs, &values[&ins.out], &mut flat);
                let (min, max) = flat
                    .iter()
                    .filter(|v| !v.is_nan())
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                        (lo.min(v), hi.max(v))
                    });
                if min < dc.lo || max > dc.hi {
                    violations.push(DomainViolation {
                        what: dc.what.clone(),
                        lo: dc.lo,
                        hi: dc.hi,
                        min,
                        max,
                    });
                }
            }
        }
        if block_values_used.contains(&ins.out) {
            pinned.insert(ins.out, values[&ins.out].clone());
        }
        for v in &ins.free_after {
            if let Some(buf) = values.remove(v) {
                pool.push(buf);
            }
        }
    }
    let outputs = plan
        .outputs
        .iter()
        .map(|o| decode_tensor(o, &values))
        .collect::<Result<Vec<_>, _>>()?;
    let blocks = plan
        .blocks
        .iter()
        .map(|m| Ok((m.name.clone(), decode_tensor(&m.tensor, &pinned)?)))
        .collect::<Result<Vec<_>, PlanError>>()?;
    Ok(SimOutput {
        outputs,
        blocks,
        domain_violations: violations,
        bootstraps,
    })
}
