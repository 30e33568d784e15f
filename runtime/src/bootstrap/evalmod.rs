//! EvalMod: the homomorphic reduction modulo q_0, by the scaled cosine and double-angle steps.
//!
//! After ModRaise and CoeffsToSlots each slot holds u = t / (q_0 K), where t = Delta m + q_0 I is a raised
//! coefficient (|I| < K with overwhelming probability, see `params`). For |Delta m| << q_0,
//! sin(2 pi K u) / (2 pi) = sin(2 pi t / q_0) / (2 pi) ≈ (t mod q_0) / q_0 = Delta m / q_0.
//! We interpolate c(u) = cos(2 pi (K u - 1/4) / 2^r) on [-1, 1] by a Chebyshev polynomial (a small
//! argument range, so a low degree), then apply c <- 2 c^2 - 1 r times: cos(2 pi (K u - 1/4)) =
//! sin(2 pi K u). Optionally y <- y + y^3 / 6 (the first terms of arcsin, two more levels) removes the
//! sine's curvature, so that q_0 / Delta can be 2^10 instead of 2^16: every error before SlotsToCoeffs is
//! amplified by q_0 / Delta, so this buys about 6 bits. The 1 / (2 pi) and q_0 / Delta go into
//! SlotsToCoeffs.
//!
//! The Chebyshev polynomial is evaluated by recursive splitting p = q T_m + r (m a power of two) down to
//! baby polynomials of degree < g, which are linear combinations of T_1..T_{g-1} (Lattigo's and OpenFHE's
//! scheme). Each baby combination's constants are encoded at the scale that lands the result exactly on the
//! scale its consumer needs, so ciphertexts at different scales are never added.

use std::borrow::Cow;
use std::collections::BTreeMap;

use num_complex::Complex64;
use rayon::prelude::*;

use crate::bootstrap::profile;
use crate::ckks::encoder::reduce_f64_integer;
use crate::ckks::{Ciphertext, Evaluator};
use crate::error::RuntimeError;
use crate::ring::limbs::{self, Pointwise};
use crate::ring::modulus::ShoupConst;
use crate::ring::{Form, RnsPoly};

/// Chebyshev coefficients c_0..c_d of the interpolant of `f` on [-1, 1] at the d + 1 Chebyshev nodes.
pub fn chebyshev_interpolate(f: impl Fn(f64) -> f64, degree: usize) -> Vec<f64> {
    let n = degree + 1;
    let pi = std::f64::consts::PI;
    let values: Vec<f64> = (0..n)
        .map(|k| f((pi * (k as f64 + 0.5) / n as f64).cos()))
        .collect();
    (0..n)
        .map(|j| {
            let s: f64 = values
                .iter()
                .enumerate()
                .map(|(k, v)| v * (pi * j as f64 * (k as f64 + 0.5) / n as f64).cos())
                .sum();
            let c = 2.0 * s / n as f64;
            if j == 0 {
                c / 2.0
            } else {
                c
            }
        })
        .collect()
}

/// sum c_j T_j(x) by Clenshaw's recurrence.
pub fn chebyshev_eval(coeffs: &[f64], x: f64) -> f64 {
    let (mut b1, mut b2) = (0.0, 0.0);
    for &c in coeffs.iter().skip(1).rev() {
        let b0 = 2.0 * x * b1 - b2 + c;
        b2 = b1;
        b1 = b0;
    }
    coeffs.first().copied().unwrap_or(0.0) + x * b1 - b2
}

/// The EvalMod polynomial: Chebyshev coefficients of the cosine and the number of double angles.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalModPoly {
    /// The range bound K: inputs u = t / (q_0 K) lie in [-1, 1].
    pub k: f64,
    pub double_angles: u32,
    pub coeffs: Vec<f64>,
    /// Baby-step size g (a power of two).
    pub baby: usize,
    /// Whether y + y^3 / 6 follows the double angles.
    pub arcsine: bool,
}

