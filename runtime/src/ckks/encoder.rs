//! The CKKS encoder: slot vectors <-> plaintext polynomials by the canonical embedding, computed with the
//! "special FFT" of the CKKS papers (slots ordered by the powers of 5, so that X -> X^(5^k) rotates them).
//!
//! n slots (a power of two <= N/2) use the subring of X^(N/(2n)): the n complex values become n real and n
//! imaginary coefficients spaced N/(2n) apart. Decoding a sparse plaintext with more slots shows the values
//! replicated.

use num_complex::Complex64;
use rayon::prelude::*;

use crate::ckks::params::Parameters;
use crate::ckks::Plaintext;
use crate::error::RuntimeError;
use crate::ring::{Form, Modulus, RnsPoly};

#[derive(Debug, Clone)]
pub struct Encoder {
    params: Parameters,
    /// 5^j mod 2N for j < N/2.
    rot_group: Vec<u64>,
    /// exp(2 pi i k / 2N) for k <= 2N.
    ksi: Vec<Complex64>,
}

impl Encoder {
    pub fn new(params: &Parameters) -> Self {
        let n = params.n();
        let m = 2 * n;
        let mut rot_group = Vec::with_capacity(n / 2);
        let mut g = 1u64;
        for _ in 0..n / 2 {
            rot_group.push(g);
            g = g * 5 % m as u64;
        }
        let ksi = (0..=m)
            .map(|k| {
                let angle = 2.0 * std::f64::consts::PI * k as f64 / m as f64;
                Complex64::new(angle.cos(), angle.sin())
            })
            .collect();
        Self {
            params: params.clone(),
            rot_group,
            ksi,
        }
    }

    pub fn params(&self) -> &Parameters {
        &self.params
    }

    /// An encoding's target: a level the chain has and a finite scale of at least 1.
    fn check_level_and_scale(&self, level: usize, scale: f64) -> Result<(), RuntimeError> {
        if level > self.params.max_level() {
            return Err(RuntimeError::LevelTooHigh {
                op: "encode",
                level,
                current: self.params.max_level(),
            });
        }
        if !scale.is_finite() || scale < 1.0 {
            return Err(RuntimeError::BadScale { log2: scale.log2() });
        }
        Ok(())
    }

    fn check_slots(&self, slots: usize) -> Result<(), RuntimeError> {
        let max = self.params.max_slots();
        if !slots.is_power_of_two() || slots > max {
            return Err(RuntimeError::SlotCount { slots, max });
        }
        Ok(())
    }

    /// Evaluations -> coefficients of the subring (HEAAN's EMBInv), in place, including the 1/n.
    fn special_ifft(&self, vals: &mut [Complex64]) {
        let size = vals.len();
        let m = 2 * self.params.n();
        let mut len = size;
        while len >= 2 {
            let lenh = len >> 1;
            let lenq = len << 2;
            let gap = m / lenq;
            for i in (0..size).step_by(len) {
                for j in 0..lenh {
                    let idx = (lenq - (self.rot_group[j] as usize % lenq)) * gap;
                    let u = vals[i + j] + vals[i + j + lenh];
                    let v = (vals[i + j] - vals[i + j + lenh]) * self.ksi[idx];
                    vals[i + j] = u;
                    vals[i + j + lenh] = v;
                }
            }
            len >>= 1;
        }
        bit_reverse_permute(vals);
        let inv = 1.0 / size as f64;
        vals.iter_mut().for_each(|v| *v *= inv);
    }

    /// Coefficients of the subring -> evaluations (HEAAN's EMB), in place.
    fn special_fft(&self, vals: &mut [Complex64]) {
        let size = vals.len();
        let m = 2 * self.params.n();
        bit_reverse_permute(vals);
        let mut len = 2;
        while len <= size {
            let lenh = len >> 1;
            let lenq = len << 2;
            let gap = m / lenq;
            for i in (0..size).step_by(len) {
                for j in 0..lenh {
                    let idx = (self.rot_group[j] as usize % lenq) * gap;
                    let u = vals[i + j];
                    let v = vals[i + j + lenh] * self.ksi[idx];
                    vals[i + j] = u + v;
                    vals[i + j + lenh] = u - v;
                }
            }
            len <<= 1;
        }
    }

