//! Keys. `SecretKey` stays with the client (`KeyGenerator`, `Decryptor`); the server receives only
//! `PublicKey` and `EvaluationKeys`, and no server-side function takes a `SecretKey`.
//!
//! The uniform half `a` of every public and switching key is expanded from a 32-byte seed, so that files
//! store the seed instead of the polynomial (half the size).

use std::collections::BTreeMap;

use std::cell::RefCell;

use rand_chacha::ChaCha20Rng;
use rand_core::SeedableRng;
use rayon::prelude::*;

use crate::ckks::params::Parameters;
use crate::ckks::sampling::{
    fresh_seed, gaussian, os_seeded_rng, sparse_ternary, ternary, uniform_poly_from_seed,
};
use crate::error::RuntimeError;
use crate::ring::automorphism::{
    galois_element_for_conjugation, galois_element_for_rotation, ntt_permutation, permute_ntt,
};
use crate::ring::limbs::{self, Pointwise};
use crate::ring::{Form, RnsPoly, ShoupConst};
use fhec_ir::ckks_params::SecretDistribution;

thread_local! {
    /// One limb of a_d s per thread for `switching_key` (reused: a fresh 512 KiB per limb cost page
    /// faults).
    static A_S: RefCell<Vec<u64>> = const { RefCell::new(Vec::new()) };
}

/// The secret key s: small coefficients, and s in NTT form over all q and p primes.
pub struct SecretKey {
    pub(crate) params: Parameters,
    pub(crate) coeffs: Vec<i64>,
    pub(crate) s_qp: RnsPoly,
}

impl std::fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret.
        f.debug_struct("SecretKey")
            .field("fingerprint", &self.params.fingerprint())
            .finish_non_exhaustive()
    }
}

impl SecretKey {
    pub(crate) fn from_coeffs(params: &Parameters, coeffs: Vec<i64>) -> Self {
        let ring = params.ring();
        let mut s_qp = ring.from_signed(&coeffs, params.q().len(), params.p().len());
        ring.to_ntt(&mut s_qp);
        Self {
            params: params.clone(),
            coeffs,
            s_qp,
        }
    }
    pub fn params(&self) -> &Parameters {
        &self.params
    }
    /// s restricted to q_0..q_level (NTT form).
    pub(crate) fn s_at(&self, level: usize) -> RnsPoly {
        self.s_qp.q_prefix(level + 1)
    }
}

/// Encryption key (b, a) = (-a s + e, a) over q_0..q_L.
#[derive(Clone, Debug, PartialEq)]
pub struct PublicKey {
    pub(crate) fingerprint: u64,
    pub(crate) seed: [u8; 32],
    pub(crate) b: RnsPoly,
    pub(crate) a: RnsPoly,
}

impl PublicKey {
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
}

/// A hybrid key-switching key from s' to s: per digit d, (b_d, a_d) over Q_L' P with
/// b_d = -a_d s + e_d + P [d's CRT idempotent] s'.
///
/// A key may be level-truncated: made for ciphertexts at levels <= L' only, it holds just the q limbs
/// 0..=L' (and P) and the ceil((L'+1)/alpha) digits such a ciphertext decomposes into. The key's level is
/// its polynomials' q limb count minus one (no separate field, so it cannot disagree with the data).
#[derive(Clone, Debug, PartialEq)]
pub struct SwitchingKey {
    pub(crate) seed: [u8; 32],
    pub(crate) b: Vec<RnsPoly>,
    pub(crate) a: Vec<RnsPoly>,
}

impl SwitchingKey {
    pub fn digits(&self) -> usize {
        self.b.len()
    }

    /// The highest ciphertext level this key can switch.
    pub fn max_level(&self) -> usize {
        self.b.first().map_or(0, |b| b.q_len().saturating_sub(1))
    }

    /// Bytes held in memory by both halves (b and the expanded uniform a).
    pub fn size_bytes(&self) -> usize {
        self.b
            .iter()
            .chain(&self.a)
            .map(|p| p.data().len() * 8)
            .sum()
    }
}

