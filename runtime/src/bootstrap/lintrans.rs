//! Linear transforms of slot vectors given by their diagonals, evaluated on ciphertexts by the
//! baby-step giant-step method with hoisted baby-step rotations.
//!
//! A transform M on m slots is the sum over offsets k of diag_k ⊙ rot_k(x), where rot_k rotates left by k
//! (rot_k(x)[s] = x[s + k mod m]) and diag_k[s] = M[s][s + k]. Writing k = j g + i (0 <= i < g) gives
//! M x = sum_j rot_{jg}( sum_i rot_{-jg}(diag_k) ⊙ rot_i(x) ): the baby rotations rot_i(x) share one key-switch
//! decomposition (hoisting), and each giant step costs one rotation of an inner sum. Every product is summed
//! before a single rescale, so one transform consumes exactly one level.
//!
//! This engine serves CoeffsToSlots/SlotsToCoeffs here, and the compiler's HFT convolution later.

use std::collections::BTreeMap;
use std::sync::Arc;

use rayon::prelude::*;

use num_complex::Complex64;

use crate::bootstrap::profile;
use crate::bootstrap::subring::{self, SubringNtt};
use crate::ckks::{Ciphertext, Encoder, Evaluator, Plaintext};
use crate::error::RuntimeError;
use crate::ring::accumulate::{accumulate_limb, accumulate_limb_u128, accumulate_pair};
use crate::ring::RnsPoly;

/// A linear map on `slots` complex slots, as its nonzero diagonals (offset in [0, slots) -> diagonal).
#[derive(Clone, Debug, PartialEq)]
pub struct LinearTransform {
    slots: usize,
    diags: BTreeMap<usize, Vec<Complex64>>,
}

/// Diagonals whose entries are all below this are dropped: they are exact zeros of the DFT factors up to
/// f64 rounding, and keeping them would cost rotations for nothing.
const ZERO_DIAGONAL: f64 = 1e-13;

impl LinearTransform {
    /// The identity on `slots` slots.
    pub fn identity(slots: usize) -> Self {
        let mut diags = BTreeMap::new();
        diags.insert(0, vec![Complex64::new(1.0, 0.0); slots]);
        Self { slots, diags }
    }

    /// From explicit diagonals; offsets are taken modulo `slots`, repeated offsets are summed.
    pub fn from_diagonals(
        slots: usize,
        diagonals: impl IntoIterator<Item = (i64, Vec<Complex64>)>,
    ) -> Result<Self, RuntimeError> {
        let diagonals: Vec<(i64, Vec<Complex64>)> = diagonals.into_iter().collect();
        if let Some((_, d)) = diagonals.iter().find(|(_, d)| d.len() != slots) {
            return Err(RuntimeError::TooManyValues {
                got: d.len(),
                slots,
            });
        }
        Ok(Self::from_full_diagonals(slots, diagonals))
    }

    /// From diagonals known to have `slots` entries each (built in this crate).
    pub(crate) fn from_full_diagonals(
        slots: usize,
        diagonals: impl IntoIterator<Item = (i64, Vec<Complex64>)>,
    ) -> Self {
        let mut diags: BTreeMap<usize, Vec<Complex64>> = BTreeMap::new();
        for (offset, d) in diagonals {
            let k = offset.rem_euclid(slots as i64) as usize;
            let entry = diags
                .entry(k)
                .or_insert_with(|| vec![Complex64::new(0.0, 0.0); slots]);
            entry.iter_mut().zip(&d).for_each(|(a, b)| *a += b);
        }
        let mut t = Self { slots, diags };
        t.prune();
        t
    }

    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The nonzero diagonals by offset.
    pub fn diagonals(&self) -> &BTreeMap<usize, Vec<Complex64>> {
        &self.diags
    }

    fn prune(&mut self) {
        self.diags
            .retain(|_, d| d.iter().any(|c| c.norm() > ZERO_DIAGONAL));
    }

    /// self ∘ other (apply `other` first): (A B)[s][s + a + b] = A_a[s] B_b[s + a].
    pub fn after(&self, other: &Self) -> Self {
        let m = self.slots;
        let mut diags: BTreeMap<usize, Vec<Complex64>> = BTreeMap::new();
        for (&a, da) in &self.diags {
            for (&b, db) in &other.diags {
                let k = (a + b) % m;
                let entry = diags
                    .entry(k)
                    .or_insert_with(|| vec![Complex64::new(0.0, 0.0); m]);
                for (s, e) in entry.iter_mut().enumerate() {
                    *e += da[s] * db[(s + a) % m];
                }
            }
        }
        let mut t = Self { slots: m, diags };
        t.prune();
        t
    }

    /// Multiplies the whole map by a constant.
    pub fn scaled(mut self, c: Complex64) -> Self {
        self.diags
            .values_mut()
            .for_each(|d| d.iter_mut().for_each(|x| *x *= c));
        self
    }

    /// Multiplies output row s by `rows[s]` (a diagonal matrix applied after this map).
    pub fn rows_scaled(mut self, rows: &[Complex64]) -> Self {
        self.diags
            .values_mut()
            .for_each(|d| d.iter_mut().zip(rows).for_each(|(x, r)| *x *= r));
        self
    }

    /// The map applied to a plain vector (f64 reference of the homomorphic evaluation).
    pub fn apply_plain(&self, x: &[Complex64]) -> Vec<Complex64> {
        let m = self.slots;
        let mut out = vec![Complex64::new(0.0, 0.0); m];
        for (&k, d) in &self.diags {
            for (s, o) in out.iter_mut().enumerate() {
                *o += d[s] * x[(s + k) % m];
            }
        }
        out
    }

    /// The baby-step giant-step plan of least estimated cost over giant steps g (powers of two) and both
    /// giant-step schemes (see `GiantSteps`): key switches weighted by their measured cost, plus a small
    /// weight per distinct rotation key (each key is 170 MiB at N = 2^16, so fewer keys is worth a little
    /// time).
    pub fn bsgs_plan(&self) -> BsgsPlan {
        let mut best: Option<(f64, BsgsPlan)> = None;
        let mut g = 1usize;
        while g <= self.slots {
            for scheme in [GiantSteps::Direct, GiantSteps::Horner] {
                let plan = BsgsPlan::new(self, g, scheme);
                let cost = plan.estimated_cost();
                if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                    best = Some((cost, plan));
                }
            }
            g <<= 1;
        }
        best.map_or_else(|| BsgsPlan::new(self, 1, GiantSteps::Direct), |(_, p)| p)
    }

    /// The plan with giant step `g` (clamped to a power of two in [1, slots]) and the given scheme.
    pub fn bsgs_plan_with(&self, g: usize, scheme: GiantSteps) -> BsgsPlan {
        let g = g
            .clamp(1, self.slots.max(1))
            .next_power_of_two()
            .min(self.slots.max(1));
        BsgsPlan::new(self, g, scheme)
    }
}

