//! Bootstrapping keys: the rotation and conjugation keys the circuit needs (inside the ordinary
//! `EvaluationKeys`), and the two sparse-secret encapsulation keys. Generated on the client from the secret
//! key; the server receives `BootstrappingKeys` and never a secret.

use std::collections::BTreeMap;

use indicatif::{ProgressBar, ProgressStyle};
use rand_chacha::ChaCha20Rng;

use crate::ckks::keys::{EvaluationKeys, KeyGenerator, SwitchingKey};
use crate::ckks::params::Parameters;
use crate::ckks::sampling::{
    fresh_seed, gaussian, os_seeded_rng, sparse_ternary, uniform_poly_from_seed,
};
use crate::error::RuntimeError;
use crate::ring::automorphism::{galois_element_for_conjugation, galois_element_for_rotation};
use crate::ring::primes::ntt_primes;
use crate::ring::{Form, RingContext, RnsPoly};

/// The key that switches a level-0 ciphertext from the dense secret s to the ephemeral sparse secret s':
/// (b, a) modulo q_0 p' with b = -a s' + e + p' s. Only the q_0 and p' residues exist, so the sparse secret
/// is never exposed modulo anything larger.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseSwitchKey {
    pub(crate) prime: u64,
    /// NTT form over (q_0, p').
    pub(crate) b: RnsPoly,
    pub(crate) a: RnsPoly,
}

/// Everything the server needs to bootstrap (and to compute: relinearisation and the caller's rotations).
#[derive(Clone, Debug, PartialEq)]
pub struct BootstrappingKeys {
    pub(crate) eval: EvaluationKeys,
    pub(crate) to_sparse: SparseSwitchKey,
    /// Switches from s' back to s over QP (hybrid key switching, as any switching key).
    pub(crate) from_sparse: SwitchingKey,
}

impl BootstrappingKeys {
    pub fn evaluation_keys(&self) -> &EvaluationKeys {
        &self.eval
    }

    /// Bytes held in memory by all keys (each polynomial limb is N words).
    pub fn size_bytes(&self, params: &Parameters) -> usize {
        let galois: usize = self
            .eval
            .galois
            .values()
            .map(SwitchingKey::size_bytes)
            .sum();
        let relin = self.eval.relin.as_ref().map_or(0, SwitchingKey::size_bytes);
        // The encapsulation key: b and a over (q_0, p').
        let encapsulation = 4 * params.n() * 8;
        galois + relin + self.from_sparse.size_bytes() + encapsulation
    }
}

/// The ephemeral special prime p': the first NTT prime of `bits` bits not already in the chain.
pub(crate) fn ephemeral_prime(params: &Parameters, bits: u32) -> Result<u64, RuntimeError> {
    let used: Vec<u64> = params.q().iter().chain(params.p()).copied().collect();
    Ok(ntt_primes(bits, params.n(), 1, &used)?[0])
}

/// Client-side generation of bootstrapping keys.
pub struct BootstrapKeyGenerator<'a> {
    keygen: &'a mut KeyGenerator,
    rng: ChaCha20Rng,
}

impl std::fmt::Debug for BootstrapKeyGenerator<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BootstrapKeyGenerator")
            .finish_non_exhaustive()
    }
}

impl<'a> BootstrapKeyGenerator<'a> {
    pub fn new(keygen: &'a mut KeyGenerator) -> Result<Self, RuntimeError> {
        Ok(Self {
            keygen,
            rng: os_seeded_rng()?,
        })
    }

    /// Relinearisation, conjugation and the rotations `rotations` (the circuit's and the caller's), plus the
    /// encapsulation keys with a sparse secret of weight `hamming_weight` and a `prime_bits`-bit p'. With
    /// `progress`, an indicatif bar counts the keys on stderr.
    pub fn generate(
        &mut self,
        rotations: &[i64],
        hamming_weight: usize,
        prime_bits: u32,
        progress: bool,
    ) -> Result<BootstrappingKeys, RuntimeError> {
        let params = self.keygen.secret_key().params().clone();
        let n = params.n();
        let mut elements: Vec<u64> = rotations
            .iter()
            .map(|&k| galois_element_for_rotation(k, n))
            .filter(|&g| g != 1)
            .collect();
        elements.push(galois_element_for_conjugation(n));
        elements.sort_unstable();
        elements.dedup();
        // Galois keys, relinearisation key, two encapsulation keys.
        let total = elements.len() as u64 + 3;
        let bar = if progress {
            let bar = ProgressBar::new(total);
            if let Ok(style) = ProgressStyle::with_template(
                "bootstrapping keys {bar:40} {pos}/{len} [{elapsed_precise}, eta {eta}]",
            ) {
                bar.set_style(style);
            }
            bar
        } else {
            ProgressBar::hidden()
        };
        let mut galois = BTreeMap::new();
        for g in elements {
            galois.insert(g, self.keygen.galois_key(g));
            bar.inc(1);
        }
        let relin = self.keygen.relin_key();
        bar.inc(1);
        let sparse = sparse_ternary(&mut self.rng, n, hamming_weight);
        let prime = ephemeral_prime(&params, prime_bits)?;
        let to_sparse = self.encapsulation_key(&params, &sparse, prime)?;
        bar.inc(1);
        // The switch back from s' to s happens at the top of the chain, so the key covers every level.
        let from_sparse = {
            let ring = params.ring();
            let mut s_prime = ring.from_signed(&sparse, params.q().len(), 0);
            ring.to_ntt(&mut s_prime);
            self.keygen.switching_key(&s_prime, params.max_level())
        };
        bar.inc(1);
        bar.finish_and_clear();
        Ok(BootstrappingKeys {
            eval: EvaluationKeys {
                fingerprint: params.fingerprint(),
                relin: Some(relin),
                galois,
            },
            to_sparse,
            from_sparse,
        })
    }