    /// Encodes up to `slots` complex values (zero-padded) at `level` with `scale`.
    pub fn encode_complex(
        &self,
        values: &[Complex64],
        slots: usize,
        level: usize,
        scale: f64,
    ) -> Result<Plaintext, RuntimeError> {
        self.check_slots(slots)?;
        if values.len() > slots {
            return Err(RuntimeError::TooManyValues {
                got: values.len(),
                slots,
            });
        }
        self.check_level_and_scale(level, scale)?;
        for (index, v) in values.iter().enumerate() {
            if !v.re.is_finite() || !v.im.is_finite() {
                return Err(RuntimeError::NonFiniteValue {
                    index,
                    value: if v.re.is_finite() { v.im } else { v.re },
                });
            }
        }
        let n = self.params.n();
        let mut vals = vec![Complex64::new(0.0, 0.0); slots];
        vals[..values.len()].copy_from_slice(values);
        self.special_ifft(&mut vals);
        let gap = n / 2 / slots;
        let mut coeffs = vec![0f64; n];
        for (i, v) in vals.iter().enumerate() {
            coeffs[i * gap] = (v.re * scale).round();
            coeffs[i * gap + n / 2] = (v.im * scale).round();
        }
        let poly = self.integers_to_poly(&coeffs, level + 1)?;
        Ok(Plaintext {
            poly,
            level,
            scale,
            slots,
        })
    }

    /// Encodes real values (imaginary parts zero).
    pub fn encode_real(
        &self,
        values: &[f64],
        slots: usize,
        level: usize,
        scale: f64,
    ) -> Result<Plaintext, RuntimeError> {
        let c: Vec<Complex64> = values.iter().map(|&x| Complex64::new(x, 0.0)).collect();
        self.encode_complex(&c, slots, level, scale)
    }

    /// Integer-valued f64 coefficients to an RNS polynomial in NTT form. Values of any size are exact: a
    /// float beyond 2^62 is mantissa * 2^exponent, reduced as (mantissa mod q) * (2^exponent mod q).
    pub fn integers_to_poly(&self, coeffs: &[f64], q_len: usize) -> Result<RnsPoly, RuntimeError> {
        let ring = self.params.ring();
        let mut poly = ring.zero(q_len, 0, Form::Coeff);
        ring.for_each_limb(&mut poly, |_, plan, limb| {
            let m = plan.modulus();
            for (x, &c) in limb.iter_mut().zip(coeffs) {
                *x = reduce_f64_integer(m, c);
            }
        });
        ring.to_ntt(&mut poly);
        Ok(poly)
    }

    /// The subring coefficients of `values` (zero-padded to `slots`) before scaling: entry i holds the
    /// coefficient of X^(i gap) in its real part and that of X^(i gap + N/2) in its imaginary part
    /// (gap = N / (2 slots)). `encode_slot_coefficients` turns them into a plaintext at any level and scale
    /// without another FFT, for a constant used at several levels or scales (the BSGS diagonals).
    pub fn slot_coefficients(
        &self,
        values: &[Complex64],
        slots: usize,
    ) -> Result<Vec<Complex64>, RuntimeError> {
        self.check_slots(slots)?;
        if values.len() > slots {
            return Err(RuntimeError::TooManyValues {
                got: values.len(),
                slots,
            });
        }
        if let Some((index, v)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| !v.re.is_finite() || !v.im.is_finite())
        {
            return Err(RuntimeError::NonFiniteValue {
                index,
                value: if v.re.is_finite() { v.im } else { v.re },
            });
        }
        let mut vals = vec![Complex64::new(0.0, 0.0); slots];
        vals[..values.len()].copy_from_slice(values);
        self.special_ifft(&mut vals);
        Ok(vals)
    }

    /// The polynomial of `slot_coefficients` output at `scale`, in NTT form over q_0..q_level and, when
    /// `with_p`, the special primes P as well (a plaintext for products in the extended basis Q_l P, as in
    /// double-hoisted linear transforms). Over q_0..q_level it equals `encode_complex` of the original
    /// values. Coefficients are rounded once and reduced from i64 (the usual case, |c| < 2^62), so the
    /// cost is one NTT per limb.
    pub fn encode_slot_coefficients(
        &self,
        coeffs: &[Complex64],
        level: usize,
        scale: f64,
        with_p: bool,
    ) -> Result<RnsPoly, RuntimeError> {
        self.encode_slot_coefficients_into(coeffs, level, scale, with_p, Vec::new())
    }

    /// The plaintext of `values` on `slots` slots at `level` and `scale` over Q_l P (the special primes
    /// too): for products in the extended basis (`Evaluator::rotate_mul_plain_sum`). Over q_0..q_level
    /// it equals `encode_complex`'s.
    pub fn encode_extended(
        &self,
        values: &[Complex64],
        slots: usize,
        level: usize,
        scale: f64,
    ) -> Result<Plaintext, RuntimeError> {
        let coeffs = self.slot_coefficients(values, slots)?;
        Ok(Plaintext {
            poly: self.encode_slot_coefficients(&coeffs, level, scale, true)?,
            level,
            scale,
            slots,
        })
    }

