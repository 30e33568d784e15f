//! Bootstrapping keys: the rotation and conjugation keys the circuit needs (inside the ordinary
//! `EvaluationKeys`), and the two sparse-secret encapsulation keys. Generated on the client from the secret
//! key; the server receives `BootstrappingKeys` and never a secret.

use std::collections::BTreeMap;

use indicatif::{ProgressBar, ProgressStyle};
use rand_chacha::ChaCha20Rng;

use crate::bootstrap::BootstrapCircuit;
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
    /// `progress`, an indicatif bar counts the keys on stderr. Every key covers every level; see
    /// `generate_at_levels` for keys cut to the levels they serve.
    pub fn generate(
        &mut self,
        rotations: &[i64],
        hamming_weight: usize,
        prime_bits: u32,
        progress: bool,
    ) -> Result<BootstrappingKeys, RuntimeError> {
        let params = self.keygen.secret_key().params().clone();
        let top = params.max_level();
        let levels = KeyLevels {
            rotations: rotations
                .iter()
                .map(|&k| (galois_element_for_rotation(k, params.n()), top))
                .collect(),
            conjugation: top,
            relinearization: top,
        };
        self.generate_at_levels(&levels, hamming_weight, prime_bits, progress)
    }

    /// As `generate`, each switching key truncated to the highest ciphertext level it serves (`levels`;
    /// a key at level l holds l + 1 q limbs and ceil((l + 1) / alpha) digits). The switch back from the
    /// sparse secret always covers the top level, where ModRaise leaves the ciphertext.
    pub fn generate_at_levels(
        &mut self,
        levels: &KeyLevels,
        hamming_weight: usize,
        prime_bits: u32,
        progress: bool,
    ) -> Result<BootstrappingKeys, RuntimeError> {
        let params = self.keygen.secret_key().params().clone();
        let mut galois = BTreeMap::new();
        let mut relin = None;
        let (to_sparse, from_sparse) = self.generate_streaming(
            levels,
            hamming_weight,
            prime_bits,
            progress,
            &mut |tag, key| {
                match tag {
                    Some(g) => {
                        galois.insert(g, key);
                    }
                    None => relin = Some(key),
                }
                Ok(())
            },
        )?;
        Ok(BootstrappingKeys {
            eval: EvaluationKeys {
                fingerprint: params.fingerprint(),
                relin,
                galois,
            },
            to_sparse,
            from_sparse,
        })
    }

    /// `generate_at_levels` one key at a time: each switching key goes to `sink` as soon as it is made
    /// (`Some(g)` for the Galois key of element g, `None` for relinearisation), so that a caller that
    /// writes and drops it holds one key at a time; returns the two encapsulation keys.
    pub fn generate_streaming(
        &mut self,
        levels: &KeyLevels,
        hamming_weight: usize,
        prime_bits: u32,
        progress: bool,
        sink: &mut dyn FnMut(Option<u64>, SwitchingKey) -> Result<(), RuntimeError>,
    ) -> Result<(SparseSwitchKey, SwitchingKey), RuntimeError> {
        let params = self.keygen.secret_key().params().clone();
        let n = params.n();
        let conjugation = galois_element_for_conjugation(n);
        let mut elements: BTreeMap<u64, usize> = BTreeMap::new();
        for (&g, &level) in &levels.rotations {
            if g != 1 {
                raise_level(&mut elements, g, level);
            }
        }
        raise_level(&mut elements, conjugation, levels.conjugation);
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
        for (g, level) in elements {
            sink(Some(g), self.keygen.galois_key_up_to(g, level))?;
            bar.inc(1);
        }
        sink(None, self.keygen.relin_key_up_to(levels.relinearization))?;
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
        Ok((to_sparse, from_sparse))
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

/// The highest ciphertext level at which each switching key is used: rotation keys by Galois element,
/// conjugation, relinearisation. A key made for level l serves every level <= l.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyLevels {
    pub rotations: BTreeMap<u64, usize>,
    pub conjugation: usize,
    pub relinearization: usize,
}

/// Records that key `g` is used at `level` (keeps the highest).
fn raise_level(levels: &mut BTreeMap<u64, usize>, g: u64, level: usize) {
    let l = levels.entry(g).or_insert(level);
    *l = (*l).max(level);
}