/// What the server needs to evaluate: the relinearisation key and Galois keys keyed by Galois element
/// (rotation by k slots: 5^k mod 2N; conjugation: 2N - 1).
#[derive(Clone, Debug, PartialEq)]
pub struct EvaluationKeys {
    pub(crate) fingerprint: u64,
    pub(crate) relin: Option<SwitchingKey>,
    pub(crate) galois: BTreeMap<u64, SwitchingKey>,
}

impl EvaluationKeys {
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
    pub fn has_relin(&self) -> bool {
        self.relin.is_some()
    }
    pub fn galois_elements(&self) -> impl Iterator<Item = u64> + '_ {
        self.galois.keys().copied()
    }
}

/// Client-side key generation from a CSPRNG.
#[derive(Debug)]
pub struct KeyGenerator {
    params: Parameters,
    secret: SecretKey,
    rng: ChaCha20Rng,
}

impl KeyGenerator {
    /// Draws a fresh secret key from the parameters' secret distribution.
    pub fn new(params: &Parameters) -> Result<Self, RuntimeError> {
        let mut rng = os_seeded_rng()?;
        let n = params.n();
        let coeffs = match params.secret_distribution() {
            SecretDistribution::UniformTernary => ternary(&mut rng, n),
            SecretDistribution::SparseTernary { hamming_weight } => {
                sparse_ternary(&mut rng, n, *hamming_weight)
            }
        };
        let secret = SecretKey::from_coeffs(params, coeffs);
        Ok(Self {
            params: params.clone(),
            secret,
            rng,
        })
    }

    /// Continues with an existing secret key (e.g. loaded from a file) to make more evaluation keys.
    pub fn from_secret_key(secret: SecretKey) -> Result<Self, RuntimeError> {
        Ok(Self {
            params: secret.params.clone(),
            secret,
            rng: os_seeded_rng()?,
        })
    }

    pub fn secret_key(&self) -> &SecretKey {
        &self.secret
    }

    pub fn into_secret_key(self) -> SecretKey {
        self.secret
    }

    /// An error polynomial in NTT form over q_len q limbs and p_len p limbs.
    fn error(&mut self, q_len: usize, p_len: usize) -> RnsPoly {
        let ring = self.params.ring();
        let e = gaussian(&mut self.rng, self.params.n(), self.params.error_std_dev());
        let mut poly = ring.from_signed(&e, q_len, p_len);
        ring.to_ntt(&mut poly);
        poly
    }

    pub fn public_key(&mut self) -> PublicKey {
        let params = self.params.clone();
        let ring = params.ring();
        let q_len = self.params.max_level() + 1;
        let seed = fresh_seed(&mut self.rng);
        let a = uniform_poly_from_seed(ring, &seed, 0, q_len, 0);
        let mut b = self.error(q_len, 0);
        let mut a_s = a.clone();
        ring.mul_assign(&mut a_s, &self.secret.s_qp.q_prefix(q_len));
        ring.sub_assign(&mut b, &a_s);
        PublicKey {
            fingerprint: self.params.fingerprint(),
            seed,
            b,
            a,
        }
    }

