//! Validated, immutable CKKS parameters: the primes, the ring with its NTT plans, and every constant that
//! key switching, rescaling and encoding need, computed once.

use std::sync::Arc;

use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral, SecretDistribution, SecurityReport};

use crate::error::RuntimeError;
use crate::ring::{primes::ntt_primes, BasisConverter, Modulus, RingContext, ShoupConst};

/// Cheap to clone (shared). Built once from a literal by `Parameters::new`.
#[derive(Clone, Debug)]
pub struct Parameters(Arc<Inner>);

#[derive(Debug)]
struct Inner {
    literal: CkksParamsLiteral,
    security: SecurityReport,
    n: usize,
    q: Vec<u64>,
    p: Vec<u64>,
    ring: RingContext,
    /// Primes per key-switching digit.
    alpha: usize,
    /// modup[level][digit]: from the digit's primes (at that level) to the other q primes of the level, then P.
    modup: Vec<Vec<BasisConverter>>,
    /// moddown[level]: from P to q_0..q_level.
    moddown: Vec<BasisConverter>,
    /// moddown_rescale[level] (level >= 1): from q_level and P (in that order) to q_0..q_{level-1}, with
    /// (P q_level)^-1 mod q_i: ModDown and rescale in one division (used by mul + relinearise + rescale).
    moddown_rescale: Vec<Option<(BasisConverter, Vec<ShoupConst>)>>,
    /// P^-1 mod q_i.
    p_inv_mod_q: Vec<ShoupConst>,
    /// P mod q_i.
    p_mod_q: Vec<u64>,
    /// rescale_inv[level][i] = q_level^-1 mod q_i for i < level.
    rescale_inv: Vec<Vec<ShoupConst>>,
    /// Which odd power of the 2N-th root each NTT slot holds (same for every prime).
    eval_exponents: Vec<u32>,
    fingerprint: u64,
}

impl Parameters {
    /// Validates the literal (shape and 128-bit security unless `allow` opts in for tests), draws the primes
    /// and precomputes the tables.
    pub fn new(literal: &CkksParamsLiteral, allow: AllowInsecure) -> Result<Self, RuntimeError> {
        let security = literal.check(allow)?;
        let n = 1usize << literal.log_n;
        let mut used: Vec<u64> = Vec::new();
        let mut draw = |bits: u32| -> Result<u64, RuntimeError> {
            let p = ntt_primes(bits, n, 1, &used)?[0];
            used.push(p);
            Ok(p)
        };
        let q = literal
            .log_q
            .iter()
            .map(|&b| draw(b))
            .collect::<Result<Vec<_>, _>>()?;
        let p = literal
            .log_p
            .iter()
            .map(|&b| draw(b))
            .collect::<Result<Vec<_>, _>>()?;
        let ring = RingContext::new(n, &q, &p)?;
        // The key switch's conversions read inverse NTTs without their 1/N pass
        // (`NttPlan::inverse_unnormalized`): their inputs are N times the coefficients.
        let unnormalized = |from: &[Modulus]| vec![n as u64; from.len()];
        let qm = ring.q_moduli();
        let pm = ring.p_moduli();
        let chain = q.len();
        let alpha = chain.div_ceil(literal.dnum as usize);
        let modup = (0..chain)
            .map(|level| {
                let q_len = level + 1;
                (0..q_len.div_ceil(alpha))
                    .map(|d| {
                        let lo = d * alpha;
                        let hi = ((d + 1) * alpha).min(q_len);
                        let to: Vec<Modulus> = qm[..lo]
                            .iter()
                            .chain(&qm[hi..q_len])
                            .chain(&pm)
                            .copied()
                            .collect();
                        BasisConverter::new(&qm[lo..hi], &to)
                            .with_input_factors(&unnormalized(&qm[lo..hi]))
                    })
                    .collect()
            })
            .collect();
        let moddown = (0..chain)
            .map(|level| {
                BasisConverter::new_centered(&pm, &qm[..=level])
                    .with_input_factors(&unnormalized(&pm))
            })
            .collect();
        let moddown_rescale = (0..chain)
            .map(|level| {
                (level > 0).then(|| {
                    // q_level first, then P: the order of the limbs at the end of a polynomial over
                    // Q_level P, so that ModDown+rescale converts them in place.
                    let from: Vec<Modulus> =
                        std::iter::once(&qm[level]).chain(&pm).copied().collect();
                    let conv = BasisConverter::new_centered(&from, &qm[..level])
                        .with_input_factors(&unnormalized(&from));
                    let inv = qm[..level]
                        .iter()
                        .map(|qi| {
                            let pq = from
                                .iter()
                                .fold(1u64, |acc, m| qi.mul(acc, qi.reduce(m.value())));
                            ShoupConst::new(qi, qi.inv(pq))
                        })
                        .collect();
                    (conv, inv)
                })
            })
            .collect();
        let p_mod_q: Vec<u64> = qm
            .iter()
            .map(|qi| {
                pm.iter()
                    .fold(1u64, |acc, pj| qi.mul(acc, qi.reduce(pj.value())))
            })
            .collect();
        let p_inv_mod_q = qm
            .iter()
            .zip(&p_mod_q)
            .map(|(qi, &pq)| ShoupConst::new(qi, qi.inv(pq)))
            .collect();
        let rescale_inv = (0..chain)
            .map(|level| {
                qm[..level]
                    .iter()
                    .map(|qi| ShoupConst::new(qi, qi.inv(qi.reduce(q[level]))))
                    .collect()
            })
            .collect();
        let eval_exponents = ring.q_plans()[0].eval_exponents();
        let fingerprint = fingerprint(literal, &q, &p);
        Ok(Self(Arc::new(Inner {
            literal: literal.clone(),
            security,
            n,
            q,
            p,
            ring,
            alpha,
            modup,
            moddown,
            moddown_rescale,
            p_inv_mod_q,
            p_mod_q,
            rescale_inv,
            eval_exponents,
            fingerprint,
        })))
    }