    /// `encode_slot_coefficients` into `buffer` (any contents, resized as needed; every word is
    /// written), so that a caller encoding many plaintexts of one size reuses their memory: a fresh
    /// 13 MB buffer at N = 2^16 costs a page fault per 4 KiB, as much as the NTTs.
    pub fn encode_slot_coefficients_into(
        &self,
        coeffs: &[Complex64],
        level: usize,
        scale: f64,
        with_p: bool,
        mut buffer: Vec<u64>,
    ) -> Result<RnsPoly, RuntimeError> {
        let slots = coeffs.len();
        self.check_slots(slots)?;
        self.check_level_and_scale(level, scale)?;
        let n = self.params.n();
        let gap = n / 2 / slots;
        let mut rounded = vec![0f64; n];
        for (i, v) in coeffs.iter().enumerate() {
            rounded[i * gap] = (v.re * scale).round();
            rounded[i * gap + n / 2] = (v.im * scale).round();
        }
        if let Some((index, &value)) = rounded.iter().enumerate().find(|(_, c)| !c.is_finite()) {
            return Err(RuntimeError::NonFiniteValue { index, value });
        }
        let ring = self.params.ring();
        let p_len = if with_p { self.params.p().len() } else { 0 };
        let words = n * (level + 1 + p_len);
        buffer.resize(words, 0);
        let mut poly = RnsPoly::from_limbs(n, level + 1, p_len, Form::Coeff, buffer)?;
        const SMALL: f64 = (1u64 << 62) as f64;
        if rounded.iter().all(|c| c.abs() < SMALL) {
            let small: Vec<i64> = rounded.iter().map(|&c| c as i64).collect();
            ring.for_each_limb(&mut poly, |_, plan, limb| {
                crate::ring::limbs::reduce_signed(plan.modulus(), &small, limb);
                plan.forward(limb);
            });
        } else if rounded.iter().all(|c| c.abs() < 2f64.powi(126)) {
            // Beyond i64 but exact as i128 (an integer-valued f64 below 2^126 converts exactly).
            let wide: Vec<i128> = rounded.iter().map(|&c| c as i128).collect();
            ring.for_each_limb(&mut poly, |_, plan, limb| {
                let m = plan.modulus();
                limb.iter_mut().zip(&wide).for_each(|(x, &c)| {
                    let r = m.reduce_u128(c.unsigned_abs());
                    *x = if c < 0 { m.neg(r) } else { r };
                });
                plan.forward(limb);
            });
        } else {
            ring.for_each_limb(&mut poly, |_, plan, limb| {
                let m = plan.modulus();
                limb.iter_mut()
                    .zip(&rounded)
                    .for_each(|(x, &c)| *x = reduce_f64_integer(m, c));
                plan.forward(limb);
            });
        }
        poly.set_form(Form::Ntt);
        Ok(poly)
    }

    /// Decodes all `plaintext.slots` values.
    pub fn decode_complex(&self, plaintext: &Plaintext) -> Result<Vec<Complex64>, RuntimeError> {
        self.check_slots(plaintext.slots)?;
        let n = self.params.n();
        let coeffs = self.poly_to_f64(&plaintext.poly);
        let slots = plaintext.slots;
        let gap = n / 2 / slots;
        let inv_scale = 1.0 / plaintext.scale;
        let mut vals: Vec<Complex64> = (0..slots)
            .map(|i| {
                Complex64::new(
                    coeffs[i * gap] * inv_scale,
                    coeffs[i * gap + n / 2] * inv_scale,
                )
            })
            .collect();
        self.special_fft(&mut vals);
        Ok(vals)
    }

    pub fn decode_real(&self, plaintext: &Plaintext) -> Result<Vec<f64>, RuntimeError> {
        Ok(self
            .decode_complex(plaintext)?
            .into_iter()
            .map(|c| c.re)
            .collect())
    }