impl EvalModPoly {
    pub fn new(k: f64, degree: usize, double_angles: u32, arcsine: bool) -> Self {
        let r = 2f64.powi(double_angles as i32);
        let two_pi = 2.0 * std::f64::consts::PI;
        let coeffs = chebyshev_interpolate(|u| (two_pi * (k * u - 0.25) / r).cos(), degree);
        // g ~ sqrt(degree), a power of two, at least 2.
        let baby = (((degree + 1) as f64).sqrt().ceil() as usize)
            .next_power_of_two()
            .max(2);
        Self {
            k,
            double_angles,
            coeffs,
            baby,
            arcsine,
        }
    }

    pub fn degree(&self) -> usize {
        self.coeffs.len().saturating_sub(1)
    }

    /// The plain evaluation of the polynomial and the double angles: ≈ sin(2 pi K u).
    pub fn sine_plain(&self, u: f64) -> f64 {
        let mut c = chebyshev_eval(&self.coeffs, u);
        for _ in 0..self.double_angles {
            c = 2.0 * c * c - 1.0;
        }
        c
    }

    /// The plain evaluation of the whole EvalMod: ≈ 2 pi (K u - round(K u)) near integers K u.
    pub fn eval_plain(&self, u: f64) -> f64 {
        let y = self.sine_plain(u);
        if self.arcsine {
            y + y * y * y / 6.0
        } else {
            y
        }
    }

    /// The largest |sine_plain(u) - sin(2 pi K u)| on a grid of `points` points over [-1, 1].
    pub fn max_error(&self, points: usize) -> f64 {
        let two_pi = 2.0 * std::f64::consts::PI;
        (0..=points)
            .map(|i| {
                let u = -1.0 + 2.0 * i as f64 / points as f64;
                (self.sine_plain(u) - (two_pi * self.k * u).sin()).abs()
            })
            .fold(0.0, f64::max)
    }

    /// Levels consumed, evaluated from `input_level`.
    pub fn depth(&self) -> usize {
        let levels = power_levels(self.degree(), self.baby, 1_000);
        let top = max_target_level(&self.coeffs, self.baby, &levels);
        (1_000 - top.unwrap_or(0).min(1_000) as usize)
            + self.double_angles as usize
            + if self.arcsine { 2 } else { 0 }
    }

    /// Relinearisations of one evaluation: the powers T_j, one per chain of remainders (each split
    /// evaluated by `eval_recursive`), the double angles and the arcsine's product.
    pub fn relinearizations(&self) -> usize {
        let mut needed = std::collections::BTreeSet::new();
        let levels = power_levels(self.degree(), self.baby, 1_000);
        let mut stack: Vec<usize> = levels.keys().copied().filter(|&j| j > 1).collect();
        while let Some(j) = stack.pop() {
            if j > 1 && needed.insert(j) {
                let a = j / 2;
                stack.extend([a, j - a, j - 2 * a]);
            }
        }
        fn chains(coeffs: &[f64], baby: usize, reduced: bool) -> usize {
            match split_point(coeffs.len().saturating_sub(1), baby) {
                None => 0,
                Some(m) => {
                    let (q, r) = split(coeffs, m);
                    usize::from(reduced) + chains(&q, baby, true) + chains(&r, baby, false)
                }
            }
        }
        needed.len()
            + chains(&self.coeffs, self.baby, true)
            + self.double_angles as usize
            + if self.arcsine { 1 } else { 0 }
    }