    /// A switching key from `s_prime` to the secret key, for ciphertexts at levels <= `max_level` (clamped
    /// to the chain's top): q limbs 0..=max_level and P, `digits_at(max_level)` digits. `s_prime` is in NTT
    /// form over at least q_0..q_max_level (its p limbs, if any, are not used: P s' is 0 modulo P).
    ///
    /// Two parallel passes: per digit (side by side) its uniform a_d (stream d of the key's seed) and its
    /// Gaussian error, drawn from a ChaCha20 generator of its own seeded from this generator (so the
    /// digits need no shared state; the law is the same); then every limb of every digit in one loop:
    /// the error reduced into the limb and transformed, minus a_d s, plus P s' on the digit's own limbs.
    pub(crate) fn switching_key(&mut self, s_prime: &RnsPoly, max_level: usize) -> SwitchingKey {
        let params = &self.params;
        let ring = params.ring();
        let max_level = max_level.min(params.max_level());
        let (q_len, p_len) = (max_level + 1, params.p().len());
        let n = params.n();
        let seed = fresh_seed(&mut self.rng);
        let alpha = params.alpha();
        let digits = params.digits_at(max_level);
        let error_seeds: Vec<[u8; 32]> = (0..digits).map(|_| fresh_seed(&mut self.rng)).collect();
        let sigma = params.error_std_dev();
        let (as_, errors): (Vec<RnsPoly>, Vec<Vec<i64>>) = error_seeds
            .par_iter()
            .enumerate()
            .map(|(d, error_seed)| {
                let a = uniform_poly_from_seed(ring, &seed, d as u64, q_len, p_len);
                let e = gaussian(&mut ChaCha20Rng::from_seed(*error_seed), n, sigma);
                (a, e)
            })
            .unzip();
        let s = &self.secret.s_qp;
        // s's limb for limb i of a key over q_0..q_max_level and P.
        let s_limb = |i: usize| {
            if i < q_len {
                s.limb(i)
            } else {
                s.limb(s.q_len() + i - q_len)
            }
        };
        let p_mod_q = params.p_mod_q();
        let bs = ring.map_limbs_of(
            digits,
            |_| (q_len, p_len, Form::Ntt),
            |d, i, m, b| {
                limbs::reduce_signed(m, &errors[d], b);
                ring.plan(q_len, i).forward(b);
                A_S.with_borrow_mut(|a_s| {
                    a_s.resize(n, 0);
                    limbs::pointwise(m, Pointwise::Mul, as_[d].limb(i), s_limb(i), a_s);
                    limbs::pointwise_assign(m, Pointwise::Sub, b, a_s);
                });
                if (d * alpha..((d + 1) * alpha).min(q_len)).contains(&i) {
                    let sp = &s_prime.data()[i * n..(i + 1) * n];
                    limbs::mul_add_const(m, b, sp, ShoupConst::new(m, p_mod_q[i]));
                }
            },
        );
        SwitchingKey {
            seed,
            b: bs,
            a: as_,
        }
    }

    /// The relinearisation key (switches s^2 to s), for every level.
    pub fn relin_key(&mut self) -> SwitchingKey {
        self.relin_key_up_to(self.params.max_level())
    }

    /// The relinearisation key for ciphertexts at levels <= `max_level` only (smaller: see `SwitchingKey`).
    pub fn relin_key_up_to(&mut self, max_level: usize) -> SwitchingKey {
        let q_len = max_level.min(self.params.max_level()) + 1;
        let s = self.secret.s_qp.q_prefix(q_len);
        let mut s2 = s.clone();
        self.params.ring().mul_assign(&mut s2, &s);
        self.switching_key(&s2, max_level)
    }

    /// The Galois key for X -> X^g (switches s(X^g) to s), for every level.
    pub fn galois_key(&mut self, g: u64) -> SwitchingKey {
        self.galois_key_up_to(g, self.params.max_level())
    }

    /// The Galois key for X -> X^g for ciphertexts at levels <= `max_level` only.
    pub fn galois_key_up_to(&mut self, g: u64, max_level: usize) -> SwitchingKey {
        let q_len = max_level.min(self.params.max_level()) + 1;
        let perm = ntt_permutation(self.params.eval_exponents(), g);
        let s = &self.secret.s_qp;
        // Every limb is written by the permutation.
        let mut sg = RnsPoly::pooled_uninit(s.n(), q_len, 0, Form::Ntt);
        self.params
            .ring()
            .for_each_limb(&mut sg, |i, _, out| permute_ntt(s.limb(i), &perm, out));
        self.switching_key(&sg, max_level)
    }

    /// Evaluation keys with relinearisation, the given left rotations, and conjugation if asked.
    pub fn evaluation_keys(&mut self, rotations: &[i64], conjugation: bool) -> EvaluationKeys {
        self.evaluation_keys_up_to(rotations, conjugation, self.params.max_level())
    }

