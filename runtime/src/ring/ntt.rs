//! The negacyclic NTT used by the ring: tfhe-ntt's prime64 plan (AVX-512 IFMA below 2^50 on this CPU).
//! `docs/ckks.md` records why it beat concrete-ntt and our own Harvey NTT (`harvey.rs`).
//!
//! Evaluations come out in tfhe-ntt's bit-reversed order; `eval_exponents` tells which odd power of the
//! 2N-th root each slot holds, which is all the automorphisms need.

use crate::error::RuntimeError;
use crate::ring::modulus::Modulus;

#[derive(Clone, Debug)]
pub struct NttPlan {
    plan: tfhe_ntt::prime64::Plan,
    modulus: Modulus,
}

impl NttPlan {
    pub fn new(n: usize, q: u64) -> Result<Self, RuntimeError> {
        let plan = tfhe_ntt::prime64::Plan::try_new(n, q).ok_or(RuntimeError::NttPlan { n, q })?;
        Ok(Self {
            plan,
            modulus: Modulus::new(q),
        })
    }

    pub fn modulus(&self) -> &Modulus {
        &self.modulus
    }

    /// Coefficients (in [0, q)) to evaluations, in place.
    #[inline]
    pub fn forward(&self, values: &mut [u64]) {
        self.plan.fwd(values);
    }

    /// Evaluations to coefficients, in place, normalised by 1/N.
    #[inline]
    pub fn inverse(&self, values: &mut [u64]) {
        self.plan.inv(values);
        self.plan.normalize(values);
    }

    /// Evaluations to N times the coefficients (residues in [0, q)), in place: `inverse` without its
    /// pass of products by 1/N, for callers that multiply every residue by a constant next anyway and
    /// fold 1/N into it (the basis conversions of key switching: `BasisConverter::with_input_factors`).
    #[inline]
    pub fn inverse_unnormalized(&self, values: &mut [u64]) {
        self.plan.inv(values);
    }

    /// For each evaluation slot j, the odd exponent e_j in [0, 2N) such that slot j holds a(psi^e_j) for the
    /// plan's primitive 2N-th root psi. Found by transforming the polynomial X and taking discrete logs by
    /// walking the powers of psi = (value at the slot of X's smallest exponent).
    pub fn eval_exponents(&self) -> Vec<u32> {
        let n = self.plan.ntt_size();
        let mut x = vec![0u64; n];
        x[1] = 1;
        self.forward(&mut x);
        // x[j] = psi^e_j. All 2N-th roots psi^e (e odd) appear once; pick psi = any of them and index by
        // its powers: psi_k := x[0]^(odd k) enumerates every slot value, so logs are relative to x[0].
        let m = &self.modulus;
        let base = x[0];
        let base_sq = m.mul(base, base);
        let mut log_of = std::collections::HashMap::with_capacity(n);
        let mut power = base;
        for k in 0..n {
            log_of.insert(power, (2 * k + 1) as u32);
            power = m.mul(power, base_sq);
        }
        x.iter()
            .map(|v| log_of.get(v).copied().unwrap_or(0))
            .collect()
    }
}