    /// Evaluates the polynomial and the double angles on a ciphertext of real slots in [-1, 1].
    ///
    /// The factor 2 of every T_2a = 2 T_a^2 - 1, T_2a+1 = 2 (T_a T_a+1 - T_1 / 2) and double angle
    /// 2 y^2 - 1 is applied in one of two ways, chosen by `x`'s scale against q_l (l = `x`'s level):
    /// - about 2 q_l (ratio >= `RELABEL_RATIO`; the bootstrap delivers 2 q_l): the doubling halves the
    ///   scale label instead of multiplying the limbs (no pass over the ciphertext). With every power's
    ///   scale twice what it would be from q_l, s_2a = s_a^2 / (2 q) keeps that factor 2 at every level
    ///   (2 s_a 2 s_a / (2 q) = 2 s_a^2 / q), and the polynomial and the double angles are delivered at
    ///   2 q too, so the output is at twice the scale of the other way, with the same integers up to the
    ///   roundings (the next transform's diagonals take any input scale);
    /// - about q_l: the product is multiplied by the integer 2 (one pass each). Relabelling there would
    ///   halve the powers' scales, squared at every level (q / 2^31 at T_32).
    pub fn eval(&self, eval: &Evaluator, x: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        self.eval_with(eval, x, false)
    }

    /// `eval` as it was before session 8, for the A/B benchmark (`bench::evalmod_trace_ab`) and the
    /// tests: every split's product relinearised and rescaled on its own, every baby polynomial by the
    /// evaluator's operations (level drop, constant product, addition per term, rescale).
    pub fn eval_separate(
        &self,
        eval: &Evaluator,
        x: &Ciphertext,
    ) -> Result<Ciphertext, RuntimeError> {
        self.eval_with(eval, x, true)
    }

    fn eval_with(
        &self,
        eval: &Evaluator,
        x: &Ciphertext,
        separate: bool,
    ) -> Result<Ciphertext, RuntimeError> {
        let levels = power_levels(self.degree(), self.baby, x.level as i64);
        let top = max_target_level(&self.coeffs, self.baby, &levels)
            .filter(|&t| t >= 0)
            .ok_or(RuntimeError::LevelTooLow {
                op: "EvalMod",
                level: x.level,
                needed: self.depth(),
            })?;
        let relabel = relabels(eval, x);
        let powers = Powers::compute(eval, x, levels.keys().copied(), relabel)?;
        let top = top as usize;
        // Relabelled doublings: the polynomial at 2 q_top keeps the double angles' factor 2 (see `eval`).
        let target = eval.params().q()[top] as f64 * if relabel { 2.0 } else { 1.0 };
        let mut y = if separate {
            eval_recursive_separate(eval, &powers, &self.coeffs, self.baby, top, target)?
        } else {
            eval_recursive(eval, &powers, &self.coeffs, self.baby, top, target)?
        };
        drop(powers);
        for _ in 0..self.double_angles {
            // 2 y^2 - 1, the rescale fused into the relinearisation's ModDown; the doubling (a relabelling
            // or an exact integer product, see `eval`) and the constant after it, at the rescaled scale.
            let mut sq = product(eval, &y, &y)?;
            double(eval, &mut sq, relabel)?;
            eval.add_const_assign(&mut sq, Complex64::new(-1.0, 0.0))?;
            y = sq;
        }
        if self.arcsine {
            // y + (y / 6) y^2 in two levels: y/6 and y^2 side by side, their product, y added at the
            // product's scale before the rescale.
            let (sixth, sq) = rayon::join(
                || -> Result<Ciphertext, RuntimeError> {
                    let mut sixth = eval.mul_const_real(&y, 1.0 / 6.0)?;
                    eval.rescale_assign(&mut sixth)?;
                    Ok(sixth)
                },
                || product(eval, &y, &y),
            );
            let (sixth, sq) = (sixth?, sq?);
            // y at the product's scale joins the tensor before the fused ModDown + rescale.
            let low = eval.drop_level(&y, sixth.level)?;
            let product_scale = sixth.scale * sq.scale;
            let mut low = eval.mul_const_with_scale(
                &low,
                Complex64::new(1.0, 0.0),
                product_scale / low.scale,
            )?;
            eval.set_scale(&mut low, product_scale)?;
            y = profile::timed(
                "product + term + relinearisation + rescale (fused)",
                sixth.level,
                1,
                || eval.mul_relin_rescale_add(&sixth, &sq, &low),
            )?;
        }
        Ok(y)
    }
}

