//! Homomorphic evaluation plans: straight-line programs over one encrypted input, as plain data.
//!
//! A plan is what the compiler lowers to ciphertext operations: ciphertext-ciphertext products, products
//! by a real constant, additions. Depth is counted the CKKS way: a ciphertext product and a product by a
//! non-integer constant both cost one level (one rescale); additions and constant additions cost none.
//! Doubling is written `Add(a, a)` so it costs no level either.
//!
//! Polynomials are split recursively at powers of two (baby-step giant-step / Paterson-Stockmeyer):
//! `p = low + G_s * high`, where `G_s` is `x^s` (power basis), `x^(2s)` (odd basis, in `y = x^2`) or `T_s`
//! (Chebyshev basis, by Chebyshev division). A small dynamic programme picks the baby-step size and the
//! split points that minimise the depth first and the number of ciphertext products second, so that
//! degree `d` takes `ceil(log2(d+1))` levels (one more for a Chebyshev series whose interval needs the
//! affine map `t = (2x - a - b) / (b - a)`). The counts on a plan are those of its actual steps.
//!
//! Numerical stability: the plan evaluates in the basis it was given. For high degrees give it a
//! [`ChebSeries`]: its coefficients stay bounded by the function's size, while power-basis coefficients of
//! the same polynomial grow like `2^d` and the cancellation between them costs CKKS precision.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::chebyshev::ChebSeries;
use crate::error::{ApproxError, Result};
use crate::poly::{OddPoly, Poly};

/// Index of a value in a plan. Value 0 is the input; step `i` defines value `i + 1`.
pub type ValueId = usize;

/// One operation of a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Step {
    /// Ciphertext-ciphertext product (a square when `a == b`); one level, needs relinearisation.
    Mul { a: ValueId, b: ValueId },
    /// Product by a real constant; one level (rescale).
    MulConst { a: ValueId, c: f64 },
    /// Sum of two ciphertexts; no level.
    Add { a: ValueId, b: ValueId },
    /// Difference `a - b`; no level.
    Sub { a: ValueId, b: ValueId },
    /// Sum with a constant; no level.
    AddConst { a: ValueId, c: f64 },
}

impl Step {
    fn operands(&self) -> [Option<ValueId>; 2] {
        match *self {
            Step::Mul { a, b } | Step::Add { a, b } | Step::Sub { a, b } => [Some(a), Some(b)],
            Step::MulConst { a, .. } | Step::AddConst { a, .. } => [Some(a), None],
        }
    }
}

/// A straight-line program with its cost. `depth`, `ct_mults`, `const_mults` and `additions` are derived
/// from `steps` when the plan is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPlan {
    pub steps: Vec<Step>,
    pub output: ValueId,
    /// Multiplicative depth of the output (levels consumed).
    pub depth: u32,
    /// Ciphertext-ciphertext products (each needs a relinearisation).
    pub ct_mults: u32,
    /// Products by a constant.
    pub const_mults: u32,
    /// Additions and subtractions, with constants or ciphertexts.
    pub additions: u32,
    /// Values where a sequential composition hands over to its next stage: the one value that carries
    /// the computation there, and the depth of the stage that starts from it. A refresh (bootstrap) is
    /// cheapest at these points: one ciphertext instead of every live power of a half-evaluated stage.
    #[serde(default)]
    pub checkpoints: Vec<Checkpoint>,
}

/// A stage boundary of a composed plan (see [`EvalPlan::checkpoints`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub value: ValueId,
    /// Levels the stage starting at `value` consumes before the next checkpoint (or the output).
    pub stage_depth: u32,
}

/// How much depth a plan may use beyond the minimum, to save ciphertext products.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlanOptions {
    pub extra_depth: u32,
}

/// Builds plans step by step; also used to splice plans together ([`PlanBuilder::append`]).
#[derive(Debug, Clone, Default)]
pub struct PlanBuilder {
    steps: Vec<Step>,
    depths: Vec<u32>,
    checkpoints: Vec<Checkpoint>,
}

