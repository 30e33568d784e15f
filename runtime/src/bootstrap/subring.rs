//! NTT form of subring plaintexts without an NTT. A plaintext whose slot vector repeats with period p is
//! a polynomial g(X^gap) with t = 2p coefficients (gap = N / t): at the NTT point psi^e it is g(w^e) with
//! w = psi^gap of order 2t, so its N NTT values take only t distinct values per prime. Evaluating those
//! directly costs t^2 multiplications per limb plus N lookups, against N log N for the NTT: worth it
//! for small t (the DFT factors made of the short butterfly stages have period 32, t = 64).

use num_complex::Complex64;

use crate::ckks::Parameters;
use crate::error::RuntimeError;
use crate::ring::{Form, RnsPoly};

/// The largest coefficient count evaluated directly (t^2 = 2^16 products per limb, well under one NTT).
pub const MAX_TERMS: usize = 256;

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
        let p = coeffs.len();
        let t = 2 * p;
        let n = self.params.n();
        if t > MAX_TERMS || t > n || !p.is_power_of_two() || level >= self.psi.len() {
            return Ok(None);
        }
        // g_k: the real parts at X^(k gap), then the imaginary parts at X^(k gap + N/2) = X^((k + p) gap),
        // rounded as the encoder rounds them.
        let rounded: Vec<f64> = coeffs
            .iter()
            .map(|c| (c.re * scale).round())
            .chain(coeffs.iter().map(|c| (c.im * scale).round()))
            .collect();
        const SMALL: f64 = (1u64 << 62) as f64;
        // NaN and infinities fail `is_finite`; finite values must be below 2^62 for the i64 path.
        if rounded.iter().any(|c| !c.is_finite() || c.abs() >= SMALL) {
            return Ok(None);
        }
        let g: Vec<i64> = rounded.iter().map(|&c| c as i64).collect();
        let gap = (n / t) as u64;
        let ring = self.params.ring();
        let mut poly = ring.zero(level + 1, 0, Form::Ntt);
        let exponents = &self.exponents;
        let psi = &self.psi;
        ring.for_each_limb(&mut poly, |i, plan, limb| {
            let m = plan.modulus();
            let gm: Vec<u64> = g.iter().map(|&c| m.reduce_i64(c)).collect();
            let w = m.pow(psi[i], gap);
            let mut powers = Vec::with_capacity(2 * t);
            let mut x = 1u64;
            for _ in 0..2 * t {
                powers.push(x);
                x = m.mul(x, w);
            }
            // values[e] = g(w^e) for odd e < 2t (even entries unused: NTT exponents are odd). 2t is a
            // power of two: exponents are reduced by a mask (a division per slot cost as much as an NTT).
            let mask = 2 * t - 1;
            let mut values = vec![0u64; 2 * t];
            for e in (1..2 * t).step_by(2) {
                values[e] = gm.iter().enumerate().fold(0u64, |acc, (k, &gk)| {
                    m.add(acc, m.mul(gk, powers[(e * k) & mask]))
                });
            }
            for (out, &e) in limb.iter_mut().zip(exponents) {
                *out = values[e as usize & mask];
            }
        });
        Ok(Some(poly))
    }
}
