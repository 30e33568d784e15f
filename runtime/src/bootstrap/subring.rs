//! NTT form of subring plaintexts without an NTT. A plaintext whose slot vector repeats with period p is
//! a polynomial g(X^gap) with t = 2p coefficients (gap = N / t): at the NTT point psi^e it is g(w^e) with
//! w = psi^gap of order 2t, so its N NTT values take only t distinct values per prime: a t-point
//! transform (twist by w^k, cyclic NTT with root w^2) plus N lookups per limb, against the N-point NTT.
//! The DFT factors made of the short butterfly stages have period 32 or 1024 (t = 64 or 2048).

use num_complex::Complex64;

use crate::ckks::Parameters;
use crate::error::RuntimeError;
use crate::ring::{Form, RnsPoly};

/// The largest coefficient count transformed directly: the N lookups stay the main cost up to here.
pub const MAX_TERMS: usize = 4096;

/// Per-prime roots and the NTT slot order, to evaluate subring polynomials in NTT form.
#[derive(Clone, Debug)]
pub struct SubringNtt {
    params: Parameters,
    /// For each NTT slot j, the odd exponent e_j with slot j holding a(psi^e_j) (the same for every prime).
    exponents: Vec<u32>,
    /// psi of each q prime: the value at the slot with exponent 1 of the NTT of X.
    psi: Vec<u64>,
}

impl SubringNtt {
    pub fn new(params: &Parameters) -> Result<Self, RuntimeError> {
        let ring = params.ring();
        let n = params.n();
        let exponents = params.eval_exponents().to_vec();
        let slot_of_one = exponents
            .iter()
            .position(|&e| e == 1)
            .ok_or(RuntimeError::Internal {
                what: "no NTT slot holds the evaluation at psi itself",
            })?;
        let psi = ring
            .q_plans()
            .iter()
            .map(|plan| {
                let mut x = vec![0u64; n];
                x[1] = 1;
                plan.forward(&mut x);
                x[slot_of_one]
            })
            .collect();
        Ok(Self {
            params: params.clone(),
            exponents,
            psi,
        })
    }

    /// The plaintext of subring coefficients `coeffs` (as `Encoder::slot_coefficients` returns them for
    /// p = coeffs.len() slots) at `scale`, in NTT form over q_0..q_level: exactly
    /// `Encoder::encode_slot_coefficients(coeffs, level, scale, false)`. None when 2p > `MAX_TERMS` or a
    /// rounded coefficient reaches 2^62 (the caller takes the NTT path then).
    pub fn encode(
        &self,
        coeffs: &[Complex64],
        level: usize,
        scale: f64,
    ) -> Result<Option<RnsPoly>, RuntimeError> {
        self.encode_into(coeffs, level, scale, &mut Vec::new())
    }

    /// `encode` into the memory of `buffer` (taken when the direct path applies, left alone otherwise).
    pub fn encode_into(
        &self,
        coeffs: &[Complex64],
        level: usize,
        scale: f64,
        buffer: &mut Vec<u64>,
    ) -> Result<Option<RnsPoly>, RuntimeError> {
        let Some(g) = self.rounded(coeffs, level, scale) else {
            return Ok(None);
        };
        let n = self.params.n();
        let ring = self.params.ring();
        // Every word is written below.
        let mut data = std::mem::take(buffer);
        data.resize(n * (level + 1), 0);
        let mut poly = RnsPoly::from_limbs(n, level + 1, 0, Form::Ntt, data)?;
        ring.for_each_limb(&mut poly, |i, _, limb| self.limb_into(&g, i, limb));
        Ok(Some(poly))
    }

    /// The subring polynomial g of `coeffs` at `scale`, rounded as the encoder rounds: the real parts at
    /// X^(k gap), then the imaginary parts at X^(k gap + N/2) = X^((k + p) gap), t = 2p terms. None when
    /// the direct path does not apply at `level` (t > `MAX_TERMS`, p not a power of two, or a rounded
    /// coefficient reaching 2^62).
    pub fn rounded(&self, coeffs: &[Complex64], level: usize, scale: f64) -> Option<Vec<i64>> {
        let p = coeffs.len();
        let t = 2 * p;
        if t > MAX_TERMS || t > self.params.n() || !p.is_power_of_two() || level >= self.psi.len() {
            return None;
        }
        const SMALL: f64 = (1u64 << 62) as f64;
        coeffs
            .iter()
            .map(|c| (c.re * scale).round())
            .chain(coeffs.iter().map(|c| (c.im * scale).round()))
            // NaN and infinities fail `is_finite`; finite values must be below 2^62 for the i64 path.
            .map(|c| (c.is_finite() && c.abs() < SMALL).then_some(c as i64))
            .collect()
    }

    /// Limb `i` (prime q_i) of the NTT form of the subring polynomial `g` (from `rounded`).
    pub fn limb_into(&self, g: &[i64], i: usize, limb: &mut [u64]) {
        let t = g.len();
        let gap = (self.params.n() / t) as u64;
        let m = self.params.ring().q_plans()[i].modulus();
        let w = m.pow(self.psi[i], gap);
        // values[i] = g(w^(2i + 1)): twist by w^k, then the cyclic transform with root w^2.
        let mut values: Vec<u64> = Vec::with_capacity(t);
        let mut wk = 1u64;
        for &gk in g {
            values.push(m.mul(m.reduce_i64(gk), wk));
            wk = m.mul(wk, w);
        }
        cyclic_ntt(m, &mut values, m.mul(w, w));
        let mask = 2 * t - 1;
        // NTT exponents are odd: e mod 2t = 2i + 1. 2t is a power of two, so a mask reduces it (a
        // division per slot cost as much as the NTT this replaces).
        for (out, &e) in limb.iter_mut().zip(&self.exponents) {
            *out = values[(e as usize & mask) >> 1];
        }
    }
}

/// a <- (sum_k a_k r^(i k))_i for r of order a.len() (a power of two): radix-2 decimation in time after a
/// bit-reversal permutation.
fn cyclic_ntt(m: &crate::ring::Modulus, a: &mut [u64], r: u64) {
    let t = a.len();
    let bits = t.trailing_zeros();
    if bits == 0 {
        return;
    }
    for i in 0..t {
        let j = i.reverse_bits() >> (usize::BITS - bits);
        if i < j {
            a.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= t {
        let root = m.pow(r, (t / len) as u64);
        let half = len / 2;
        let twiddles: Vec<u64> = std::iter::successors(Some(1u64), |&x| Some(m.mul(x, root)))
            .take(half)
            .collect();
        for block in a.chunks_mut(len) {
            let (lo, hi) = block.split_at_mut(half);
            for ((u, v), &tw) in lo.iter_mut().zip(hi.iter_mut()).zip(&twiddles) {
                let x = *u;
                let y = m.mul(*v, tw);
                *u = m.add(x, y);
                *v = m.sub(x, y);
            }
        }
        len <<= 1;
    }
}