    fn error(&mut self, params: &Parameters) -> Vec<i64> {
        gaussian(&mut self.rng, params.n(), params.error_std_dev())
    }

    /// (b, a) modulo q_0 p' with b = -a s' + e + p' s.
    fn encapsulation_key(
        &mut self,
        params: &Parameters,
        sparse: &[i64],
        prime: u64,
    ) -> Result<SparseSwitchKey, RuntimeError> {
        let ring = encapsulation_ring(params, prime)?;
        let e = self.error(params);
        let seed = fresh_seed(&mut self.rng);
        let a = uniform_poly_from_seed(&ring, &seed, 0, 2, 0);
        let mut b = ring.from_signed(&e, 2, 0);
        ring.to_ntt(&mut b);
        // + p' s: zero modulo p', p' mod q_0 times s modulo q_0.
        let mut s = ring.from_signed(&self.keygen.secret_key().coeffs, 2, 0);
        ring.to_ntt(&mut s);
        let p_mod_q = ring.modulus(2, 0).reduce(prime);
        ring.mul_rns_scalar_assign(&mut s, &[p_mod_q, 0]);
        ring.add_assign(&mut b, &s);
        let mut sp = ring.from_signed(sparse, 2, 0);
        ring.to_ntt(&mut sp);
        ring.mul_assign(&mut sp, &a);
        ring.sub_assign(&mut b, &sp);
        Ok(SparseSwitchKey { prime, b, a })
    }
}

/// The two-prime ring (q_0, p') of the encapsulation key.
pub(crate) fn encapsulation_ring(
    params: &Parameters,
    prime: u64,
) -> Result<RingContext, RuntimeError> {
    RingContext::new(params.n(), &[params.q()[0], prime], &[])
}

impl SparseSwitchKey {
    /// Switches a level-0 ciphertext (c_0, c_1) under s to one under s': (c_0 + ModDown(c_1 b),
    /// ModDown(c_1 a)), ModDown being the division by p' with rounding. `ring` is `encapsulation_ring`.
    pub(crate) fn switch(
        &self,
        ring: &RingContext,
        c0: &RnsPoly,
        c1: &RnsPoly,
    ) -> Result<(RnsPoly, RnsPoly), RuntimeError> {
        let n = ring.n();
        let (q_plan, p_plan) = (&ring.q_plans()[0], &ring.q_plans()[1]);
        let (q, p) = (q_plan.modulus(), p_plan.modulus());
        // c_1 lifted exactly from q_0 to (q_0, p') (centred).
        let mut coeff = c1.limb(0).to_vec();
        q_plan.inverse(&mut coeff);
        let centred: Vec<i64> = coeff.iter().map(|&x| q.center(x)).collect();
        let mut lifted = ring.from_signed(&centred, 2, 0);
        ring.to_ntt(&mut lifted);
        let p_inv = q.inv(q.reduce(self.prime));
        let mod_down = |key: &RnsPoly| -> Vec<u64> {
            let mut x = lifted.clone();
            ring.mul_assign(&mut x, key);
            let mut xp = x.limb(1).to_vec();
            p_plan.inverse(&mut xp);
            let mut corr: Vec<u64> = xp.iter().map(|&v| q.reduce_i64(p.center(v))).collect();
            q_plan.forward(&mut corr);
            x.limb(0)
                .iter()
                .zip(&corr)
                .map(|(&v, &c)| q.mul(q.sub(v, c), p_inv))
                .collect()
        };
        let d0 = mod_down(&self.b);
        let d1 = mod_down(&self.a);
        let mut out0 = c0.clone();
        out0.limb_mut(0)
            .iter_mut()
            .zip(&d0)
            .for_each(|(x, &y)| *x = q.add(*x, y));
        let out1 = RnsPoly::from_limbs(n, 1, 0, Form::Ntt, d1)?;
        Ok((out0, out1))
    }
}