impl KeyLevels {
    /// Adds the uses of `other` (each key at the higher of the two levels).
    pub fn merge(&mut self, other: &KeyLevels) {
        for (&g, &level) in &other.rotations {
            raise_level(&mut self.rotations, g, level);
        }
        self.conjugation = self.conjugation.max(other.conjugation);
        self.relinearization = self.relinearization.max(other.relinearization);
    }

    /// Records a rotation by `k` slots at `level` (the identity needs no key and is skipped).
    pub fn add_rotation(&mut self, k: i64, n: usize, level: usize) {
        let g = galois_element_for_rotation(k, n);
        if g != 1 {
            raise_level(&mut self.rotations, g, level);
        }
    }
}

impl BootstrapCircuit {
    /// The level at which the circuit uses each of its keys. Every stage's rotations act on the stage's
    /// input (hoisted baby steps and giant steps alike, before its rescale), so a stage's keys serve its
    /// input level: the trace and CoeffsToSlots sit at the top, one level lower per stage; the
    /// conjugations at level 0 (the real projection), at the end of CoeffsToSlots (before or after its
    /// last rescale) and at the output; EvalMod's products start where CoeffsToSlots ends;
    /// SlotsToCoeffs begins EvalMod's depth lower. At BOOT_N16_L10 SlotsToCoeffs rotates by the same
    /// steps as CoeffsToSlots, so its keys serve CoeffsToSlots' levels.
    pub fn key_levels(&self) -> KeyLevels {
        let n = self.params.n();
        let top = self.params.max_level();
        let mut levels = KeyLevels::default();
        for k in self.trace_rotations() {
            levels.add_rotation(k, n, top);
        }
        for (i, plan) in self.c2s.iter().enumerate() {
            for k in plan.rotations() {
                levels.add_rotation(k, n, top - i);
            }
        }
        let after_c2s = top - self.c2s.len();
        let s2c_top = after_c2s - self.evalmod.depth();
        for (i, plan) in self.s2c.iter().enumerate() {
            for k in plan.rotations() {
                levels.add_rotation(k, n, s2c_top - i);
            }
        }
        // The real-slot circuit may add x + conj x before the last CoeffsToSlots stage's rescale, at
        // that stage's input level: the conjugation key serves that level (one above `after_c2s`).
        levels.conjugation = (after_c2s + 1).min(top);
        levels.relinearization = after_c2s;
        levels
    }
}