impl PlanBuilder {
    /// A builder whose only value is the input, at depth 0.
    pub fn new() -> Self {
        Self {
            steps: Vec::new(),
            depths: vec![0],
            checkpoints: Vec::new(),
        }
    }

    pub const INPUT: ValueId = 0;

    /// Steps emitted so far.
    pub fn step_count(&self) -> usize {
        self.steps.len()
    }

    /// Depth of a value defined so far (0 for an unknown id, which `finish` then rejects).
    pub fn depth_of(&self, v: ValueId) -> u32 {
        self.depths.get(v).copied().unwrap_or(0)
    }

    fn push(&mut self, step: Step, depth: u32) -> ValueId {
        self.steps.push(step);
        self.depths.push(depth);
        self.depths.len() - 1
    }

    pub fn mul(&mut self, a: ValueId, b: ValueId) -> ValueId {
        let d = self.depth_of(a).max(self.depth_of(b)) + 1;
        self.push(Step::Mul { a, b }, d)
    }

    pub fn mul_const(&mut self, a: ValueId, c: f64) -> ValueId {
        let d = self.depth_of(a) + 1;
        self.push(Step::MulConst { a, c }, d)
    }

    pub fn add(&mut self, a: ValueId, b: ValueId) -> ValueId {
        let d = self.depth_of(a).max(self.depth_of(b));
        self.push(Step::Add { a, b }, d)
    }

    pub fn sub(&mut self, a: ValueId, b: ValueId) -> ValueId {
        let d = self.depth_of(a).max(self.depth_of(b));
        self.push(Step::Sub { a, b }, d)
    }

    pub fn add_const(&mut self, a: ValueId, c: f64) -> ValueId {
        let d = self.depth_of(a);
        self.push(Step::AddConst { a, c }, d)
    }

    /// Marks `value` as a stage boundary whose stage consumes `stage_depth` levels. A value marked twice
    /// keeps the smaller depth (the finer stage: an outer composition's boundary that is also the start
    /// of an inner one).
    pub fn checkpoint(&mut self, value: ValueId, stage_depth: u32) {
        // An empty stage (a composition with zero copies) starts nothing.
        if stage_depth == 0 {
            return;
        }
        match self.checkpoints.iter_mut().find(|c| c.value == value) {
            Some(c) => c.stage_depth = c.stage_depth.min(stage_depth),
            None => self.checkpoints.push(Checkpoint { value, stage_depth }),
        }
    }

    /// Re-emit `plan` with its input bound to `input`; returns the value holding its output. The plan's
    /// checkpoints come along, mapped to the new value ids.
    pub fn append(&mut self, plan: &EvalPlan, input: ValueId) -> ValueId {
        let mut map = Vec::with_capacity(plan.steps.len() + 1);
        map.push(input);
        let m = |map: &Vec<ValueId>, v: ValueId| map.get(v).copied().unwrap_or(usize::MAX);
        for step in &plan.steps {
            let id = match *step {
                Step::Mul { a, b } => self.mul(m(&map, a), m(&map, b)),
                Step::MulConst { a, c } => self.mul_const(m(&map, a), c),
                Step::Add { a, b } => self.add(m(&map, a), m(&map, b)),
                Step::Sub { a, b } => self.sub(m(&map, a), m(&map, b)),
                Step::AddConst { a, c } => self.add_const(m(&map, a), c),
            };
            map.push(id);
        }
        for c in &plan.checkpoints {
            self.checkpoint(m(&map, c.value), c.stage_depth);
        }
        m(&map, plan.output)
    }

    /// The finished plan with `output` as its result; counts are taken from the steps.
    pub fn finish(self, output: ValueId) -> Result<EvalPlan> {
        let plan = EvalPlan {
            depth: self.depth_of(output),
            ct_mults: count(&self.steps, |s| matches!(s, Step::Mul { .. })),
            const_mults: count(&self.steps, |s| matches!(s, Step::MulConst { .. })),
            additions: count(&self.steps, |s| {
                matches!(
                    s,
                    Step::Add { .. } | Step::Sub { .. } | Step::AddConst { .. }
                )
            }),
            steps: self.steps,
            output,
            checkpoints: self.checkpoints,
        };
        plan.validate()?;
        Ok(plan)
    }
}

