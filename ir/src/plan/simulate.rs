//! The slot-level simulator: runs a plan on cleartext complex slot vectors with the same op semantics as
//! the CKKS executor (cyclic rotations over the slot count, constants periodic, approximations exactly as
//! scheduled) but no encryption and no noise. Levels are not tracked here (the verifier does that);
//! rescaling and level drops leave the message unchanged. A bootstrap applies EvalMod's systematic
//! error ([`evalmod_model`]), which depends on the input's scale label; every other error of the
//! bootstrap is noise and not simulated.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use super::complex::C64;
use super::error::PlanError;
use super::format::{
    ConstData, CtId, CtOp, EvalModError, PackedCt, Plan, SlotRun, TensorSignature,
};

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
    fn to_c64(self) -> C64;
    /// max(|re|, |im|).
    fn max_abs_part(self) -> f64;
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
    fn to_c64(self) -> C64 {
        self
    }
    fn max_abs_part(self) -> f64 {
        self.re.abs().max(self.im.abs())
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
    fn to_c64(self) -> C64 {
        C64::real(self)
    }
    fn max_abs_part(self) -> f64 {
        self.abs()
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
    /// Number of bootstraps executed.
    pub bootstraps: usize,
    /// Per bootstrap, in plan order: the largest |slot| of its input (every slot, gaps included: the
    /// bootstrap refreshes them all).
    pub bootstrap_input_max_abs: Vec<f64>,
    /// Per bootstrap: the largest |change| EvalMod's modelled error made to a slot.
    pub bootstrap_evalmod_error: Vec<f64>,
    /// Per bootstrap: the predicted refresh error, EvalMod's modelled error plus the refresh noise the
    /// plan's `BootstrapSpec` states (not simulated: a mean error, for reports).
    pub bootstrap_predicted_error: Vec<f64>,
}

/// (3/40) (2 pi)^4: EvalMod's arcsine-corrected sine, arcsin3(sin y) = y + y^3/6 composed with
/// sin y, is y - (3/40) y^5 + O(y^7); with y = 2 pi t / q_0 a coefficient t = Delta a of the
/// message polynomial comes back as a (1 - (3/40) (2 pi t / q_0)^4) ([`EvalModError::ArcsineQuintic`]).
/// The Chebyshev fit of the sine and the double angles are exact far below it
/// (docs/bootstrapping.md) and count as noise.
pub const EVALMOD_QUINTIC: f64 = 0.075 * 1_558.545_456_544;

/// (1/6) (2 pi)^2: EvalMod without the arcsine returns sin y = y - y^3/6 + O(y^5), so a coefficient
/// comes back as a (1 - (2 pi t / q_0)^2 / 6) ([`EvalModError::SineCubic`]; the y^5 / 120 term is
/// y^2 / 20 ~ 1e-6 of it at the presets' q_0 / Delta = 2^10 and is left out).
pub const EVALMOD_CUBIC: f64 = 39.478_417_604_357_43 / 6.0;

impl EvalModError {
    /// The constant c of the relative error c (2 pi)^-p y^p, in units of (t / q_0)^p.
    pub fn coefficient(self) -> f64 {
        match self {
            Self::ArcsineQuintic => EVALMOD_QUINTIC,
            Self::SineCubic => EVALMOD_CUBIC,
        }
    }
}

/// [`evalmod_model_of`] with the arcsine-corrected EvalMod (BOOT_N16_L10, and every plan without an
/// error model).
pub fn evalmod_model(z: &[C64], log_scale: f64, log_q0: f64, real_slots: bool) -> Vec<C64> {
    evalmod_model_of(
        z,
        log_scale,
        log_q0,
        real_slots,
        EvalModError::ArcsineQuintic,
    )
}

/// EvalMod's systematic error on one refreshed slot vector `z` (n slots, the message of a ring of
/// degree 2n, the subring of a sparse packing) labelled at 2^`log_scale`, with a first prime of
/// `log_q0` bits. EvalMod acts on the polynomial's coefficients, not on the slots: the coefficients
/// a_j of z (inverse canonical embedding, slot k at the root zeta^(5^k)) each lose
/// `c (a_j 2^log_scale / q_0)^p` of themselves (`model`: c and p), and the slots are re-embedded. A
/// message spread over many slots has coefficients far below its largest slot (the slot-wise bound
/// overstates the error of the bundled models' refreshes by ~300x); a constant message has one
/// coefficient equal to it. `real_slots`: the full-packing circuit refreshes the real parts, as
/// x + conj(x) at twice the label, which doubles every coefficient t.
pub fn evalmod_model_of(
    z: &[C64],
    log_scale: f64,
    log_q0: f64,
    real_slots: bool,
    model: EvalModError,
) -> Vec<C64> {
    let n = z.len();
    if n == 0 || !n.is_power_of_two() {
        return z.to_vec();
    }
    let degree = 2 * n;
    let two_degree = 2 * degree;
    let input: Vec<C64> = if real_slots {
        z.iter().map(|c| C64::real(c.re)).collect()
    } else {
        z.to_vec()
    };
    // Slot k sits at the odd exponent e_k = 5^k mod 2 degree, its conjugate at 2 degree - e_k; index
    // r = (e - 1) / 2 over the degree odd exponents.
    let tables = cached_tables(degree);
    let (roots, zetas, exponent) = (&tables.0, &tables.1, &tables.2);
    let mut w = vec![C64::ZERO; degree];
    for (k, &e) in exponent.iter().enumerate() {
        w[(e - 1) / 2] = input[k];
        w[(two_degree - e - 1) / 2] = input[k].conj();
    }
    // a_j = (1 / degree) zeta^-j sum_r w_r omega^-jr, zeta = exp(i pi / degree), omega = zeta^2.
    dft(&mut w, -1.0, roots);
    let doubled = if real_slots { 1.0 } else { 0.0 };
    let power = model.power();
    let dp = (log_scale + doubled - log_q0).exp2().powi(power);
    let c = model.coefficient();
    // In place, w_j becomes delta_j zeta^j: the slot error is sum_j delta_j zeta^(j e_k) =
    // sum_j (delta_j zeta^j) omega^(j r_k).
    for (j, wj) in w.iter_mut().enumerate() {
        let zeta_j = zetas[j];
        let a = (*wj * zeta_j.conj()).re / degree as f64;
        *wj = zeta_j.scale(-c * dp * a.powi(power + 1));
    }
    dft(&mut w, 1.0, roots);
    exponent
        .iter()
        .enumerate()
        .map(|(k, &e)| input[k] + w[(e - 1) / 2])
        .collect()
}

/// [`sparse_evalmod_model_of`] with the arcsine-corrected EvalMod.
pub fn sparse_evalmod_model(z: &[C64], k: usize, log_scale: f64, log_q0: f64) -> Vec<C64> {
    sparse_evalmod_model_of(z, k, log_scale, log_q0, EvalModError::ArcsineQuintic)
}

/// EvalMod's systematic error on a sparse-slot bootstrap of `z` (the full slot vector) over `k` slots
/// ([`evalmod_model_of`] on the subring): the runtime's trace averages the
/// copies of every k-slot block (the identity on a k-periodic vector, which the verifier demands),
/// EvalMod then sees the coefficients of the subring polynomial of degree 2k that encodes that block
/// (the full ring's coefficients at stride N/2k are exactly those), and the result is the refreshed
/// block, replicated. The sparse circuit has no real-slot projection: the coefficients are not doubled.
pub fn sparse_evalmod_model_of(
    z: &[C64],
    k: usize,
    log_scale: f64,
    log_q0: f64,
    model: EvalModError,
) -> Vec<C64> {
    if k == 0 || !z.len().is_multiple_of(k) {
        return z.to_vec();
    }
    let copies = z.len() / k;
    let mut block = vec![C64::ZERO; k];
    for chunk in z.chunks(k) {
        for (b, &c) in block.iter_mut().zip(chunk) {
            *b = *b + c;
        }
    }
    let block: Vec<C64> = block.iter().map(|b| b.scale(1.0 / copies as f64)).collect();
    let refreshed = evalmod_model_of(&block, log_scale, log_q0, false, model);
    refreshed.iter().copied().cycle().take(z.len()).collect()
}

/// Per ring degree: the DFT's twiddles, zeta^j (j < degree) and the slots' exponents 5^k.
type Tables = std::rc::Rc<(Vec<C64>, Vec<C64>, Vec<usize>)>;

thread_local! {
    /// The tables of every ring degree used so far: a simulation refreshes at a few degrees (the
    /// full ring's and the sparse bootstraps' subrings), many times.
    static TABLES: std::cell::RefCell<Vec<(usize, Tables)>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// The [`Tables`] of `degree`, computed once per thread and degree.
fn cached_tables(degree: usize) -> Tables {
    TABLES.with(|cell| {
        let mut cached = cell.borrow_mut();
        match cached.iter().find(|(d, _)| *d == degree) {
            Some((_, t)) => t.clone(),
            None => {
                let mut exponent = Vec::with_capacity(degree / 2);
                let mut e = 1usize;
                for _ in 0..degree / 2 {
                    exponent.push(e);
                    e = e * 5 % (2 * degree);
                }
                let t = std::rc::Rc::new((twiddles(degree), twiddles(2 * degree), exponent));
                cached.push((degree, t.clone()));
                t
            }
        }
    })
}

/// exp(2 pi i k / n) for k < n / 2 (the largest stage's twiddles; a smaller stage strides them).
fn twiddles(n: usize) -> Vec<C64> {
    (0..n / 2)
        .map(|k| C64::cis(2.0 * std::f64::consts::PI * k as f64 / n as f64))
        .collect()
}

/// In place: a[r] <- sum_j a[j] exp(sign 2 pi i j r / len), len a power of two (radix 2);
/// `roots` = [`twiddles`]`(len)`.
fn dft(a: &mut [C64], sign: f64, roots: &[C64]) {
    let n = a.len();
    let mut j = 0usize;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            a.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let half = len / 2;
        let stride = n / len;
        for chunk in a.chunks_mut(len) {
            let (lo, hi) = chunk.split_at_mut(half);
            for (k, (u, v)) in lo.iter_mut().zip(hi.iter_mut()).enumerate() {
                let t = roots[k * stride];
                let t = if sign < 0.0 { t.conj() } else { t };
                let x = *u;
                let y = *v * t;
                *u = x + y;
                *v = x - y;
            }
        }
        len <<= 1;
    }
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
    let mut bootstrap_input_max_abs = Vec::new();
    let mut bootstrap_evalmod_error = Vec::new();
    let mut bootstrap_predicted_error = Vec::new();
    let evalmod_error = plan
        .bootstrap
        .as_ref()
        .map(|b| b.evalmod_error)
        .unwrap_or_default();
    let log_q0 = plan.params.log_q.first().map_or(0.0, |&q| f64::from(q));
    // Full packing (N/2 slots): the runtime's bootstrapping presets all refresh real slots there
    // (`BootstrapParams::real_slots`), and project complex slots onto their real parts.
    let full_packing = plan.params.log_n >= 1 && slots == 1usize << (plan.params.log_n - 1);
    // The scale label of every value (a bootstrap's error depends on its input's).
    let log_scale_of: HashMap<CtId, f64> =
        plan.instrs.iter().map(|i| (i.out, i.log_scale)).collect();
    // A plan before liveness frees nothing: free each value after its last use here, so that a
    // 2^15-slot plan of thousands of values fits (outputs are kept to the end).
    let computed_frees = plan
        .instrs
        .iter()
        .all(|i| i.free_after.is_empty())
        .then(|| last_uses(plan));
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
            CtOp::Bootstrap { x, .. } => {
                bootstraps += 1;
                let v = get(x)?;
                bootstrap_input_max_abs
                    .push(v.iter().map(|c| c.max_abs_part()).fold(0.0, f64::max));
                let log_scale = log_scale_of.get(&x).copied().unwrap_or(ins.log_scale);
                scratch.clear();
                scratch.extend(v.iter().map(|c| c.to_c64()));
                let sparse = ins.op.bootstrap_slots().filter(|&k| k < slots);
                let refreshed = match sparse {
                    Some(k) => {
                        sparse_evalmod_model_of(&scratch, k, log_scale, log_q0, evalmod_error)
                    }
                    None => {
                        evalmod_model_of(&scratch, log_scale, log_q0, full_packing, evalmod_error)
                    }
                };
                let error = refreshed
                    .iter()
                    .zip(&scratch)
                    .map(|(a, b)| (*a - *b).abs())
                    .fold(0.0, f64::max);
                bootstrap_evalmod_error.push(error);
                // The noise is absolute at the input's label: 2^(waterline - label) at the
                // waterline's scale, where the plan's values are read.
                let waterline = f64::from(plan.params.log_default_scale);
                let noise = plan
                    .bootstrap
                    .as_ref()
                    .map_or(0.0, |b| b.noise_over(sparse));
                bootstrap_predicted_error.push(error + noise * (waterline - log_scale).exp2());
                out.extend(refreshed.into_iter().map(T::from_c64));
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
        let frees = match &computed_frees {
            Some(f) => f.get(index).map_or(&[][..], Vec::as_slice),
            None => &ins.free_after,
        };
        for v in frees {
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
        bootstrap_input_max_abs,
        bootstrap_evalmod_error,
        bootstrap_predicted_error,
    })
}

/// Per instruction, the values whose last use it is (never an output's value).
fn last_uses(plan: &Plan) -> Vec<Vec<CtId>> {
    let kept: BTreeSet<CtId> = plan
        .outputs
        .iter()
        .flat_map(|o| o.cts.iter().map(|c| c.value))
        .collect();
    let mut last: HashMap<CtId, usize> = HashMap::new();
    for (k, ins) in plan.instrs.iter().enumerate() {
        last.insert(ins.out, k);
        for v in ins.op.operands() {
            last.insert(v, k);
        }
    }
    let mut frees = vec![Vec::new(); plan.instrs.len()];
    for (v, k) in last {
        if !kept.contains(&v) {
            frees[k].push(v);
        }
    }
    frees
}
