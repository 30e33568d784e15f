//! NTT form of subring plaintexts without an NTT. A plaintext whose slot vector repeats with period p is
//! a polynomial g(X^gap) with t = 2p coefficients (gap = N / t): at the NTT point psi^e it is g(w^e) with
//! w = psi^gap of order 2t, so its N NTT values take only t distinct values per prime: a t-point
//! transform (twist by w^k, cyclic NTT with root w^2) plus N lookups per limb, against the N-point NTT.
//! The DFT factors made of the short butterfly stages have period 32 or 1024 (t = 64 or 2048).

use std::sync::OnceLock;

use num_complex::Complex64;

use crate::ckks::Parameters;
use crate::error::RuntimeError;
use crate::ring::{limbs, Form, NttPlan, RnsPoly};

/// The largest coefficient count transformed directly: the N lookups stay the main cost up to here.
pub const MAX_TERMS: usize = 4096;

/// The smallest t-point transform tfhe-ntt plans (its vector kernels assume full registers); below, the
/// scalar `cyclic_ntt` serves.
const SMALLEST_PLAN: usize = 16;

/// What `limb_into` needs for one coefficient count t, built on first use.
#[derive(Clone, Debug)]
struct ShortTables {
    /// Which i (value g(w^(2i+1))) NTT slot j holds: one entry per aligned run of `run` slots when every
    /// such run holds a single i (then a limb is t constant fills), else one per slot.
    index: Vec<u32>,
    run: usize,
    /// Per q prime, for t >= `SMALLEST_PLAN`: tfhe-ntt's t-point negacyclic plan and, per i, the output
    /// slot holding g(w^(2i+1)) (the plan evaluates at the 2t-th roots in its own order).
    plans: Vec<(NttPlan, Vec<u32>)>,
}