fn count(steps: &[Step], pred: impl Fn(&Step) -> bool) -> u32 {
    u32::try_from(steps.iter().filter(|s| pred(s)).count()).unwrap_or(u32::MAX)
}

impl EvalPlan {
    /// Plan for a general polynomial in the power basis.
    pub fn poly(p: &Poly) -> Result<EvalPlan> {
        Self::poly_with(p, PlanOptions::default())
    }

    pub fn poly_with(p: &Poly, opts: PlanOptions) -> Result<EvalPlan> {
        let mut coeffs = p.coeffs.clone();
        trim(&mut coeffs);
        build_plan(Basis::Power, coeffs, opts, None)
    }

    /// Plan for an odd polynomial: the terms `c_i x^(2i+1)` are split in `y = x^2`, with the constants
    /// multiplied into `x` at depth 1 (so degree 7 takes depth 3 and 5 products).
    pub fn odd_poly(p: &OddPoly) -> Result<EvalPlan> {
        Self::odd_poly_with(p, PlanOptions::default())
    }

    pub fn odd_poly_with(p: &OddPoly, opts: PlanOptions) -> Result<EvalPlan> {
        let mut coeffs = p.coeffs.clone();
        trim(&mut coeffs);
        build_plan(Basis::Odd, coeffs, opts, None)
    }

    /// Plan for a Chebyshev series whose input is `x` in `[a, b]`: the affine map to `[-1, 1]` is its first
    /// step (one level, unless the interval is already `[-1, 1]`).
    pub fn chebyshev(s: &ChebSeries) -> Result<EvalPlan> {
        Self::chebyshev_with(s, PlanOptions::default())
    }

    pub fn chebyshev_with(s: &ChebSeries, opts: PlanOptions) -> Result<EvalPlan> {
        let mut coeffs = s.coeffs.clone();
        trim(&mut coeffs);
        let scale = 2.0 / (s.b - s.a);
        let offset = -(s.a + s.b) / (s.b - s.a);
        build_plan(Basis::Chebyshev, coeffs, opts, Some((scale, offset)))
    }

    /// Plan for a Chebyshev series whose input has already been mapped to `t in [-1, 1]` (for instance by
    /// folding the map into the preceding linear layer, as bootstrapping does with CoeffsToSlots).
    pub fn chebyshev_unit(s: &ChebSeries, opts: PlanOptions) -> Result<EvalPlan> {
        let mut coeffs = s.coeffs.clone();
        trim(&mut coeffs);
        build_plan(Basis::Chebyshev, coeffs, opts, None)
    }

    /// `second(first(x))`; the input and the hand-over value become checkpoints.
    pub fn then(&self, second: &EvalPlan) -> Result<EvalPlan> {
        let mut b = PlanBuilder::new();
        b.checkpoint(PlanBuilder::INPUT, self.depth);
        let mid = b.append(self, PlanBuilder::INPUT);
        b.checkpoint(mid, second.depth);
        let out = b.append(second, mid);
        b.finish(out)
    }

    /// `plan` applied `times` times in sequence (the input itself for `times == 0`); the input of every
    /// copy is a checkpoint.
    pub fn repeated(plan: &EvalPlan, times: u32) -> Result<EvalPlan> {
        let mut b = PlanBuilder::new();
        let mut v = PlanBuilder::INPUT;
        for _ in 0..times {
            b.checkpoint(v, plan.depth);
            v = b.append(plan, v);
        }
        b.finish(v)
    }

    /// Check that every step refers only to values defined before it, and the output exists.
    pub fn validate(&self) -> Result<()> {
        for (i, step) in self.steps.iter().enumerate() {
            for v in step.operands().into_iter().flatten() {
                if v > i {
                    return Err(ApproxError::DanglingValue { step: i, value: v });
                }
            }
        }
        if self.output > self.steps.len() {
            return Err(ApproxError::DanglingValue {
                step: self.steps.len(),
                value: self.output,
            });
        }
        Ok(())
    }