/// Keys for `circuit` plus the caller's `extra` uses, each key cut to the highest level it serves:
/// what `crate::bootstrap::generate_keys` makes, smaller (see `BootstrapCircuit::key_levels`).
pub fn generate_keys_at_levels(
    circuit: &BootstrapCircuit,
    keygen: &mut KeyGenerator,
    extra: &KeyLevels,
    progress: bool,
) -> Result<BootstrappingKeys, RuntimeError> {
    let mut levels = circuit.key_levels();
    levels.merge(extra);
    let boot = circuit.boot_params();
    BootstrapKeyGenerator::new(keygen)?.generate_at_levels(
        &levels,
        boot.ephemeral_hamming_weight,
        boot.ephemeral_prime_bits,
        progress,
    )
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may unwrap

    use num_complex::Complex64;

    use super::{BootstrapKeyGenerator, KeyLevels};
    use crate::bootstrap::params::{TEST_INSECURE_BOOT_N11, TEST_INSECURE_BOOT_N11_SPARSE};
    use crate::bootstrap::{precision_bits, BootstrapCircuit, BootstrapPreset, Bootstrapper};
    use crate::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};
    use crate::error::RuntimeError;
    use crate::ring::automorphism::galois_element_for_conjugation;
    use fhec_ir::ckks_params::AllowInsecure;

    /// Bootstraps a sweep over [-1, 1] with keys made at `levels`; the precision in bits, or the
    /// bootstrap's error.
    fn bootstrap_with(
        circuit: &BootstrapCircuit,
        levels: &KeyLevels,
    ) -> Result<(f64, usize), RuntimeError> {
        let params = circuit.params().clone();
        let mut keygen = KeyGenerator::new(&params).unwrap();
        let pk = keygen.public_key();
        let boot = circuit.boot_params();
        let keys = BootstrapKeyGenerator::new(&mut keygen)
            .unwrap()
            .generate_at_levels(
                levels,
                boot.ephemeral_hamming_weight,
                boot.ephemeral_prime_bits,
                false,
            )
            .unwrap();
        let bytes = keys.size_bytes(&params);
        let bootstrapper = Bootstrapper::new(circuit.clone(), keys).unwrap();
        let encoder = Encoder::new(&params);
        let mut enc = Encryptor::new(&params, pk).unwrap();
        let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
        let slots = circuit.layout().slots;
        let x: Vec<Complex64> = (0..slots)
            .map(|i| Complex64::new(-1.0 + 2.0 * i as f64 / (slots - 1) as f64, 0.0))
            .collect();
        let pt = encoder
            .encode_complex(&x, slots, 0, params.default_scale())
            .unwrap();
        let out = bootstrapper.bootstrap(&enc.encrypt(&pt).unwrap())?;
        let got = encoder.decode_complex(&dec.decrypt(&out).unwrap()).unwrap();
        Ok((precision_bits(&got, &x), bytes))
    }

    /// Keys cut to `BootstrapCircuit::key_levels` bootstrap as precisely as the issue asks (20 bits, the
    /// bar of the other bootstrapping tests) with fewer bytes than full keys, for full and sparse
    /// packing; and the levels are tight: the lowest rotation key or the relinearisation key one level
    /// lower is refused by the bootstrap (a key-level error, not a wrong result). (The conjugation
    /// key's level also covers a conjugation before CoeffsToSlots' last rescale, which the circuit may
    /// or may not do, so it is not pinned.)
    #[test]
    fn keys_at_their_levels_bootstrap_and_the_levels_are_tight() {
        for name in [TEST_INSECURE_BOOT_N11, TEST_INSECURE_BOOT_N11_SPARSE] {
            let preset = BootstrapPreset::named(name).unwrap();
            let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
            let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
            let levels = circuit.key_levels();
            let top = params.max_level();
            assert!(levels.rotations.values().any(|&l| l < top), "{name}");
            let (bits, bytes) = bootstrap_with(&circuit, &levels).unwrap();
            let mut full = levels.clone();
            full.rotations.values_mut().for_each(|l| *l = top);
            full.conjugation = top;
            full.relinearization = top;
            let (full_bits, full_bytes) = bootstrap_with(&circuit, &full).unwrap();
            eprintln!(
                "{name}: {bits:.2} bits with keys at their levels ({bytes} B), {full_bits:.2} bits \
                 with full keys ({full_bytes} B)"
            );
            assert!(bits >= 20.0, "{name}: {bits:.2} bits");
            assert!(bytes < full_bytes, "{name}");
            // The lowest-level rotation key one level lower, then the relinearisation key one level
            // lower: each must be refused.
            let (&lowest, _) = levels
                .rotations
                .iter()
                .filter(|(&g, _)| g != galois_element_for_conjugation(params.n()))
                .min_by_key(|(_, &l)| l)
                .unwrap();
            let mut short = [levels.clone(), levels.clone()];
            *short[0].rotations.get_mut(&lowest).unwrap() -= 1;
            short[1].relinearization -= 1;
            for (what, l) in ["rotation", "relinearisation"].iter().zip(&short) {
                assert!(
                    matches!(
                        bootstrap_with(&circuit, l),
                        Err(RuntimeError::KeyLevelTooLow { .. })
                    ),
                    "{name}: a {what} key one level below its use was not refused"
                );
            }
        }
    }

    /// The circuit's own uses merged with a caller's: each key at the higher level, keys of either kept.
    #[test]
    fn merged_levels_keep_the_higher_use() {
        let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
        let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
        let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
        let n = params.n();
        let mut extra = KeyLevels::default();
        extra.add_rotation(1, n, params.max_level());
        extra.add_rotation(3, n, 0);
        extra.add_rotation(0, n, 5);
        let mut merged = circuit.key_levels();
        merged.merge(&extra);
        let g = |k| crate::ring::automorphism::galois_element_for_rotation(k, n);
        assert_eq!(merged.rotations[&g(1)], params.max_level());
        assert!(merged.rotations.contains_key(&g(3)));
        assert!(
            !merged.rotations.contains_key(&1),
            "the identity needs no key"
        );
    }
}