/// Relative costs for choosing a BSGS plan, from the per-operation profile at N = 2^16
/// (docs/bootstrapping.md): a hoisted baby rotation (key inner product, two ModDowns, automorphism) is 1;
/// a giant rotation adds its own decomposition (ModUp): 1.9; a rotation key held in memory: 0.25.
const BABY_COST: f64 = 1.0;
const GIANT_COST: f64 = 1.9;
const KEY_COST: f64 = 0.25;

/// How the giant steps of a BSGS plan are applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GiantSteps {
    /// sum_j rot_{jg}(inner_j): one rotation and one key per nonzero giant offset j g.
    Direct,
    /// Horner's scheme on signed giant indices: inner_0 + rot_g(inner_1 + rot_g(inner_2 + ...)) plus the
    /// same with rot_{-g} for negative indices. One rotation per giant index up to the largest (the same
    /// count as `Direct` when every index occurs, as in the DFT factors) but only the two keys rot_{±g}.
    Horner,
}

/// How a transform is evaluated: giant step g, and per signed giant index j the baby offsets i (0 <= i < g,
/// offset k = j g + i modulo the slots) with their diagonals pre-rotated by -j g.
#[derive(Clone, Debug)]
pub struct BsgsPlan {
    slots: usize,
    giant_step: usize,
    scheme: GiantSteps,
    groups: BTreeMap<i64, Vec<(usize, Vec<Complex64>)>>,
    /// Whether `groups` holds the diagonals' subring coefficients (`Encoder::slot_coefficients`, done once
    /// by `with_slot_coefficients`) instead of their slot values: each use then skips the FFT. A diagonal
    /// that repeats with period p is kept as its p coefficients (the subring of X^(N / 2p)).
    coefficients: bool,
    /// Direct NTT-form evaluation of the short-period diagonals (set with `coefficients`).
    subring: Option<Arc<SubringNtt>>,
}

/// The smallest power-of-two period of `d` (exact equality: the DFT factors are exactly periodic, their
/// entries computed from s mod len by the same floating-point operations).
fn period(d: &[Complex64]) -> usize {
    let mut p = 1;
    while p < d.len() && (p..d.len()).any(|s| d[s] != d[s % p]) {
        p <<= 1;
    }
    p
}

impl BsgsPlan {
    fn new(t: &LinearTransform, g: usize, scheme: GiantSteps) -> Self {
        let m = t.slots;
        let mut groups: BTreeMap<i64, Vec<(usize, Vec<Complex64>)>> = BTreeMap::new();
        for (&k, d) in &t.diags {
            // Signed offset in (-m/2, m/2] so that the DFT factors' ±h offsets stay near 0.
            let signed = if k > m / 2 {
                k as i64 - m as i64
            } else {
                k as i64
            };
            let j = signed.div_euclid(g as i64);
            let i = signed.rem_euclid(g as i64) as usize;
            let shift = (j.rem_euclid(m as i64)) as usize * g % m;
            // rot_{-jg}(d)[s] = d[s - jg].
            let rotated: Vec<Complex64> = (0..m).map(|s| d[(s + m - shift) % m]).collect();
            groups.entry(j).or_default().push((i, rotated));
        }
        Self {
            slots: m,
            giant_step: g,
            scheme,
            groups,
            coefficients: false,
            subring: None,
        }
    }

    /// The plan with every diagonal replaced by its subring coefficients over its period, so that `apply`
    /// encodes a diagonal with one rounding and one NTT per limb and no FFT, and a short-period one
    /// (2 p <= `subring::MAX_TERMS`) without an NTT either. Memory: p complex values per diagonal.
    pub fn with_slot_coefficients(mut self, encoder: &Encoder) -> Result<Self, RuntimeError> {
        if self.coefficients {
            return Ok(self);
        }
        self.groups
            .par_iter_mut()
            .flat_map(|(_, group)| group.par_iter_mut())
            .try_for_each(|(_, diag)| -> Result<(), RuntimeError> {
                let p = period(diag);
                *diag = encoder.slot_coefficients(&diag[..p], p)?;
                Ok(())
            })?;
        let short = self
            .groups
            .values()
            .flatten()
            .any(|(_, c)| 2 * c.len() <= subring::MAX_TERMS);
        if short {
            self.subring = Some(Arc::new(SubringNtt::new(encoder.params())?));
        }
        self.coefficients = true;
        Ok(self)
    }

    /// A diagonal (as stored in `groups`) encoded at `level` and `scale`, in the memory of `buffer`
    /// (a previous plaintext's, so that no encoding pays fresh pages).
    fn encode_diagonal(
        &self,
        encoder: &Encoder,
        diag: &[Complex64],
        level: usize,
        scale: f64,
        mut buffer: Vec<u64>,
    ) -> Result<Plaintext, RuntimeError> {
        let direct = match (&self.subring, self.coefficients) {
            (Some(sub), true) => sub.encode_into(diag, level, scale, &mut buffer)?,
            _ => None,
        };
        let poly = if let Some(poly) = direct {
            poly
        } else if self.coefficients {
            encoder.encode_slot_coefficients_into(diag, level, scale, false, buffer)?
        } else {
            let coeffs = encoder.slot_coefficients(diag, self.slots)?;
            encoder.encode_slot_coefficients_into(&coeffs, level, scale, false, buffer)?
        };
        Ok(Plaintext {
            poly,
            level,
            scale,
            slots: self.slots,
        })
    }

    pub fn giant_step(&self) -> usize {
        self.giant_step
    }

    pub fn scheme(&self) -> GiantSteps {
        self.scheme
    }