    /// The centred integer coefficients of a polynomial (any level) as f64, by balanced mixed-radix (Garner)
    /// reconstruction: exact digits, one f64 rounding per Horner step.
    pub fn poly_to_f64(&self, poly: &RnsPoly) -> Vec<f64> {
        let ring = self.params.ring();
        let mut p = poly.clone();
        ring.to_coeff(&mut p);
        let q_len = p.q_len();
        let moduli: Vec<Modulus> = (0..q_len).map(|i| *ring.modulus(q_len, i)).collect();
        // inv[i][k] = q_i^-1 mod q_k for k > i.
        let inv: Vec<Vec<(u64, u64)>> = (0..q_len)
            .map(|i| {
                (0..q_len)
                    .map(|k| {
                        if k > i {
                            let w = moduli[k].inv(moduli[k].reduce(moduli[i].value()));
                            (w, moduli[k].shoup(w))
                        } else {
                            (0, 0)
                        }
                    })
                    .collect()
            })
            .collect();
        let n = p.n();
        (0..n)
            .into_par_iter()
            .with_min_len(256)
            .map_init(
                || (vec![0u64; q_len], vec![0i64; q_len]),
                |(r, digits), c| {
                    for (i, ri) in r.iter_mut().enumerate() {
                        *ri = p.limb(i)[c];
                    }
                    for i in 0..q_len {
                        let v = moduli[i].center(r[i]);
                        digits[i] = v;
                        for k in i + 1..q_len {
                            let mk = &moduli[k];
                            let t = mk.sub(r[k], mk.reduce_i64(v));
                            r[k] = mk.mul_shoup(t, inv[i][k].0, inv[i][k].1);
                        }
                    }
                    let mut acc = 0f64;
                    for i in (0..q_len).rev() {
                        acc = acc * moduli[i].value() as f64 + digits[i] as f64;
                    }
                    acc
                },
            )
            .collect()
    }
}

fn bit_reverse_permute(vals: &mut [Complex64]) {
    let n = vals.len();
    let bits = n.trailing_zeros();
    if bits == 0 {
        return;
    }
    for i in 0..n {
        let j = i.reverse_bits() >> (usize::BITS - bits);
        if i < j {
            vals.swap(i, j);
        }
    }
}

/// An integer-valued finite f64 modulo q, exactly.
pub fn reduce_f64_integer(m: &Modulus, c: f64) -> u64 {
    if c.abs() < 9.0e18 {
        return m.reduce_i64(c as i64);
    }
    let bits = c.to_bits();
    let exponent = ((bits >> 52) & 0x7ff) as i64 - 1075;
    let mantissa = (bits & ((1u64 << 52) - 1)) | (1u64 << 52);
    // |c| >= 2^63 so exponent > 0.
    let r = m.mul(m.reduce(mantissa), m.pow(2, exponent.max(0) as u64));
    if c < 0.0 {
        m.neg(r)
    } else {
        r
    }
}

// Limb-by-limb encoding of subring coefficients, for callers that consume each plaintext limb at once
// (bootstrapping's linear transforms multiply-accumulate a giant group limb by limb and never hold a
// whole plaintext).
impl Encoder {
    /// The integer coefficients `encode_slot_coefficients(coeffs, level, scale, _)` reduces, as i64 (N
    /// entries), or None when one reaches 2^62 (that function's wider paths apply then).
    pub fn round_slot_coefficients(
        &self,
        coeffs: &[Complex64],
        level: usize,
        scale: f64,
    ) -> Result<Option<Vec<i64>>, RuntimeError> {
        let slots = coeffs.len();
        self.check_slots(slots)?;
        self.check_level_and_scale(level, scale)?;
        let n = self.params.n();
        let gap = n / 2 / slots;
        const SMALL: f64 = (1u64 << 62) as f64;
        let mut rounded = vec![0i64; n];
        for (i, v) in coeffs.iter().enumerate() {
            for (at, c) in [(i * gap, v.re), (i * gap + n / 2, v.im)] {
                let r = (c * scale).round();
                if !r.is_finite() {
                    return Err(RuntimeError::NonFiniteValue {
                        index: at,
                        value: r,
                    });
                }
                if r.abs() >= SMALL {
                    return Ok(None);
                }
                rounded[at] = r as i64;
            }
        }
        Ok(Some(rounded))
    }

    /// Limb `i` (prime q_i) of the NTT-form plaintext of `round_slot_coefficients`' output: equal to that
    /// limb of `encode_slot_coefficients`.
    pub fn encode_rounded_limb(&self, rounded: &[i64], i: usize, limb: &mut [u64]) {
        self.encode_rounded_limb_extended(rounded, self.params.q().len(), i, limb);
    }

    /// Limb `i` of the same plaintext over q_0..q_(q_len - 1) and then P: for i >= q_len, the special prime
    /// p_(i - q_len) (`encode_slot_coefficients` with `with_p`, for products in the extended basis).
    pub fn encode_rounded_limb_extended(
        &self,
        rounded: &[i64],
        q_len: usize,
        i: usize,
        limb: &mut [u64],
    ) {
        let plan = self.params.ring().plan(q_len, i);
        crate::ring::limbs::reduce_signed(plan.modulus(), rounded, limb);
        plan.forward(limb);
    }
}