/// The Chebyshev powers T_j a polynomial evaluation needs (baby 1..g-1 and giant g, 2g, 4g, ... <= degree)
/// and the level each lands on when T_1 is at `top`: T_j = 2 T_a T_b - T_{b-a} with a = j/2, b = j - a.
fn power_levels(degree: usize, baby: usize, top: i64) -> BTreeMap<usize, i64> {
    let mut levels = BTreeMap::new();
    levels.insert(1usize, top);
    fn level_of(j: usize, levels: &mut BTreeMap<usize, i64>) -> i64 {
        if let Some(&l) = levels.get(&j) {
            return l;
        }
        let a = j / 2;
        let b = j - a;
        let l = level_of(a, levels).min(level_of(b, levels)) - 1;
        levels.insert(j, l);
        l
    }
    for j in 1..baby.min(degree + 1).max(2) {
        level_of(j, &mut levels);
    }
    let mut m = baby;
    while m <= degree {
        level_of(m, &mut levels);
        m *= 2;
    }
    levels
}

/// p = q T_m + r with m the largest power of two <= deg p (m >= baby).
fn split(coeffs: &[f64], m: usize) -> (Vec<f64>, Vec<f64>) {
    let d = coeffs.len() - 1;
    let mut q = vec![0.0; d - m + 1];
    let mut r: Vec<f64> = coeffs[..m].to_vec();
    q[0] = coeffs[m];
    for j in 1..=d - m {
        q[j] = 2.0 * coeffs[m + j];
        r[m - j] -= coeffs[m + j];
    }
    (q, r)
}

fn split_point(degree: usize, baby: usize) -> Option<usize> {
    if degree < baby {
        return None;
    }
    let mut m = baby;
    while m * 2 <= degree {
        m *= 2;
    }
    Some(m)
}

/// The highest level at which `coeffs` can be delivered, given the levels of the powers.
fn max_target_level(coeffs: &[f64], baby: usize, levels: &BTreeMap<usize, i64>) -> Option<i64> {
    let degree = coeffs.len().saturating_sub(1);
    match split_point(degree, baby) {
        None => (1..=degree.max(1))
            .map(|i| levels.get(&i).copied())
            .collect::<Option<Vec<i64>>>()
            .and_then(|v| v.into_iter().min())
            .map(|l| l - 1),
        Some(m) => {
            let (q, r) = split(coeffs, m);
            let lm = levels.get(&m).copied()?;
            let lq = max_target_level(&q, baby, levels)?;
            let lr = max_target_level(&r, baby, levels)?;
            Some((lm - 1).min(lq - 1).min(lr))
        }
    }
}

/// `x / q_l` from which `EvalModPoly::eval` doubles by relabelling the scale (2 expected; 1 otherwise).
pub(crate) const RELABEL_RATIO: f64 = 1.5;

/// Whether `EvalModPoly::eval` doubles `x`'s powers by relabelling (`x` at about 2 q_l).
fn relabels(eval: &Evaluator, x: &Ciphertext) -> bool {
    x.scale >= RELABEL_RATIO * eval.params().q()[x.level] as f64
}

/// `ct` times 2: its scale label halved (`relabel`, no pass over the limbs) or its limbs doubled.
fn double(eval: &Evaluator, ct: &mut Ciphertext, relabel: bool) -> Result<(), RuntimeError> {
    if relabel {
        let half = ct.scale / 2.0;
        eval.set_scale(ct, half)
    } else {
        eval.mul_integer_assign(ct, 2)
    }
}

/// a * b relinearised and rescaled in one step (the rescale fused into the relinearisation's ModDown:
/// one ModDown instead of a ModDown and a rescale of each polynomial).
fn product(eval: &Evaluator, a: &Ciphertext, b: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
    profile::timed(
        "product + relinearisation + rescale (fused)",
        a.level,
        1,
        || eval.mul_relin_rescale(a, b),
    )
}

/// `ct` at `level` (borrowed when it is there already: a drop is a copy).
fn at_level<'c>(
    eval: &Evaluator,
    ct: &'c Ciphertext,
    level: usize,
) -> Result<Cow<'c, Ciphertext>, RuntimeError> {
    if ct.level == level {
        Ok(Cow::Borrowed(ct))
    } else {
        eval.drop_level(ct, level).map(Cow::Owned)
    }
}