    /// The distinct nonzero baby offsets.
    pub fn baby_rotations(&self) -> Vec<usize> {
        let mut v: Vec<usize> = self
            .groups
            .values()
            .flat_map(|g| g.iter().map(|(i, _)| *i))
            .filter(|&i| i != 0)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Left rotation by `k` slots as an offset in [0, slots).
    fn left(&self, k: i64) -> usize {
        k.rem_euclid(self.slots as i64) as usize
    }

    /// The distinct nonzero giant rotations a key is needed for (as left rotations in [0, slots)).
    pub fn giant_rotations(&self) -> Vec<usize> {
        let g = self.giant_step as i64;
        let mut v: Vec<usize> = match self.scheme {
            GiantSteps::Direct => self.groups.keys().map(|&j| self.left(j * g)).collect(),
            GiantSteps::Horner => {
                let (lo, hi) = self.giant_range();
                let mut v = Vec::new();
                if hi > 0 {
                    v.push(self.left(g));
                }
                if lo < 0 {
                    v.push(self.left(-g));
                }
                v
            }
        };
        v.retain(|&k| k != 0);
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The smallest and largest giant index (0 included).
    fn giant_range(&self) -> (i64, i64) {
        let lo = self.groups.keys().next().copied().unwrap_or(0).min(0);
        let hi = self.groups.keys().next_back().copied().unwrap_or(0).max(0);
        (lo, hi)
    }

    /// Giant-step key switches per evaluation.
    pub fn giant_count(&self) -> usize {
        match self.scheme {
            GiantSteps::Direct => self
                .groups
                .keys()
                .filter(|&&j| self.left(j * self.giant_step as i64) != 0)
                .count(),
            GiantSteps::Horner => {
                if self.left(self.giant_step as i64) == 0 {
                    return 0;
                }
                let (lo, hi) = self.giant_range();
                (hi - lo) as usize
            }
        }
    }

    /// Every rotation (left, in slots) this plan needs a Galois key for.
    pub fn rotations(&self) -> Vec<i64> {
        let mut v: Vec<i64> = self
            .baby_rotations()
            .into_iter()
            .chain(self.giant_rotations())
            .map(|k| k as i64)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Key switches per evaluation (hoisted baby steps count once each).
    pub fn rotation_count(&self) -> usize {
        self.baby_rotations().len() + self.giant_count()
    }

    fn estimated_cost(&self) -> f64 {
        self.baby_rotations().len() as f64 * BABY_COST
            + self.giant_count() as f64 * GIANT_COST
            + self.rotations().len() as f64 * KEY_COST
    }

    /// Bytes held by the stored diagonals (slot values or subring coefficients, 16 bytes each).
    pub fn diagonal_bytes(&self) -> usize {
        self.groups
            .values()
            .flatten()
            .map(|(_, d)| d.len() * std::mem::size_of::<Complex64>())
            .sum()
    }

    /// Number of plaintext diagonals.
    pub fn diagonal_count(&self) -> usize {
        self.groups.values().map(Vec::len).sum()
    }

    /// Evaluates the transform on `ct` (whose slot count must be this plan's), consuming one level. The
    /// diagonals are encoded at the scale that makes the output scale exactly `target_scale` after the
    /// rescale. Diagonals are encoded when used, limb by limb inside each giant group's products
    /// (`group_product_by_limb`), so no plaintext is stored or held whole.
    pub fn apply(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        self.apply_double_hoisted(eval, encoder, ct, target_scale, true)
    }

    /// `apply` with one ModDown per rotation (single hoisting: the baby rotations share one
    /// decomposition, each brought down to Q_l before its products), the evaluation before session 7:
    /// the reference of the double-hoisted one in tests and benchmarks.
    pub fn apply_single_hoisted(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        let mut out = self.apply_before_rescale_with(eval, encoder, ct, target_scale, true)?;
        eval.rescale_assign(&mut out)?;
        eval.set_scale(&mut out, target_scale)?;
        Ok(out)
    }

    /// `apply` without its final rescale: the sum of the products at `ct.level`, whose scale becomes
    /// `target_scale` once rescaled. For a caller that adds something at this scale first (where
    /// key-switch noise, which is absolute, is far below the signal).
    pub fn apply_before_rescale(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        self.apply_double_hoisted(eval, encoder, ct, target_scale, false)
    }

    /// `apply_before_rescale` by single hoisting (see `apply_single_hoisted`), with each giant group's
    /// products computed limb by limb (`by_limb`, see
    /// `group_product_by_limb`) or from whole encoded plaintexts (the path for coefficients beyond i64,
    /// and the reference in tests: both give the same ciphertext bit for bit).
    pub(crate) fn apply_before_rescale_with(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
        by_limb: bool,
    ) -> Result<Ciphertext, RuntimeError> {
        self.check_input(ct)?;
        let level = ct.level;
        let q_top = eval.params().q()[level] as f64;
        let pt_scale = target_scale * q_top / ct.scale;
        let babies = self.baby_rotations();
        let mut shifts: Vec<i64> = vec![0];
        shifts.extend(babies.iter().map(|&i| i as i64));
        let rotated = profile::timed(
            "baby rotations (hoisted key switches)",
            level,
            babies.len(),
            // Key switches one after the other: inside the circuit's own joins the evaluator's side-by-side
            // key switches measured 4-11% more wall and 7-13% more CPU (docs/bootstrapping.md, session 5).
            || eval.rotate_hoisted_sequential(ct, &shifts),
        )?;
        let baby_of: BTreeMap<usize, &Ciphertext> = shifts
            .iter()
            .map(|&i| i as usize)
            .zip(rotated.iter())
            .collect();
        // Buffers of this transform's plaintexts, reused from group to group (a lock: groups are encoded
        // side by side).
        let spare: std::sync::Mutex<Vec<Vec<u64>>> = std::sync::Mutex::new(Vec::new());
        let take_buffer = || {
            spare
                .lock()
                .map(|mut v| v.pop().unwrap_or_default())
                .unwrap_or_default()
        };
        // inner_j = sum_i rot_{-jg}(diag) ⊙ rot_i(x), one giant group at a time: limb by limb, or (the
        // fallback for coefficients beyond i64) its diagonals encoded whole, side by side.
        let inner = |j: i64| -> Result<Option<Ciphertext>, RuntimeError> {
            let Some(group) = self.groups.get(&j) else {
                return Ok(None);
            };
            if by_limb {
                let terms = group
                    .iter()
                    .map(|(i, diag)| {
                        let x = *baby_of.get(i).ok_or(RuntimeError::Internal {
                            what: "BSGS baby rotation missing from the hoisted set",
                        })?;
                        Ok((x, diag.as_slice()))
                    })
                    .collect::<Result<Vec<_>, RuntimeError>>()?;
                let sum = profile::timed(
                    "diagonal encoding + multiply-add (by limb)",
                    level,
                    terms.len(),
                    || self.group_product_by_limb(eval, encoder, &terms, level, pt_scale),
                )?;
                if sum.is_some() {
                    return Ok(sum);
                }
            }
            let terms = group
                .par_iter()
                .map(|(i, diag)| {
                    let buffer = take_buffer();
                    let pt = profile::timed("diagonal encoding", level, 1, || {
                        self.encode_diagonal(encoder, diag, level, pt_scale, buffer)
                    })?;
                    let x = *baby_of.get(i).ok_or(RuntimeError::Internal {
                        what: "BSGS baby rotation missing from the hoisted set",
                    })?;
                    Ok((x, pt))
                })
                .collect::<Result<Vec<_>, RuntimeError>>()?;
            let sum = profile::timed("plaintext multiply-add", level, terms.len(), || {
                multiply_accumulate(eval, &terms)
            });
            // The plaintexts' buffers serve the next group's encodings (kept here, not in the key
            // switches' pool, which they would crowd out: that cost the key switches 30-60%).
            if let Ok(mut v) = spare.lock() {
                v.extend(terms.into_iter().map(|(_, pt)| pt.poly.into_data()));
            }
            sum.map(Some)
        };
        let g = self.giant_step as i64;
        let rotate = |c: &Ciphertext, k: i64| {
            profile::timed("giant rotation (key switch)", level, 1, || {
                eval.rotate(c, k)
            })
        };
        // Additions mod q are exact, so the order in which the parts below are summed does not change a
        // bit of the result: the side-by-side evaluation equals the sequential one.
        let add_into = |acc: &mut Option<Ciphertext>, c: Option<Ciphertext>| match (acc.as_mut(), c)
        {
            (_, None) => Ok(()),
            (None, Some(c)) => {
                *acc = Some(c);
                Ok(())
            }
            (Some(a), Some(c)) => eval.add_assign(a, &c),
        };
        let mut total: Option<Ciphertext> = None;
        match self.scheme {
            GiantSteps::Direct => {
                // Every giant group is independent: all of them side by side.
                let parts = self
                    .groups
                    .keys()
                    .copied()
                    .collect::<Vec<i64>>()
                    .into_par_iter()
                    .map(|j| -> Result<Option<Ciphertext>, RuntimeError> {
                        let Some(sum) = inner(j)? else {
                            return Ok(None);
                        };
                        let k = self.left(j * g);
                        Ok(Some(if k == 0 { sum } else { rotate(&sum, k as i64)? }))
                    })
                    .collect::<Result<Vec<_>, RuntimeError>>()?;
                for part in parts {
                    add_into(&mut total, part)?;
                }
            }
            GiantSteps::Horner => {
                let (lo, hi) = self.giant_range();
                // Positive indices hi..1 with rot_g, negative ones lo..-1 with rot_{-g} (as the left rotation
                // slots - g, the key `rotations` lists), each from the outermost inwards:
                // acc <- rot(acc) + inner_j, and one last rotation into the total. The two chains and
                // inner_0 are independent and run side by side; within a chain the next group's
                // encodings and products run beside the rotation of the accumulator.
                let chain = |indices: Vec<i64>,
                             step: i64|
                 -> Result<Option<Ciphertext>, RuntimeError> {
                    let mut acc: Option<Ciphertext> = None;
                    for j in indices {
                        match acc.take() {
                            Some(a) => {
                                let (rotated, part) = rayon::join(|| rotate(&a, step), || inner(j));
                                drop(a);
                                acc = Some(rotated?);
                                add_into(&mut acc, part?)?;
                            }
                            None => add_into(&mut acc, inner(j)?)?,
                        }
                    }
                    acc.map(|a| rotate(&a, step)).transpose()
                };
                let (positive, (negative, zero)) = rayon::join(
                    || chain((1..=hi).rev().collect(), self.left(g) as i64),
                    || {
                        rayon::join(
                            || chain((lo..=-1).collect(), self.left(-g) as i64),
                            || inner(0),
                        )
                    },
                );
                add_into(&mut total, zero?)?;
                add_into(&mut total, positive?)?;
                add_into(&mut total, negative?)?;
            }
        }
        match total {
            Some(t) => Ok(t),
            // The zero map: ct * 0 keeps the bookkeeping consistent.
            None => eval.mul_const_with_scale(ct, Complex64::new(0.0, 0.0), pt_scale),
        }
    }
}

/// A ciphertext held in the extended basis Q_l P (see `keyswitch::lift_to_extended`): (c_0, c_1).
type Extended = (RnsPoly, RnsPoly);

impl BsgsPlan {
    /// The transform of `ct` by double hoisting, at `ct.scale * pt_scale`, still in the extended basis
    /// Q_l P: the baby rotations share one decomposition and skip their ModDowns, every giant group's
    /// products are summed over Q_l P, a giant rotation brings only the c_1 of its input down (for its own
    /// ModUp) and leaves its output in Q_l P, and the caller ends with one ModDown (or ModDown + rescale)
    /// of the total. None for the zero map.
    fn apply_extended(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        pt_scale: f64,
    ) -> Result<Option<Extended>, RuntimeError> {
        use crate::ckks::keyswitch::{
            check_key_level, decompose, hoisted_image_extended, lift_to_extended, rotate_extended,
        };
        use crate::ring::automorphism::galois_element_for_rotation;
        const OP: &str = "linear transform";
        if ct.polys.len() != 2 {
            return Err(RuntimeError::Degree {
                op: OP,
                degree: ct.polys.len() - 1,
            });
        }
        let params = eval.params();
        let ring = params.ring();
        let n = params.n();
        let level = ct.level;
        // The key and NTT permutation of a left rotation by k, None for the identity.
        let key_of = |k: usize| -> Result<_, RuntimeError> {
            let g = galois_element_for_rotation(k as i64, n);
            if g == 1 {
                return Ok(None);
            }
            let (key, perm) = eval
                .galois_key(g)
                .ok_or_else(|| RuntimeError::MissingGaloisKey {
                    op: OP,
                    what: format!("rotation by {k}"),
                })?;
            check_key_level(OP, key, level, || format!("rotation by {k}"))?;
            Ok(Some((key, perm)))
        };
        let babies = self.baby_rotations();
        let baby_keys = babies
            .iter()
            .map(|&i| Ok((i, key_of(i)?)))
            .collect::<Result<Vec<_>, RuntimeError>>()?;
        let rotated: Vec<(usize, Extended)> = profile::timed(
            "baby rotations (double-hoisted: in Q_l P)",
            level,
            babies.len(),
            || {
                let lifted = (
                    lift_to_extended(params, &ct.polys[0]),
                    lift_to_extended(params, &ct.polys[1]),
                );
                let dec = (!baby_keys.is_empty()).then(|| decompose(params, &ct.polys[1]));
                // One after the other, each limb-parallel (as `rotate_hoisted_sequential`).
                let mut out: Vec<(usize, Extended)> = baby_keys
                    .iter()
                    .map(|&(i, key)| {
                        let image = match (key, dec.as_ref()) {
                            (Some((key, perm)), Some(dec)) => {
                                hoisted_image_extended(params, &lifted.0, dec, key, perm)
                            }
                            _ => (lifted.0.clone(), lifted.1.clone()),
                        };
                        (i, image)
                    })
                    .collect();
                out.push((0, lifted));
                out
            },
        );
        let baby_of: BTreeMap<usize, &Extended> = rotated.iter().map(|(i, x)| (*i, x)).collect();
        let inner = |j: i64| -> Result<Option<Extended>, RuntimeError> {
            let Some(group) = self.groups.get(&j) else {
                return Ok(None);
            };
            let xs = group
                .iter()
                .map(|(i, _)| {
                    baby_of.get(i).copied().ok_or(RuntimeError::Internal {
                        what: "BSGS baby rotation missing from the hoisted set",
                    })
                })
                .collect::<Result<Vec<&Extended>, RuntimeError>>()?;
            let c0: Vec<&RnsPoly> = xs.iter().map(|x| &x.0).collect();
            let c1: Vec<&RnsPoly> = xs.iter().map(|x| &x.1).collect();
            let p_len = params.p().len();
            let mut o0 = RnsPoly::pooled_uninit(n, level + 1, p_len, crate::ring::Form::Ntt);
            let mut o1 = RnsPoly::pooled_uninit(n, level + 1, p_len, crate::ring::Form::Ntt);
            let rounded = if self.coefficients {
                group
                    .par_iter()
                    .map(|(_, d)| self.round_diagonal(encoder, d, level, pt_scale))
                    .collect::<Result<Option<Vec<_>>, RuntimeError>>()?
            } else {
                None
            };
            if let Some(rounded) = rounded {
                profile::timed(
                    "diagonal encoding + multiply-add (by limb, Q_l P)",
                    level,
                    group.len(),
                    || {
                        self.fill_group_by_limb(
                            eval, encoder, &rounded, &c0, &c1, level, &mut o0, &mut o1,
                        )
                    },
                );
            } else {
                // Coefficients beyond i64: whole plaintexts over Q_l P.
                let pts = group
                    .par_iter()
                    .map(|(_, diag)| {
                        profile::timed("diagonal encoding (Q_l P)", level, 1, || {
                            if self.coefficients {
                                encoder.encode_slot_coefficients(diag, level, pt_scale, true)
                            } else {
                                let coeffs = encoder.slot_coefficients(diag, self.slots)?;
                                encoder.encode_slot_coefficients(&coeffs, level, pt_scale, true)
                            }
                        })
                    })
                    .collect::<Result<Vec<RnsPoly>, RuntimeError>>()?;
                let pts: Vec<&RnsPoly> = pts.iter().collect();
                profile::timed("plaintext multiply-add (Q_l P)", level, group.len(), || {
                    accumulate_pair(ring, &pts, &c0, &c1, level + 1, &mut o0, &mut o1, true)
                });
            }
            Ok(Some((o0, o1)))
        };
        let rotate = |x: Extended, k: usize| -> Result<Extended, RuntimeError> {
            match key_of(k)? {
                None => Ok(x),
                Some((key, perm)) => Ok(profile::timed(
                    "giant rotation (double-hoisted: in Q_l P)",
                    level,
                    1,
                    || rotate_extended(params, x.0, x.1, key, perm),
                )),
            }
        };
        let add_into = |acc: &mut Option<Extended>, part: Option<Extended>| {
            let Some(part) = part else { return };
            match acc.as_mut() {
                None => *acc = Some(part),
                Some(a) => {
                    ring.add_assign(&mut a.0, &part.0);
                    ring.add_assign(&mut a.1, &part.1);
                    crate::ring::scratch::give(part.0.into_data());
                    crate::ring::scratch::give(part.1.into_data());
                }
            }
        };
        let g = self.giant_step as i64;
        let mut total: Option<Extended> = None;
        match self.scheme {
            GiantSteps::Direct => {
                let parts = self
                    .groups
                    .keys()
                    .copied()
                    .collect::<Vec<i64>>()
                    .into_par_iter()
                    .map(|j| -> Result<Option<Extended>, RuntimeError> {
                        let Some(sum) = inner(j)? else {
                            return Ok(None);
                        };
                        rotate(sum, self.left(j * g)).map(Some)
                    })
                    .collect::<Result<Vec<_>, RuntimeError>>()?;
                for part in parts {
                    add_into(&mut total, part);
                }
            }
            GiantSteps::Horner => {
                let (lo, hi) = self.giant_range();
                // As in `apply_before_rescale_with`: two chains acc <- rot(acc) + inner_j and inner_0,
                // side by side; additions mod q are exact, so the order does not change the result.
                let chain = |indices: Vec<i64>,
                             step: usize|
                 -> Result<Option<Extended>, RuntimeError> {
                    let mut acc: Option<Extended> = None;
                    for j in indices {
                        match acc.take() {
                            Some(a) => {
                                let (rotated, part) = rayon::join(|| rotate(a, step), || inner(j));
                                acc = Some(rotated?);
                                add_into(&mut acc, part?);
                            }
                            None => add_into(&mut acc, inner(j)?),
                        }
                    }
                    acc.map(|a| rotate(a, step)).transpose()
                };
                let (positive, (negative, zero)) = rayon::join(
                    || chain((1..=hi).rev().collect(), self.left(g)),
                    || rayon::join(|| chain((lo..=-1).collect(), self.left(-g)), || inner(0)),
                );
                add_into(&mut total, zero?);
                add_into(&mut total, positive?);
                add_into(&mut total, negative?);
            }
        }
        drop(rotated);
        Ok(total)
    }

    /// `apply` by double hoisting (`apply_extended`), the final ModDown fused with the rescale.
    fn apply_double_hoisted(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
        rescale: bool,
    ) -> Result<Ciphertext, RuntimeError> {
        use crate::ckks::keyswitch::{mod_down, mod_down_rescale};
        self.check_input(ct)?;
        let params = eval.params();
        let level = ct.level;
        let pt_scale = target_scale * params.q()[level] as f64 / ct.scale;
        let Some((x0, x1)) = self.apply_extended(eval, encoder, ct, pt_scale)? else {
            let zero = eval.mul_const_with_scale(ct, Complex64::new(0.0, 0.0), pt_scale)?;
            return if rescale {
                let mut out = eval.rescale(&zero)?;
                eval.set_scale(&mut out, target_scale)?;
                Ok(out)
            } else {
                Ok(zero)
            };
        };
        let (polys, out_level, scale) = if rescale {
            let (r0, r1) = profile::timed("ModDown + rescale (Q_l P -> Q_(l-1))", level, 2, || {
                rayon::join(
                    || mod_down_rescale(params, x0),
                    || mod_down_rescale(params, x1),
                )
            });
            let missing = RuntimeError::Internal {
                what: "no ModDown+rescale tables at this level",
            };
            (
                vec![r0.ok_or(missing.clone())?, r1.ok_or(missing)?],
                level - 1,
                target_scale,
            )
        } else {
            let (r0, r1) = profile::timed("ModDown (Q_l P -> Q_l)", level, 2, || {
                rayon::join(|| mod_down(params, x0), || mod_down(params, x1))
            });
            (vec![r0, r1], level, ct.scale * pt_scale)
        };
        Ok(Ciphertext {
            polys,
            level: out_level,
            scale,
            slots: ct.slots,
            fingerprint: ct.fingerprint,
        })
    }

    /// `apply` of `ct` plus the complex conjugate of that, rescaled once to `target_scale`: the
    /// conjugation runs on the extended-basis sum (its c_1 alone brought down for the key switch), and
    /// one ModDown + rescale ends both (CoeffsToSlots' and SlotsToCoeffs' last stages with real slots).
    pub fn apply_plus_conjugate(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
    ) -> Result<Ciphertext, RuntimeError> {
        use crate::ckks::keyswitch::{check_key_level, image_extended, mod_down_rescale};
        use crate::ring::automorphism::galois_element_for_conjugation;
        const OP: &str = "linear transform + conjugate";
        self.check_input(ct)?;
        let params = eval.params();
        let ring = params.ring();
        let level = ct.level;
        let g = galois_element_for_conjugation(params.n());
        let (key, perm) = eval
            .galois_key(g)
            .ok_or_else(|| RuntimeError::MissingGaloisKey {
                op: OP,
                what: "conjugation".into(),
            })?;
        check_key_level(OP, key, level, || "conjugation".into())?;
        let pt_scale = target_scale * params.q()[level] as f64 / ct.scale;
        let Some((mut x0, mut x1)) = self.apply_extended(eval, encoder, ct, pt_scale)? else {
            // The zero map (and its conjugate): the plain path's bookkeeping.
            return self.apply(eval, encoder, ct, target_scale);
        };
        let (c0, c1) = profile::timed("conjugation (double-hoisted: in Q_l P)", level, 1, || {
            // x1 is kept for the sum: its ModDown works on a (pooled) copy.
            let mut copy =
                RnsPoly::pooled_uninit(params.n(), level + 1, params.p().len(), x1.form());
            copy.data_mut().copy_from_slice(x1.data());
            image_extended(params, &x0, copy, key, perm)
        });
        ring.add_assign(&mut x0, &c0);
        ring.add_assign(&mut x1, &c1);
        crate::ring::scratch::give(c0.into_data());
        crate::ring::scratch::give(c1.into_data());
        let (r0, r1) = profile::timed("ModDown + rescale (Q_l P -> Q_(l-1))", level, 2, || {
            rayon::join(
                || mod_down_rescale(params, x0),
                || mod_down_rescale(params, x1),
            )
        });
        let missing = RuntimeError::Internal {
            what: "no ModDown+rescale tables at this level",
        };
        Ok(Ciphertext {
            polys: vec![r0.ok_or(missing.clone())?, r1.ok_or(missing)?],
            level: level - 1,
            scale: target_scale,
            slots: ct.slots,
            fingerprint: ct.fingerprint,
        })
    }

    /// `apply` of `ct` and the complex conjugate c of that, as the two sums x + c and x - c, each
    /// rescaled once to `target_scale`: one conjugation on the extended-basis sum (as
    /// `apply_plus_conjugate`, where its key-switch noise is negligible) serves both, and four ModDown +
    /// rescales end them. x + c is twice the real part of the transform, x - c 2i times its imaginary
    /// part: the paired bootstrap's splits of one complex message into two real ones.
    pub fn apply_conjugate_split(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        ct: &Ciphertext,
        target_scale: f64,
    ) -> Result<(Ciphertext, Ciphertext), RuntimeError> {
        use crate::ckks::keyswitch::{check_key_level, image_extended, mod_down_rescale};
        use crate::ring::automorphism::galois_element_for_conjugation;
        const OP: &str = "linear transform + conjugate split";
        self.check_input(ct)?;
        let params = eval.params();
        let ring = params.ring();
        let level = ct.level;
        let g = galois_element_for_conjugation(params.n());
        let (key, perm) = eval
            .galois_key(g)
            .ok_or_else(|| RuntimeError::MissingGaloisKey {
                op: OP,
                what: "conjugation".into(),
            })?;
        check_key_level(OP, key, level, || "conjugation".into())?;
        let pt_scale = target_scale * params.q()[level] as f64 / ct.scale;
        let Some((mut x0, mut x1)) = self.apply_extended(eval, encoder, ct, pt_scale)? else {
            // The zero map: both sums are zero.
            let zero = self.apply(eval, encoder, ct, target_scale)?;
            return Ok((zero.clone(), zero));
        };
        let pooled_copy = |x: &RnsPoly| {
            let mut copy =
                RnsPoly::pooled_uninit(params.n(), level + 1, params.p().len(), x.form());
            copy.data_mut().copy_from_slice(x.data());
            copy
        };
        let (c0, c1) = profile::timed("conjugation (double-hoisted: in Q_l P)", level, 1, || {
            // x1 is kept for the sums: its ModDown works on a (pooled) copy.
            image_extended(params, &x0, pooled_copy(&x1), key, perm)
        });
        // In place, without copies of x (two extended polynomials, ~14 MiB each at N = 2^16): c <- x - c
        // (the difference), then x <- 2 x - (x - c) = x + c (the sum); exact mod every prime.
        let twos = vec![2u64; level + 1 + params.p().len()];
        let (mut y0, mut y1) = (c0, c1);
        for (x, y) in [(&mut x0, &mut y0), (&mut x1, &mut y1)] {
            ring.neg_assign(y);
            ring.add_assign(y, x);
            ring.mul_rns_scalar_assign(x, &twos);
            ring.sub_assign(x, y);
        }
        let ((s0, s1), (d0, d1)) =
            profile::timed("ModDown + rescale (Q_l P -> Q_(l-1))", level, 4, || {
                rayon::join(
                    || {
                        rayon::join(
                            || mod_down_rescale(params, x0),
                            || mod_down_rescale(params, x1),
                        )
                    },
                    || {
                        rayon::join(
                            || mod_down_rescale(params, y0),
                            || mod_down_rescale(params, y1),
                        )
                    },
                )
            });
        let missing = RuntimeError::Internal {
            what: "no ModDown+rescale tables at this level",
        };
        let out = |p0: Option<RnsPoly>, p1: Option<RnsPoly>| -> Result<Ciphertext, RuntimeError> {
            Ok(Ciphertext {
                polys: vec![p0.ok_or(missing.clone())?, p1.ok_or(missing.clone())?],
                level: level - 1,
                scale: target_scale,
                slots: ct.slots,
                fingerprint: ct.fingerprint,
            })
        };
        Ok((out(s0, s1)?, out(d0, d1)?))
    }

    /// The slot count and level checks of every `apply`.
    fn check_input(&self, ct: &Ciphertext) -> Result<(), RuntimeError> {
        if ct.slots != self.slots {
            return Err(RuntimeError::SlotMismatch {
                op: "linear transform",
                left: ct.slots,
                right: self.slots,
            });
        }
        if ct.level == 0 {
            return Err(RuntimeError::LevelTooLow {
                op: "linear transform",
                level: ct.level,
                needed: 1,
            });
        }
        Ok(())
    }
}

/// sum_t x_t ⊙ pt_t over ciphertexts at one level and scale and plaintexts at one scale: products summed in
/// u128 and reduced once per coefficient (a full reduction per product cost as much as the product); limbs
/// of primes below 2^51 (SlotsToCoeffs' 40-bit ones) on the AVX-512 IFMA kernel where the CPU has it.
fn multiply_accumulate(
    eval: &Evaluator,
    terms: &[(&Ciphertext, Plaintext)],
) -> Result<Ciphertext, RuntimeError> {
    multiply_accumulate_with(eval, terms, true)
}

/// Checks that the terms of one giant group agree in level, slots, scale and parameters (with `first`),
/// and returns the output ciphertext's shape: polynomials at that level with unspecified contents (the
/// caller writes every limb), scale x.scale * pt_scale.
fn group_output(
    eval: &Evaluator,
    xs: &[&Ciphertext],
    level: usize,
    pt_scale: f64,
) -> Result<Ciphertext, RuntimeError> {
    let first = xs.first().ok_or(RuntimeError::Internal {
        what: "BSGS giant group without diagonals",
    })?;
    let same = xs.iter().all(|x| {
        x.level == level
            && x.slots == first.slots
            && x.fingerprint == first.fingerprint
            && x.polys.len() == first.polys.len()
            && x.scale == first.scale
    });
    if !same {
        return Err(RuntimeError::Internal {
            what: "BSGS terms of one giant group differ in level, slots, scale or parameters",
        });
    }
    let n = eval.params().n();
    Ok(Ciphertext {
        // Pooled buffers (every caller writes every limb in full): fresh zeroed ones cost page faults
        // and kernel zeroing, 28 MiB per giant group at the top of BOOT_N16_L10.
        polys: (0..first.polys.len())
            .map(|_| crate::ring::RnsPoly::pooled_uninit(n, level + 1, 0, crate::ring::Form::Ntt))
            .collect(),
        level,
        scale: first.scale * pt_scale,
        slots: first.slots,
        fingerprint: first.fingerprint,
    })
}

/// `multiply_accumulate`, on the scalar path only unless `simd` (for the paired test).
pub(crate) fn multiply_accumulate_with(
    eval: &Evaluator,
    terms: &[(&Ciphertext, Plaintext)],
    simd: bool,
) -> Result<Ciphertext, RuntimeError> {
    let (first, first_pt) = terms.first().ok_or(RuntimeError::Internal {
        what: "BSGS giant group without diagonals",
    })?;
    if terms.len() == 1 {
        return eval.mul_plain(first, first_pt);
    }
    if terms
        .iter()
        .any(|(_, pt)| pt.level != first.level || pt.scale != first_pt.scale)
    {
        return Err(RuntimeError::Internal {
            what: "BSGS plaintexts of one giant group differ in level or scale",
        });
    }
    let xs: Vec<&Ciphertext> = terms.iter().map(|(x, _)| *x).collect();
    let mut out = group_output(eval, &xs, first.level, first_pt.scale)?;
    let ring = eval.params().ring();
    let n = eval.params().n();
    let q_len = first.level + 1;
    if out.polys.len() == 2 {
        let pts: Vec<&RnsPoly> = terms.iter().map(|(_, pt)| &pt.poly).collect();
        let c0: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[0]).collect();
        let c1: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[1]).collect();
        let (head, tail) = out.polys.split_at_mut(1);
        accumulate_pair(
            ring,
            &pts,
            &c0,
            &c1,
            q_len,
            &mut head[0],
            &mut tail[0],
            simd,
        );
    } else {
        for (p, out_poly) in out.polys.iter_mut().enumerate() {
            out_poly
                .data_mut()
                .par_chunks_mut(n)
                .enumerate()
                .for_each(|(limb, o)| {
                    let pts: Vec<&[u64]> = terms.iter().map(|(_, pt)| pt.poly.limb(limb)).collect();
                    let xs: Vec<&[u64]> = xs.iter().map(|x| x.polys[p].limb(limb)).collect();
                    accumulate_limb_u128(ring.modulus(q_len, limb), &pts, &xs, o);
                });
        }
    }
    Ok(out)
}

/// A diagonal rounded at its plaintext scale, encoded one limb at a time by `encode_limb`.
enum RoundedDiagonal {
    /// A short-period diagonal's subring polynomial (`SubringNtt::rounded`).
    Subring(Vec<i64>),
    /// The N integer coefficients (`Encoder::round_slot_coefficients`).
    Coefficients(Vec<i64>),
}

impl BsgsPlan {
    /// `diag` (subring coefficients, as `with_slot_coefficients` stores them) rounded at `scale` for
    /// `level`; None when a coefficient reaches 2^62 (the whole-plaintext encoding handles that).
    fn round_diagonal(
        &self,
        encoder: &Encoder,
        diag: &[Complex64],
        level: usize,
        scale: f64,
    ) -> Result<Option<RoundedDiagonal>, RuntimeError> {
        if let Some(g) = self
            .subring
            .as_ref()
            .and_then(|sub| sub.rounded(diag, level, scale))
        {
            return Ok(Some(RoundedDiagonal::Subring(g)));
        }
        Ok(encoder
            .round_slot_coefficients(diag, level, scale)?
            .map(RoundedDiagonal::Coefficients))
    }