    /// A named preset (see `CkksParamsLiteral::preset`); `TEST_INSECURE_*` ones need `allow`.
    pub fn preset(name: &str, allow: AllowInsecure) -> Result<Self, RuntimeError> {
        Self::new(&CkksParamsLiteral::preset(name)?, allow)
    }

    pub fn literal(&self) -> &CkksParamsLiteral {
        &self.0.literal
    }
    pub fn security(&self) -> &SecurityReport {
        &self.0.security
    }
    pub fn n(&self) -> usize {
        self.0.n
    }
    pub fn log_n(&self) -> u32 {
        self.0.literal.log_n
    }
    /// Default slot count 2^log_slots.
    pub fn slots(&self) -> usize {
        1 << self.0.literal.log_slots
    }
    pub fn max_slots(&self) -> usize {
        self.0.n / 2
    }
    pub fn default_scale(&self) -> f64 {
        2f64.powi(self.0.literal.log_default_scale as i32)
    }
    /// The highest level L (fresh ciphertexts); level l uses q_0..q_l.
    pub fn max_level(&self) -> usize {
        self.0.q.len() - 1
    }
    pub fn q(&self) -> &[u64] {
        &self.0.q
    }
    pub fn p(&self) -> &[u64] {
        &self.0.p
    }
    pub fn ring(&self) -> &RingContext {
        &self.0.ring
    }
    pub fn secret_distribution(&self) -> &SecretDistribution {
        &self.0.literal.secret
    }
    pub fn error_std_dev(&self) -> f64 {
        self.0.literal.error_std_dev
    }
    /// Number of key-switching digits at the top level.
    pub fn dnum(&self) -> usize {
        self.0.q.len().div_ceil(self.0.alpha)
    }
    /// Primes per key-switching digit.
    pub fn alpha(&self) -> usize {
        self.0.alpha
    }
    /// ModUp's conversion of `digit` at `level`. Its input is the digit's limbs as
    /// `NttPlan::inverse_unnormalized` leaves them (N times the coefficients); so is every converter's
    /// below.
    pub fn modup(&self, level: usize, digit: usize) -> &BasisConverter {
        &self.0.modup[level][digit]
    }
    pub fn digits_at(&self, level: usize) -> usize {
        self.0.modup[level].len()
    }
    pub fn moddown(&self, level: usize) -> &BasisConverter {
        &self.0.moddown[level]
    }
    /// The P q_level -> q_0..q_{level-1} converter and (P q_level)^-1 mod q_i; None at level 0.
    pub fn moddown_rescale(&self, level: usize) -> Option<&(BasisConverter, Vec<ShoupConst>)> {
        self.0.moddown_rescale[level].as_ref()
    }
    pub fn p_inv_mod_q(&self) -> &[ShoupConst] {
        &self.0.p_inv_mod_q
    }
    pub fn p_mod_q(&self) -> &[u64] {
        &self.0.p_mod_q
    }
    pub fn rescale_inv(&self, level: usize) -> &[ShoupConst] {
        &self.0.rescale_inv[level]
    }
    pub fn eval_exponents(&self) -> &[u32] {
        &self.0.eval_exponents
    }
    /// log2(QP) of the actual primes.
    pub fn log_qp(&self) -> f64 {
        self.0
            .q
            .iter()
            .chain(&self.0.p)
            .map(|&x| (x as f64).log2())
            .sum()
    }
    /// Hash of the literal and the primes; files and keys carry it so that foreign ones are refused.
    pub fn fingerprint(&self) -> u64 {
        self.0.fingerprint
    }
}

/// FNV-1a over a canonical byte encoding of the literal and the primes. Detects accidental mismatches
/// (other parameters), not forgery.
fn fingerprint(lit: &CkksParamsLiteral, q: &[u64], p: &[u64]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    eat(b"fhec-ckks-params-v1");
    eat(&lit.log_n.to_le_bytes());
    for list in [&lit.log_q, &lit.log_p] {
        eat(&(list.len() as u32).to_le_bytes());
        list.iter().for_each(|b| eat(&b.to_le_bytes()));
    }
    eat(&lit.log_default_scale.to_le_bytes());
    eat(&lit.log_slots.to_le_bytes());
    match lit.secret {
        SecretDistribution::UniformTernary => eat(&[0]),
        SecretDistribution::SparseTernary { hamming_weight } => {
            eat(&[1]);
            eat(&(hamming_weight as u64).to_le_bytes());
        }
    }
    eat(&lit.error_std_dev.to_bits().to_le_bytes());
    eat(&lit.dnum.to_le_bytes());
    for list in [q, p] {
        eat(&(list.len() as u32).to_le_bytes());
        list.iter().for_each(|x| eat(&x.to_le_bytes()));
    }
    h
}