    /// As `evaluation_keys`, with every key truncated to ciphertexts at levels <= `max_level`.
    pub fn evaluation_keys_up_to(
        &mut self,
        rotations: &[i64],
        conjugation: bool,
        max_level: usize,
    ) -> EvaluationKeys {
        let n = self.params.n();
        let mut galois = BTreeMap::new();
        let mut elements: Vec<u64> = rotations
            .iter()
            .map(|&k| galois_element_for_rotation(k, n))
            .collect();
        if conjugation {
            elements.push(galois_element_for_conjugation(n));
        }
        for g in elements {
            if g != 1 && !galois.contains_key(&g) {
                let key = self.galois_key_up_to(g, max_level);
                galois.insert(g, key);
            }
        }
        EvaluationKeys {
            fingerprint: self.params.fingerprint(),
            relin: Some(self.relin_key_up_to(max_level)),
            galois,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ckks::sampling::uniform_poly_from_seed;
    use fhec_ir::ckks_params::AllowInsecure;

    /// b_d + a_d s - P [d] s' is each digit's error: the same small integers in every limb (so each limb
    /// was reduced, transformed and combined under its own prime), within the Gaussian's 6 sigma cut,
    /// with the Gaussian's variance, different per digit; a_d is stream d of the key's seed. At the top
    /// level and truncated, on a chain with 60-bit primes too.
    #[test]
    fn switching_keys_satisfy_the_key_equation() {
        let boot = crate::bootstrap::BootstrapPreset::named(
            crate::bootstrap::params::TEST_INSECURE_BOOT_N11,
        )
        .unwrap();
        let sets = [
            Parameters::preset("TEST_INSECURE_N11_L6", AllowInsecure::YesForTestsOnly).unwrap(),
            Parameters::new(&boot.literal, AllowInsecure::YesForTestsOnly).unwrap(),
        ];
        for params in sets {
            let ring = params.ring();
            let n = params.n();
            let mut kg = KeyGenerator::new(&params).unwrap();
            for max_level in [params.max_level(), 2] {
                let g = crate::ring::automorphism::galois_element_for_rotation(3, n);
                let key = kg.galois_key_up_to(g, max_level);
                let perm = ntt_permutation(params.eval_exponents(), g);
                let s = &kg.secret_key().s_qp;
                let (q_len, p_len) = (max_level + 1, params.p().len());
                let mut errors: Vec<Vec<i64>> = Vec::new();
                for d in 0..key.digits() {
                    assert_eq!(
                        key.a[d],
                        uniform_poly_from_seed(ring, &key.seed, d as u64, q_len, p_len)
                    );
                    let lo = d * params.alpha();
                    let hi = ((d + 1) * params.alpha()).min(q_len);
                    let mut e = key.b[d].clone();
                    let mut digit_error: Option<Vec<i64>> = None;
                    for i in 0..q_len + p_len {
                        let m = *ring.modulus(q_len, i);
                        let si = if i < q_len { i } else { s.q_len() + i - q_len };
                        let limb = e.limb_mut(i);
                        for (x, (&a, &sv)) in
                            limb.iter_mut().zip(key.a[d].limb(i).iter().zip(s.limb(si)))
                        {
                            *x = m.add(*x, m.mul(a, sv));
                        }
                        // Minus P s(X^g) on the digit's own limbs.
                        if (lo..hi).contains(&i) {
                            let mut sg = vec![0u64; n];
                            permute_ntt(s.limb(i), &perm, &mut sg);
                            for (x, &v) in limb.iter_mut().zip(&sg) {
                                *x = m.sub(*x, m.mul(params.p_mod_q()[i], v));
                            }
                        }
                        ring.plan(q_len, i).inverse(limb);
                        let centred: Vec<i64> = limb
                            .iter()
                            .map(|&x| {
                                if x > m.value() / 2 {
                                    x as i64 - m.value() as i64
                                } else {
                                    x as i64
                                }
                            })
                            .collect();
                        match &digit_error {
                            None => digit_error = Some(centred),
                            Some(first) => assert_eq!(first, &centred, "digit {d}, limb {i}"),
                        }
                    }
                    let e = digit_error.unwrap();
                    assert_eq!(params.error_std_dev(), 3.2);
                    // 6 sigma = 19.2: the sampler rejects beyond it.
                    assert!(e.iter().all(|x| x.abs() <= 19), "digit {d}");
                    // Variance sigma^2 + 1/12 (rounding) = 10.32; at n = 2^11 the sample variance has a
                    // relative standard error of ~3%, so 20% is > 6 standard errors.
                    let var = e.iter().map(|&x| (x * x) as f64).sum::<f64>() / n as f64;
                    assert!(
                        (var - 10.32).abs() < 0.2 * 10.32,
                        "digit {d}: variance {var}"
                    );
                    assert!(errors.iter().all(|other| other != &e), "digit {d} repeats");
                    errors.push(e);
                }
            }
        }
    }
}