    /// Limb `i` of the plaintext of `d` over q_0..q_(q_len - 1), then P (limbs i >= q_len: the special
    /// primes, for products in the extended basis).
    fn encode_limb(
        &self,
        encoder: &Encoder,
        d: &RoundedDiagonal,
        q_len: usize,
        i: usize,
        limb: &mut [u64],
    ) {
        match (d, &self.subring) {
            (RoundedDiagonal::Subring(g), Some(sub)) => {
                sub.limb_into(g, sub.prime_of_limb(q_len, i), limb)
            }
            (RoundedDiagonal::Coefficients(c), _) => {
                encoder.encode_rounded_limb_extended(c, q_len, i, limb)
            }
            // `round_diagonal` makes a subring diagonal only when the plan has the tables.
            (RoundedDiagonal::Subring(_), None) => limb.fill(0),
        }
    }

    /// One giant group's sum_t x_t ⊙ encode(diag_t) computed limb by limb: each limb's task encodes the
    /// group's diagonals at that limb only, into a per-thread scratch of (terms x N) words, and
    /// multiply-accumulates them at once, so that no whole plaintext (13-15 MB each at N = 2^16) is ever
    /// held and each plaintext limb is consumed while it is in cache. Exactly the plaintexts and the sums
    /// of the whole-plaintext path. None when the plan does not keep subring coefficients, a ciphertext
    /// is not of degree 1, or a diagonal's rounding exceeds i64 (the caller takes that path then).
    fn group_product_by_limb(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        terms: &[(&Ciphertext, &[Complex64])],
        level: usize,
        pt_scale: f64,
    ) -> Result<Option<Ciphertext>, RuntimeError> {
        if !self.coefficients || terms.iter().any(|(x, _)| x.polys.len() != 2) {
            return Ok(None);
        }
        let rounded = terms
            .par_iter()
            .map(|(_, d)| self.round_diagonal(encoder, d, level, pt_scale))
            .collect::<Result<Option<Vec<_>>, RuntimeError>>()?;
        let Some(rounded) = rounded else {
            return Ok(None);
        };
        let xs: Vec<&Ciphertext> = terms.iter().map(|(x, _)| *x).collect();
        let mut out = group_output(eval, &xs, level, pt_scale)?;
        let c0: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[0]).collect();
        let c1: Vec<&RnsPoly> = xs.iter().map(|x| &x.polys[1]).collect();
        let (head, tail) = out.polys.split_at_mut(1);
        self.fill_group_by_limb(
            eval,
            encoder,
            &rounded,
            &c0,
            &c1,
            level,
            &mut head[0],
            &mut tail[0],
        );
        Ok(Some(out))
    }