    /// The depth of every value (index = value id), for level assignment: the input is at depth 0.
    pub fn value_depths(&self) -> Result<Vec<u32>> {
        self.validate()?;
        let mut b = PlanBuilder::new();
        b.append(self, PlanBuilder::INPUT);
        Ok(b.depths)
    }

    /// Run the plan on one real value in f64, with exactly the operations a ciphertext would see.
    pub fn execute(&self, x: f64) -> Result<f64> {
        self.validate()?;
        Ok(self.run(x))
    }

    /// Run the plan slot-wise on a vector of values (what a packed ciphertext holds).
    pub fn execute_slots(&self, xs: &[f64]) -> Result<Vec<f64>> {
        self.validate()?;
        Ok(xs.iter().map(|&x| self.run(x)).collect())
    }

    fn run(&self, x: f64) -> f64 {
        let mut vals = Vec::with_capacity(self.steps.len() + 1);
        vals.push(x);
        // validate() has run, so every operand index is below vals.len().
        let get = |vals: &Vec<f64>, v: ValueId| vals.get(v).copied().unwrap_or(f64::NAN);
        for step in &self.steps {
            let v = match *step {
                Step::Mul { a, b } => get(&vals, a) * get(&vals, b),
                Step::MulConst { a, c } => get(&vals, a) * c,
                Step::Add { a, b } => get(&vals, a) + get(&vals, b),
                Step::Sub { a, b } => get(&vals, a) - get(&vals, b),
                Step::AddConst { a, c } => get(&vals, a) + c,
            };
            vals.push(v);
        }
        get(&vals, self.output)
    }
}