/// The Chebyshev powers T_j of one ciphertext that a polynomial evaluation needs.
pub(crate) struct Powers {
    t: BTreeMap<usize, Ciphertext>,
}

impl Powers {
    /// T_1 = `x` and every power in `wanted` with the ones they are built from (T_j = 2 T_a T_b - T_{b-a},
    /// a = j/2, b = j - a), in rounds: the powers whose factors are ready are computed side by side
    /// (T_3 and T_4; T_5 to T_8). Each power is computed by the same operations whatever the order, so
    /// the result does not depend on the thread count.
    /// The doublings are relabellings of the scale with `relabel` (for `x` at about 2 q_l: see
    /// `EvalModPoly::eval`), integer products otherwise.
    pub(crate) fn compute(
        eval: &Evaluator,
        x: &Ciphertext,
        wanted: impl IntoIterator<Item = usize>,
        relabel: bool,
    ) -> Result<Self, RuntimeError> {
        let mut needed = std::collections::BTreeSet::new();
        let mut stack: Vec<usize> = wanted.into_iter().filter(|&j| j > 1).collect();
        while let Some(j) = stack.pop() {
            if j > 1 && needed.insert(j) {
                let a = j / 2;
                stack.extend([a, j - a, j - 2 * a]);
            }
        }
        let mut t = BTreeMap::new();
        t.insert(1, x.clone());
        while !needed.is_empty() {
            let ready: Vec<usize> = needed
                .iter()
                .copied()
                .filter(|&j| {
                    let a = j / 2;
                    [a, j - a, j - 2 * a]
                        .iter()
                        .all(|k| *k == 0 || t.contains_key(k))
                })
                .collect();
            if ready.is_empty() {
                return Err(RuntimeError::Internal {
                    what: "EvalMod Chebyshev powers with a missing factor",
                });
            }
            let done = ready
                .par_iter()
                .map(|&j| Self::power(eval, &t, j, relabel).map(|c| (j, c)))
                .collect::<Result<Vec<_>, RuntimeError>>()?;
            for (j, c) in done {
                needed.remove(&j);
                t.insert(j, c);
            }
        }
        Ok(Self { t })
    }

    /// T_j from the powers in `t`.
    fn power(
        eval: &Evaluator,
        t: &BTreeMap<usize, Ciphertext>,
        j: usize,
        relabel: bool,
    ) -> Result<Ciphertext, RuntimeError> {
        let missing = RuntimeError::Internal {
            what: "EvalMod Chebyshev power computed before its factors",
        };
        let a = j / 2;
        let b = j - a;
        let (ta, tb) = (
            t.get(&a).ok_or(missing.clone())?,
            t.get(&b).ok_or(missing.clone())?,
        );
        let level = ta.level.min(tb.level);
        let ta = at_level(eval, ta, level)?;
        let tb = at_level(eval, tb, level)?;
        if a == b {
            // T_2a = 2 T_a^2 - 1 (the rescale fused into the product; doubling and constant after it, the
            // doubling a relabelling or an exact integer product: see `EvalModPoly::eval`).
            let mut prod = product(eval, &ta, &tb)?;
            double(eval, &mut prod, relabel)?;
            eval.add_const_assign(&mut prod, Complex64::new(-1.0, 0.0))?;
            return Ok(prod);
        }
        // T_{2a+1} = 2 (T_a T_{a+1} - T_1 / 2): -T_1 / 2 brought to the product's scale joins the tensor
        // before the fused ModDown + rescale, and the doubling comes after it (as for T_2a).
        let t1 = at_level(eval, t.get(&(b - a)).ok_or(missing)?, level)?;
        let product_scale = ta.scale * tb.scale;
        let mut half_t1 =
            eval.mul_const_with_scale(&t1, Complex64::new(-0.5, 0.0), product_scale / t1.scale)?;
        eval.set_scale(&mut half_t1, product_scale)?;
        let mut prod = profile::timed(
            "product + term + relinearisation + rescale (fused)",
            ta.level,
            1,
            || eval.mul_relin_rescale_add(&ta, &tb, &half_t1),
        )?;
        double(eval, &mut prod, relabel)?;
        Ok(prod)
    }

