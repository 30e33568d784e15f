//! The CKKS encoder: slot vectors <-> plaintext polynomials by the canonical embedding, computed with the
//! "special FFT" of the CKKS papers (slots ordered by the powers of 5, so that X -> X^(5^k) rotates them).
//!
//! n slots (a power of two <= N/2) use the subring of X^(N/(2n)): the n complex values become n real and n
//! imaginary coefficients spaced N/(2n) apart. Decoding a sparse plaintext with more slots shows the values
//! replicated.

use std::sync::{Arc, OnceLock};

use num_complex::Complex64;
use rayon::prelude::*;

use crate::bootstrap::subring::SubringNtt;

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
    /// The subring transform of `encode_periodic` (short periods without the N-point NTT), built on first
    /// use (N-point NTTs of every prime: not paid by encoders that never encode periodic constants) and
    /// shared by clones. None if it could not be built (then the NTT path serves).
    subring: Arc<OnceLock<Option<SubringNtt>>>,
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
            subring: Arc::new(OnceLock::new()),
        }
    }

    fn subring(&self) -> Option<&SubringNtt> {
        self.subring
            .get_or_init(|| SubringNtt::new(&self.params).ok())
            .as_ref()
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
            // lenq is a power of two: `& (lenq - 1)` is the `% lenq` of the papers without a division per
            // butterfly (which was most of the transform's time), and the same twiddles bit for bit.
            let mask = lenq - 1;
            for i in (0..size).step_by(len) {
                for j in 0..lenh {
                    let idx = (lenq - (self.rot_group[j] as usize & mask)) * gap;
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
            let mask = lenq - 1;
            for i in (0..size).step_by(len) {
                for j in 0..lenh {
                    let idx = (self.rot_group[j] as usize & mask) * gap;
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
        let mut vals = Vec::new();
        self.slot_coefficients_in(values, slots, &mut vals)?;
        Ok(vals)
    }

    /// `slot_coefficients` into `vals` (its contents replaced, its memory reused).
    fn slot_coefficients_in(
        &self,
        values: &[Complex64],
        slots: usize,
        vals: &mut Vec<Complex64>,
    ) -> Result<(), RuntimeError> {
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
        vals.clear();
        vals.extend_from_slice(values);
        vals.resize(slots, Complex64::new(0.0, 0.0));
        self.special_ifft(vals);
        Ok(())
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

    /// The plaintext on `slots` slots of the vector that repeats `period` (slot s holds
    /// `period[s % period.len()]`), at `level` and `scale`, over Q_l (and P when `with_p`).
    ///
    /// A vector of period p (a power of two dividing `slots`) lies in the subring of X^(N/(2p)): it is
    /// the p-slot encoding of one period (slot j of a p-slot plaintext is slot j mod p of the full one,
    /// since 5 has order p modulo 4p), so the special FFT runs over p points instead of `slots` and only
    /// p real and p imaginary coefficients are rounded. The polynomial is `encode_complex` of the repeated
    /// vector up to the FFT's floating-point rounding (coefficients that are zero in exact arithmetic are
    /// exactly zero here instead of rounding to zero), and it is labelled with `slots`, so it multiplies
    /// ciphertexts of `slots` slots. Other periods are repeated over `slots` first.
    pub fn encode_periodic(
        &self,
        period: &[Complex64],
        slots: usize,
        level: usize,
        scale: f64,
        with_p: bool,
    ) -> Result<Plaintext, RuntimeError> {
        self.check_slots(slots)?;
        let p = period.len();
        if p == 0 {
            return Err(RuntimeError::Internal {
                what: "a periodic plaintext needs at least one value",
            });
        }
        let mut coeffs = VALUES.take();
        let result = self.encode_periodic_in(period, slots, level, scale, with_p, &mut coeffs);
        VALUES.set(coeffs);
        result
    }

    /// `encode_periodic` with the FFT values in `coeffs` (this thread's reused buffer).
    fn encode_periodic_in(
        &self,
        period: &[Complex64],
        slots: usize,
        level: usize,
        scale: f64,
        with_p: bool,
        coeffs: &mut Vec<Complex64>,
    ) -> Result<Plaintext, RuntimeError> {
        let p = period.len();
        if p.is_power_of_two() && slots % p == 0 {
            self.slot_coefficients_in(period, p, coeffs)?;
        } else {
            let full: Vec<Complex64> = (0..slots).map(|s| period[s % p]).collect();
            self.slot_coefficients_in(&full, slots, coeffs)?;
        }
        let coeffs: &[Complex64] = coeffs;
        self.check_level_and_scale(level, scale)?;
        // A short period: the 2p subring coefficients' t-point transform and N fills per limb
        // (`SubringNtt`, bit for bit the NTT path's limbs) instead of N reductions and an N-point NTT.
        // `rounded` declines (None) periods beyond its `MAX_TERMS`, coefficients of 2^62 and more, and
        // non-finite ones (the NTT path then reports them).
        if let Some((sub, g)) = self
            .subring()
            .and_then(|sub| Some((sub, sub.rounded(coeffs, level, scale)?)))
        {
            let n = self.params.n();
            let p_len = if with_p { self.params.p().len() } else { 0 };
            let q_len = level + 1;
            // Every limb is written below.
            let mut poly = RnsPoly::pooled_uninit(n, q_len, p_len, Form::Ntt);
            self.params.ring().for_each_limb(&mut poly, |i, _, limb| {
                sub.limb_into(&g, sub.prime_of_limb(q_len, i), limb)
            });
            return Ok(Plaintext {
                poly,
                level,
                scale,
                slots,
            });
        }
        Ok(Plaintext {
            poly: self.encode_slot_coefficients(&coeffs, level, scale, with_p)?,
            level,
            scale,
            slots,
        })
    }

    /// `encode_periodic` without the subring transform (the N-point NTT path for every period): the
    /// reference of the tests and benchmarks.
    pub fn encode_periodic_by_ntt(
        &self,
        period: &[Complex64],
        slots: usize,
        level: usize,
        scale: f64,
        with_p: bool,
    ) -> Result<Plaintext, RuntimeError> {
        self.check_slots(slots)?;
        let p = period.len();
        if p == 0 {
            return Err(RuntimeError::Internal {
                what: "a periodic plaintext needs at least one value",
            });
        }
        let coeffs = if p.is_power_of_two() && slots % p == 0 {
            self.slot_coefficients(period, p)?
        } else {
            let full: Vec<Complex64> = (0..slots).map(|s| period[s % p]).collect();
            self.slot_coefficients(&full, slots)?
        };
        Ok(Plaintext {
            poly: self.encode_slot_coefficients(&coeffs, level, scale, with_p)?,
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
        let ring = self.params.ring();
        let p_len = if with_p { self.params.p().len() } else { 0 };
        let words = n * (level + 1 + p_len);
        if buffer.capacity() < words {
            // A pooled buffer (stale contents: every word is written below): a fresh one costs a page
            // fault and the kernel's zeroing per 4 KiB, 13% of an encode's samples at level 14.
            crate::ring::scratch::give(std::mem::take(&mut buffer));
            buffer = crate::ring::scratch::take(words);
        } else {
            buffer.resize(words, 0);
        }
        // The usual case, every rounded coefficient finite and below 2^62: rounded straight to i64 in
        // this thread's reused buffer (two fresh N-word vectors per encode were a fifth of its samples in
        // page faults). The same integers as the general path below, which reports the errors.
        const SMALL: f64 = (1u64 << 62) as f64;
        let mut small = ROUNDED.take();
        small.clear();
        small.resize(n, 0);
        let mut fits = true;
        for (i, v) in coeffs.iter().enumerate() {
            let (re, im) = ((v.re * scale).round(), (v.im * scale).round());
            // NaN and infinities fail the comparison.
            fits &= re.abs() < SMALL && im.abs() < SMALL;
            small[i * gap] = re as i64;
            small[i * gap + n / 2] = im as i64;
        }
        if fits {
            let mut poly = RnsPoly::from_limbs(n, level + 1, p_len, Form::Coeff, buffer)?;
            ring.for_each_limb(&mut poly, |_, plan, limb| {
                crate::ring::limbs::reduce_signed(plan.modulus(), &small, limb);
                plan.forward(limb);
            });
            ROUNDED.set(small);
            poly.set_form(Form::Ntt);
            return Ok(poly);
        }
        ROUNDED.set(small);
        let mut rounded = vec![0f64; n];
        for (i, v) in coeffs.iter().enumerate() {
            rounded[i * gap] = (v.re * scale).round();
            rounded[i * gap + n / 2] = (v.im * scale).round();
        }
        if let Some((index, &value)) = rounded.iter().enumerate().find(|(_, c)| !c.is_finite()) {
            return Err(RuntimeError::NonFiniteValue { index, value });
        }
        let mut poly = RnsPoly::from_limbs(n, level + 1, p_len, Form::Coeff, buffer)?;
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

thread_local! {
    /// This thread's buffer of rounded coefficients for `encode_slot_coefficients_into` (taken out for
    /// the encode and put back after, so that a nested encode on the same thread, which rayon's work
    /// stealing allows, finds it empty and allocates its own).
    static ROUNDED: std::cell::Cell<Vec<i64>> = const { std::cell::Cell::new(Vec::new()) };
    /// This thread's buffer of FFT values for `encode_periodic` (the same discipline).
    static VALUES: std::cell::Cell<Vec<Complex64>> = const { std::cell::Cell::new(Vec::new()) };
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, reason = "tests fail by panicking")]

    use super::*;
    use fhec_ir::ckks_params::AllowInsecure;

    fn encoder() -> Encoder {
        let params =
            Parameters::preset("TEST_INSECURE_N10_L4", AllowInsecure::YesForTestsOnly).unwrap();
        Encoder::new(&params)
    }

    fn period(p: usize) -> Vec<Complex64> {
        (0..p)
            .map(|i| Complex64::new((i as f64 * 0.71).sin(), 0.3 * (i as f64 * 0.37).cos()))
            .collect()
    }

    /// The periodic encoding against the full one of the repeated vector (an independent path: the FFT
    /// over every slot, coefficients reduced from f64): the same integer coefficients up to the FFT's
    /// rounding (a coefficient near a half integer may round the other way: at most 1 apart), and it
    /// decodes to the repeated vector within 2^-30 (scale 2^40: rounding to integers is 2^-40
    /// relative, the FFTs add a few ulps of O(1) values).
    #[test]
    fn periodic_encoding_is_the_repeated_vector() {
        let enc = encoder();
        let slots = enc.params().max_slots();
        let scale = 2f64.powi(40);
        // Powers of two dividing the slots (the subring path), the full period, and 3 (repeated first).
        for p in [1, 2, 8, 64, slots, 3] {
            let values = period(p);
            let full: Vec<Complex64> = (0..slots).map(|s| values[s % p]).collect();
            for level in [0, 2, 4] {
                let got = enc
                    .encode_periodic(&values, slots, level, scale, false)
                    .unwrap();
                assert_eq!((got.level, got.slots), (level, slots));
                let want = enc.encode_complex(&full, slots, level, scale).unwrap();
                let (a, b) = (enc.poly_to_f64(&got.poly), enc.poly_to_f64(&want.poly));
                let worst = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max);
                assert!(
                    worst <= 1.0,
                    "period {p} level {level}: coefficients {worst} apart"
                );
                let decoded = enc.decode_complex(&got).unwrap();
                let err = decoded
                    .iter()
                    .zip(&full)
                    .map(|(x, y)| (x - y).norm())
                    .fold(0.0, f64::max);
                assert!(
                    err < 2f64.powi(-30),
                    "period {p} level {level}: decoded {err:e} off"
                );
            }
        }
    }

    /// With P: the q limbs are the plain encoding's, bit for bit, and P is there.
    #[test]
    fn periodic_encoding_over_the_extended_basis() {
        let enc = encoder();
        let slots = enc.params().max_slots();
        let values = period(16);
        let plain = enc
            .encode_periodic(&values, slots, 3, 2f64.powi(40), false)
            .unwrap();
        let ext = enc
            .encode_periodic(&values, slots, 3, 2f64.powi(40), true)
            .unwrap();
        assert_eq!(ext.poly.p_len(), enc.params().p().len());
        for i in 0..=3 {
            assert_eq!(ext.poly.limb(i), plain.poly.limb(i));
        }
    }

    /// Random complex values of both signs up to `amp`, from a xorshift seed.
    fn random_period(p: usize, seed: u64, amp: f64) -> Vec<Complex64> {
        let mut s = seed | 1;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        (0..p)
            .map(|_| Complex64::new(amp * next(), amp * next()))
            .collect()
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(6))]
        /// The subring path of `encode_periodic` (t-point transforms and fills) gives the limbs of the
        /// N-point NTT path (`encode_periodic_by_ntt`, which rounds and reduces every coefficient and
        /// transforms each limb) bit for bit: every power-of-two period up to the slots and a
        /// non-power-of-two one, every level, with and without P, on a 40/50/60-bit chain (the
        /// bootstrap test chain) and the N = 2^10 one; scales from 2^20 to 2^70 (coefficients past 2^62
        /// take the wide NTT path on both sides).
        #[test]
        fn periodic_subring_path_equals_the_ntt_path(seed in proptest::prelude::any::<u64>()) {
            let boot = crate::bootstrap::BootstrapPreset::named(
                crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
            )
            .unwrap();
            let sets = [
                Parameters::new(&boot.literal, AllowInsecure::YesForTestsOnly).unwrap(),
                encoder().params().clone(),
            ];
            for params in sets {
                let enc = Encoder::new(&params);
                let slots = params.max_slots();
                let mut periods: Vec<usize> =
                    std::iter::successors(Some(1), |&p| (p < slots).then_some(2 * p)).collect();
                periods.push(3);
                for (k, &p) in periods.iter().enumerate() {
                    let values = random_period(p, seed ^ (k as u64) << 32, 1.5);
                    for level in [0, params.max_level() / 2, params.max_level()] {
                        for log_scale in [20, 45, 70] {
                            let scale = 2f64.powi(log_scale);
                            for with_p in [false, true] {
                                let got = enc.encode_periodic(&values, slots, level, scale, with_p).unwrap();
                                let want = enc
                                    .encode_periodic_by_ntt(&values, slots, level, scale, with_p)
                                    .unwrap();
                                proptest::prop_assert_eq!(
                                    (got.level, got.slots, got.poly.q_len(), got.poly.p_len()),
                                    (want.level, want.slots, want.poly.q_len(), want.poly.p_len())
                                );
                                proptest::prop_assert!(
                                    got.poly.data() == want.poly.data(),
                                    "N {} period {} level {} scale 2^{} P {}",
                                    params.n(), p, level, log_scale, with_p
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// The i64 rounding of `encode_slot_coefficients` (this thread's reused buffer, `reduce_signed`)
    /// against `integers_to_poly` of the rounded coefficients built here (reduced one f64 at a time by
    /// `reduce_f64_integer`, an independent path): bit for bit, twice in a row on one thread (the
    /// second encode reuses the buffer the first left), at every slot count (sparse and full gaps).
    #[test]
    fn rounding_into_the_reused_buffer_equals_the_f64_reduction() {
        let enc = encoder();
        let n = enc.params().n();
        let scale = 2f64.powi(45);
        for (k, slots) in [4, 64, enc.params().max_slots()].into_iter().enumerate() {
            let coeffs = enc
                .slot_coefficients(&random_period(slots, 11 + k as u64, 3.0), slots)
                .unwrap();
            let gap = n / 2 / slots;
            let mut rounded = vec![0f64; n];
            for (i, v) in coeffs.iter().enumerate() {
                rounded[i * gap] = (v.re * scale).round();
                rounded[i * gap + n / 2] = (v.im * scale).round();
            }
            let want = enc.integers_to_poly(&rounded, 4).unwrap();
            for _ in 0..2 {
                let got = enc
                    .encode_slot_coefficients(&coeffs, 3, scale, false)
                    .unwrap();
                assert!(got.data() == want.data(), "{slots} slots");
            }
        }
    }

    /// A pooled buffer with stale contents (the plaintext encoder takes one when it is given none):
    /// the encoding overwrites every word, so two encodings of the same values agree whatever the
    /// pool held before.
    #[test]
    fn encoding_into_a_stale_pooled_buffer_is_complete() {
        let enc = encoder();
        let slots = enc.params().max_slots();
        let coeffs = enc
            .slot_coefficients(&random_period(slots, 7, 1.0), slots)
            .unwrap();
        let want = enc
            .encode_slot_coefficients_into(&coeffs, 4, 2f64.powi(40), true, vec![0; 1 << 20])
            .unwrap();
        let words = want.data().len();
        crate::ring::scratch::give(vec![u64::MAX; words]);
        let got = enc
            .encode_slot_coefficients(&coeffs, 4, 2f64.powi(40), true)
            .unwrap();
        assert!(got.data() == want.data());
    }

    #[test]
    fn periodic_encoding_refuses_bad_input() {
        let enc = encoder();
        let slots = enc.params().max_slots();
        assert!(enc
            .encode_periodic(&[], slots, 0, 2f64.powi(40), false)
            .is_err());
        assert!(enc
            .encode_periodic(&period(4), slots + 1, 0, 2f64.powi(40), false)
            .is_err());
        let nan = [Complex64::new(f64::NAN, 0.0)];
        assert!(matches!(
            enc.encode_periodic(&nan, slots, 0, 2f64.powi(40), false),
            Err(RuntimeError::NonFiniteValue { .. })
        ));
    }
}