fn trim(coeffs: &mut Vec<f64>) {
    while coeffs.len() > 1 && coeffs.last() == Some(&0.0) {
        coeffs.pop();
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Basis {
    /// terms `x^j`
    Power,
    /// terms `x^(2j+1)`, split in `y = x^2`
    Odd,
    /// terms `T_j(t)`
    Chebyshev,
}

fn ceil_log2(k: usize) -> u32 {
    if k <= 1 {
        0
    } else {
        usize::BITS - (k - 1).leading_zeros()
    }
}

impl Basis {
    /// Depth of the basis element of term `j` (relative to the input of the series).
    fn elem_depth(self, j: usize) -> u32 {
        match self {
            Basis::Power | Basis::Chebyshev => ceil_log2(j),
            Basis::Odd => ceil_log2(2 * j + 1),
        }
    }

    /// Whether term `j` is a plain constant (no ciphertext involved).
    fn elem_is_const(self, j: usize) -> bool {
        j == 0 && self != Basis::Odd
    }

    /// Depth of the giant step `G_s` for a power of two `s`.
    fn giant_depth(self, s: usize) -> u32 {
        match self {
            Basis::Power | Basis::Chebyshev => ceil_log2(s),
            Basis::Odd => ceil_log2(s) + 1,
        }
    }

    /// Split points allowed for `t` terms.
    fn splits(self, t: usize) -> Vec<usize> {
        let mut out = Vec::new();
        let mut s = 1;
        while s < t {
            // Chebyshev division by T_s needs t <= 2s (quotient and remainder both of degree < s).
            if self != Basis::Chebyshev || t <= 2 * s {
                out.push(s);
            }
            s *= 2;
        }
        out
    }
}

#[derive(Debug, Clone, Copy)]
enum Choice {
    Baby,
    Split(usize),
}

/// The split structure for one (baby size, largest giant) pair, by dynamic programming over
/// (number of terms, depth budget): the fewest ciphertext products.
struct Structure {
    basis: Basis,
    baby: usize,
    max_giant: usize,
    memo: HashMap<(usize, u32), Option<(u32, Choice)>>,
}

impl Structure {
    fn baby_depth(&self, t: usize) -> u32 {
        (0..t)
            .filter(|&j| !self.basis.elem_is_const(j))
            .map(|j| self.basis.elem_depth(j) + 1)
            .max()
            .unwrap_or(0)
    }

    fn solve(&mut self, t: usize, budget: u32) -> Option<(u32, Choice)> {
        if let Some(r) = self.memo.get(&(t, budget)) {
            return *r;
        }
        let mut best: Option<(u32, Choice)> = None;
        if t <= self.baby && self.baby_depth(t) <= budget {
            best = Some((0, Choice::Baby));
        }
        for s in self.basis.splits(t) {
            if s > self.max_giant || budget == 0 || self.basis.giant_depth(s) + 1 > budget {
                continue;
            }
            let Some((low, _)) = self.solve(s, budget) else {
                continue;
            };
            let high_t = t - s;
            let high = if high_t == 1 && self.basis.elem_is_const(0) {
                Some(0) // G_s times a constant: no ciphertext product
            } else {
                self.solve(high_t, budget - 1).map(|(m, _)| m + 1)
            };
            if let Some(h) = high {
                let total = low + h;
                if best.is_none_or(|(b, _)| total < b) {
                    best = Some((total, Choice::Split(s)));
                }
            }
        }
        self.memo.insert((t, budget), best);
        best
    }
}

/// A built value: a ciphertext, a known constant, or nothing (all coefficients zero).
#[derive(Debug, Clone, Copy)]
enum Val {
    Ct(ValueId),
    Const(f64),
    Zero,
}

/// Emits the steps of one series; powers are made on demand and shared.
struct Emitter {
    basis: Basis,
    b: PlanBuilder,
    /// The series variable: `x` for power and odd bases, `t` for Chebyshev.
    var: ValueId,
    powers: HashMap<usize, ValueId>,
}

impl Emitter {
    /// `x^k` (power and odd bases): squares for powers of two, else `x^(2^a) * x^(k - 2^a)`; depth
    /// `ceil(log2 k)`.
    fn x_power(&mut self, k: usize) -> ValueId {
        if k == 1 {
            return self.var;
        }
        if let Some(&v) = self.powers.get(&k) {
            return v;
        }
        let v = if k.is_power_of_two() {
            let h = self.x_power(k / 2);
            self.b.mul(h, h)
        } else {
            let p = 1 << (usize::BITS - 1 - k.leading_zeros());
            let hi = self.x_power(p);
            let lo = self.x_power(k - p);
            self.b.mul(hi, lo)
        };
        self.powers.insert(k, v);
        v
    }

    /// `T_k(t)` for `k >= 1`: `T_2k = 2 T_k^2 - 1`, `T_(2^a + r) = 2 T_(2^a) T_r - T_(2^a - r)`; depth
    /// `ceil(log2 k)`.
    fn cheb_power(&mut self, k: usize) -> ValueId {
        if k == 1 {
            return self.var;
        }
        if let Some(&v) = self.powers.get(&k) {
            return v;
        }
        let v = if k.is_power_of_two() {
            let h = self.cheb_power(k / 2);
            let sq = self.b.mul(h, h);
            let dbl = self.b.add(sq, sq);
            self.b.add_const(dbl, -1.0)
        } else {
            let p = 1 << (usize::BITS - 1 - k.leading_zeros());
            let r = k - p;
            let hi = self.cheb_power(p);
            let lo = self.cheb_power(r);
            let prod = self.b.mul(hi, lo);
            let dbl = self.b.add(prod, prod);
            let back = self.cheb_power(p - r);
            self.b.sub(dbl, back)
        };
        self.powers.insert(k, v);
        v
    }

    /// The ciphertext of basis element `j` (not for constant elements).
    fn elem(&mut self, j: usize) -> ValueId {
        match self.basis {
            Basis::Power => self.x_power(j),
            Basis::Odd => self.x_power(2 * j + 1),
            Basis::Chebyshev => self.cheb_power(j),
        }
    }

    fn giant(&mut self, s: usize) -> ValueId {
        match self.basis {
            Basis::Power => self.x_power(s),
            Basis::Odd => self.x_power(2 * s),
            Basis::Chebyshev => self.cheb_power(s),
        }
    }

    fn combine(&mut self, a: Val, b: Val) -> Val {
        match (a, b) {
            (Val::Zero, v) | (v, Val::Zero) => v,
            (Val::Const(x), Val::Const(y)) => Val::Const(x + y),
            (Val::Ct(c), Val::Const(k)) | (Val::Const(k), Val::Ct(c)) => {
                if k == 0.0 {
                    Val::Ct(c)
                } else {
                    Val::Ct(self.b.add_const(c, k))
                }
            }
            (Val::Ct(x), Val::Ct(y)) => Val::Ct(self.b.add(x, y)),
        }
    }

    fn emit(&mut self, st: &mut Structure, coeffs: &[f64], budget: u32) -> Val {
        let t = coeffs.len();
        let choice = st.solve(t, budget).map_or(Choice::Baby, |(_, c)| c);
        match choice {
            Choice::Baby => {
                let mut acc = Val::Zero;
                for (j, &c) in coeffs.iter().enumerate() {
                    if c == 0.0 {
                        continue;
                    }
                    let term = if self.basis.elem_is_const(j) {
                        Val::Const(c)
                    } else {
                        let e = self.elem(j);
                        Val::Ct(self.b.mul_const(e, c))
                    };
                    acc = self.combine(acc, term);
                }
                acc
            }
            Choice::Split(s) => {
                let (low, high) = match self.basis {
                    Basis::Power | Basis::Odd => (coeffs[..s].to_vec(), coeffs[s..].to_vec()),
                    Basis::Chebyshev => chebyshev_divide(coeffs, s),
                };
                let low_v = self.emit(st, &low, budget);
                let high_v = self.emit(st, &high, budget.saturating_sub(1));
                let prod = match high_v {
                    Val::Zero => Val::Zero,
                    Val::Const(c) => {
                        let g = self.giant(s);
                        Val::Ct(self.b.mul_const(g, c))
                    }
                    Val::Ct(h) => {
                        let g = self.giant(s);
                        Val::Ct(self.b.mul(g, h))
                    }
                };
                self.combine(low_v, prod)
            }
        }
    }
}

/// `sum_k c_k T_k = q * T_s + r` for `len(c) <= 2s`, from `T_(s+j) = 2 T_s T_j - T_(s-j)`:
/// `q_0 = c_s`, `q_j = 2 c_(s+j)`, `r_k = c_k - c_(2s-k)` (the last for `k > 0` with `2s-k` in range).
fn chebyshev_divide(c: &[f64], s: usize) -> (Vec<f64>, Vec<f64>) {
    let mut r = c[..s].to_vec();
    let mut q = vec![0.0; c.len() - s];
    for j in 0..q.len() {
        let cj = c[s + j];
        if j == 0 {
            q[0] = cj;
        } else {
            q[j] = 2.0 * cj;
            r[s - j] -= cj;
        }
    }
    (r, q)
}

/// Cost of the powers a structure needs, by a dry run of the emitter.
fn power_cost(basis: Basis, t: usize, baby: usize, max_giant: usize) -> u32 {
    let mut e = Emitter {
        basis,
        b: PlanBuilder::new(),
        var: PlanBuilder::INPUT,
        powers: HashMap::new(),
    };
    for j in 0..baby.min(t) {
        if !basis.elem_is_const(j) {
            e.elem(j);
        }
    }
    let mut s = 1;
    while s <= max_giant && s < t {
        e.giant(s);
        s *= 2;
    }
    count(&e.b.steps, |s| matches!(s, Step::Mul { .. }))
}

fn build_plan(
    basis: Basis,
    coeffs: Vec<f64>,
    opts: PlanOptions,
    affine: Option<(f64, f64)>,
) -> Result<EvalPlan> {
    let t = coeffs.len();
    if t <= 1 && basis != Basis::Odd {
        return Err(ApproxError::ConstantPolynomial {
            value: coeffs.first().copied().unwrap_or(0.0),
        });
    }
    // Search every (baby size, largest giant) pair; keep the least depth, then the fewest products.
    let mut candidates = Vec::new();
    let mut baby = 1;
    while baby <= t.next_power_of_two() {
        let mut max_giant = 0;
        loop {
            let mut st = Structure {
                basis,
                baby,
                max_giant,
                memo: HashMap::new(),
            };
            let powers = power_cost(basis, t, baby, max_giant);
            // Depth never exceeds the term count plus a few levels for the powers.
            let limit = u32::try_from(t).unwrap_or(u32::MAX).saturating_add(8);
            if let Some(d) = (0..=limit).find(|&d| st.solve(t, d).is_some()) {
                candidates.push((d, baby, max_giant, powers));
            }
            if max_giant >= t {
                break;
            }
            max_giant = if max_giant == 0 { 1 } else { max_giant * 2 };
        }
        baby *= 2;
    }
    let min_depth = candidates.iter().map(|c| c.0).min().unwrap_or(0);
    let budget = min_depth + opts.extra_depth;
    let mut best: Option<(u32, usize, usize)> = None;
    for &(_, baby, max_giant, powers) in &candidates {
        let mut st = Structure {
            basis,
            baby,
            max_giant,
            memo: HashMap::new(),
        };
        if let Some((m, _)) = st.solve(t, budget) {
            let total = m + powers;
            if best.is_none_or(|(b, _, _)| total < b) {
                best = Some((total, baby, max_giant));
            }
        }
    }
    let (_, baby, max_giant) = best.ok_or(ApproxError::ConstantPolynomial { value: 0.0 })?;
    let mut b = PlanBuilder::new();
    let var = match affine {
        Some((scale, offset)) if scale != 1.0 || offset != 0.0 => {
            let scaled = if scale == 1.0 {
                PlanBuilder::INPUT
            } else {
                b.mul_const(PlanBuilder::INPUT, scale)
            };
            if offset == 0.0 {
                scaled
            } else {
                b.add_const(scaled, offset)
            }
        }
        _ => PlanBuilder::INPUT,
    };
    let mut e = Emitter {
        basis,
        b,
        var,
        powers: HashMap::new(),
    };
    let mut st = Structure {
        basis,
        baby,
        max_giant,
        memo: HashMap::new(),
    };
    match e.emit(&mut st, &coeffs, budget) {
        Val::Ct(out) => e.b.finish(out),
        Val::Const(c) => Err(ApproxError::ConstantPolynomial { value: c }),
        Val::Zero => Err(ApproxError::ConstantPolynomial { value: 0.0 }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const TANH7: [f64; 4] = [
        0.98706113691,
        -0.27681288708,
        0.058967341492,
        -0.0053521420541,
    ];

    #[test]
    fn tanh_degree7_depth3_five_products() {
        // method-notes §4: y = x^2, z = y^2, p = (c1 x + (c3 x) y) + z ((c5 x) + (c7 x) y).
        let p = OddPoly::new(TANH7.to_vec());
        let plan = EvalPlan::odd_poly(&p).unwrap();
        assert_eq!((plan.depth, plan.ct_mults), (3, 5), "{plan:?}");
        assert_eq!(plan.const_mults, 4);
        let depths = plan.value_depths().unwrap();
        assert_eq!(depths.len(), plan.steps.len() + 1);
        assert_eq!(depths[plan.output], 3);
        for x in [-2.0, -0.3, 0.0, 1.1, 2.0] {
            assert!((plan.execute(x).unwrap() - p.eval(x)).abs() < 1e-14);
        }
    }

    #[test]
    fn odd_depth_is_log2_of_degree_plus_one() {
        for m in 1..=32usize {
            let p = OddPoly::new((0..m).map(|i| 1.0 / (i + 1) as f64).collect());
            let plan = EvalPlan::odd_poly(&p).unwrap();
            assert_eq!(plan.depth, ceil_log2(2 * m), "odd degree {}", 2 * m - 1);
        }
    }

    #[test]
    fn power_and_chebyshev_depths() {
        for d in 1..=40usize {
            let coeffs: Vec<f64> = (0..=d).map(|i| 1.0 + i as f64 * 0.1).collect();
            let plan = EvalPlan::poly(&Poly::new(coeffs.clone())).unwrap();
            assert_eq!(plan.depth, ceil_log2(d + 1), "power degree {d}");
            let unit = ChebSeries {
                a: -1.0,
                b: 1.0,
                coeffs: coeffs.clone(),
            };
            let plan = EvalPlan::chebyshev(&unit).unwrap();
            assert_eq!(plan.depth, ceil_log2(d + 1), "chebyshev degree {d}");
            // On another interval the affine map costs one level.
            let wide = ChebSeries {
                a: -3.0,
                b: 5.0,
                coeffs,
            };
            let plan = EvalPlan::chebyshev(&wide).unwrap();
            assert_eq!(
                plan.depth,
                ceil_log2(d + 1) + 1,
                "chebyshev degree {d} on [-3, 5]"
            );
        }
    }

    #[test]
    fn extra_depth_trades_levels_for_products() {
        // Degree 31 at minimal depth 5 against depth 6: BSGS with more baby steps needs fewer products.
        let s = ChebSeries {
            a: -1.0,
            b: 1.0,
            coeffs: (0..32).map(|i| 1.0 / (1 + i) as f64).collect(),
        };
        let tight = EvalPlan::chebyshev(&s).unwrap();
        let loose = EvalPlan::chebyshev_with(&s, PlanOptions { extra_depth: 1 }).unwrap();
        assert_eq!(tight.depth, 5);
        assert_eq!(loose.depth, 6);
        assert!(
            loose.ct_mults < tight.ct_mults,
            "{} vs {}",
            loose.ct_mults,
            tight.ct_mults
        );
    }

    #[test]
    fn constant_polynomial_is_refused() {
        assert!(matches!(
            EvalPlan::poly(&Poly::new(vec![3.0, 0.0])),
            Err(ApproxError::ConstantPolynomial { value }) if value == 3.0
        ));
    }

    #[test]
    fn dangling_reference_is_reported() {
        let plan = EvalPlan {
            steps: vec![Step::Mul { a: 0, b: 2 }],
            output: 1,
            depth: 1,
            ct_mults: 1,
            const_mults: 0,
            additions: 0,
            checkpoints: Vec::new(),
        };
        assert!(matches!(
            plan.execute(1.0),
            Err(ApproxError::DanglingValue { step: 0, value: 2 })
        ));
    }

    #[test]
    fn serde_round_trip() {
        let plan = EvalPlan::odd_poly(&OddPoly::new(TANH7.to_vec())).unwrap();
        let json = serde_json::to_string(&plan).unwrap();
        let back: EvalPlan = serde_json::from_str(&json).unwrap();
        assert_eq!(back, plan);
    }

    fn relative_close(a: f64, b: f64) -> bool {
        // The plan and Horner/Clenshaw round differently; with coefficients in [-1, 1], |x| <= 1 and degree
        // <= 40 the two differ by a few hundred ulps of the sum of |terms| at most.
        (a - b).abs() <= 1e-11 * (1.0 + b.abs())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn power_plan_matches_horner(coeffs in prop::collection::vec(-1.0f64..1.0, 2..40), x in -1.0f64..1.0) {
            let p = Poly::new(coeffs);
            if let Ok(plan) = EvalPlan::poly(&p) {
                prop_assert!(relative_close(plan.execute(x).unwrap(), p.eval(x)));
            }
        }

        #[test]
        fn odd_plan_matches_horner(coeffs in prop::collection::vec(-1.0f64..1.0, 1..20), x in -1.0f64..1.0, extra in 0u32..3) {
            let p = OddPoly::new(coeffs);
            let plan = EvalPlan::odd_poly_with(&p, PlanOptions { extra_depth: extra }).unwrap();
            prop_assert!(relative_close(plan.execute(x).unwrap(), p.eval(x)));
        }

        #[test]
        fn chebyshev_plan_matches_clenshaw(coeffs in prop::collection::vec(-1.0f64..1.0, 2..40), x in -2.0f64..3.0, extra in 0u32..3) {
            let s = ChebSeries { a: -2.0, b: 3.0, coeffs };
            if let Ok(plan) = EvalPlan::chebyshev_with(&s, PlanOptions { extra_depth: extra }) {
                prop_assert!(relative_close(plan.execute(x).unwrap(), s.eval(x)));
            }
        }
    }
}