    pub(crate) fn get(&self, j: usize) -> Result<&Ciphertext, RuntimeError> {
        self.t.get(&j).ok_or(RuntimeError::Internal {
            what: "EvalMod Chebyshev power not computed",
        })
    }
}

/// Evaluates sum c_j T_j at `level` with scale exactly `scale`: `eval_unreduced` one level up, then one
/// relinearisation fused with the rescale (`relin_rescale`).
fn eval_recursive(
    eval: &Evaluator,
    powers: &Powers,
    coeffs: &[f64],
    baby: usize,
    level: usize,
    scale: f64,
) -> Result<Ciphertext, RuntimeError> {
    let sum = eval_unreduced(eval, powers, coeffs, baby, level, scale)?;
    let mut out = relin_rescale(eval, sum)?;
    eval.set_scale(&mut out, scale)?;
    Ok(out)
}

/// sum c_j T_j at `level` + 1 with scale `scale` * q_(level+1), neither relinearised nor rescaled (degree
/// 2 when it holds a product): what `eval_recursive` brings down with one fused relinearisation and
/// rescale. A baby polynomial is one linear combination of the powers (`linear_combination`); a split
/// p = q T_m + r is the tensor product q T_m plus r, itself unreduced, at the same level and scale. So
/// a chain of remainders (p = q T_32 + (q' T_16 + (q'' T_8 + r''))) costs one relinearisation and one
/// rescale instead of one per product and per baby polynomial: 3 relinearisations instead of 6 for
/// degree 55, and 4 baby-polynomial rescales instead of 7. The two halves of each split are evaluated
/// side by side; sums are exact (mod q), so the result does not depend on the thread count.
fn eval_unreduced(
    eval: &Evaluator,
    powers: &Powers,
    coeffs: &[f64],
    baby: usize,
    level: usize,
    scale: f64,
) -> Result<Ciphertext, RuntimeError> {
    let degree = coeffs.len().saturating_sub(1);
    let q = |l: usize| eval.params().q()[l] as f64;
    let l = level + 1;
    match split_point(degree, baby) {
        None => linear_combination(eval, powers, coeffs, l, scale * q(l)),
        Some(m) => {
            let (qc, rc) = split(coeffs, m);
            let tm = at_level(eval, powers.get(m)?, l)?;
            let (qct, rct) = rayon::join(
                || eval_recursive(eval, powers, &qc, baby, l, scale * q(l) / tm.scale),
                || eval_unreduced(eval, powers, &rc, baby, level, scale),
            );
            let (qct, mut rct) = (qct?, rct?);
            let mut tensor = eval.mul_no_relin(&qct, &tm)?;
            // Both are scale * q_l up to the f64 rounding of the ratios above.
            eval.set_scale(&mut rct, tensor.scale)?;
            eval.add_assign(&mut tensor, &rct)?;
            Ok(tensor)
        }
    }
}