/// Per-prime roots and the NTT slot order, to evaluate subring polynomials in NTT form.
#[derive(Clone, Debug)]
pub struct SubringNtt {
    params: Parameters,
    /// For each NTT slot j, the odd exponent e_j with slot j holding a(psi^e_j) (the same for every prime).
    exponents: Vec<u32>,
    /// psi of each prime, the q primes then the special primes P (the prime index of `limb_into`): the
    /// value at the slot with exponent 1 of the NTT of X.
    psi: Vec<u64>,
    /// How many of `psi`'s primes are q primes (a prime index at or above it names P's prime index - it).
    q_count: usize,
    /// Entry k: the tables for t = 2^k coefficients (k <= log2 `MAX_TERMS`).
    short: Vec<OnceLock<Result<ShortTables, RuntimeError>>>,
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
            .chain(ring.p_plans())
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
            q_count: ring.q_plans().len(),
            short: (0..=MAX_TERMS.trailing_zeros())
                .map(|_| OnceLock::new())
                .collect(),
        })
    }

    /// The tables for t coefficients (a power of two <= `MAX_TERMS`), built on first use.
    fn tables(&self, t: usize) -> Result<&ShortTables, RuntimeError> {
        let k = t.trailing_zeros() as usize;
        let entry = self.short.get(k).ok_or(RuntimeError::Internal {
            what: "subring transform beyond MAX_TERMS coefficients",
        })?;
        entry
            .get_or_init(|| self.build_tables(t))
            .as_ref()
            .map_err(Clone::clone)
    }

    fn build_tables(&self, t: usize) -> Result<ShortTables, RuntimeError> {
        let n = self.params.n();
        let mask = 2 * t - 1;
        let per_slot: Vec<u32> = self
            .exponents
            .iter()
            .map(|&e| ((e as usize & mask) >> 1) as u32)
            .collect();
        let run = n / t;
        let runs_hold = per_slot.chunks(run).all(|c| c.iter().all(|&i| i == c[0]));
        let index = if runs_hold {
            per_slot.chunks(run).map(|c| c[0]).collect()
        } else {
            per_slot
        };
        let plans = if t >= SMALLEST_PLAN {
            let gap = (n / t) as u64;
            let ring = self.params.ring();
            ring.q_plans()
                .iter()
                .chain(ring.p_plans())
                .zip(&self.psi)
                .map(|(big, &psi)| -> Result<(NttPlan, Vec<u32>), RuntimeError> {
                    let m = big.modulus();
                    let plan = NttPlan::new(t, m.value())?;
                    // The plan's evaluation points: its transform of X.
                    let mut points = vec![0u64; t];
                    points[1] = 1;
                    plan.forward(&mut points);
                    let slot_of_point: std::collections::HashMap<u64, u32> = points
                        .iter()
                        .enumerate()
                        .map(|(k, &x)| (x, k as u32))
                        .collect();
                    let w = m.pow(psi, gap);
                    let w2 = m.mul(w, w);
                    let mut point = w;
                    let mut slot_of = Vec::with_capacity(t);
                    for _ in 0..t {
                        slot_of.push(*slot_of_point.get(&point).ok_or(RuntimeError::Internal {
                            what: "a 2t-th root missing from the short transform's points",
                        })?);
                        point = m.mul(point, w2);
                    }
                    Ok((plan, slot_of))
                })
                .collect::<Result<Vec<_>, _>>()?
        } else {
            Vec::new()
        };
        Ok(ShortTables { index, run, plans })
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
        if t > MAX_TERMS || t > self.params.n() || !p.is_power_of_two() || level >= self.q_count {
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

    /// The plan of prime index `prime`: q_prime below the q count, else the special prime p_(prime - count).
    fn prime_plan(&self, prime: usize) -> &NttPlan {
        self.params.ring().plan(self.q_count, prime)
    }

    /// The prime index (of `limb_into`) of limb `i` of a polynomial over q_0..q_(q_len - 1) and P.
    pub fn prime_of_limb(&self, q_len: usize, i: usize) -> usize {
        if i < q_len {
            i
        } else {
            self.q_count + (i - q_len)
        }
    }

    /// Limb `i` (prime index: q_i, or for i >= the q count the special prime, see `prime_of_limb`) of the NTT form of the subring polynomial `g` (from `rounded`): the t values
    /// g(w^(2i+1)) by tfhe-ntt's t-point negacyclic transform (the scalar twist and cyclic transform
    /// below 16 points, or if the tables cannot be built), then spread over the N slots, t constant
    /// fills where the slot order allows (it does for tfhe-ntt's order).
    pub fn limb_into(&self, g: &[i64], i: usize, limb: &mut [u64]) {
        let t = g.len();
        let m = self.prime_plan(i).modulus();
        let Ok(tables) = self.tables(t) else {
            self.limb_into_scalar(g, i, limb);
            return;
        };
        let (values, slot_of) = match tables.plans.get(i) {
            Some((plan, slot_of)) => {
                let mut values = vec![0u64; t];
                limbs::reduce_signed(m, g, &mut values);
                plan.forward(&mut values);
                (values, Some(slot_of))
            }
            None => (self.short_values(g, i), None),
        };
        let value = |k: u32| match slot_of {
            Some(s) => values[s[k as usize] as usize],
            None => values[k as usize],
        };
        if tables.index.len() == t {
            for (out, &k) in limb.chunks_mut(tables.run).zip(&tables.index) {
                out.fill(value(k));
            }
        } else {
            for (out, &k) in limb.iter_mut().zip(&tables.index) {
                *out = value(k);
            }
        }
    }

    /// values[i] = g(w^(2i + 1)) mod q_i by the twist by w^k and the scalar cyclic transform with root w^2.
    fn short_values(&self, g: &[i64], i: usize) -> Vec<u64> {
        let t = g.len();
        let gap = (self.params.n() / t) as u64;
        let m = self.prime_plan(i).modulus();
        let w = m.pow(self.psi[i], gap);
        let mut values: Vec<u64> = Vec::with_capacity(t);
        let mut wk = 1u64;
        for &gk in g {
            values.push(m.mul(m.reduce_i64(gk), wk));
            wk = m.mul(wk, w);
        }
        cyclic_ntt(m, &mut values, m.mul(w, w));
        values
    }

    /// `limb_into` by `short_values` and a lookup per slot (the path before session 6; the reference of
    /// the tests).
    pub(crate) fn limb_into_scalar(&self, g: &[i64], i: usize, limb: &mut [u64]) {
        let t = g.len();
        let values = self.short_values(g, i);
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

#[cfg(test)]
mod tests {
    use super::*;
    use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral};
    use proptest::prelude::*;

    /// Parameter sets at N = 2^11 (40-60-bit primes: the bootstrap's test chain), 2^12 and 2^13.
    fn param_sets() -> Vec<Parameters> {
        let boot = crate::bootstrap::BootstrapPreset::named(
            crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
        )
        .unwrap();
        let mut n13 = CkksParamsLiteral::preset("TEST_INSECURE_N12_L8").unwrap();
        n13.log_n = 13;
        [
            boot.literal,
            CkksParamsLiteral::preset("TEST_INSECURE_N12_L8").unwrap(),
            n13,
        ]
        .iter()
        .map(|lit| Parameters::new(lit, AllowInsecure::YesForTestsOnly).unwrap())
        .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(8))]
        /// The t-point tfhe-ntt transform with the constant fills gives the scalar twist-and-transform
        /// path's limbs bit for bit, for every power-of-two t from 2 to min(N, MAX_TERMS), on every limb,
        /// with coefficients of both signs up to 2^62.
        #[test]
        fn planned_limbs_equal_the_scalar_path(seed in any::<u64>()) {
            for params in param_sets() {
                let sub = SubringNtt::new(&params).unwrap();
                let n = params.n();
                let mut s = seed | 1;
                let mut t = 2;
                while t <= n.min(MAX_TERMS) {
                    let g: Vec<i64> = (0..t)
                        .map(|k| {
                            s ^= s << 13;
                            s ^= s >> 7;
                            s ^= s << 17;
                            let v = (s >> 2) as i64 >> (k % 40);
                            if k % 3 == 0 { -v } else { v }
                        })
                        .collect();
                    for i in 0..params.q().len() + params.p().len() {
                        let (mut got, mut want) = (vec![0u64; n], vec![1u64; n]);
                        sub.limb_into(&g, i, &mut got);
                        sub.limb_into_scalar(&g, i, &mut want);
                        prop_assert_eq!(&got, &want, "N {}, t {}, limb {}", n, t, i);
                    }
                    // tfhe-ntt's slot order makes every t a set of constant runs (the fast fill).
                    prop_assert_eq!(sub.tables(t).unwrap().index.len(), t);
                    t <<= 1;
                }
            }
        }
    }
}
