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
use crate::ckks::{Ciphertext, Evaluator};
use crate::error::RuntimeError;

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

    /// Evaluates the polynomial and the double angles on a ciphertext of real slots in [-1, 1].
    pub fn eval(&self, eval: &Evaluator, x: &Ciphertext) -> Result<Ciphertext, RuntimeError> {
        let levels = power_levels(self.degree(), self.baby, x.level as i64);
        let top = max_target_level(&self.coeffs, self.baby, &levels)
            .filter(|&t| t >= 0)
            .ok_or(RuntimeError::LevelTooLow {
                op: "EvalMod",
                level: x.level,
                needed: self.depth(),
            })?;
        let powers = Powers::compute(eval, x, levels.keys().copied())?;
        let top = top as usize;
        let target = eval.params().q()[top] as f64;
        let mut y = eval_recursive(eval, &powers, &self.coeffs, self.baby, top, target)?;
        drop(powers);
        for _ in 0..self.double_angles {
            // 2 y^2 - 1, the rescale fused into the relinearisation's ModDown; the doubling and the
            // constant after it (exact integer and constant operations at the rescaled scale).
            let mut sq = product(eval, &y, &y)?;
            eval.mul_integer_assign(&mut sq, 2)?;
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
struct Powers {
    t: BTreeMap<usize, Ciphertext>,
}

impl Powers {
    /// T_1 = `x` and every power in `wanted` with the ones they are built from (T_j = 2 T_a T_b - T_{b-a},
    /// a = j/2, b = j - a), in rounds: the powers whose factors are ready are computed side by side
    /// (T_3 and T_4; T_5 to T_8). Each power is computed by the same operations whatever the order, so
    /// the result does not depend on the thread count.
    fn compute(
        eval: &Evaluator,
        x: &Ciphertext,
        wanted: impl IntoIterator<Item = usize>,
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
                .map(|&j| Self::power(eval, &t, j).map(|c| (j, c)))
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
            // T_2a = 2 T_a^2 - 1 (the rescale fused into the product; doubling and constant after it).
            let mut prod = product(eval, &ta, &tb)?;
            eval.mul_integer_assign(&mut prod, 2)?;
            eval.add_const_assign(&mut prod, Complex64::new(-1.0, 0.0))?;
            return Ok(prod);
        }
        // T_{2a+1} = 2 (T_a T_{a+1} - T_1 / 2): -T_1 / 2 brought to the product's scale joins the tensor
        // before the fused ModDown + rescale, and the doubling comes after it (exact, as for T_2a).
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
        eval.mul_integer_assign(&mut prod, 2)?;
        Ok(prod)
    }

    fn get(&self, j: usize) -> Result<&Ciphertext, RuntimeError> {
        self.t.get(&j).ok_or(RuntimeError::Internal {
            what: "EvalMod Chebyshev power not computed",
        })
    }
}

/// Evaluates sum c_j T_j at `level` with scale exactly `scale`. The two halves of each split (q T_m and
/// r) are evaluated side by side, as are the terms of a baby polynomial; their sums are exact (mod q),
/// so the result does not depend on the thread count.
fn eval_recursive(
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
                        // Scales agree up to f64 rounding of the products above.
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
                    let qct = eval_recursive(eval, powers, &qc, baby, l, scale * q(l) / tm.scale)?;
                    let mut prod = product(eval, &qct, &tm)?;
                    eval.set_scale(&mut prod, scale)?;
                    Ok(prod)
                },
                || eval_recursive(eval, powers, &rc, baby, level, scale),
            );
            let mut prod = prod?;
            eval.add_assign(&mut prod, &rct?)?;
            Ok(prod)
        }
    }
}