/// A ciphertext of degree 1 or 2 relinearised and rescaled: for degree 2 the key inner product of its
/// c_2 with P (c_0, c_1) lifted in, then one ModDown + rescale (the evaluator's fused
/// `mul_relin_rescale` after its tensor); for degree 1 a rescale.
fn relin_rescale(eval: &Evaluator, mut t: Ciphertext) -> Result<Ciphertext, RuntimeError> {
    use crate::ckks::keyswitch::{
        check_key_level, decompose, key_inner_product_lifted, mod_down_rescale,
    };
    match t.degree() {
        1 => return eval.rescale(&t),
        2 => {}
        degree => {
            return Err(RuntimeError::Degree {
                op: "EvalMod relinearisation",
                degree,
            })
        }
    }
    if t.level == 0 {
        return Err(RuntimeError::LevelTooLow {
            op: "EvalMod relinearisation",
            level: 0,
            needed: 1,
        });
    }
    let params = eval.params();
    let key = eval.relin_key()?;
    check_key_level("EvalMod relinearisation", key, t.level, || {
        "relinearisation".into()
    })?;
    profile::timed(
        "tensor sum: relinearisation + rescale (fused)",
        t.level,
        1,
        || {
            let missing = RuntimeError::Internal {
                what: "degree-2 ciphertext without c2",
            };
            let c2 = t.polys.pop().ok_or(missing)?;
            let dec = decompose(params, &c2);
            crate::ring::scratch::give(c2.into_data());
            let (acc0, acc1) =
                key_inner_product_lifted(params, &dec, key, &t.polys[0], &t.polys[1]);
            drop(dec);
            for p in t.polys.drain(..) {
                crate::ring::scratch::give(p.into_data());
            }
            let (r0, r1) = rayon::join(
                || mod_down_rescale(params, acc0),
                || mod_down_rescale(params, acc1),
            );
            let missing = RuntimeError::Internal {
                what: "no ModDown+rescale tables at this level",
            };
            Ok(Ciphertext {
                polys: vec![r0.ok_or(missing.clone())?, r1.ok_or(missing)?],
                level: t.level - 1,
                scale: t.scale / params.q()[t.level] as f64,
                slots: t.slots,
                fingerprint: t.fingerprint,
            })
        },
    )
}

/// The session 7 evaluation of sum c_j T_j at `level` and `scale` (`EvalModPoly::eval_separate`).
fn eval_recursive_separate(
    eval: &Evaluator,
    powers: &Powers,
    coeffs: &[f64],
    baby: usize,
    level: usize,
    scale: f64,
) -> Result<Ciphertext, RuntimeError> {
    let degree = coeffs.len().saturating_sub(1);
    let q = |l: usize| eval.params().q()[l] as f64;
    match split_point(degree, baby) {
        None => {
            let l = level + 1;
            let pre_scale = scale * q(l);
            let terms = (1..=degree.max(1))
                .into_par_iter()
                .map(|i| {
                    let c = coeffs.get(i).copied().unwrap_or(0.0);
                    let ti = at_level(eval, powers.get(i)?, l)?;
                    eval.mul_const_with_scale(&ti, Complex64::new(c, 0.0), pre_scale / ti.scale)
                })
                .collect::<Result<Vec<_>, RuntimeError>>()?;
            let mut acc: Option<Ciphertext> = None;
            for term in terms {
                match acc.as_mut() {
                    None => acc = Some(term),
                    Some(a) => {
                        eval.set_scale(a, term.scale)?;
                        eval.add_assign(a, &term)?;
                    }
                }
            }
            let mut acc = acc.ok_or(RuntimeError::Internal {
                what: "EvalMod baby polynomial without terms",
            })?;
            eval.add_const_assign(&mut acc, Complex64::new(coeffs[0], 0.0))?;
            eval.rescale_assign(&mut acc)?;
            eval.set_scale(&mut acc, scale)?;
            Ok(acc)
        }
        Some(m) => {
            let (qc, rc) = split(coeffs, m);
            let l = level + 1;
            let tm = at_level(eval, powers.get(m)?, l)?;
            let (prod, rct) = rayon::join(
                || -> Result<Ciphertext, RuntimeError> {
                    let qct = eval_recursive_separate(
                        eval,
                        powers,
                        &qc,
                        baby,
                        l,
                        scale * q(l) / tm.scale,
                    )?;
                    let mut prod = product(eval, &qct, &tm)?;
                    eval.set_scale(&mut prod, scale)?;
                    Ok(prod)
                },
                || eval_recursive_separate(eval, powers, &rc, baby, level, scale),
            );
            let mut prod = prod?;
            eval.add_assign(&mut prod, &rct?)?;
            Ok(prod)
        }
    }
}