    /// (o0, o1) = sum_t (c0_t, c1_t) * encode(rounded_t), limb by limb over every limb of the outputs
    /// (q_0..q_level, and P when the terms are in the extended basis), each limb's plaintext limbs
    /// encoded into a per-thread scratch just before their products.
    #[expect(
        clippy::too_many_arguments,
        reason = "one giant group's operands, called from two places"
    )]
    fn fill_group_by_limb(
        &self,
        eval: &Evaluator,
        encoder: &Encoder,
        rounded: &[RoundedDiagonal],
        c0: &[&RnsPoly],
        c1: &[&RnsPoly],
        level: usize,
        o0: &mut RnsPoly,
        o1: &mut RnsPoly,
    ) {
        let n = eval.params().n();
        let ring = eval.params().ring();
        let q_len = level + 1;
        o0.data_mut()
            .par_chunks_mut(n)
            .zip(o1.data_mut().par_chunks_mut(n))
            .enumerate()
            .for_each(|(i, (o0, o1))| {
                LIMB_SCRATCH.with(|scratch| {
                    // Nothing below re-enters rayon, so the borrow is never taken twice on one thread.
                    let mut buffer = scratch.borrow_mut();
                    buffer.resize(rounded.len() * n, 0);
                    for (d, limb) in rounded.iter().zip(buffer.chunks_mut(n)) {
                        self.encode_limb(encoder, d, q_len, i, limb);
                    }
                    let pts: Vec<&[u64]> = buffer.chunks(n).collect();
                    let x0: Vec<&[u64]> = c0.iter().map(|x| x.limb(i)).collect();
                    let x1: Vec<&[u64]> = c1.iter().map(|x| x.limb(i)).collect();
                    accumulate_limb(ring.modulus(q_len, i), &pts, &x0, &x1, o0, o1, true);
                })
            });
    }
}

#[cfg(test)]
impl BsgsPlan {
    /// Whether every diagonal takes the by-limb path at this level and plaintext scale (tests check that
    /// the comparison with the whole-plaintext path is not vacuous).
    pub(crate) fn by_limb_covers(
        &self,
        encoder: &Encoder,
        level: usize,
        pt_scale: f64,
    ) -> Result<bool, RuntimeError> {
        for (_, d) in self.groups.values().flatten() {
            if self.round_diagonal(encoder, d, level, pt_scale)?.is_none() {
                return Ok(false);
            }
        }
        Ok(self.coefficients)
    }
}

thread_local! {
    /// One giant group's plaintext limbs (terms x N words: 4 MiB for 8 terms at N = 2^16), per thread.
    static LIMB_SCRATCH: std::cell::RefCell<Vec<u64>> = const { std::cell::RefCell::new(Vec::new()) };
}