/// Words of a limb handled by one task of `linear_combination` (its product buffer stays in L1).
const COMBINATION_CHUNK: usize = 2048;

/// c_0 + sum_{i >= 1} c_i T_i at `level` (the powers read at their first level + 1 limbs, no copies), each
/// c_i rounded at the scale that brings c_i T_i to `pre_scale`; not rescaled. One pass over the output
/// limbs: every task multiplies its piece of each T_i by its constant and accumulates in place (AVX-512
/// kernels), where the evaluator's path was a level drop (copy), a constant product into a new
/// ciphertext and an addition per term. The result is bit for bit that path's
/// (`mul_const_with_scale` per term, `add` in order, `add_const_assign` at the last term's scale): the
/// same rounded constants, and sums mod q are exact (test `baby_polynomial_combination_matches_the_evaluator`).
pub(crate) fn linear_combination(
    eval: &Evaluator,
    powers: &Powers,
    coeffs: &[f64],
    level: usize,
    pre_scale: f64,
) -> Result<Ciphertext, RuntimeError> {
    let degree = coeffs.len().saturating_sub(1);
    let params = eval.params();
    let ring = params.ring();
    let n = params.n();
    let q_len = level + 1;
    // Per term: the power and its constant's residues at every limb (Shoup form).
    let mut terms: Vec<(&Ciphertext, Vec<ShoupConst>)> = Vec::with_capacity(degree.max(1));
    let mut scale = pre_scale;
    for i in 1..=degree.max(1) {
        let c = coeffs.get(i).copied().unwrap_or(0.0);
        let t = powers.get(i)?;
        if t.level < level {
            return Err(RuntimeError::LevelTooHigh {
                op: "EvalMod baby polynomial",
                level,
                current: t.level,
            });
        }
        if t.degree() != 1 {
            return Err(RuntimeError::Degree {
                op: "EvalMod baby polynomial",
                degree: t.degree(),
            });
        }
        let const_scale = pre_scale / t.scale;
        if !c.is_finite() || !const_scale.is_finite() || const_scale < 1.0 {
            return Err(RuntimeError::BadScale {
                log2: const_scale.log2(),
            });
        }
        let x = (c * const_scale).round();
        let w = (0..q_len)
            .map(|j| {
                let m = ring.modulus(q_len, j);
                ShoupConst::new(m, reduce_f64_integer(m, x))
            })
            .collect();
        // The evaluator's path labels the sum with the last term's scale.
        scale = t.scale * const_scale;
        terms.push((t, w));
    }
    let first = terms[0].0;
    let mut o0 = RnsPoly::pooled_uninit(n, q_len, 0, Form::Ntt);
    let mut o1 = RnsPoly::pooled_uninit(n, q_len, 0, Form::Ntt);
    let chunk = COMBINATION_CHUNK.min(n);
    o0.data_mut()
        .par_chunks_mut(chunk)
        .zip(o1.data_mut().par_chunks_mut(chunk))
        .enumerate()
        .for_each_init(
            || vec![0u64; chunk],
            |tmp, (j, (a, b))| {
                let (i, start) = (j * chunk / n, j * chunk % n);
                let range = start..start + a.len();
                let m = ring.modulus(q_len, i);
                for (k, out) in [a, b].into_iter().enumerate() {
                    for (t, (power, w)) in terms.iter().enumerate() {
                        let x = &power.polys[k].limb(i)[range.clone()];
                        if t == 0 {
                            limbs::mul_const(m, x, w[i], out);
                        } else {
                            let tmp = &mut tmp[..out.len()];
                            limbs::mul_const(m, x, w[i], tmp);
                            limbs::pointwise_assign(m, Pointwise::Add, out, tmp);
                        }
                    }
                }
            },
        );
    let mut acc = Ciphertext {
        polys: vec![o0, o1],
        level,
        scale,
        slots: first.slots,
        fingerprint: first.fingerprint,
    };
    eval.add_const_assign(&mut acc, Complex64::new(coeffs[0], 0.0))?;
    Ok(acc)
}
